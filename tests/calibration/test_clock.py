"""The one map of the autopilot's clock onto commands (daif_mav.companion.flightlog.AutopilotClock),
as identification, the step-response analysis and the flight replays use it; and the calibration
package's shape: analysis apart from flying, tools that import it without editing sys.path."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daif_mav.calibration.analysis import to_autopilot_clock
from daif_mav.companion.flightlog import AutopilotClock

ROOT = Path(__file__).resolve().parents[2]


def _samples(rate=1.0, c=-1000.0, downlink=(0.15, 0.2), n=500, seed=0):
    """50 Hz samples of an autopilot whose clock is ``rate * wall + c``, each received after a
    downlink delay drawn from ``downlink``: (received wall s, stamp s)."""
    rng = np.random.default_rng(seed)
    wall = 2000.0 + 0.02 * np.arange(n)
    return wall + rng.uniform(*downlink, n), rate * wall + c


def test_telemetry_maps_by_the_least_delayed_sample():
    recv, stamp = _samples(downlink=(0.15, 0.2))
    clock = AutopilotClock.from_telemetry(recv, stamp)
    # without the link's delay the least delayed sample stands for none: early by its downlink
    assert clock.rate == pytest.approx(1.0, abs=1e-4)
    assert clock(2005.0) - (2005.0 - 1000.0) == pytest.approx(-0.15, abs=2e-3)
    assert clock.one_way_s is None and "round trip" in clock.includes
    assert clock.arrival(2005.0) == clock(2005.0)
    # with the link's known delay: on time, and a command arrives that much later
    known = AutopilotClock.from_telemetry(recv, stamp, downlink_s=0.15)
    assert known(2005.0) == pytest.approx(1005.0, abs=2e-3)
    assert known.arrival(2005.0) == pytest.approx(1005.15, abs=2e-3)
    assert "known delay" in known.includes


def test_a_clock_running_slow_is_followed():
    recv, stamp = _samples(rate=0.98, downlink=(0.1, 0.1001))
    clock = AutopilotClock.from_telemetry(recv, stamp, downlink_s=0.1)
    assert clock.rate == pytest.approx(0.98, abs=1e-4)
    for t in (2001.0, 2009.0):
        assert clock(t) == pytest.approx(0.98 * t - 1000.0, abs=1e-3)


def test_timesync_round_trips_give_the_uplink():
    wall = 5000.0 + np.arange(20.0)
    pairs = [(w, w + 0.3, (w + 0.15) - 4000.0) for w in wall]   # 150 ms each way, answered at the midpoint
    clock = AutopilotClock.from_timesync(pairs)
    assert clock(5010.0) == pytest.approx(1010.0, abs=1e-9)
    assert clock.one_way_s == pytest.approx(0.15, abs=1e-9)
    assert clock.arrival(5010.0) == pytest.approx(1010.15, abs=1e-9)


def test_the_step_analysis_maps_each_command_by_the_least_delayed_sample_near_it():
    """Within 2 s of each command (the clock here runs 1 % slow: the lag grows); a command far
    from every sample takes the least delayed of all."""
    recv, stamp = _samples(rate=0.99, downlink=(0.15, 0.4), n=1000, seed=3)
    lag = recv - stamp
    trace = {"samples": [(r, s, 0.0, 0.0, 0.0, 0.0) for r, s in zip(recv, stamp)],
             "commands": [(2003.0, (1.0, 0.0, 0.0)), (2012.5, (0.0, 1.0, 0.0)), (3000.0, (0.0, 0.0, 0.0))]}
    samples, cmds = to_autopilot_clock(trace)
    assert samples.shape == (1000, 4) and np.array_equal(samples[:, 0], stamp)
    for (t, v), (t_ap, v_ap) in zip(trace["commands"], cmds):
        near = np.abs(recv - t) <= 2.0
        want = t - (lag[near].min() if near.any() else lag.min())
        assert t_ap == pytest.approx(want, abs=1e-9) and v_ap == v
    assert cmds[1][0] < 2012.5 - lag.min() - 0.05    # the local offset, not the global one


def test_the_fit_imports_no_flying():
    """Analysis apart from flying: importing the fit does not import the step flights (nor the
    real-SITL harness they fly with)."""
    code = ("import sys, daif_mav.calibration.fit, daif_mav.calibration.analysis, daif_mav.calibration.replay; "
            "print(sorted(m for m in sys.modules if m in ('daif_mav.calibration.steps', 'daif_mav.real_sitl')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def _sys_path_edits(path: Path) -> list[int]:
    tree = ast.parse(path.read_text())
    return [n.lineno for n in ast.walk(tree)
            if isinstance(n, ast.Attribute) and n.attr in ("insert", "append")
            and isinstance(n.value, ast.Attribute) and n.value.attr == "path"
            and isinstance(n.value.value, ast.Name) and n.value.value.id == "sys"]


def test_no_tool_edits_sys_path():
    scripts = sorted(p for d in ("tools", "benchmarks", "devtools", "daif_mav", "sim") for p in (ROOT / d).rglob("*.py"))
    assert len(scripts) > 50
    edits = {str(p.relative_to(ROOT)): lines for p in scripts if (lines := _sys_path_edits(p))}
    assert edits == {}

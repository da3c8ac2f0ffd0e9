"""The compiled core (issue 25): every controller's step equals the numpy core's record
(``tests/data/core_golden.npz``, written by main 252a447's numpy core) to 1e-9, as one flight
and as a batch on per-row clocks; the sweeps' metrics equal theirs
(``tests/data/sweep_golden.json``); and no flight pays the compile on its first sample."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tests import golden_core
from tests import golden_sweep
from daif_mav.core import AxisModel, make_controller, paper_line
from daif_mav.core import kernels as kn

GOLDEN = np.load(golden_core.DATA)


def _close(got: np.ndarray, want: np.ndarray, what: str) -> None:
    got = np.broadcast_to(got.reshape(got.shape + (1,) * (want.ndim - got.ndim)), want.shape)  # AIFC's 0.0
    err = np.abs(got - want) / (1.0 + np.abs(want))
    assert np.all(err <= 1e-9), (what, float(np.nanmax(err)))


@pytest.mark.parametrize("batch", [False, True], ids=["flights", "batch"])
@pytest.mark.parametrize("case", list(golden_core.CASES))
def test_every_step_equals_the_numpy_cores_record(case, batch):
    got = golden_core.trace(case, batch)
    fields = [f for f in golden_core.FIELDS if f"{case}|{f}" in GOLDEN.files]
    assert set(got) == set(fields)
    for f in fields:
        _close(got[f], GOLDEN[f"{case}|{f}"], f"{case} {f}")


@pytest.mark.parametrize("name", list(golden_sweep.SPECS))
def test_sweep_metrics_equal_the_numpy_cores(name):
    want = json.loads(golden_sweep.DATA.read_text())[name]
    got = golden_sweep.rows(name)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.keys() == w.keys()
        for key, value in w.items():
            if isinstance(value, float) and isinstance(g[key], float):
                assert g[key] == pytest.approx(value, rel=1e-9, abs=1e-9), (name, g["run"], key)
            else:
                assert g[key] == value, (name, g["run"], key)


def test_a_flight_is_a_batch_of_one_row_bit_for_bit():
    """The same kernel: a row of a batch on its own clock is the flight alone, to the bit."""
    model = AxisModel(2, 0.0)
    target = paper_line().state
    for name in ("daif", "daif+"):
        bat = make_controller(name, model, batch=3)
        alone = [make_controller(name, model) for _ in range(3)]
        rng = np.random.default_rng(1)
        t = np.array([0.0, 0.004, 0.011])
        for i in range(200):
            y = rng.normal(0.0, 0.2, (3, 4))
            h = np.array([0.1, 0.2, 0.05]) + 0.03 * np.sin(i / 3.0)
            u = bat.step(t, y, t + h, target)
            for r, c in enumerate(alone):
                assert np.array_equal(c.step(float(t[r]), y[r], float(t[r] + h[r]), target), u[r]), (name, i, r)
            t = t + 0.01 + 0.002 * rng.random(3)
        assert np.array_equal(bat.internals.free_energy.total,
                              [c.internals.free_energy.total for c in alone])


def test_a_record_kept_from_one_step_is_not_changed_by_the_next():
    ctrl = make_controller("daif", AxisModel(2, 0.0))
    target = paper_line().state
    ctrl.step(0.0, np.zeros(4), 0.1, target)
    belief, fe = ctrl.internals.belief, ctrl.internals.free_energy.total
    kept = belief.copy()
    ctrl.step(0.01, np.ones(4), 0.11, target)
    assert np.array_equal(belief, kept) and not np.array_equal(ctrl.internals.belief, kept)
    assert fe != ctrl.internals.free_energy.total


def test_the_kernel_refuses_bad_inputs_with_the_messages_and_steps_nothing():
    ctrl = make_controller("daif+", AxisModel(2, 0.0))
    target = paper_line().state
    ctrl.step(0.0, np.zeros(4), 0.1, target)
    before = ctrl.belief.copy(), len(ctrl.predictor), ctrl.law.integral.copy()
    for y, t_s, t_act, msg in ((np.array([0.0, np.nan, 0.0, 0.0]), 0.01, 0.11, "NaN or Inf"),
                               (np.zeros(4), 0.01, 0.0, "horizon >= 0"),
                               (np.zeros(4), -0.01, 0.1, "went backwards")):
        with pytest.raises(ValueError, match=msg):
            ctrl.step(t_s, y, t_act, target)
        assert np.array_equal(ctrl.belief, before[0]) and len(ctrl.predictor) == before[1]
    assert ctrl.internals.t_s == 0.0
    ctrl.step(0.01, np.zeros(4), 0.11, target, check=True)    # and steps on afterwards


def test_the_pi_law_kernel_is_the_one_the_steps_run():
    """PILaw calls kernels.pi_law, the function the step kernels call: a D-AIF step's a_bar is
    the law applied to its recorded error."""
    ctrl = make_controller("daif", AxisModel(2, 0.4), batch=2)
    target = paper_line().state
    for i in range(3):
        t = np.full(2, 0.02 * i)
        ctrl.step(t, np.full((2, 4), 0.1 * i), t + 0.3, target)
    it = ctrl.internals
    integral = ctrl.law.integral.copy()
    P = ctrl._P
    off = np.zeros((2, 2))
    before = integral - it.error[:, :2] * 0.02        # the integral before the last step
    cmd, sat = np.empty((2, 2)), np.zeros(2, dtype=bool)
    clamped = kn.pi_law_rows(P, before, np.zeros(2, dtype=np.int64), np.ascontiguousarray(it.error),
                             np.ascontiguousarray(it.target), np.full(2, 0.02), off, cmd, sat)
    np.testing.assert_allclose(cmd, it.a_bar, rtol=1e-12, atol=1e-12)
    assert not clamped and not sat.any()


FIRST_SAMPLE = r"""
import dataclasses, json, sys, time, numpy as np
from daif_mav.companion.flight import FlightLoop
from daif_mav.core.autopilot import autopilot_params
from daif_mav.core.profiles import PROFILES
from daif_mav.core import paper_line
family, model, names = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
profile = PROFILES[(family, "velocity")]
if model == "autopilot":
    profile = dataclasses.replace(profile, autopilot=autopilot_params(family))
out = {}
for name in names:
    loop = FlightLoop(name, profile, paper_line(1.0), 10.0, 5.0, 3.0)
    loop.begin(0.0)
    times = []
    for i in range(60):
        t = 0.02 * i
        y = np.array([0.01 * i, 0.0, -10.0, 0.5, 0.0, 0.0])
        t0 = time.perf_counter()
        loop.command_state(t, y, t + 0.35)
        times.append(time.perf_counter() - t0)
        loop.record()
    out[name] = times
print(json.dumps(out))
"""


@pytest.mark.timing
@pytest.mark.parametrize("family, model, names", [
    ("px4", "lag", "daif,daif+"),
    # on the autopilot's own model each controller in a fresh process: the first one built in a
    # process must not leave a kernel (the PI law's, say) to load on its first sample
    *((f, "autopilot", n) for f in ("ardupilot", "px4") for n in ("daif", "daif+", "smith", "ppd")),
])
def test_the_first_tracked_sample_is_not_an_outlier(family, model, names):
    """In a fresh process (the kernels on disk, not yet in it) the flight loop's first sample
    costs no more than a few of its later ones: the kernels load when the loop is built."""
    run = subprocess.run([sys.executable, "-c", FIRST_SAMPLE, family, model, names], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    for name, times in json.loads(run.stdout).items():
        rest = float(np.median(times[10:]))
        assert times[0] <= 10.0 * rest + 2e-3, (name, times[0], rest)

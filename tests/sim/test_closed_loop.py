"""Closed loop on the offline simulator: D-AIFC on the paper's scenario, baselines, bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from daif_mav.core import ControllerConfig, double_integrator, make_controller, paper_line
from daif_mav.sim.closed_loop import Scenario, simulate
from daif_mav.sim.paper import PAPER_DELAYS
from daif_mav.sim.plants import Disturbance


@pytest.mark.parametrize("delay_s", PAPER_DELAYS)
def test_daif_stays_bounded_and_tracks_the_paper_line(delay_s):
    r = simulate(Scenario(controller="daif", delay_s=delay_s, record_every=10))
    m = r.metrics
    assert not m["diverged"]
    # the disturbance's d*tau prediction bias grows with the delay: ~11 m of peak per s of delay
    assert m["max_cross_track_m"] < 1.0 + 12.0 * delay_s
    # and it converges back onto the line once the disturbance is gone, but for the bias the
    # unmodelled yaw-rate term (eq. 18, 0.15 m/s^2 at 30 s) leaves through the prediction
    assert abs(r.cross_track[-1]) < 0.05 + 0.4 * delay_s
    assert abs(r.along_track[-1]) < 0.5
    # SPE barely depends on the delay (Fig. 10): the belief is the state at the sample instant
    assert m["rms_spe"] == pytest.approx(0.0403, rel=0.05)


def test_baselines_at_the_papers_gains_diverge_without_prediction():
    """The paper's k2 = 500 closes the loop at ~500 rad/s: 0.1 s of delay is ~50 rad of lag."""
    for name in ("pi", "aifc"):
        m = simulate(Scenario(controller=name, delay_s=0.1, duration_s=3.0)).metrics
        assert m["diverged"] and m["diverged_at_s"] < 1.0, name
    # with no delay the same PI law is stable: the divergence is the delay's doing
    m = simulate(Scenario(controller="pi", delay_s=0.0, duration_s=3.0, disturbances=())).metrics
    assert not m["diverged"]


def test_daif_beats_baselines_on_a_lagged_velocity_plant():
    cfg = ControllerConfig(k1=0.4, k2=1.5, kappa_u=1.5, max_command=5.0)
    common = dict(config=cfg, plant="velocity-loop", plant_lag_s=0.4, delay_s=0.6, dt_s=0.01,
                  disturbances=(Disturbance(10, 12, (0.0, 2.0)),))
    rms = {c: simulate(Scenario(controller=c, **common)).metrics["rms_cross_track_m"]
           for c in ("daif", "aifc", "pi", "smith")}
    assert rms["daif"] < min(rms["aifc"], rms["pi"], rms["smith"]), rms


def test_simulation_is_deterministic_and_seeded():
    a = simulate(Scenario(duration_s=4.0, seed=3)).metrics
    b = simulate(Scenario(duration_s=4.0, seed=3)).metrics
    c = simulate(Scenario(duration_s=4.0, seed=4)).metrics
    assert a == b
    assert a["rms_cross_track_m"] != c["rms_cross_track_m"]


def test_saturation_clamps_every_command_and_counts():
    cfg = ControllerConfig(max_command=3.0)
    r = simulate(Scenario(controller="daif", config=cfg, duration_s=8.0))
    assert np.max(np.linalg.norm(r.u, axis=1)) <= 3.0 + 1e-9
    assert r.metrics["saturations"] > 0


@pytest.mark.parametrize("kwargs, match", [
    (dict(delay_s=-0.1), "delay_s"),
    (dict(delay_s=float("nan")), "delay_s"),
    (dict(dt_s=0.0), "dt_s"),
    (dict(start=(1.0, 2.0, 3.0)), "start"),
])
def test_bad_scenarios_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Scenario(**kwargs)


def test_bad_controller_input_raises_value_error():
    m = double_integrator(2)
    c = make_controller("daif", m)
    path = paper_line().state
    with pytest.raises(ValueError, match="NaN"):
        c.step(0.0, [0, np.nan, 0, 0], 0.1, path)
    with pytest.raises(ValueError, match="entries"):
        c.step(0.0, [0, 0, 0], 0.1, path)
    with pytest.raises(ValueError, match="horizon"):
        c.step(1.0, [0, 0, 0, 0], 0.5, path)
    c.step(1.0, [0, 0, 0, 0], 1.1, path)
    with pytest.raises(ValueError, match="backwards"):
        c.step(0.5, [0, 0, 0, 0], 0.6, path)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("lqr", m)
    with pytest.raises(ValueError, match="k1"):
        ControllerConfig(k1=-1.0)
    with pytest.raises(ValueError, match="max_command"):
        ControllerConfig(max_command=0.0)


def test_paper_command_writes_figures_and_metrics(tmp_path):
    out = tmp_path / "paper"
    proc = subprocess.run([sys.executable, "-m", "daif_mav", "paper", "--out", str(out),
                           "--controllers", "daif,pi", "--delays", "0.1,0.3", "--jobs", "2"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "metrics.json").read_text())
    runs = {(r["controller"], r["delay_s"]): r for r in doc["runs"]}
    assert set(runs) == {("daif", 0.1), ("daif", 0.3), ("pi", 0.1), ("pi", 0.3)}
    assert runs[("pi", 0.1)]["diverged"] and not runs[("daif", 0.1)]["diverged"]
    for key in ("rms_cross_track_m", "max_cross_track_m", "rms_spe", "control_energy", "diverged"):
        assert key in runs[("daif", 0.3)]
    for name in ("fig5_trajectory", "fig6_control", "fig7_spe", "fig8_tracking_error",
                 "fig9_free_energy", "fig10_spe_per_delay"):
        png = out / f"{name}.png"
        assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("args, needle", [
    (["--delays", "0.1,x"], "--delays"),
    (["--controllers", "daif,lqr"], "--controllers"),
    (["--delays", "-1"], "--delays"),
])
def test_paper_command_rejects_bad_options_in_one_line(tmp_path, args, needle):
    proc = subprocess.run([sys.executable, "-m", "daif_mav", "paper", "--out", str(tmp_path)] + args,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert needle in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_ppd_is_the_pd_on_a_constant_velocity_prediction():
    """ppd: p + v h against the target at t_act, k2 on the position error, no integral (velocity
    input); the law's closed form checked on one step, and no windup over many."""
    from daif_mav.core import AxisModel, ControllerConfig, make_controller, paper_line
    model = AxisModel(2, 0.3)
    ctrl = make_controller("ppd", model, ControllerConfig(k1=0.7, k2=1.5))
    path = paper_line(1.0)
    y = np.array([0.2, -0.4, 0.5, 0.6])
    u = ctrl.step(1.0, y, 1.4, path.state)
    tgt = path.state(1.4)
    p_pred = y[:2] + y[2:] * 0.4
    assert np.allclose(u, tgt[2:] - 1.5 * (p_pred - tgt[:2]), atol=1e-12)
    for i in range(1, 200):  # a constant offset: the command does not grow (no integral)
        u2 = ctrl.step(1.0 + 0.02 * i, y, 1.4 + 0.02 * i, lambda t: tgt)
    assert np.allclose(u2, tgt[2:] - 1.5 * (p_pred - tgt[:2]), atol=1e-12)

"""Traces of every controller's step (commands and internals) on fixed inputs: the record the
compiled kernels are tested against (``tests/data/core_golden.npz``, written by the numpy core
of main 252a447 with ``python tests/golden_core.py``; ``test_core_compiled.py`` compares).

The inputs do not depend on the commands (an open loop: measurements around a drifting track
plus noise), the step jitters and the horizon swings faster than the step at times, so commands
overtake buffered ones."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from daif_mav.core import AxisModel, ControllerConfig, WaypointPath, make_controller, paper_line
from daif_mav.core.daif_plus import DAIFPlusConfig, infer_delay_config, model_error_config

DATA = Path(__file__).parent / "data" / "core_golden.npz"

#: name -> (controller, model (axes, lag, measure), config, uniform step)
CASES = {
    "daif": ("daif", (2, 0.0, "pv"), ControllerConfig(k1=20.0, k2=30.0), False),
    "daif-lag": ("daif", (3, 0.35, "pv"), ControllerConfig(k1=1.0, k2=1.6, max_command=3.0), False),
    "daif-p": ("daif", (2, 0.0, "p"), ControllerConfig(k1=20.0, k2=30.0, max_command=40.0), False),
    "daif-closed": ("daif", (2, 0.3, "pv"), ControllerConfig(k1=1.0, k2=1.6, closed_form=True), False),
    "daif-phi": ("daif", (2, 0.0, "pv"), ControllerConfig(k1=20.0, k2=30.0, phi_literal=True,
                                                          kappa_a=2.0, kappa_x=3.0), False),
    "daif-paper": ("daif", (2, 0.0, "pv"), ControllerConfig(), True),
    "daif+": ("daif+", (2, 0.0, "pv"), DAIFPlusConfig(k1=20.0, k2=30.0, max_command=50.0), False),
    "daif+paper": ("daif+", (2, 0.0, "pv"), DAIFPlusConfig(), True),
    "daif+lag": ("daif+", (3, 0.35, "pv"), DAIFPlusConfig(k1=1.0, k2=1.6, max_command=3.0), False),
    "daif+explained": ("daif+", (3, 0.25, "pv"),
                       model_error_config(k1=0.4, k2=1.5, max_command=5.0, disturbance_rw_cap=20.0), False),
    "daif+slow": ("daif+", (2, 0.0, "pv"), DAIFPlusConfig(k1=20.0, k2=30.0, kappa_x=0.5, kappa_d=2.0,
                                                          state_var=0.5), False),
    "daif+adapt": ("daif+", (2, 0.0, "pv"), DAIFPlusConfig(k1=20.0, k2=30.0, adapt_precision=True,
                                                           precision_bound=3.0), False),
    "daif+p": ("daif+", (2, 0.3, "p"), DAIFPlusConfig(k1=1.0, k2=1.6, adapt_disturbance=False), False),
    "daif+closed": ("daif+", (2, 0.0, "pv"), DAIFPlusConfig(k1=20.0, k2=30.0, closed_form=True,
                                                            max_disturbance=4.0), False),
    "daif+delay": ("daif+", (2, 0.0, "pv"), infer_delay_config(k1=20.0, k2=30.0), True),
    "aifc": ("aifc", (2, 0.0, "pv"), ControllerConfig(kappa_u=3.0), False),
    "pi": ("pi", (2, 0.35, "pv"), ControllerConfig(k1=1.0, k2=1.6, max_command=3.0), False),
    "smith": ("smith", (2, 0.35, "pv"), ControllerConfig(k1=1.0, k2=1.6), False),
    "ppd": ("ppd", (2, 0.0, "pv"), ControllerConfig(k1=20.0, k2=30.0), False),
}

FIELDS = ("command", "belief", "prior", "predicted", "error", "a_bar", "disturbance", "rw_factor",
          "pi_obs", "fe_state", "fe_sensory", "fe_control", "saturated")
STEPS = 300
ROWS = 3


def _inputs(case: str, k: int, p: int, uniform: bool):
    """(t_s (STEPS, ROWS), t_act, y (STEPS, ROWS, p)): per-row clocks and horizons."""
    rng = np.random.default_rng(sum(map(ord, case)))
    base = 0.001 if uniform else 0.02
    dt = np.full((STEPS, ROWS), base) if uniform else base * rng.uniform(0.6, 1.4, (STEPS, ROWS))
    t_s = np.cumsum(dt, axis=0) + np.array([0.0, 0.013, 0.31])[:ROWS]
    i = np.arange(STEPS)[:, None]
    if uniform:
        h = np.full((STEPS, ROWS), 0.1) + np.array([0.0, 0.02, 0.05])[:ROWS]
    else:
        h = 0.25 + 0.12 * np.sin(i / 5.0 + np.arange(ROWS)) + 0.03 * np.arange(ROWS)
    t_act = t_s + h
    pos = np.stack([np.sin(0.7 * t_s + a) * (1.5 + a) for a in range(k)], axis=-1)
    vel = np.stack([0.7 * np.cos(0.7 * t_s + a) * (1.5 + a) for a in range(k)], axis=-1)
    y = np.concatenate((pos, vel), axis=-1)[..., :p] + rng.normal(0, 0.05, (STEPS, ROWS, p))
    y[120:140, :, k:] += 0.4 if p > k else 0.0          # a step in the velocities (a gust)
    return t_s, t_act, y


def _target(k: int, bent: bool):
    if k == 2 and not bent:
        return paper_line().state
    path = WaypointPath([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]], 0.8) if bent else paper_line()
    if k == 2:
        return path.state

    def state3(t):
        s = path.state(t)
        z = np.zeros(s.shape[:-1] + (1,))
        return np.concatenate((s[..., :2], z, s[..., 2:], z), axis=-1)
    return state3


def _record(it, u) -> dict:
    fe = it.free_energy
    out = {"command": u, "belief": it.belief, "prior": it.prior, "predicted": it.predicted,
           "error": it.error, "a_bar": it.a_bar, "saturated": it.saturated,
           "disturbance": getattr(it, "disturbance", None), "rw_factor": getattr(it, "rw_factor", None),
           "pi_obs": getattr(it, "pi_obs", None)}
    if fe is not None:
        out.update(fe_state=fe.state, fe_sensory=fe.sensory, fe_control=fe.control)
    return out


def trace(case: str, batch: bool) -> dict[str, np.ndarray]:
    """The case's STEPS steps: as ROWS one-flight controllers (batch False) or one controller of
    ROWS rows on per-row clocks (batch True, not for a uniform-step case's delay bank).
    Returns field -> (STEPS, ROWS, ...) (absent fields left out)."""
    name, (k, lag, measure), config, uniform = CASES[case]
    model = AxisModel(k, lag, measure)
    t_s, t_act, y = _inputs(case, k, model.p, uniform)
    target = _target(k, bent=case.endswith("lag"))
    if batch:
        ctrl = make_controller(name, model, config, batch=ROWS)
        steps = [[_record(ctrl.internals, ctrl.step(t_s[i], y[i], t_act[i], target)) for i in range(STEPS)]]
        per_row = False
    else:
        steps = []
        for r in range(ROWS):
            ctrl = make_controller(name, model, config)
            steps.append([_record(ctrl.internals, ctrl.step(float(t_s[i, r]), y[i, r], float(t_act[i, r]), target))
                          for i in range(STEPS)])
        per_row = True
    out = {}
    for f in FIELDS:
        if steps[0][0].get(f) is None:
            continue
        if per_row:   # (ROWS, STEPS, ...) -> (STEPS, ROWS, ...)
            arr = np.array([[np.asarray(s[f], dtype=float) for s in row] for row in steps])
            out[f] = np.swapaxes(arr, 0, 1)
        else:
            out[f] = np.array([np.asarray(s[f], dtype=float) for s in steps[0]])
    return out


def write() -> None:
    data = {}
    for case in CASES:
        for f, arr in trace(case, batch=False).items():
            data[f"{case}|{f}"] = arr
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **data)
    print(f"wrote {DATA} ({len(data)} arrays)")


if __name__ == "__main__":
    sys.exit(write())

#!/usr/bin/env python3
"""Fit an airframe preset's velocity loops to a step-response trace of tools/step_response.py.

Each measured step (a single-axis change of the velocity setpoint) is one row of a batched
:class:`sim.airframes.AirframePlant` trimmed at the step's start; scipy's least squares fits the
horizontal loop (dead time, kp, ki, attitude lag, shaper time constant, linear drag) to the
north/east steps, then the vertical loop (same dead time) to the down steps. Prints the fitted
parameters, the RMS residual, and the preset's figures beside the measured ones.

    python tools/fit_airframe.py arducopter sr-ardupilot/trace.json
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent))
from step_response import analyse, to_autopilot_clock  # noqa: E402

from daif_mav.sim.airframes import AirframePlant, airframe, trim  # noqa: E402

WINDOW_S = 4.0
H_PARAMS = ("kp_1_s", "ki_1_s2", "tau_att_s", "tau_shape_s", "drag_lin_1_s")


def measured_steps(trace: dict, axes: str) -> list[tuple[float, float, np.ndarray, np.ndarray]]:
    """(v0, v1, t since the command, velocity) of each single-axis step on ``axes``."""
    samples, cmds = to_autopilot_clock(trace)
    out = []
    for i in range(1, len(cmds)):
        (t_cmd, v), prev = cmds[i], cmds[i - 1][1]
        changed = [a for a in range(3) if v[a] != prev[a]]
        if len(changed) != 1 or "ned"[changed[0]] not in axes:
            continue
        a = changed[0]
        t_end = min(cmds[i + 1][0] if i + 1 < len(cmds) else samples[-1, 0], t_cmd + WINDOW_S)
        sel = (samples[:, 0] >= t_cmd) & (samples[:, 0] < t_end)
        out.append((prev[a], v[a], samples[sel, 0] - t_cmd, samples[sel, 1 + a]))
    return out


def simulate(af, steps, axis: int) -> list[np.ndarray]:
    """The preset's velocity on ``axis`` at each step's sample times."""
    B = len(steps)
    plant = AirframePlant(af, n_axes=3, batch=B)
    v0 = np.zeros((B, 3))
    v0[:, axis] = [s[0] for s in steps]
    trim(plant, v0)
    u = v0.copy()
    u[:, axis] = [s[1] for s in steps]
    plant.command(u, 0.0)
    n = int(WINDOW_S / plant.h) + 1
    ts, vs = np.zeros(n + 1), np.zeros((n + 1, B))
    vs[0] = v0[:, axis]
    for i in range(n):
        plant.step(plant.h)
        ts[i + 1], vs[i + 1] = plant.t, plant._x[:, 3 + axis]
    return [np.interp(s[2], ts, vs[:, r]) for r, s in enumerate(steps)]


def _with(af, group: str, names, x, dead: float | None = None):
    loop = replace(getattr(af, group), **dict(zip(names, map(float, x))))
    return replace(af, **{group: loop}, **({} if dead is None else {"dead_time_s": float(dead)}))


def fit(name: str, trace: dict) -> tuple[object, dict]:
    af = airframe(name)
    report = {}
    h_steps = measured_steps(trace, "ne")
    if h_steps:
        x0 = [af.dead_time_s] + [getattr(af.horizontal, p) for p in H_PARAMS]
        lo = [0.0, 0.2, 0.0, 0.02, 0.01, 0.0]
        hi = [0.5, 10.0, 10.0, 0.6, 1.5, 2.0]

        def res_h(x):
            trial = _with(af, "horizontal", H_PARAMS, x[1:], dead=x[0])
            return np.concatenate([s - m[3] for s, m in zip(simulate(trial, h_steps, 0), h_steps)])
        r = least_squares(res_h, np.clip(x0, lo, hi), bounds=(lo, hi), diff_step=0.02, max_nfev=60)
        af = _with(af, "horizontal", H_PARAMS, r.x[1:], dead=r.x[0])
        report["horizontal"] = {"dead_time_s": round(float(r.x[0]), 4),
                                **{p: round(float(v), 4) for p, v in zip(H_PARAMS, r.x[1:])},
                                "rms_residual_m_s": round(float(np.sqrt(np.mean(r.fun ** 2))), 4)}
    v_steps = measured_steps(trace, "d")
    if v_steps:
        x0 = [getattr(af.vertical, p) for p in H_PARAMS]
        lo, hi = [0.2, 0.0, 0.01, 0.01, 0.0], [15.0, 15.0, 0.6, 1.5, 2.0]

        def res_v(x):
            trial = _with(af, "vertical", H_PARAMS, x)
            return np.concatenate([s - m[3] for s, m in zip(simulate(trial, v_steps, 2), v_steps)])
        r = least_squares(res_v, np.clip(x0, lo, hi), bounds=(lo, hi), diff_step=0.02, max_nfev=60)
        af = _with(af, "vertical", H_PARAMS, r.x)
        report["vertical"] = {**{p: round(float(v), 4) for p, v in zip(H_PARAMS, r.x)},
                              "rms_residual_m_s": round(float(np.sqrt(np.mean(r.fun ** 2))), 4)}
    return af, report


def fit_report(name: str, trace: dict) -> dict:
    af, report = fit(name, trace)
    report["measured"] = analyse(trace)["summary"]
    return report


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    print(json.dumps(fit_report(sys.argv[1], json.loads(Path(sys.argv[2]).read_text())), indent=1))

"""Fit an airframe preset's velocity loops to a step-response trace of :mod:`daif_mav.calibration.steps`.

Each measured step (a single-axis change of the velocity setpoint) is one row of a batched
:class:`sim.airframes.AirframePlant` trimmed at the step's start; scipy's least squares fits the
horizontal loop (dead time, kp, ki, attitude lag, shaper time constant) to the north/east
steps, then the vertical loop (same dead time) to the down steps. Calm steps cannot identify
drag or how stiff the loop is (a stiff loop and a soft one both follow the shaper): with a wind
step in the trace (``steps --wind``), the loop gains, attitude lag and drag are
fitted to the wind responses (a few starting points), then dead time, shaper and feed-forward
to the steps again. Without one, drag
stays the preset's. Prints the fitted
parameters, the RMS residual, and the preset's figures beside the measured ones.

With ``--replay``, companion flights through a wind step (their tlogs, from
``python -m daif_mav.real_sitl --wind``) join the wind stage: each flight's setpoints are replayed
into the preset at the instants they reached the autopilot (:mod:`.replay`), and the cross-track deviation over
the 3 s after the step is fitted beside the held-setpoint wind response (residuals in m and m/s
side by side). A step response at rest says nothing of how the loop answers a controller's
corrections while it holds the wind; these flights do.

    python -m daif_mav.calibration.fit arducopter sr-ardupilot/trace.json
    python -m daif_mav.calibration.fit arducopter sr-ardupilot/trace.json --replay ppd/flight.tlog daif+/flight.tlog
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from daif_mav.sim.airframes import AirframePlant, airframe, trim
from daif_mav.sim.wind import Wind, WindStep

from .analysis import analyse, to_autopilot_clock, wind_events
from .replay import read_flight, replay

WINDOW_S = 4.0
H_PARAMS = ("kp_1_s", "ki_1_s2", "tau_att_s", "tau_shape_s")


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


def measured_winds(trace: dict, window_s: float = 8.0):
    """The wind sequence as one segment: [(t of each change since the first, its change)],
    t since the first change, (vn, ve) from it to the last change + ``window_s`` (or to a jump
    of the estimate)."""
    events = wind_events(trace)
    if not events:
        return None
    samples, _ = to_autopilot_clock(trace)
    t0 = events[0][0]
    sel = (samples[:, 0] >= t0) & (samples[:, 0] < events[-1][0] + window_s)
    t, v = samples[sel, 0] - t0, samples[sel, 1:3]
    # an estimate that jumps (an EKF reset: no airframe changes speed by 0.3 m/s in a sample)
    # ends the usable segment
    jump = np.nonzero(np.max(np.abs(np.diff(v, axis=0)), axis=1) > 0.3)[0]
    if len(jump):
        t, v = t[:jump[0] + 1], v[:jump[0] + 1]
    return [(at - t0, dw) for at, dw in events if at - t0 < t[-1]], t, v


def simulate_winds(af, winds) -> np.ndarray:
    """The preset's (vn, ve) holding zero velocity, calm at first, through the wind changes."""
    changes, t, _ = winds
    wind = Wind(steps=tuple(WindStep(max(at, 1e-9), tuple(d)) for at, d in changes))
    plant = AirframePlant(af, n_axes=3, wind=wind)
    trim(plant, np.zeros(3))
    n = int(t[-1] / plant.h) + 2
    ts, vs = np.zeros(n + 1), np.zeros((n + 1, 2))
    for i in range(n):
        plant.step(plant.h)
        ts[i + 1], vs[i + 1] = plant.t, plant._x[0, 3:5]
    return np.column_stack([np.interp(t, ts, vs[:, j]) for j in range(2)])


def _with(af, group: str, names, x, dead: float | None = None):
    loop = replace(getattr(af, group), **dict(zip(names, map(float, x))))
    return replace(af, **{group: loop}, **({} if dead is None else {"dead_time_s": float(dead)}))


def replay_residuals(af, flights, wind_m_s: float, wind_from_deg: float) -> np.ndarray:
    """Real minus replayed cross-track deviation (m) of each flight over the 3 s after its
    wind step, every 5th substep (20 ms)."""
    out = []
    for f in flights:
        _, real, sim = replay(f, af, wind_m_s, wind_from_deg)
        out.append((real - sim)[::5])
    return np.concatenate(out)


def fit(name: str, trace: dict, flights=(), wind_m_s: float = 6.0, wind_from_deg: float = 135.0) -> tuple[object, dict]:
    af = airframe(name)
    report = {}
    h_steps = measured_steps(trace, "ne")
    if h_steps:
        x0 = [af.dead_time_s] + [getattr(af.horizontal, p) for p in H_PARAMS]
        lo = [0.0, 0.2, 0.0, 0.01, 0.01]
        hi = [0.5, 15.0, 15.0, 0.6, 1.5]

        def res_h(x):
            trial = _with(af, "horizontal", H_PARAMS, x[1:], dead=x[0])
            return np.concatenate([s - m[3] for s, m in zip(simulate(trial, h_steps, 0), h_steps)])
        r = least_squares(res_h, np.clip(x0, lo, hi), bounds=(lo, hi), diff_step=0.02, max_nfev=60)
        af = _with(af, "horizontal", H_PARAMS, r.x[1:], dead=r.x[0])
        winds = measured_winds(trace)
        if winds:   # the loop's stiffness and the drag from the wind, then the rest from the steps
            W = ("kp_1_s", "ki_1_s2", "tau_att_s", "drag_lin_1_s", "drag_quad_1_m")
            lw, hw = [0.1, 0.0, 0.01, 0.0, 0.0], [15.0, 15.0, 0.6, 2.0, 0.2]

            def res_w(x):
                trial = _with(af, "horizontal", W, x)
                return (simulate_winds(trial, winds) - winds[2]).ravel()
            # a few starts: the preset's, a lightly damped PI loop (ArduCopter's), PX4's defaults on
            # SIH's drag (MPC_XY_VEL_P/I_ACC 1.8 / 0.4, SIH_KDV 1 on 1 kg)
            starts = [[getattr(af.horizontal, p) for p in W], [1.1, 3.2, 0.02, 0.3, 0.01],
                      [1.8, 0.4, 0.05, 1.0, 0.0]]
            rw = min((least_squares(res_w, np.clip(x, lw, hw), bounds=(lw, hw), diff_step=0.02, max_nfev=12)
                      for x in starts), key=lambda r: r.cost)
            af = _with(af, "horizontal", W, rw.x)
            report["wind"] = {**{p: round(float(v), 4) for p, v in zip(W, rw.x)},
                              "rms_residual_m_s": round(float(np.sqrt(np.mean(rw.fun ** 2))), 4)}
            if flights:   # everything at once: the steps, the held wind and the closed-loop flights
                J = ("kp_1_s", "ki_1_s2", "tau_att_s", "tau_shape_s", "drag_lin_1_s", "drag_quad_1_m", "ff")
                lj = [0.0, 0.1, 0.0, 0.005, 0.01, 0.0, 0.0, 0.0]
                hj = [0.5, 15.0, 15.0, 0.6, 1.5, 2.0, 0.2, 1.5]

                def parts(x):
                    trial = _with(af, "horizontal", J, x[1:], dead=x[0])
                    return (np.concatenate([s - m[3] for s, m in zip(simulate(trial, h_steps, 0), h_steps)]),
                            (simulate_winds(trial, winds) - winds[2]).ravel(),
                            replay_residuals(trial, flights, wind_m_s, wind_from_deg))

                x0 = [af.dead_time_s] + [getattr(af.horizontal, p) for p in J]
                before = parts(x0)
                rj = least_squares(lambda x: np.concatenate(parts(x)), np.clip(x0, lj, hj), bounds=(lj, hj),
                                   diff_step=0.02, max_nfev=25)
                af = _with(af, "horizontal", J, rj.x[1:], dead=rj.x[0])
                rms = lambda r: round(float(np.sqrt(np.mean(r ** 2))), 4)  # noqa: E731
                report["closed_loop"] = {"flights": len(flights), "dead_time_s": round(float(rj.x[0]), 4),
                                         **{p: round(float(v), 4) for p, v in zip(J, rj.x[1:])},
                                         "before (steps m/s, wind m/s, flights m)": [rms(r) for r in before],
                                         "after (steps m/s, wind m/s, flights m)": [rms(r) for r in parts(rj.x)]}
            else:   # then dead time, shaper and feed-forward from the steps again
                S = ("tau_shape_s", "ff")

                def res_s(x):
                    trial = _with(af, "horizontal", S, x[1:], dead=x[0])
                    return np.concatenate([s - m[3] for s, m in zip(simulate(trial, h_steps, 0), h_steps)])
                xs = [af.dead_time_s] + [getattr(af.horizontal, p) for p in S]
                ls_, hs_ = [0.0, 0.01, 0.0], [0.5, 1.5, 1.5]
                r = least_squares(res_s, np.clip(xs, ls_, hs_), bounds=(ls_, hs_), diff_step=0.02, max_nfev=60)
                af = _with(af, "horizontal", S, r.x[1:], dead=r.x[0])
        steps_res = np.concatenate([s - m[3] for s, m in zip(simulate(af, h_steps, 0), h_steps)])
        report["horizontal"] = {"dead_time_s": round(af.dead_time_s, 4),
                                **{p: round(float(getattr(af.horizontal, p)), 4) for p in H_PARAMS + ("ff",)},
                                "rms_residual_m_s": round(float(np.sqrt(np.mean(steps_res ** 2))), 4)}
    v_steps = measured_steps(trace, "d")
    if v_steps:
        x0 = [getattr(af.vertical, p) for p in H_PARAMS]
        lo, hi = [0.2, 0.0, 0.01, 0.01], [15.0, 15.0, 0.6, 1.5]

        def res_v(x):
            trial = _with(af, "vertical", H_PARAMS, x)
            return np.concatenate([s - m[3] for s, m in zip(simulate(trial, v_steps, 2), v_steps)])
        r = least_squares(res_v, np.clip(x0, lo, hi), bounds=(lo, hi), diff_step=0.02, max_nfev=60)
        af = _with(af, "vertical", H_PARAMS, r.x)
        report["vertical"] = {**{p: round(float(v), 4) for p, v in zip(H_PARAMS, r.x)},
                              "rms_residual_m_s": round(float(np.sqrt(np.mean(r.fun ** 2))), 4)}
    return af, report


def fit_report(name: str, trace: dict, flights=(), **wind) -> dict:
    af, report = fit(name, trace, flights, **wind)
    report["measured"] = analyse(trace)["summary"]
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("preset")
    p.add_argument("trace", help="the trace.json of python -m daif_mav.calibration.steps")
    p.add_argument("--replay", nargs="*", default=[], help="tlogs of companion flights through a wind step")
    p.add_argument("--latency", type=float, default=0.15, help="their link latency each way, s (default 0.15)")
    p.add_argument("--wind", default="6,135", help="their wind step: SPEED,FROM_DEG (default 6,135)")
    args = p.parse_args(argv)
    try:
        speed, from_deg = (float(x) for x in args.wind.split(","))
        trace = json.loads(Path(args.trace).read_text())
        flights = [read_flight(t, args.latency) for t in args.replay]
        airframe(args.preset)
    except (OSError, ValueError) as exc:
        print(f"daif_mav.calibration.fit: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(fit_report(args.preset, trace, flights, wind_m_s=speed, wind_from_deg=from_deg), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

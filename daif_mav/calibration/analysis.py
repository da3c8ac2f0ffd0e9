"""Step responses and wind responses out of a recorded trace (:mod:`daif_mav.calibration.steps`'s
``trace.json``): the analysis, apart from the flying.

Per velocity step: the dead time (command to 5 % of the step), the time to 63 %, the rise time
(10 -> 90 %), the overshoot and the settling time (into +-5 % of the final value for good), all
from the command's send time mapped onto the autopilot's clock; per wind change while holding
zero velocity: the peak speed it caused and the time to recover. The autopilot's clock is mapped
to this machine's by :class:`daif_mav.companion.flightlog.AutopilotClock`: the offset of the least
delayed sample within 2 s of each command (a SITL under load runs its clock slower than the wall's).
"""

from __future__ import annotations

import json
import math

import numpy as np

from daif_mav.companion.flightlog import AutopilotClock
from daif_mav.sim.wind import wind_from

#: a command's offset is taken from the least delayed sample this close to it (s)
CLOCK_WINDOW_S = 2.0


def to_autopilot_clock(trace: dict) -> tuple[np.ndarray, list]:
    """Samples as (t, vn, ve, vd) on the autopilot's clock and the commands on the same clock."""
    s = np.array(trace["samples"], dtype=float)
    clock = AutopilotClock.from_telemetry(s[:, 0], s[:, 1], window_s=CLOCK_WINDOW_S)
    times = clock.arrival(np.array([t for t, _ in trace["commands"]], dtype=float))
    cmds = [(float(ta), tuple(v)) for ta, (_, v) in zip(times, trace["commands"])]
    return np.column_stack((s[:, 1], s[:, 2:5])), cmds


def crossing(t: np.ndarray, frac: np.ndarray, level: float) -> float:
    """First time frac reaches level (linear between samples); NaN if never."""
    idx = np.nonzero(frac >= level)[0]
    if not len(idx):
        return math.nan
    i = idx[0]
    if i == 0:
        return float(t[0])
    f0, f1 = frac[i - 1], frac[i]
    return float(t[i - 1] + (level - f0) / (f1 - f0) * (t[i] - t[i - 1]))


def step_figures(t: np.ndarray, v: np.ndarray, t_cmd: float, v0: float, v1: float) -> dict:
    """Figures of one step from v0 to v1 commanded at t_cmd (t, v: the samples until the next
    command). The final value is the mean of the last second."""
    final = float(np.mean(v[t >= t[-1] - 1.0]))
    start = v0
    span = final - start
    frac = (v - start) / span
    tr = t - t_cmd
    dead = crossing(tr, frac, 0.05)
    t10, t63, t90 = (crossing(tr, frac, x) for x in (0.1, 0.632, 0.9))
    outside = np.nonzero(np.abs(frac - 1.0) > 0.05)[0]
    settle = float(tr[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(tr) else (
        math.nan if len(outside) else 0.0)
    return {"from_m_s": v0, "to_m_s": v1, "final_m_s": round(final, 4),
            "dead_time_s": round(dead, 3), "t63_s": round(t63, 3), "tau63_s": round(t63 - dead, 3),
            "rise_10_90_s": round(t90 - t10, 3),
            "overshoot_pct": round(max(0.0, float(np.max(frac)) - 1.0) * 100, 1),
            "settling_5pct_s": round(settle, 3)}


def analyse(trace: dict) -> dict:
    samples, cmds = to_autopilot_clock(trace)
    t = samples[:, 0]
    steps = []
    for i in range(1, len(cmds)):
        t_cmd, v = cmds[i]
        prev = cmds[i - 1][1]
        changed = [a for a in range(3) if v[a] != prev[a]]
        if len(changed) != 1:
            continue
        ax = changed[0]
        t_end = cmds[i + 1][0] if i + 1 < len(cmds) else t[-1]
        sel = (t >= t_cmd) & (t < t_end)
        if sel.sum() < 10:
            continue
        fig = step_figures(t[sel], samples[sel, 1 + ax], t_cmd, prev[ax], v[ax])
        fig["axis"] = "ned"[ax]
        steps.append(fig)
    return {"steps": steps, "summary": summarise(steps), "wind": wind_figures(trace)}


def wind_events(trace: dict) -> list[tuple[float, tuple]]:
    """Each wind change as (time on the autopilot's clock, its NED air-velocity change)."""
    if not trace.get("winds"):
        return []
    lagged = {"commands": [(t, (0.0, 0.0, 0.0)) for t, _, _ in trace["winds"]], "samples": trace["samples"]}
    times = [t for t, _ in to_autopilot_clock(lagged)[1]]
    out, prev = [], np.zeros(3)
    for t, (_, speed, frm) in zip(times, trace["winds"]):
        w = np.array(wind_from(speed, frm))
        out.append((t, tuple(w - prev)))
        prev = w
    return out


def wind_figures(trace: dict, window_s: float = 8.0) -> list[dict]:
    """Per wind change while holding zero velocity: the peak horizontal speed it caused, when,
    and the time until the speed is back under 10 % of that peak for good."""
    if not trace.get("winds"):
        return []
    samples, _ = to_autopilot_clock(trace)
    out = []
    for t0, dw in wind_events(trace):
        sel = (samples[:, 0] >= t0) & (samples[:, 0] < t0 + window_s)
        t, speed = samples[sel, 0] - t0, np.hypot(samples[sel, 1], samples[sel, 2])
        i = int(np.argmax(speed))
        above = np.nonzero(speed > 0.1 * speed[i])[0]
        out.append({"wind_change_m_s": round(float(np.hypot(dw[0], dw[1])), 2),
                    "peak_speed_m_s": round(float(speed[i]), 3), "peak_at_s": round(float(t[i]), 3),
                    "recovered_10pct_s": round(float(t[above[-1]]), 3) if len(above) else 0.0})
    return out


def summarise(steps: list[dict]) -> dict:
    """Medians per axis group (horizontal, vertical) over the 1 m/s steps, and over all."""
    out = {}
    for group, axes in (("horizontal", "ne"), ("vertical", "d")):
        for size, pick in (("1 m/s", lambda s: abs(s["to_m_s"] - s["from_m_s"]) == 1.0), ("all", lambda s: True)):
            sel = [s for s in steps if s["axis"] in axes and pick(s)]
            if not sel:
                continue
            keys = ("dead_time_s", "t63_s", "tau63_s", "rise_10_90_s", "overshoot_pct", "settling_5pct_s")
            out[f"{group}, {size} steps"] = {k: round(float(np.nanmedian([s[k] for s in sel])), 3) for k in keys} | {"n": len(sel)}
    return out


def print_table(result: dict) -> None:
    print(f"{'axis':4} {'from':>5} {'to':>5} {'dead s':>7} {'t63 s':>6} {'tau63 s':>7} {'rise s':>7} "
          f"{'over %':>6} {'settle s':>8}")
    for s in result["steps"]:
        print(f"{s['axis']:4} {s['from_m_s']:5.1f} {s['to_m_s']:5.1f} {s['dead_time_s']:7.3f} {s['t63_s']:6.3f} "
              f"{s['tau63_s']:7.3f} {s['rise_10_90_s']:7.3f} {s['overshoot_pct']:6.1f} {s['settling_5pct_s']:8.3f}")
    for k, v in result["summary"].items():
        print(f"{k}: {json.dumps(v)}")
    for w in result.get("wind", []):
        print(f"wind step: {json.dumps(w)}")

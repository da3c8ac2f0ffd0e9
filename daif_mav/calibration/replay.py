"""A real flight's tlog as the autopilot lived it, and the same setpoints replayed into a preset.

``read_flight`` takes the companion's tlog of a flight through a link of known latency: the
vehicle's own samples (LOCAL_POSITION_NED on its clock, time_boot_ms) and every velocity
setpoint at the instant it reached the autopilot, on that same clock (read with
:func:`daif_mav.companion.flightlog.read_tlog_frames`, mapped with its
:class:`~daif_mav.companion.flightlog.AutopilotClock` from the least delayed sample and the
link's known latency). ``wind_onset`` finds a wind step in it; ``replay`` feeds the flight's
setpoints, at their arrival times, to an :class:`AirframePlant` in the same wind step and returns
the real and the simulated cross-track deviation side by side: a closed-loop flight checks a
preset's response to the commands a controller really sent, in the wind, which a step response at
rest cannot.

Used by tools/gust_floor.py (``--tlog``), tools/gust_flights.py and
:mod:`daif_mav.calibration.fit` (``--replay``).
"""

from __future__ import annotations

import os

import numpy as np

from daif_mav.companion.flight import MASK_VELOCITY
from daif_mav.companion.flightlog import AutopilotClock, read_tlog_frames
from daif_mav.sim.airframes import H_MAX_S, AirframePlant, trim
from daif_mav.sim.wind import Wind, WindStep, wind_from


def read_flight(tlog: str, latency_s: float = 0.15) -> dict:
    """``t_s``, ``position`` (n, 2), ``velocity`` (n, 2): the vehicle's samples on its clock;
    ``t_cmd_s``, ``command`` (m, 2): the velocity setpoints at their arrival, on that clock;
    ``normal``: the unit vector across the path (the setpoints' median velocity turned left)."""
    if not os.path.isfile(tlog):
        raise ValueError(f"{tlog}: no such file")
    frames = read_tlog_frames(tlog)
    pos = frames.positions
    if frames.autopilot is not None:
        pos = pos[pos[:, 6] == frames.autopilot]
    sent = frames.setpoints[frames.setpoints[:, 3] == MASK_VELOCITY]   # the velocity setpoints (not a hold or a position)
    if len(pos) < 200 or len(sent) < 50:
        raise ValueError(f"{tlog}: {len(pos)} LOCAL_POSITION_NED and {len(sent)} velocity setpoints, "
                         "too few for a flight")
    a = np.array(sorted({r[0]: r for r in map(tuple, pos)}.values()))   # (stamp, receipt, x, y, vx, vy, src)
    s = sent[:, :3]
    clock = AutopilotClock.from_telemetry(a[:, 1], a[:, 0], downlink_s=latency_s)
    tangent = np.median(s[:, 1:3], axis=0)
    if np.linalg.norm(tangent) < 0.2:
        raise ValueError(f"{tlog}: no path flown (the setpoints' median speed is below 0.2 m/s)")
    tangent = tangent / np.linalg.norm(tangent)
    return {"t_s": a[:, 0], "position": a[:, 2:4], "velocity": a[:, 4:6],
            "t_cmd_s": clock.arrival(s[:, 0]), "command": s[:, 1:3],
            "normal": np.array([-tangent[1], tangent[0]])}


def wind_onset(flight: dict, onset_m_s: float = 0.1, steady_m_s: float = 0.15) -> tuple[int, int]:
    """(the last sample before a wind step, the first that shows it). The step is found where
    the velocity across the path first departs by more than ``onset_m_s`` from its mean over
    the 2 s before, stays beyond for 3 samples and grows past 3 x that within 0.5 s (an
    estimate's glitch or a slow drift is not a gust), while the setpoints of those 2 s stayed within ``steady_m_s`` of their
    median (so a manoeuvre is not taken for a gust); its onset is then walked back to the last
    sample still within the calm's noise (4 sd of those 2 s, at least 0.02 m/s) of that mean."""
    t, v_cross = flight["t_s"], flight["velocity"] @ flight["normal"]
    t_cmd, cmd = flight["t_cmd_s"], flight["command"]
    typical = np.median(cmd, axis=0)
    for i in range(len(t)):
        before = (t < t[i] - 0.5) & (t >= t[i] - 2.5)
        if before.sum() < 20:
            continue
        held = (t_cmd < t[i]) & (t_cmd >= t[i] - 2.0)
        if held.sum() < 20 or np.abs(cmd[held] - typical).max() > steady_m_s:
            continue
        base = float(np.mean(v_cross[before]))
        soon = (t >= t[i]) & (t < t[i] + 0.5)
        if (i + 3 <= len(t) and np.all(np.abs(v_cross[i:i + 3] - base) > onset_m_s)
                and np.abs(v_cross[soon] - base).max() > 3.0 * onset_m_s):    # 3 samples on, and growing
            calm = max(0.02, 4.0 * float(np.std(v_cross[before])))
            j = i - 1
            while j > 0 and abs(v_cross[j] - base) > calm:
                j -= 1
            return j, j + 1
    raise ValueError(f"no wind step found (the velocity across the path never departs by {onset_m_s} m/s "
                     "while the setpoints hold)")


def cross_deviation(flight: dict, i_on: int, detrend: bool = True) -> np.ndarray:
    """The cross-track deviation from the sample ``i_on`` (with ``detrend``: the drift across
    the path over the 2 s before it removed)."""
    t, normal = flight["t_s"], flight["normal"]
    before = (t < t[i_on]) & (t >= t[i_on] - 2.0)
    drift = float(np.mean(flight["velocity"][before] @ normal)) if detrend and before.any() else 0.0
    c = flight["position"] @ normal
    return c - c[i_on] - drift * (t - t[i_on])


def replay(flight: dict, airframe, wind_m_s: float, wind_from_deg: float, lead_s: float = 4.0,
           span_s: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t since the onset, real deviation, simulated deviation) over [0, span_s]: the preset
    trimmed at the real state ``lead_s`` before the onset, flown on the flight's setpoints at
    their arrival, in a wind step of ``wind_m_s`` from ``wind_from_deg`` at the onset."""
    i_on, _ = wind_onset(flight)
    t, p, v = flight["t_s"], flight["position"], flight["velocity"]
    t_on = t[i_on]
    i0 = int(np.searchsorted(t, t_on - lead_s))
    t0 = t[i0]
    wind = Wind(steps=(WindStep(t_on - t0, wind_from(wind_m_s, wind_from_deg)),))
    plant = AirframePlant(airframe, n_axes=2, wind=wind, x0=np.concatenate([p[i0], v[i0]]))
    trim(plant, v[i0])
    t_cmd, cmd = flight["t_cmd_s"], flight["command"]
    j = int(np.searchsorted(t_cmd, t0, side="right")) - 1
    if j >= 0:
        plant.command(cmd[j], 0.0)
    n = int(round((t_on - t0 + span_s) / H_MAX_S))
    ts, ps = np.empty(n), np.empty((n, 2))
    for k in range(n):
        now = t0 + k * H_MAX_S
        while j + 1 < len(t_cmd) and t_cmd[j + 1] <= now:
            j += 1
            plant.command(cmd[j], k * H_MAX_S)
        ts[k], ps[k] = now, np.reshape(plant.position, -1)[:2]
        plant.step(H_MAX_S)
    sim = ps @ flight["normal"]
    keep = (ts >= t_on)
    sim_dev = sim[keep] - np.interp(t_on, ts, sim)
    real = np.interp(ts[keep], t, cross_deviation(flight, i_on, detrend=False))
    return ts[keep] - t_on, real, sim_dev

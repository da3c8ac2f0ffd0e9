"""The step excitation identification flies: a bounded sequence of velocity steps (N then E)
that integrates to zero displacement, and its value at a time. Pure."""

from __future__ import annotations

import numpy as np


def step_excitation(speed_m_s: float, duration_s: float = 10.0, axes: int = 2,
                    lead_s: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A bounded step sequence for identification: ``(t_s, v_cmd)`` breakpoints (each row holds
    until the next; the last is zero).

    ``lead_s`` of hold first (the response starts from rest at a known setpoint), then per
    horizontal axis in turn the steps 0 -> +v -> 0 -> -v -> 0, of unequal lengths (1 : 1.4 :
    1 : 1.4, no period for the dead time to alias with). Every setpoint is at most ``speed_m_s``
    and each axis's steps integrate to zero: the vehicle ends where it started (up to the
    lag's transients, which cancel too for a linear loop).
    """
    if not (speed_m_s > 0 and duration_s > lead_s):
        raise ValueError("the excitation needs a positive speed and a duration beyond its lead")
    per_axis = (duration_s - lead_s) / axes
    unit = per_axis / 4.8
    pattern = ((1.0, 1.0), (0.0, 1.4), (-1.0, 1.0), (0.0, 1.4))
    t, rows = [0.0], [np.zeros(axes)]
    now = lead_s
    for ax in range(axes):
        for sign, length in pattern:
            row = np.zeros(axes)
            row[ax] = sign * speed_m_s
            t.append(now)
            rows.append(row)
            now += length * unit
    return np.array(t), np.array(rows)


def excitation_at(schedule: tuple[np.ndarray, np.ndarray], t_s: float) -> np.ndarray:
    """The setpoint of a :func:`step_excitation` schedule at ``t_s`` from its start."""
    t, rows = schedule
    return rows[max(0, int(np.searchsorted(t, t_s, side="right")) - 1)]

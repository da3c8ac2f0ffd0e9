"""What goes where: the dashboard's entity paths and the writers that fill them from columns
(arrays with one row per sample; NaN rows are skipped). Used by the live sink, tlog replay and
the paper recordings alike. See ENTITIES.md for the list a user sees.

Map coordinates: 2-D views in rerun have x right and y down, so positions are drawn as
``(east, -north)`` for NED flights (north up, east right) and ``(x, -y)`` for the paper's planar
runs (y up, as in the paper's figures).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import rerun_api as rx

FRAMES = {"ned": ("n", "e", "d"), "xy": ("x", "y")}

# (entity name, series label, colour) for the scalar time series
SCALARS = {
    "cross_track_m": ("errors/cross_track_m", "cross-track (m)", (230, 80, 60)),
    "along_track_m": ("errors/along_track_m", "along-track (m)", (240, 170, 40)),
    "spe": ("spe", "SPE |y - Cx|", (150, 90, 220)),
    "free_energy": ("free_energy/total", "F total", (40, 40, 40)),
    "free_energy_state": ("free_energy/state", "F state (prior)", (60, 130, 230)),
    "free_energy_sensory": ("free_energy/sensory", "F sensory", (150, 90, 220)),
    "free_energy_control": ("free_energy/control", "F control", (40, 170, 90)),
    "delay_estimate_s": ("delay/estimate_s", "delay estimate (s)", (60, 130, 230)),
    "configured_delay_s": ("delay/configured_s", "configured delay (s)", (230, 80, 60)),
    "telemetry_age_s": ("delay/telemetry_age_s", "telemetry age (s)", (120, 120, 120)),
    "loop_latency_ms": ("timing/loop_latency_ms", "loop latency (ms)", (40, 40, 40)),
    "saturated": ("status/saturated", "command saturated (0/1)", (230, 80, 60)),
}
# (entity name, colour, radius m) for the map's states
STATES = {
    "truth": ("map/truth", (40, 170, 90), 0.06),
    "measured": ("map/measured", (150, 150, 150), 0.05),
    "belief": ("map/belief", (60, 130, 230), 0.05),
    "predicted": ("map/predicted", (150, 90, 220), 0.05),
    "target": ("map/target", (230, 80, 60), 0.12),
}
PATH = "map/target_path"
SETPOINT = "map/setpoint"
EVENTS = "events"
COMMAND = "command"
COMMAND_COLORS = [(230, 80, 60), (40, 170, 90), (60, 130, 230)]
# setpoint arrow length per unit of command: velocity 1 s (the metres flown in 1 s),
# acceleration 0.2 s^2; arrows longer than ARROW_MAX_M are shortened to it (direction kept)
ARROW_SCALE = {"velocity": 1.0, "acceleration": 0.2}
ARROW_MAX_M = 3.0


@dataclass
class StepColumns:
    """Many control steps as columns: ``t_s`` (N,), state arrays (N, 2k) or (N, >=2), scalars (N,).
    Missing values are NaN (a missing array may be None)."""

    t_s: np.ndarray
    measured: np.ndarray | None = None
    target: np.ndarray | None = None
    setpoint: np.ndarray | None = None
    setpoint_kind: str = "velocity"
    belief: np.ndarray | None = None
    predicted: np.ndarray | None = None
    truth: np.ndarray | None = None
    scalars: dict = field(default_factory=dict)   # key of SCALARS -> (N,)
    arrow_origin: np.ndarray | None = None        # setpoint arrow origin; None: predicted/measured


def records_to_columns(records) -> StepColumns:
    """StepRecords -> StepColumns (NaN where a record has None)."""
    n = len(records)

    def stack(name):
        rows = [getattr(r, name) for r in records]
        width = max((len(v) for v in rows if v is not None), default=0)
        if width == 0:
            return None
        out = np.full((n, width), np.nan)
        for i, v in enumerate(rows):
            if v is not None:
                out[i, :len(v)] = v
        return out

    scalars = {}
    for key in SCALARS:
        vals = [getattr(r, key) for r in records]
        if any(v is not None for v in vals):
            scalars[key] = np.array([np.nan if v is None else float(v) for v in vals])
    kind = records[0].setpoint_kind if records else "velocity"
    return StepColumns(np.array([r.t_flight_s for r in records], dtype=float),
                       measured=stack("measured"), target=stack("target"), setpoint=stack("setpoint"),
                       setpoint_kind=kind, belief=stack("belief"), predicted=stack("predicted"),
                       truth=stack("truth"), scalars=scalars)


class Layout:
    """Entity paths under ``prefix`` for a vehicle in ``frame`` ("ned" or "xy")."""

    def __init__(self, prefix: str = "", frame: str = "ned"):
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {', '.join(FRAMES)}, got {frame!r}")
        self.prefix = prefix.strip("/")
        self.frame = frame
        self.axes = FRAMES[frame]

    def path(self, name: str) -> str:
        return f"{self.prefix}/{name}" if self.prefix else name

    def command_paths(self) -> list[str]:
        return [self.path(f"{COMMAND}/{a}") for a in self.axes]

    def map_xy(self, p: np.ndarray) -> np.ndarray:
        """(N, >=2) positions -> display coordinates (see module docstring)."""
        p = np.asarray(p, dtype=float)
        if self.frame == "ned":
            return np.column_stack((p[:, 1], -p[:, 0]))
        return np.column_stack((p[:, 0], -p[:, 1]))

    # --- static -------------------------------------------------------------------------
    def log_styles(self, rec, label: str = "", color=None) -> None:
        """Names and colours of every series and map layer (static). For overlays of several
        runs, ``label`` prefixes the series names and ``color`` (RGB) colours the run's scalar
        series and its true track."""
        lead = f"{label} " if label else ""
        for path, name, default in SCALARS.values():
            rx.style_series(rec, self.path(path), lead + name, color or default)
        for axis, path, default in zip(self.axes, self.command_paths(), COMMAND_COLORS):
            rx.style_series(rec, path, f"{lead}command {axis}", default)
        for key, (path, default, radius) in STATES.items():
            rx.style_points(rec, self.path(path), color if color and key == "truth" else default, radius)
        rx.style_arrows(rec, self.path(SETPOINT), (240, 170, 40), 0.03)

    def log_home(self, rec, north_east) -> None:
        """Place this vehicle's map on a fleet's common frame: its home, north/east metres."""
        xy = self.map_xy(np.array([[north_east[0], north_east[1]]]))[0]
        rx.log_translation(rec, self.path("map"), xy)

    def log_target_path(self, rec, points) -> None:
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] < 2 or len(pts) < 2:
            raise ValueError(f"a target path needs >= 2 points of >= 2 coordinates, got shape {pts.shape}")
        rx.log_line_strip(rec, self.path(PATH), self.map_xy(pts), (230, 80, 60, 160))

    # --- temporal -----------------------------------------------------------------------
    def write_state(self, rec, key: str, t_s, states) -> int:
        """Positions of ``states`` on the map layer ``key`` (a STATES key); returns rows sent."""
        if states is None:
            return 0
        states = np.asarray(states, dtype=float)
        ok = np.all(np.isfinite(states[:, :2]), axis=1)
        if not np.any(ok):
            return 0
        rx.send_points(rec, self.path(STATES[key][0]), np.asarray(t_s)[ok], self.map_xy(states[ok]))
        return int(ok.sum())

    def write_scalar(self, rec, key: str, t_s, values) -> int:
        values = np.asarray(values, dtype=float)
        ok = np.isfinite(values)
        if not np.any(ok):
            return 0
        rx.send_scalars(rec, self.path(SCALARS[key][0]), np.asarray(t_s)[ok], values[ok])
        return int(ok.sum())

    def write_setpoints(self, rec, t_s, setpoint, kind: str, origin) -> None:
        """Commands per axis, and the horizontal command as an arrow from ``origin`` (a state:
        the predicted state when known, else the measured one; for a position setpoint the
        arrow points from the origin to the setpoint)."""
        if setpoint is None:
            return
        t_s = np.asarray(t_s, dtype=float)
        sp = np.asarray(setpoint, dtype=float)
        for j, path in enumerate(self.command_paths()):
            if j < sp.shape[1]:
                ok = np.isfinite(sp[:, j])
                if np.any(ok):
                    rx.send_scalars(rec, path, t_s[ok], sp[ok, j])
        if origin is None:
            return
        origin = np.asarray(origin, dtype=float)
        ok = np.all(np.isfinite(sp[:, :2]), axis=1) & np.all(np.isfinite(origin[:, :2]), axis=1)
        if not np.any(ok):
            return
        o = self.map_xy(origin[ok])
        if kind == "position":
            v = self.map_xy(sp[ok]) - o
        else:
            v = self.map_xy(sp[ok]) * ARROW_SCALE.get(kind, 1.0)
            norm = np.linalg.norm(v, axis=1, keepdims=True)
            v = np.where(norm > ARROW_MAX_M, v * (ARROW_MAX_M / np.maximum(norm, 1e-12)), v)
        rx.send_arrows(rec, self.path(SETPOINT), t_s[ok], o, v)

    def write_steps(self, rec, cols: StepColumns) -> None:
        """Everything a batch of control steps shows."""
        t = cols.t_s
        for key in ("truth", "measured", "belief", "predicted", "target"):
            self.write_state(rec, key, t, getattr(cols, key))
        for key, values in cols.scalars.items():
            self.write_scalar(rec, key, t, values)
        origin = cols.measured if cols.arrow_origin is None else cols.arrow_origin
        if cols.arrow_origin is None and cols.predicted is not None and cols.measured is not None:
            origin = np.where(np.isfinite(cols.predicted[:, :2]).all(axis=1, keepdims=True),
                              cols.predicted[:, :2], cols.measured[:, :2])
        self.write_setpoints(rec, t, cols.setpoint, cols.setpoint_kind, origin)

    def write_events(self, rec, t_s, texts, levels) -> None:
        if len(texts):
            rx.send_text(rec, self.path(EVENTS), t_s, texts, levels)

    def entity_paths(self) -> list[str]:
        """Every entity this layout can produce (the documented list)."""
        names = [PATH, SETPOINT, EVENTS] + [v[0] for v in STATES.values()] + \
                [v[0] for v in SCALARS.values()]
        return sorted([self.path(n) for n in names] + self.command_paths())

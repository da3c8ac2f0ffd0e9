"""Deterministic offline closed-loop simulator: plant + input delay + noise + disturbances +
any controller, no sockets; one run, or many in lockstep (the engine behind ``daif-mav sweep``
and ``daif-mav paper``): the same batched plant and controllers either way.

At every step of ``dt_s`` the controller gets the current noisy measurement of the true state
(sample time t) and returns a command that takes effect at t + ``delay_s`` (the input delay of
eq. 8); the plant integrates exactly, switching input at the activation instants, so a delay
that is not a multiple of the step is applied exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from daif_mav.core import AIFController, ControllerConfig, DAIFController, WaypointPath, make_controller, paper_line
from daif_mav.core.autopilot import AutopilotModel, autopilot_params
from daif_mav.core.models import AxisModel, check_dt
from daif_mav.core.profiles import PROFILES, flies_autopilot_model, profile_config

from .airframes import AirframePlant, airframe, substep_for
from . import loop_kernel as lk
from .plants import Disturbance, make_plant
from .wind import CALM, Wind

PAPER_DISTURBANCE = Disturbance(5.0, 7.0, (-40.0, -50.0))


@dataclass
class Scenario:
    """One closed-loop run. Defaults: the paper's section V experiment with D-AIFC."""

    controller: str = "daif"
    config: ControllerConfig = field(default_factory=ControllerConfig)
    plant: str = "paper-uav"
    plant_lag_s: float = 0.4              # velocity-loop plant only
    model_lag_s: float | None = None      # controller's model; None: the plant's nominal one
    path: WaypointPath = field(default_factory=paper_line)
    start: tuple[float, ...] = (-3.0, -3.0)
    duration_s: float = 30.0
    dt_s: float = 1e-3
    delay_s: float = 0.1                  # true input delay
    assumed_delay_s: float | None = None  # the controller's; None: the true one
    process_noise: float = 1e-3           # m^2/s^3, white acceleration noise
    obs_noise_var: float = 1e-3           # per measured component (m^2, (m/s)^2)
    disturbances: tuple[Disturbance, ...] = (PAPER_DISTURBANCE,)
    settle_s: float = 3.0                 # metrics ignore [0, settle_s)
    seed: int = 0
    diverge_m: float = 100.0              # |state| beyond this is divergence
    record_every: int = 1                 # keep every n-th step in the time series
    airframe: str | None = None           # an airframe preset (sim.airframes) flies instead of `plant`
    wind: Wind = CALM                     # the air's velocity (acts through an airframe's drag)
    model_dead_time_s: float = 0.0        # the controller adds it to its horizon (the companion's profile)
    autopilot: object | None = None       # an AutopilotParams: the controller's model is that autopilot

    def __post_init__(self):
        for name in ("duration_s", "delay_s", "process_noise", "obs_noise_var", "settle_s"):
            check_dt(name, getattr(self, name))
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        if self.assumed_delay_s is not None:
            check_dt("assumed_delay_s", self.assumed_delay_s)
        if len(self.start) != self.path.n_axes:
            raise ValueError(f"start must have {self.path.n_axes} coordinates, got {self.start}")
        check_dt("model_dead_time_s", self.model_dead_time_s)
        if self.airframe is not None:
            airframe(self.airframe)
            if self.model_lag_s is None:
                raise ValueError("an airframe scenario needs the controller's model_lag_s (its profile's)")
            if self.process_noise:
                raise ValueError("an airframe scenario has no process noise (use wind turbulence)")
        elif not self.wind.calm:
            raise ValueError("wind acts through an airframe's drag: set airframe too")


@dataclass
class RunResult:
    """Time series (every ``record_every`` step) and the metrics of one run."""

    scenario: Scenario
    t: np.ndarray
    x_true: np.ndarray
    y: np.ndarray
    u: np.ndarray
    belief: np.ndarray
    predicted: np.ndarray
    spe: np.ndarray               # |y - C x| (NaN for controllers without a belief)
    free_energy: np.ndarray       # total VFE (NaN without a belief)
    cross_track: np.ndarray       # D(t)
    along_track: np.ndarray
    metrics: dict


def _nan_to_none(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


_SHARED = ("controller", "config", "plant", "plant_lag_s", "model_lag_s", "start", "duration_s",
           "dt_s", "process_noise", "obs_noise_var", "settle_s", "diverge_m", "record_every", "airframe",
           "model_dead_time_s")


def batch_key(sc: Scenario) -> tuple:
    """Scenarios with equal keys can share a batch (they differ only in delay, assumed delay,
    disturbances, wind and seed)."""
    path = sc.path
    # an autopilot model steps every row on one time grid: its rows share their delays too
    grid = (sc.autopilot, sc.delay_s, sc.assumed_delay_s) if sc.autopilot is not None else ()
    return tuple(getattr(sc, f) for f in _SHARED) + grid + (
        tuple(map(tuple, path.points.tolist())), path.speed_mps, path.t0_s, path.extend)


class _ObsNoise:
    """Each run's measurement noise, drawn in chunks from its own generator (the same numbers
    as one block of all steps: numpy's streams do not depend on the chunking)."""

    def __init__(self, gens, n_steps: int, p: int, sd: float, chunk: int):
        self.gens, self.n_steps, self.p, self.sd, self.chunk = gens, n_steps, p, sd, chunk
        self.start = -(1 << 60)

    def at(self, i: int) -> np.ndarray:
        if not self.start <= i < self.start + self.chunk:
            m = min(self.chunk, self.n_steps - i)
            self.block = np.stack([g.normal(0.0, self.sd, (m, self.p)) for g in self.gens], axis=1)
            self.start = i
        return self.block[i - self.start]


def _process_rngs(seeds, skip: int) -> list[np.random.Generator]:
    """Per run, its generator advanced past its measurement-noise block (the scalar order)."""
    out = []
    for seed in seeds:
        g = np.random.default_rng(seed)
        left = skip
        while left:
            m = min(left, 1 << 18)
            g.standard_normal(m)
            left -= m
        out.append(g)
    return out


def simulate_batch(scenarios: Sequence[Scenario], chunk_steps: int = 1000, spe_series: list | None = None,
                   record: bool = False) -> list[dict] | list[RunResult]:
    """Run scenarios in lockstep, one row each of a batched plant and controller; return each
    run's metrics dict (or, with ``record``, its :class:`RunResult` with the time series).

    The scenarios must share a :func:`batch_key`. Every operation is elementwise across runs, so
    a run's numbers do not depend on which other runs share its batch: a sweep gives identical
    results however it is split over processes or a Dask cluster. ``spe_series``, if a list,
    receives ``(t, |y - Cx| per run)`` at every recorded step after the settling time (the
    active-inference controllers only): Fig. 10 without a second run."""
    scs = list(scenarios)
    if not scs:
        return []
    sc0 = scs[0]
    key = batch_key(sc0)
    for sc in scs[1:]:
        if batch_key(sc) != key:
            raise ValueError("a batch needs scenarios that differ only in delay_s, assumed_delay_s, "
                             "disturbances, wind and seed")
    B, path, k, dt = len(scs), sc0.path, sc0.path.n_axes, float(sc0.dt_s)
    n_steps = int(round(sc0.duration_s / dt))
    seeds = [sc.seed for sc in scs]
    proc_rngs = _process_rngs(seeds, n_steps * 2 * k) if sc0.process_noise > 0.0 else None
    if sc0.airframe is not None:
        plant = AirframePlant(airframe(sc0.airframe), k, x0=list(sc0.start) + [0.0] * k,
                              wind=[sc.wind for sc in scs], seeds=seeds, h_s=substep_for(dt),
                              disturbances=[sc.disturbances for sc in scs], batch=B)
        model = AxisModel(k, sc0.model_lag_s) if sc0.autopilot is None else AutopilotModel(sc0.autopilot, k)
    else:
        plant = make_plant(sc0.plant, k, lag_s=sc0.plant_lag_s, x0=list(sc0.start) + [0.0] * k,
                           process_noise=sc0.process_noise, disturbances=[sc.disturbances for sc in scs],
                           rngs=proc_rngs, batch=B)
        model = AxisModel(k, plant.model.lag_s if sc0.model_lag_s is None else sc0.model_lag_s)
    ctrl = make_controller(sc0.controller, model, sc0.config, batch=B)
    # every time is per run (B,): the elementwise paths, so a run's bits do not depend on its batch
    delay = np.array([sc.delay_s for sc in scs], dtype=float)
    assumed_list = [sc.delay_s if sc.assumed_delay_s is None else sc.assumed_delay_s for sc in scs]
    assumed = np.array(assumed_list, dtype=float)
    if sc0.model_dead_time_s:   # the horizon also spans the autopilot's modelled dead time
        assumed = assumed + sc0.model_dead_time_s
    noise = _ObsNoise([np.random.default_rng(s) for s in seeds], n_steps, model.p,
                      math.sqrt(sc0.obs_noise_var), chunk_steps)
    every = max(1, int(sc0.record_every))
    target, C, it = path.state, model.C[:, :2 * k], ctrl.internals   # the plant holds [p, v]
    CT = np.ascontiguousarray(C.T)
    C_full = np.ascontiguousarray(model.C)   # y - C x of the controller's belief (its own state)
    has_belief = isinstance(ctrl, (DAIFController, AIFController))  # the active-inference controllers

    # disturbance windows per run: [first onset, last end + 5 s] (wind: its event window)
    win0 = np.array([min([d.start_s for d in sc.disturbances] + [_wind_window(sc)[0]]) for sc in scs])
    win1 = np.array([max([d.end_s + 5.0 for d in sc.disturbances] + [_wind_window(sc)[1]]) for sc in scs])
    acc = np.zeros((lk.FIELDS, B))            # each row's sums (sim.loop_kernel's FIELDS)
    acc[lk.MAX], acc[lk.PEAK] = -np.inf, -np.inf
    frozen, sat_frozen = acc.copy(), np.zeros(B, dtype=np.int64)
    alive = np.ones(B, dtype=bool)
    diverged_at = np.full(B, np.nan)
    series = {name: [] for name in ("t", "x", "y", "u", "b", "pred", "spe", "fe", "D", "along")} if record else None
    n_rec_of = np.zeros(B, dtype=np.int64)
    compiled = not isinstance(plant, AirframePlant)
    line = path._line is not None
    frame = tuple(float(v) for v in path._frame) if line else (0.0, 0.0, 0.0, 0.0)
    zeros_b = np.zeros(B)
    D_buf, along_buf = np.zeros(B), np.zeros(B)
    obs_zero = np.zeros((B, model.p))
    y = plant._x @ CT + noise.at(0)
    with np.errstate(all="ignore"):
        for i in range(n_steps):
            t = i * dt
            t_s = np.full(B, t)
            u = ctrl.step(t_s, y, t_s + assumed, target, check=False)
            if i % every == 0:   # metrics of the record at t (the state before the step)
                settled = t >= sc0.settle_s
                x_true = plant._x
                D, along = (np.zeros(B), np.zeros(B)) if record else (D_buf, along_buf)
                if not line:
                    D[:] = path.cross_track(x_true[:, :k])
                spe = fe = zeros_b
                sensed = has_belief and (settled or record)
                if sensed:
                    spe, fe, y_rec, bel = np.empty(B), it.free_energy.total, it.y, it.belief
                lk.metrics(x_true, k, t, settled, win0, win1, line, D, frame, path.along_frame(t),
                           y_rec if sensed else y, bel if sensed else x_true, C_full, spe, fe, sensed, along, acc)
                if sensed and settled and spe_series is not None:
                    spe_series.append((t, spe))
                if record:
                    for name, value in (("t", t), ("x", x_true.copy()), ("y", y), ("u", u), ("D", D),
                                        ("along", along), ("pred", it.predicted),
                                        ("b", it.belief[:, :2 * k] if has_belief else None),
                                        ("spe", spe if has_belief else None), ("fe", fe if has_belief else None)):
                        series[name].append(value)
                    n_rec_of += alive
            check = i % 50 == 0
            lim = sc0.diverge_m + path.speed_mps * t
            if compiled:
                y = _advance(plant, t, dt, (t + delay) + plant.dead_time_s, u, check, lim, alive, diverged_at, acc,
                             frozen, ctrl.law.saturations, sat_frozen, CT,
                             noise.at(i + 1) if i + 1 < n_steps else obs_zero)
            else:
                plant.command(u, t + delay)
                plant.step(dt)
                lk.account(plant._x, t, dt, u, check, lim, alive, diverged_at, acc, frozen, ctrl.law.saturations,
                           sat_frozen)
                if i + 1 < n_steps:
                    y = plant._x @ CT + noise.at(i + 1)
            if check and not alive.any():
                break
    acc[:, ~alive] = frozen[:, ~alive]
    saturations = np.where(alive, ctrl.law.saturations, sat_frozen)
    out = []
    for r, sc in enumerate(scs):
        cnt = int(acc[lk.N, r])
        div = bool(np.isfinite(diverged_at[r]))
        rms = math.sqrt(acc[lk.D2, r] / cnt) if cnt else float("nan")
        mx = float(acc[lk.MAX, r]) if cnt else float("nan")
        m = {
            "controller": sc.controller,
            "delay_s": sc.delay_s,
            "assumed_delay_s": assumed_list[r],
            "plant": sc.plant if sc.airframe is None else sc.airframe,
            "seed": sc.seed,
            "rms_cross_track_m": _nan_to_none(rms) if div else rms,
            "max_cross_track_m": _nan_to_none(mx) if div else mx,
            "rms_along_track_m": math.sqrt(acc[lk.A2, r] / cnt) if cnt else float("nan"),
            "rms_spe": (_nan_to_none(math.sqrt(acc[lk.SPE2, r] / cnt)) if cnt else None) if has_belief else None,
            "mean_free_energy": _nan_to_none(acc[lk.FE, r] / cnt) if has_belief and cnt else None,
            "control_energy": float(acc[lk.E, r]),
            "saturations": int(saturations[r]),
            "disturbance_peak_m": ((float(acc[lk.PEAK, r]) if acc[lk.WIN, r] else None)
                                   if sc.disturbances or sc.wind.event_window() else None),
            "diverged": div,
            "diverged_at_s": float(diverged_at[r]) if div else None,
        }
        out.append(m)
    if not record:
        return out
    return [_run_result(sc, m, series, r, int(n_rec_of[r]), k, model.p, has_belief)
            for r, (sc, m) in enumerate(zip(scs, out))]


def _advance(plant, t, dt, t_act, u, check, lim, alive, diverged_at, acc, frozen, sat, sat_frozen, CT, obs_noise):
    """The compiled plant's part of a step (:func:`sim.loop_kernel.advance`): returns the next
    measurement."""
    line, win = plant._inputs, plant._windows
    if line._n == line._cap - 1:   # one spare slot: the inf that ends every row
        line._make_room()
    noise, scale = plant._noise(dt)
    if u.dtype != np.float64 or not u.flags.c_contiguous:
        u = np.ascontiguousarray(u, dtype=float)
    Y = np.empty(obs_noise.shape)
    bad = lk.advance(plant._P, plant._x, line._t, line._u, line._z, line._hint, line._n, plant.t, dt, t_act, u,
                     win.start, win.end, win.acc, plant.yaw_accel, noise, scale, plant._last_input,
                     t, check, lim, alive, diverged_at, acc, frozen, sat, sat_frozen, CT, obs_noise, Y)
    line._n += 1
    if bad >= 0:
        line._too_old(plant.t)
    line._forget = plant.t
    plant.t = plant.t + dt
    return Y


def _wind_window(sc: Scenario) -> tuple[float, float]:
    w = sc.wind.event_window()
    return (np.inf, -np.inf) if w is None else w


def airframe_scenario(controller: str, airframe_name: str, delay_s: float, *, wind: Wind = CALM,
                      seed: int = 0, autopilot: str | None = None, **kw) -> Scenario:
    """A companion-like flight of an airframe preset: the companion's velocity profile of the
    autopilot family that flies it (its model, gains and dead time: never the preset's), the
    paper's line at 1 m/s from its start, 50 Hz control, 0.02 m / 0.02 m/s telemetry noise, 5 s
    settling (the companion's --settle), 25 s. ``delay_s`` is the link's round trip (the offline
    loop holds it all as input delay: for a linear loop the split does not matter)."""
    af = airframe(airframe_name)
    family = autopilot or af.autopilot
    profile = PROFILES[(family, "velocity")]
    if flies_autopilot_model(kw.pop("model", "auto"), family, "velocity"):   # as the companion reads it
        profile = replace(profile, autopilot=autopilot_params(family, af.parameters() if family == af.autopilot else None))
    ap = profile.autopilot if profile.flies_autopilot(controller) else None
    path = kw.pop("path", paper_line(1.0))
    base = dict(controller=controller, config=profile_config(controller, profile, 5.0),
                airframe=airframe_name, model_lag_s=profile.lag_s, autopilot=ap,
                model_dead_time_s=profile.dead_time_s if ap is None else ap.dead_time_s,
                path=path, start=tuple(path.points[0]), duration_s=25.0, dt_s=0.02, delay_s=delay_s,
                process_noise=0.0, obs_noise_var=0.02 ** 2, disturbances=(), settle_s=5.0,
                seed=seed, wind=wind)
    base.update(kw)
    return Scenario(**base)


def _run_result(sc: Scenario, metrics: dict, series: dict, r: int, n: int, k: int, p: int,
                has_belief: bool) -> RunResult:
    """Run r's time series (its first n records: up to its divergence) as a RunResult."""
    def rows(name, width):
        if not n or series[name][0] is None:
            return np.full((n, width), np.nan) if width else np.full(n, np.nan)
        return np.array([v[r] for v in series[name][:n]])
    return RunResult(sc, np.array(series["t"][:n], dtype=float), rows("x", 2 * k), rows("y", p), rows("u", k),
                     rows("b", 2 * k), rows("pred", 2 * k), rows("spe", 0), rows("fe", 0), rows("D", 0),
                     rows("along", 0), metrics)


def simulate(sc: Scenario) -> RunResult:
    """Run one scenario (a batch of one); deterministic for a given seed."""
    return simulate_batch([sc], record=True)[0]

"""Deterministic offline closed-loop simulator: plant + input delay + noise + disturbances +
any controller, no sockets.

At every step of ``dt_s`` the controller gets the current noisy measurement of the true state
(sample time t) and returns a command that takes effect at t + ``delay_s`` (the input delay of
eq. 8); the plant integrates exactly, switching input at the activation instants, so a delay
that is not a multiple of the step is applied exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from daif_mav.core import ControllerConfig, WaypointPath, make_controller, paper_line
from daif_mav.core.models import AxisModel, check_dt

from .plants import Disturbance, make_plant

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

    def __post_init__(self):
        for name in ("duration_s", "delay_s", "process_noise", "obs_noise_var", "settle_s"):
            check_dt(name, getattr(self, name))
        if not self.dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        if self.assumed_delay_s is not None:
            check_dt("assumed_delay_s", self.assumed_delay_s)
        if len(self.start) != self.path.n_axes:
            raise ValueError(f"start must have {self.path.n_axes} coordinates, got {self.start}")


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


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


def _nan_to_none(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def simulate(sc: Scenario) -> RunResult:
    """Run one scenario; deterministic for a given seed."""
    k = sc.path.n_axes
    rng = np.random.default_rng(sc.seed)
    plant = make_plant(sc.plant, k, lag_s=sc.plant_lag_s, x0=list(sc.start) + [0.0] * k,
                       process_noise=sc.process_noise, disturbances=sc.disturbances, rng=rng)
    if sc.model_lag_s is None:
        model = AxisModel(k, plant.model.lag_s)
    else:
        model = AxisModel(k, sc.model_lag_s)
    ctrl = make_controller(sc.controller, model, sc.config)
    assumed = sc.delay_s if sc.assumed_delay_s is None else sc.assumed_delay_s
    n_steps = int(round(sc.duration_s / sc.dt_s))
    every = max(1, int(sc.record_every))
    n_rec = (n_steps + every - 1) // every
    obs_noise = rng.normal(0.0, math.sqrt(sc.obs_noise_var), (n_steps, model.p))
    target = sc.path.state
    has_belief = hasattr(ctrl, "belief")  # the active-inference controllers (daif, aifc, daif+)
    rec = {name: np.full((n_rec, size), np.nan) for name, size in
           (("x", 2 * k), ("y", model.p), ("u", k), ("b", 2 * k), ("pred", 2 * k))}
    spe = np.full(n_rec, np.nan)
    fe = np.full(n_rec, np.nan)
    t_rec = np.full(n_rec, np.nan)
    energy = 0.0
    diverged_at = None
    C = model.C
    it = ctrl.internals
    j = 0
    for i in range(n_steps):
        t = i * sc.dt_s
        y = C @ plant.state + obs_noise[i]
        u = ctrl.step(t, y, t + assumed, target)
        if i % every == 0:
            t_rec[j] = t
            rec["x"][j] = plant.state
            rec["y"][j] = y
            rec["u"][j] = u
            rec["pred"][j] = it.predicted
            if has_belief:
                rec["b"][j] = it.belief
                spe[j] = float(np.linalg.norm(it.eps_obs))
                fe[j] = it.free_energy.total
            j += 1
        plant.command(u, t + sc.delay_s)
        plant.step(sc.dt_s)
        energy += float(u @ u) * sc.dt_s
        if i % 50 == 0:
            s = plant.state
            if not (np.all(np.isfinite(s)) and np.max(np.abs(s)) < sc.diverge_m + sc.path.speed_mps * t
                    and np.all(np.isfinite(u))):
                diverged_at = t
                break
    n_rec = j
    t_rec = t_rec[:n_rec]
    x_true = rec["x"][:n_rec]
    D = sc.path.cross_track(x_true[:, :k]) if n_rec else np.zeros(0)
    along = np.array([sc.path.along_track(x_true[m, :k], t_rec[m]) for m in range(n_rec)])
    settled = t_rec >= sc.settle_s
    dist_peak = None
    if sc.disturbances:
        d0 = min(d.start_s for d in sc.disturbances)
        d1 = max(d.end_s for d in sc.disturbances)
        win = (t_rec >= d0) & (t_rec <= d1 + 5.0)
        dist_peak = float(np.max(np.abs(D[win]))) if np.any(win) else None
    diverged = diverged_at is not None
    metrics = {
        "controller": sc.controller,
        "delay_s": sc.delay_s,
        "assumed_delay_s": assumed,
        "plant": sc.plant,
        "seed": sc.seed,
        "rms_cross_track_m": _rms(D[settled]),
        "max_cross_track_m": float(np.max(np.abs(D[settled]))) if np.any(settled) else float("nan"),
        "rms_along_track_m": _rms(along[settled]),
        "rms_spe": _nan_to_none(_rms(spe[:n_rec][settled])) if has_belief else None,
        "mean_free_energy": _nan_to_none(float(np.mean(fe[:n_rec][settled]))) if has_belief and np.any(settled) else None,
        "control_energy": energy,
        "saturations": ctrl.law.saturations,
        "disturbance_peak_m": dist_peak,
        "diverged": diverged,
        "diverged_at_s": diverged_at,
    }
    if diverged:  # errors of a diverged run are not comparable figures
        metrics["rms_cross_track_m"] = _nan_to_none(metrics["rms_cross_track_m"])
        metrics["max_cross_track_m"] = _nan_to_none(metrics["max_cross_track_m"])
    return RunResult(sc, t_rec, x_true, rec["y"][:n_rec], rec["u"][:n_rec], rec["b"][:n_rec],
                     rec["pred"][:n_rec], spe[:n_rec], fe[:n_rec], D, along, metrics)


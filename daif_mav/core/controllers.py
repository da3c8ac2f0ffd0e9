"""The controllers, one step interface, for one flight or a batch of flights.

``step(t_s, y, t_act, target) -> command``:

* ``t_s``: the instant the measurement ``y`` describes (its sample time, on the controller's clock);
* ``t_act``: the instant the returned command will take effect (now + uplink delay);
  ``t_act - t_s`` is the delay horizon (measurement age + command delay);
* ``target(t)``: the target state ``[p, v]`` at any time (a path's ``state``).

One flight: ``y`` is (p,), the times are floats and the command comes back as (m,). A batch of
B flights stepped together (a sweep, the offline simulator, a fleet): build the controller with
``batch=B``; ``y`` is (B, p), each time a float or (B,), ``target`` takes a float or (B,) times
and the commands come back as (B, m). Both are the same code: a flight is a batch of one.

Each keeps what it computed in ``internals`` (belief, prior, prediction, errors, free energy)
for the dashboard and the tests.

* ``daif``  - D-AIF (eq. 10-16): the belief's prior is the eq. 10 prediction of the previous
  belief; the control prior is the delay-feedback PI (eq. 13-14) on the error predicted at t_act;
  the control belief descends eq. 15.
* ``aifc``  - the paper's AIFC (eq. 4-7): target-biased belief, action on the sensory error (eq. 6).
* ``pi``    - the same PI law on the raw (delayed) measured error.
* ``smith`` - the same PI law on a Smith-predictor error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Callable

import numpy as np

from .free_energy import BeliefFlow, FreeEnergyTerms, Precisions, control_flow_step, daif_free_energy
from . import kernels as kn
from .compiled import META, daif_step, law_parameters, parameters, record_layout
from .models import AxisModel
from .predictor import DelayPredictor
from .step_record import Internals, RecordInternals, RecordState

Target = Callable[[float], np.ndarray]
_F64 = np.dtype(np.float64)


def _predictor(model, keep_s: float, batch: int):
    """The eq. 10 predictor of a model: its own (an autopilot model's shaper replica) or the
    LTI command line."""
    make = getattr(model, "predictor", None)
    return make(batch, max(keep_s, 0.5)) if make is not None else DelayPredictor(model, keep_s, batch)


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and precisions; the defaults are the paper's (section V)."""

    k1: float = 200.0            # PI integral gain (eq. 13)
    k2: float = 500.0            # PI proportional gain (eq. 13)
    kappa_x: float = 100.0       # belief learning rate (kappa_mu)
    kappa_a: float = 200.0       # control learning rate (D-AIF's kappa_a)
    kappa_u: float = 200.0       # AIFC's action learning rate (eq. 5-6)
    state_var: float = 1e-3      # Sigma_mu
    obs_var: float = 1e-3        # Sigma_o
    control_var: float = 1e-3    # Sigma_a
    max_command: float | None = None  # clamp of the command's norm (m/s or m/s^2); None = none
    closed_form: bool = False    # D-AIF/AIFC: belief by eq. 16 / eq. 7 instead of the flow
    feedforward: bool = True     # velocity-input models: add the target's velocity
    phi_literal: bool = False    # D-AIF: the PI law acts on eq. 12's Phi = e^{-A tau} psi(t + tau)
                                 # instead of psi(t + tau), the error predicted at t_act

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or value is None or (f.type == "str" and isinstance(value, str)):
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value)) or value < 0:
                raise ValueError(f"{f.name} must be a finite number >= 0, got {value!r}")
        for name in ("state_var", "obs_var", "control_var", "kappa_x", "kappa_a"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.max_command is not None and self.max_command <= 0:
            raise ValueError(f"max_command must be > 0, got {self.max_command!r}")

    def with_(self, **changes) -> "ControllerConfig":
        return replace(self, **changes)


def _col(t):
    """A per-row time (B,) as a column (B, 1) that broadcasts against (B, k); floats as they are."""
    return t[:, None] if isinstance(t, np.ndarray) else t


_WARM_LAW: list = []


class PILaw:
    """The delay-feedback PI law (eq. 13-14) on error states e = [e_p, e_v], one row per flight.

    Eq. 13 reads a' = -k1 Phi - k2 Phi' with a the velocity-level command (its rate is the
    paper's "term containing forward acceleration"). So:

    * acceleration-input model: command = a' = -k1 e_p - k2 e_v (e_v = d e_p / dt);
    * velocity-input model:     command = a  = v_ff - k2 e_p - k1 int e_p.

    Each row's command norm is clamped to ``max_command``; its integral is frozen while clamped
    (conditional-integration anti-windup). ``saturations`` counts each row's clamped steps.
    The arithmetic is the compiled kernel's (:func:`daif_mav.core.kernels.pi_law`), the one the
    compiled controllers' steps run.
    """

    def __init__(self, n_axes: int, input_kind: str, k1: float, k2: float,
                 max_command: float | None = None, feedforward: bool = True, batch: int = 1):
        self.k, self.input_kind = n_axes, input_kind
        self.k1, self.k2 = float(k1), float(k2)
        self.max_command = max_command
        self.feedforward = feedforward
        self.P = law_parameters(n_axes, input_kind, self.k1, self.k2, max_command, feedforward)
        self.integral = np.zeros((batch, n_axes))
        #: per row: a command line's lookup hint (column 0, a compiled step's) and the clamp count
        self._ri = np.zeros((batch, 2), dtype=np.int64)
        self.saturations = self._ri[:, 1]
        self._none_saturated = np.zeros(batch, dtype=bool)
        self._none_saturated.flags.writeable = False
        self._zero_offset = np.zeros((batch, n_axes))
        self._dt = np.zeros(batch)                 # this call's steps, per row
        self._sat = np.zeros(batch, dtype=bool)    # which rows clamped (the kernel's output)
        self.saturated = self._none_saturated
        if not _WARM_LAW:     # the kernel loaded here (numba's disk cache), never on a first sample
            _WARM_LAW.append(True)
            PILaw(n_axes, input_kind, k1, k2)(np.zeros((1, 2 * n_axes)), np.zeros(2 * n_axes), 0.01)

    def reset(self) -> None:
        self.integral[:] = 0.0
        self.saturated = self._none_saturated

    def __call__(self, e: np.ndarray, target_state: np.ndarray, dt,
                 offset: np.ndarray | None = None) -> np.ndarray:
        """The commands (B, k) for errors ``e`` (B, 2k); ``offset`` (a feed-forward, e.g. daif+'s
        disturbance cancellation) is added before the clamp, so a command stays within
        ``max_command``."""
        B, k = len(e), self.k
        dts = self._dt if B == len(self._dt) else np.zeros(B)
        dts[:] = dt
        off = self._zero_offset if offset is None else _rows(offset, B, k)
        cmd = np.empty((B, k))
        if kn.pi_law_rows(self.P, self.integral, self.saturations, _rows(e, B, 2 * k),
                          _rows(target_state, B, 2 * k), dts, off, cmd, self._sat):
            self.saturated = self._sat.copy()
        else:
            self.saturated = self._none_saturated
        return cmd


def _rows(a, B: int, width: int) -> np.ndarray:
    """``a`` as a kernel's C-contiguous float rows (B, width) from one flight's vector, a shared
    one or per-row ones (as it is when it is that already)."""
    if a.__class__ is np.ndarray and a.ndim == 2 and a.dtype is _F64 and a.flags.c_contiguous:
        return a
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[None] if B == 1 else np.broadcast_to(a, (B, width))
    return np.array(a, order="C")


def _row(a):
    """Row 0 of a batch of one (what one flight's caller sees); None and floats as they are."""
    return a[0] if isinstance(a, np.ndarray) and a.ndim == 2 else a


class Controller:
    """Base: validation, time bookkeeping and the shared PI law, over B rows."""

    name = "base"

    def __init__(self, model: AxisModel, config: ControllerConfig | None = None, batch: int = 1):
        if not (isinstance(model, AxisModel) or getattr(model, "n_axes", None) and model.n >= 2 * model.n_axes):
            raise ValueError("model must be an AxisModel or an AutopilotModel (per-axis [position, "
                             "velocity, ...] state)")
        if int(batch) != batch or batch < 1:
            raise ValueError(f"batch must be a positive integer, got {batch!r}")
        self.model = model
        self.config = config or ControllerConfig()
        self.B = int(batch)
        self.law = PILaw(model.n_axes, model.input_kind, self._k1(), self._k2(),
                         self.config.max_command, self.config.feedforward, self.B)
        self.internals = self._new_internals()
        self.internals._C = model.C
        self._C_pinv_T = np.linalg.pinv(model.C).T
        self._y_shape = (self.B, model.p)
        self._pv_width = 2 * model.n_axes
        self._pv = model.n == self._pv_width   # the state is [p, v] alone
        self._single = True
        self._setup()
        self.reset()

    def _new_internals(self) -> Internals:
        return Internals()

    def _setup(self) -> None:
        """Build what a subclass needs (after the base's state, before the first reset());
        overrides call ``super()._setup()`` first."""

    def _belief_setup(self) -> None:
        """An active-inference controller's precisions and belief flow (eq. 4-5, 15)."""
        cfg, model = self.config, self.model
        self.prec = Precisions.from_variances(model.n, model.p, model.m, cfg.state_var,
                                              cfg.obs_var, cfg.control_var)
        self.flow = BeliefFlow(model.C, self.prec.state, self.prec.obs, cfg.kappa_x)

    def _k1(self) -> float:
        return self.config.k1

    def _k2(self) -> float:
        return self.config.k2

    def reset(self) -> None:
        """Forget the past: the next step starts afresh from its measurement."""
        self.t_prev = None
        self.law.reset()

    def _check(self, t_s, y: np.ndarray, t_act) -> None:
        if y.shape != self._y_shape:
            want = self.model.p if self._single else (self.B, self.model.p)
            got = y.shape[1:] if self._single else y.shape
            raise ValueError(f"measurement must have {want} entries, got shape {got}")
        if not math.isfinite(np.add.reduce(y, axis=None)):  # one sum (y.sum()) catches NaN and Inf
            raise ValueError("measurement contains NaN or Inf")
        if isinstance(t_s, np.ndarray) or isinstance(t_act, np.ndarray):
            finite, ahead = bool(np.isfinite(t_s).all()), bool(np.all(t_act >= t_s))
            back = self.t_prev is not None and bool(np.any(t_s < self.t_prev))
        else:
            finite, ahead = math.isfinite(t_s), t_act >= t_s
            back = self.t_prev is not None and t_s < self.t_prev
        if not finite:
            raise ValueError(f"t_s must be finite, got {t_s}")
        if not ahead:
            raise ValueError(f"t_act must be >= t_s (horizon >= 0), got t_s={t_s}, t_act={t_act}")
        if back:
            raise ValueError(f"sample time went backwards ({t_s} < {self.t_prev}): reset() first")

    def step(self, t_s, y, t_act, target: Target, check: bool = True) -> np.ndarray:
        """The command(s) for measurement(s) y sampled at t_s, acting from t_act (module
        docstring). ``check=False`` skips validating the inputs (a simulator's own, which are
        NaN once a run has diverged)."""
        if y.__class__ is not np.ndarray or y.dtype is not _F64:
            y = np.asarray(y, dtype=float)
        one = self._single = y.ndim == 1
        if one:
            y = y[None]
        if check:
            self._check(t_s, y, t_act)
        u = self._step(t_s, y, t_act, target)
        return u[0] if one else u

    def _step(self, t_s, y: np.ndarray, t_act, target: Target) -> np.ndarray:
        raise NotImplementedError

    def _start(self, t_s, y: np.ndarray) -> np.ndarray:
        """The first belief from a measurement, and the predictor's history begun there (a
        model that says what holds the vehicle in steady flight, the autopilot's, starts its
        loops and shaper at the measured velocity rather than at rest)."""
        x = y @ self._C_pinv_T
        steady = getattr(self.model, "steady", None)
        u0 = None
        if steady is not None:
            x, u0 = steady(x)
        pred = self.predictor
        if pred.start > np.min(t_s):
            if u0 is None:
                pred.reset(t_s)
            else:
                pred.reset(t_s, u0)
        return x

    def _tracked(self, x: np.ndarray) -> np.ndarray:
        """The [p, v] part of a state (an autopilot model's hidden loop states follow it)."""
        return x if self._pv else x[:, :self._pv_width]

    def _record(self, t_s, y, t_act, belief, prior, predicted, target, error, cmd, fe) -> None:
        it = self.internals
        sat = self.law.saturated
        if self._single:   # one flight's rows (a 1-D target is one already)
            y, error, cmd, sat = y[0], error[0], cmd[0], bool(sat[0])
            belief = None if belief is None else belief[0]
            prior = None if prior is None else _row(prior)
            predicted = predicted[0]
            target = _row(target)
        it.t_s, it.t_act, it.y, it.belief, it.prior = t_s, t_act, y, belief, prior
        it.predicted, it.target, it.error, it.command = predicted, target, error, cmd
        it.saturated = sat
        it._fe = fe


class DAIFController(Controller):
    """D-AIF (eq. 10-16). On a per-axis model (:class:`AxisModel`) the step is the compiled
    kernel :func:`daif_mav.core.compiled.daif_step`; an autopilot model steps its own predictor
    and loops (:meth:`_step_model`)."""

    name = "daif"
    belief = RecordState("belief", "n")
    u = RecordState("command", "m")
    t_prev = RecordState("t_s", None)
    _z_prev = RecordState("z_s", "n")

    def __init__(self, model: AxisModel, config: ControllerConfig | None = None, keep_s: float = 0.1,
                 batch: int = 1):
        self.keep_s = keep_s
        self._P, self._O = None, None
        super().__init__(model, config, batch)

    def _setup(self) -> None:
        super()._setup()
        self._belief_setup()
        cfg, model = self.config, self.model
        rate = cfg.kappa_a * self.prec.control
        self.control_rate = float(rate[0]) if np.all(rate == rate[0]) else rate
        self.predictor = _predictor(model, self.keep_s, self.B)
        if isinstance(model, AxisModel):
            self._compile_setup(np.broadcast_to(rate, (model.m,)))

    def _compile_setup(self, rate: np.ndarray) -> None:
        """The compiled path's constants, layout and scratch arrays, and the kernel loaded (from
        numba's disk cache, compiled on the very first run): here, never on a first sample."""
        model = self.model
        B = self.B
        self._P = np.concatenate((self._parameters(rate), np.zeros(2 * B + META)))   # + the step's io
        self._tt, self._meta = self._P[-META - 2 * B:-META], self._P[-META:]
        lay = record_layout(model.n, model.n_axes, model.m, model.p)
        lay.update(_n=model.n, _m=model.m, _p=model.p, _k=model.n_axes, **{"_2k": 2 * model.n_axes})
        self._lay = lay
        self._y_shape = (B, model.p)
        self._y_one = (model.p,) if B == 1 else None     # one flight's measurement
        self._u_cols = (lay["command"], lay["command"] + model.m)
        self._plain = type(self) is DAIFController      # D-AIF itself: no hooks around its kernel
        self._O_shape = (B, lay["width"])
        self._kernel, self._blank, self._S = daif_step, np.empty, self.law.integral  # the kernel writes every column
        self._ri = self.law._ri
        self._checking = None        # what the kernel's MCHECK holds
        self.internals = self._new_internals()
        self.internals._C = model.C
        self.internals._lay, self.internals._one, self.internals._O = lay, True, None
        _warm(type(self), model, self.config)

    def _parameters(self, rate: np.ndarray) -> np.ndarray:
        return parameters(self.model, self.config, self.law, self.prec, self.flow, rate)

    def _new_internals(self) -> Internals:
        return RecordInternals() if self._P is not None else Internals()

    def reset(self) -> None:
        super().reset()
        self.belief = None
        self.u = None
        self.predictor.clear()
        if self._P is not None:
            self._O = None
            self.internals._O = None

    def _error(self, psi: np.ndarray, h) -> np.ndarray:
        """The PI law's error: psi(t + tau), or with ``phi_literal`` eq. 12's Phi = e^{-A tau} psi."""
        return self.model.free(psi, -h) if self.config.phi_literal else psi

    def step(self, t_s, y, t_act, target: Target, check: bool = True) -> np.ndarray:
        P = self._P
        if P is None:
            return super().step(t_s, y, t_act, target, check)
        if y.__class__ is not np.ndarray or y.dtype is not _F64 or not y.flags.c_contiguous:
            y = np.array(y, dtype=float, order="C")       # the kernel's one layout (and writable)
        one = self._single = y.ndim == 1
        if y.shape != (self._y_one if one else self._y_shape):
            self._check(t_s, y if not one else y[None], t_act)      # raises the shape's message
        pred, meta = self.predictor, self._meta
        first = self._O is None
        if first:
            if check:
                self._check(t_s, y[None] if one else y, t_act)
            if pred.start > np.min(t_s):
                pred.reset(t_s)
            meta[kn.MFIRST] = 1.0
        if check != self._checking:
            meta[kn.MCHECK] = self._checking = check
        n = pred._n
        if n == pred._cap - 1:
            pred._make_room()
            n = pred._n
        ts, ta = t_s, t_act              # the kernel's: floats for one flight, else (B,) rows
        if not (one and ts.__class__ is float and ta.__class__ is float):
            ts, ta = self._times(t_s, one), self._times(t_act, one)
        t_tgt = t_act if self._plain else self._pre_step(t_s, y[None] if one else y, t_act, first)
        x_tgt = target(t_tgt)
        if (x_tgt.__class__ is not np.ndarray or x_tgt.ndim != y.ndim or x_tgt.dtype is not _F64
                or not x_tgt.flags.c_contiguous):
            x_tgt = np.array(np.reshape(x_tgt, -1), dtype=float) if one else _rows(x_tgt, self.B, self._pv_width)
        O = self._blank(self._O_shape)
        n = self._kernel(P, self._S, O if first else self._O, O, y, x_tgt, pred._t, pred._u, pred._z, self._ri,
                         n, ts, ta)
        if n < 0:
            self._raise(t_s, t_act)
        pred._n = n
        pred._forget = t_s
        self._O = O
        if not self._plain:
            self._post_step(O)
        it = self.internals
        it._O, it._one, it.t_s, it.t_act = O, one, t_s, t_tgt
        a, b = self._u_cols
        return O[0, a:b] if one else O[:, a:b]

    def _times(self, t, one: bool):
        """A step's time as the kernel takes it: a float for one flight, (B,) rows for a batch."""
        return float(np.reshape(t, -1)[0]) if one else np.array(np.broadcast_to(t, (self.B,)), dtype=float)

    def _pre_step(self, t_s, y, t_act, first):
        """Before the kernel (a subclass's own inputs): the instant the command acts."""
        return t_act

    def _post_step(self, O) -> None:
        """After the kernel, with its record."""

    def _raise(self, t_s, t_act):
        """The ValueError of a step the kernel refused (nothing was stepped)."""
        meta = self._meta
        code, r = int(meta[kn.MERR]), int(meta[kn.MROW])
        meta[kn.MERR] = 0
        meta[kn.MFIRST] = 1.0 if self._O is None else 0.0
        if code == kn.E_OLD:
            pred = self.predictor
            t = min(float(np.ravel(t_s)[min(r, np.size(t_s) - 1)]), float(np.ravel(t_act)[min(r, np.size(t_act) - 1)]))
            raise ValueError(f"time {t:.6f} s is older than the command history (starts at {pred.start:.6f} s)")
        if code == kn.E_NONFINITE:
            raise ValueError("measurement contains NaN or Inf")
        if code == kn.E_TIME:
            raise ValueError(f"t_s must be finite, got {t_s}")
        if code == kn.E_AHEAD:
            raise ValueError(f"t_act must be >= t_s (horizon >= 0), got t_s={t_s}, t_act={t_act}")
        raise ValueError(f"sample time went backwards ({t_s} < {self.t_prev}): reset() first")

    def _step(self, t_s, y, t_act, target: Target) -> np.ndarray:
        return self._step_model(t_s, y, t_act, target)

    def _step_model(self, t_s, y, t_act, target: Target) -> np.ndarray:
        """The step on a model with its own predictor and closed forms (an autopilot model)."""
        pred, model = self.predictor, self.model
        if self.t_prev is None:
            x, dt = self._start(t_s, y), 0.0
            z_s = pred._shadow(t_s)
            mu_hat = x
        else:
            # eq. 10 from the previous belief: e^{A dt} (x - z(t_prev)) + z(t_s), the prior
            dt = t_s - self.t_prev
            z_s = pred._shadow(t_s)
            mu_hat = model.shift(self.belief, self._z_prev, z_s, dt)
            x = self.belief
        if self.config.closed_form:
            x = self.flow.optimum(mu_hat, y)                             # eq. 16
        else:
            x = self.flow.step(x, mu_hat, y, dt)                         # eq. 15, exact step
        z_act = pred._shadow(t_act)
        h = t_act - t_s
        x_pred = model.shift(x, z_s, z_act, h)                           # eq. 10 over the horizon
        x_tgt = target(t_act)
        psi = self._tracked(x_pred) - x_tgt   # psi(t + tau): the error predicted at t_act
        a_bar = self.law(self._error(psi, h), x_tgt, dt)                 # eq. 13-14
        if self.u is None:
            u = a_bar
        else:
            u = control_flow_step(self.u, a_bar, self.control_rate, dt)  # eq. 15
        pred._push(t_act, u, z_act)
        pred.forget_before(t_s)
        self.belief, self.u, self.t_prev, self._z_prev = x, u, t_s, z_s
        self._record(t_s, y, t_act, x, mu_hat, self._tracked(x_pred), x_tgt, psi, u, self._free_energy)
        self.internals.a_bar = a_bar[0] if self._single else a_bar
        return u

    def _free_energy(self, it: Internals) -> FreeEnergyTerms:
        return daif_free_energy(it.belief, it.prior, it.y, self.model.C, it.command, it.a_bar, self.prec)


_WARM: set = set()


def _warm(cls, model: AxisModel, config: ControllerConfig) -> None:
    """Run a compiled controller's kernel once per process and signature (loaded from numba's
    disk cache, or compiled on the very first run), so that no flight pays it on a sample."""
    if cls in _WARM:
        return
    _WARM.add(cls)
    ctrl = cls(AxisModel(model.n_axes, model.lag_s, model.measure), config)
    k = model.n_axes
    tgt = np.zeros(2 * k)
    rows = cls(AxisModel(model.n_axes, model.lag_s, model.measure), config, batch=2)
    for i in range(3):   # one flight's vectors and a batch's rows: the kernel's two signatures
        ctrl.step(0.01 * i, np.zeros(ctrl.model.p), 0.01 * i + 0.05, lambda t: tgt)
        t = np.full(2, 0.01 * i)
        rows.step(t, np.zeros((2, ctrl.model.p)), t + 0.05, lambda t: np.zeros((2, 2 * k)))
    ctrl.law(np.zeros((1, 2 * k)), np.zeros((1, 2 * k)), 0.01)

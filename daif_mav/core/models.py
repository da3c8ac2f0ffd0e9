"""Continuous LTI models (A, B, C), their exact zero-order-hold discretisation and the paper's
phi1/phi2 terms.

State layout of the per-axis models used everywhere in daif-mav: ``[p_1..p_k, v_1..v_k]``
(positions of the k axes, then their velocities; NED order when k = 3).
"""

from __future__ import annotations

import math

import numpy as np


def expm(a: np.ndarray) -> np.ndarray:
    """The matrix exponential (scipy.linalg.expm), imported on first use: importing scipy.linalg
    costs ~0.2 s of every start, and the closed forms the controllers step never need it."""
    from scipy.linalg import expm as scipy_expm
    return scipy_expm(a)


def as_matrix(name: str, value, shape: tuple[int | None, int | None]) -> np.ndarray:
    """Validate a finite 2-D float matrix; ``None`` in ``shape`` accepts any size."""
    arr = np.array(value, dtype=float)
    if arr.ndim == 1 and shape[1] == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {arr.shape}")
    for got, want, what in zip(arr.shape, shape, ("rows", "columns")):
        if want is not None and got != want:
            raise ValueError(f"{name} must have {want} {what}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def any_true(mask: np.ndarray) -> bool:
    """``mask.any()`` for a boolean array, at a third of its cost on the small arrays of a step."""
    return np.count_nonzero(mask) > 0


def all_true(mask: np.ndarray) -> bool:
    """``mask.all()`` for a boolean array (see :func:`any_true`)."""
    return np.count_nonzero(mask) == mask.size


def check_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def check_dt(name: str, dt: float) -> float:
    dt = check_finite(name, dt)
    if dt < 0.0:
        raise ValueError(f"{name} must be >= 0, got {dt}")
    return dt


class LTIModel:
    """x' = A x + B u, y = C x (paper eq. 2-3 with A^ = A, B^ = B, C^ = C).

    ``propagate`` advances the state exactly under a zero-order-hold input:
    x(t + dt) = phi1(dt) x + phi1(dt) phi2(dt) u, the one-piece case of eq. 10's Gamma sum.
    """

    def __init__(self, A, B, C=None):
        A = as_matrix("A", A, (None, None))
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        B = as_matrix("B", B, (n, None))
        C = np.eye(n) if C is None else as_matrix("C", C, (None, n))
        self.A, self.B, self.C = A, B, C
        self.n, self.m, self.p = n, B.shape[1], C.shape[0]

    # -- exact discretisation --------------------------------------------------------------
    def discretize(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact ZOH (Ad, Bd) = (e^{A dt}, int_0^dt e^{A s} ds B), from one block expm."""
        dt = check_dt("dt", dt)
        n, m = self.n, self.m
        block = np.zeros((n + m, n + m))
        block[:n, :n] = self.A
        block[:n, n:] = self.B
        e = expm(block * dt)
        return e[:n, :n], e[:n, n:]

    def phi1(self, zeta: float) -> np.ndarray:
        """phi1(zeta) = e^{A zeta} (paper, after eq. 10)."""
        return expm(self.A * check_finite("zeta", zeta))

    def phi2(self, zeta: float) -> np.ndarray:
        """phi2(zeta) = int_0^zeta e^{-A s} ds B (paper, after eq. 10)."""
        zeta = check_finite("zeta", zeta)
        n, m = self.n, self.m
        block = np.zeros((n + m, n + m))
        block[:n, :n] = -self.A
        block[:n, n:] = self.B
        return expm(block * zeta)[:n, n:]

    # Each method takes one state (n,) or a batch of states (B, n) with one dt or one per row (B,).
    def _rows(self, x: np.ndarray, dt) -> list[tuple[np.ndarray, np.ndarray]]:
        dts = np.broadcast_to(np.asarray(dt, dtype=float), x.shape[:-1])
        return [self.discretize(float(h)) for h in dts.reshape(-1)]

    def propagate(self, x: np.ndarray, u: np.ndarray, dt) -> np.ndarray:
        """x(t + dt) under constant input u (exact)."""
        if x.ndim == 1:
            Ad, Bd = self.discretize(dt)
            return Ad @ x + Bd @ u
        return np.stack([Ad @ xi + Bd @ ui for (Ad, Bd), xi, ui in zip(self._rows(x, dt), x, u)])

    def free(self, x: np.ndarray, dt) -> np.ndarray:
        """x(t + dt) with zero input: e^{A dt} x."""
        if x.ndim == 1:
            return self.phi1(dt) @ x
        return np.stack([Ad @ xi for (Ad, _), xi in zip(self._rows(x, dt), x)])

    def shift(self, x: np.ndarray, z0: np.ndarray, z1: np.ndarray, dt) -> np.ndarray:
        """e^{A dt} (x - z0) + z1: eq. 10 written with the predictor's shadow model."""
        return self.free(x - z0, dt) + z1


def _series_g1(x):
    """g1 / dt = (1 - e^{-x}) / x to x^4 (Horner), for |x| < 1e-2."""
    return 1.0 - x * (1.0 / 2.0 - x * (1.0 / 6.0 - x * (1.0 / 24.0 - x / 120.0)))


def _series_g2(x):
    """g2 / dt^2 = (x - 1 + e^{-x}) / x^2 to x^4 (Horner), for |x| < 1e-2."""
    return 0.5 - x * (1.0 / 6.0 - x * (1.0 / 24.0 - x * (1.0 / 120.0 - x / 720.0)))


def _is_one(e) -> bool:
    """e is the float 1.0 (lam = 0): multiplying by it is the identity, bit for bit."""
    return isinstance(e, float) and e == 1.0


def _scale_velocity(x: np.ndarray, k: int, e) -> np.ndarray:
    """[p, e v] of x = [p, v] (x itself when e is 1.0)."""
    return x if _is_one(e) else np.concatenate((x[..., :k], e * x[..., k:]), axis=-1)


class AxisModel(LTIModel):
    """k independent axes, each p' = v, v' = -lam v + b u (closed-form exponentials).

    * ``lag_s = 0``: double integrator, the input is an acceleration (lam = 0, b = 1);
    * ``lag_s = T > 0``: first-order velocity loop, the input is a velocity command
      (v' = (u - v) / T, i.e. lam = b = 1 / T).

    ``measure`` selects what y holds: ``"pv"`` (position and velocity, as LOCAL_POSITION_NED) or
    ``"p"`` (position only).
    """

    def __init__(self, n_axes: int = 2, lag_s: float = 0.0, measure: str = "pv"):
        if int(n_axes) != n_axes or n_axes < 1:
            raise ValueError(f"n_axes must be a positive integer, got {n_axes}")
        lag_s = check_dt("lag_s", lag_s)
        if measure not in ("pv", "p"):
            raise ValueError(f"measure must be 'pv' or 'p', got {measure!r}")
        k = int(n_axes)
        self.n_axes, self.lag_s, self.measure = k, lag_s, measure
        self.lam = 0.0 if lag_s == 0.0 else 1.0 / lag_s
        self.b = 1.0 if lag_s == 0.0 else self.lam
        self.input_kind = "acceleration" if lag_s == 0.0 else "velocity"
        eye, zero = np.eye(k), np.zeros((k, k))
        A = np.block([[zero, eye], [zero, -self.lam * eye]])
        B = np.vstack([zero, self.b * eye])
        C = np.eye(2 * k) if measure == "pv" else np.hstack([eye, zero])
        super().__init__(A, B, C)

    def gains(self, dt):
        """(e^{-lam dt}, g1, g2) with g1 = int_0^dt e^{-lam s} ds, g2 = int_0^dt g1(s) ds.

        ``dt`` is a float (floats back, by ``math``: one flight's fast path) or an array (B,)
        of per-row steps ((B, 1) columns back, elementwise numpy: a row's bits do not depend on
        the other rows of its batch)."""
        if isinstance(dt, np.ndarray):
            return self._gains_array(dt[:, None])
        return self._gains(dt)

    def _gains(self, dt: float) -> tuple[float, float, float]:
        lam = self.lam
        if lam == 0.0:  # the series at x = 0, exactly: e^0 = 1, dt * 1.0 = dt, dt^2 * 0.5
            return 1.0, dt, dt * dt * 0.5
        x = lam * dt
        if abs(x) < 1e-2:  # series: no cancellation for small lam*dt (exact when lam = 0)
            return math.exp(-x), dt * _series_g1(x), dt * dt * _series_g2(x)
        e = math.exp(-x)
        g1 = -math.expm1(-x) / lam
        return e, g1, (dt - g1) / lam

    def _gains_array(self, dt: np.ndarray):
        """``_gains`` elementwise: each element takes the branch its own lam*dt selects."""
        lam = self.lam
        if lam == 0.0:  # the series at x = 0, exactly (dt * 1.0 is dt)
            return 1.0, dt, dt * dt * 0.5
        x = lam * dt
        small = np.abs(x) < 1e-2
        e = np.exp(-x)
        if not any_true(small):
            g1 = -np.expm1(-x) / lam
            return e, g1, (dt - g1) / lam
        g1, g2 = dt * _series_g1(x), dt * dt * _series_g2(x)
        if all_true(small):
            return e, g1, g2
        g1x = -np.expm1(-x) / lam
        return e, np.where(small, g1, g1x), np.where(small, g2, (dt - g1x) / lam)

    def discretize(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        dt = check_dt("dt", dt)
        e, g1, g2 = self._gains(dt)
        k = self.n_axes
        eye, zero = np.eye(k), np.zeros((k, k))
        Ad = np.block([[eye, g1 * eye], [zero, e * eye]])
        Bd = np.vstack([self.b * g2 * eye, self.b * g1 * eye])
        return Ad, Bd

    # The closed forms below work on one state (n,) or a batch (B, n) alike: positions are
    # x[..., :k], velocities x[..., k:]; dt is one step or one per row (see ``gains``). One row
    # with a float dt (one flight) is computed on Python floats: for the 4-6 numbers of a vehicle
    # state that is several times faster than numpy's per-call overhead (the companion's path).
    def _one_row(self, x: np.ndarray, dt) -> bool:
        return x.shape[0] == 1 and x.ndim == 2 and not isinstance(dt, np.ndarray)

    def propagate(self, x: np.ndarray, u: np.ndarray, dt) -> np.ndarray:
        e, g1, g2 = self.gains(dt)
        k, b = self.n_axes, self.b
        if self._one_row(x, dt):
            xs, bus = x[0].tolist(), u[0].tolist()
            if b != 1.0:
                bus = [b * w for w in bus]
            vs = xs[k:]
            out = [p + g1 * v + g2 * bu for p, v, bu in zip(xs, vs, bus)]   # zip stops at k
            out += [e * v + g1 * bu for v, bu in zip(vs, bus)]
            return np.array(out)[None]
        bu = u if b == 1.0 else b * u
        v = x[..., k:]
        # [p + g1 v, e v + g1 bu] as one product g1 [v, bu] on [p, e v], then p's + g2 bu
        # (the same operations on the same numbers as term by term: the same bits)
        out = _scale_velocity(x, k, e) + g1 * np.concatenate((v, bu), axis=-1)
        out[..., :k] += g2 * bu
        return out

    def free(self, x: np.ndarray, dt) -> np.ndarray:
        e, g1, _ = self.gains(dt)
        k = self.n_axes
        out = x.copy()
        out[..., :k] += g1 * x[..., k:]
        if not _is_one(e):
            out[..., k:] *= e
        return out

    def shift(self, x: np.ndarray, z0: np.ndarray, z1: np.ndarray, dt) -> np.ndarray:
        """e^{A dt} (x - z0) + z1: eq. 10 written with the predictor's shadow model."""
        e, g1, _ = self.gains(dt)
        k = self.n_axes
        if self._one_row(x, dt):
            d = [a - c for a, c in zip(x[0].tolist(), z0[0].tolist())]
            z = z1[0].tolist()
            dv = d[k:]
            out = [p + g1 * v + zi for p, v, zi in zip(d, dv, z)]   # zip stops at k
            out += [e * v + zi for v, zi in zip(dv, z[k:])]
            return np.array(out)[None]
        out = x - z0
        out[..., :k] += g1 * out[..., k:]
        if not _is_one(e):
            out[..., k:] *= e
        out += z1
        return out


def double_integrator(n_axes: int = 2, measure: str = "pv") -> AxisModel:
    """Acceleration-commanded point mass: the nominal model of the paper's UAV (eq. 18)."""
    return AxisModel(n_axes, 0.0, measure)


def first_order_velocity(n_axes: int = 2, lag_s: float = 0.4, measure: str = "pv") -> AxisModel:
    """Velocity-commanded vehicle whose velocity loop is a first-order lag of ``lag_s``."""
    if lag_s <= 0:
        raise ValueError(f"lag_s must be > 0 for a first-order velocity loop, got {lag_s}")
    return AxisModel(n_axes, lag_s, measure)

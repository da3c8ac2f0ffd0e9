"""Wind as users meet it: an air velocity field (NED, m/s) per axis, steady plus steps, discrete
gusts and Dryden turbulence, seeded, for one vehicle or a batch of B.

Wind is the velocity of the air, not a force: it acts on a vehicle through its drag on the
air-relative velocity (:mod:`sim.airframes`). Directions follow the meteorological convention
(``from_deg``: where the wind blows from, degrees clockwise from north).

* **Steady and steps**: a constant vector, plus step changes at given times.
* **Discrete gusts**: the "1 - cos" shape of MIL-F-8785C, w(t) = A/2 (1 - cos(2 pi (t - t0)/d))
  on [t0, t0 + d].
* **Turbulence**: the Dryden form of MIL-F-8785C (low altitude), frozen turbulence carried past
  the vehicle at ``advection_m_s``: shaping filters on seeded white noise, the longitudinal
  one H_u = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s), lateral and vertical
  H = sigma sqrt(L / (pi V)) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2, each discretised exactly
  (the sampled process has exactly the continuous one's statistics, started stationary).
  Scales at altitude h (ft): L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2;
  sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4, with W20 (the wind
  at 20 ft) 15 / 30 / 45 kt for light / moderate / severe. Longitudinal is along the mean wind
  (north when there is none), vertical is down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FT_M = 0.3048
KT_M_S = 0.514444
INTENSITY_W20_KT = {"light": 15.0, "moderate": 30.0, "severe": 45.0}


def wind_from(speed_m_s: float, from_deg: float, down_m_s: float = 0.0) -> tuple[float, float, float]:
    """The NED air velocity of a wind of ``speed_m_s`` blowing from ``from_deg``."""
    a = math.radians(from_deg)
    return (-speed_m_s * math.cos(a), -speed_m_s * math.sin(a), float(down_m_s))


@dataclass(frozen=True)
class WindStep:
    """From ``at_s`` on, the air velocity changes by ``delta`` (NED m/s)."""

    at_s: float
    delta: tuple[float, float, float]


@dataclass(frozen=True)
class Gust:
    """A discrete 1 - cos gust of peak ``amplitude`` (NED m/s) on [start_s, start_s + duration_s]."""

    start_s: float
    duration_s: float
    amplitude: tuple[float, float, float]

    def __post_init__(self):
        if not self.duration_s > 0:
            raise ValueError(f"gust duration must be > 0 s, got {self.duration_s}")


@dataclass(frozen=True)
class Turbulence:
    """Dryden turbulence (MIL-F-8785C, low altitude) of an intensity at an altitude."""

    intensity: str = "light"
    altitude_m: float = 10.0
    advection_m_s: float = 5.0     # speed of the frozen field past the vehicle (V in the spectra)
    seed: int | None = None        # None: from the run's seed

    def __post_init__(self):
        if self.intensity not in INTENSITY_W20_KT:
            raise ValueError(f"turbulence intensity must be one of {', '.join(INTENSITY_W20_KT)}, "
                             f"got {self.intensity!r}")
        if not (self.altitude_m > 0 and self.advection_m_s > 0):
            raise ValueError("turbulence altitude and advection speed must be > 0")

    def scales(self) -> tuple[np.ndarray, np.ndarray]:
        """(sigma (u, v, w) m/s, length scale (u, v, w) m)."""
        h = max(self.altitude_m / FT_M, 10.0)
        q = 0.177 + 0.000823 * h
        sw = 0.1 * INTENSITY_W20_KT[self.intensity] * KT_M_S
        su = sw / q ** 0.4
        lu = h / q ** 1.2 * FT_M
        return np.array([su, su, sw]), np.array([lu, lu, h * FT_M])

    def time_constants_s(self) -> np.ndarray:
        """L / V per axis (u, v, w)."""
        return self.scales()[1] / self.advection_m_s


@dataclass(frozen=True)
class Wind:
    """One vehicle's wind: steady + steps + gusts + turbulence."""

    steady: tuple[float, float, float] = (0.0, 0.0, 0.0)
    steps: tuple[WindStep, ...] = ()
    gusts: tuple[Gust, ...] = ()
    turbulence: Turbulence | None = None

    @property
    def calm(self) -> bool:
        return not (any(self.steady) or self.steps or self.gusts or self.turbulence)

    def event_window(self) -> tuple[float, float] | None:
        """[first step or gust onset, last gust end + 5 s (inf after a step)], or None."""
        starts = [s.at_s for s in self.steps] + [g.start_s for g in self.gusts]
        if not starts:
            return None
        end = math.inf if self.steps else max(g.start_s + g.duration_s for g in self.gusts) + 5.0
        return min(starts), end

    def mean_direction(self) -> np.ndarray:
        """Unit NE vector the mean wind (steady + steps) blows towards; north if calm."""
        v = np.array(self.steady[:2], dtype=float) + sum((np.array(s.delta[:2]) for s in self.steps), np.zeros(2))
        n = math.hypot(v[0], v[1])
        return v / n if n > 0 else np.array([1.0, 0.0])


def _second_order(T: float, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(1 + sqrt(3) T s) / (1 + T s)^2 in state space, driven by unit white noise, exactly
    discretised over h: (Ad, chol(Qd), C scaled to unit stationary variance, chol(P))."""
    from scipy.linalg import expm, solve_continuous_lyapunov   # on first use: 0.2 s off every start
    A = np.array([[0.0, 1.0], [-1.0 / T ** 2, -2.0 / T]])
    Bm = np.array([[0.0], [1.0 / T ** 2]])
    C = np.array([1.0, math.sqrt(3.0) * T])
    P = solve_continuous_lyapunov(A, -Bm @ Bm.T)
    C = C / math.sqrt(C @ P @ C)
    M = expm(np.block([[-A, Bm @ Bm.T], [np.zeros((2, 2)), A.T]]) * h)   # van Loan
    Ad = M[2:, 2:].T
    Qd = Ad @ M[:2, 2:]
    return Ad, np.linalg.cholesky(Qd + 1e-300 * np.eye(2)), C, np.linalg.cholesky(P)


class WindField:
    """The wind of B vehicles, advanced in fixed steps of ``h_s`` (one :class:`Wind` for all, or
    one per row; ``seeds`` per row seed the turbulence whose own seed is None).

    ``advance()`` moves the turbulence one step and returns the air velocity (B, 3) at the
    current time; ``at(t)`` the deterministic part only. Every operation is elementwise per
    row: a row's wind does not depend on which rows share its batch.
    """

    def __init__(self, winds, h_s: float, batch: int = 1, seeds=None):
        winds = [winds] * batch if isinstance(winds, Wind) else list(winds)
        if len(winds) != batch:
            raise ValueError(f"wind: one per row ({batch}) or one for all, got {len(winds)}")
        self.B, self.h, self.winds = batch, float(h_s), winds
        B = batch
        self.i = 0        # steps taken: the time is i * h
        self.steady = np.array([w.steady for w in winds], dtype=float).reshape(B, 3)
        S = max([len(w.steps) for w in winds] + [0])
        G = max([len(w.gusts) for w in winds] + [0])
        self.s_at = np.full((B, S), np.inf)
        self.s_d = np.zeros((B, S, 3))
        self.g_t0 = np.full((B, G), np.inf)
        self.g_dur = np.ones((B, G))
        self.g_amp = np.zeros((B, G, 3))
        for r, w in enumerate(winds):
            for i, s in enumerate(w.steps):
                self.s_at[r, i], self.s_d[r, i] = s.at_s, s.delta
            for i, g in enumerate(w.gusts):
                self.g_t0[r, i], self.g_dur[r, i], self.g_amp[r, i] = g.start_s, g.duration_s, g.amplitude
        self.turbulent = any(w.turbulence is not None for w in winds)
        if self.turbulent:
            self._init_turbulence(seeds if seeds is not None else [0] * B)

    def _init_turbulence(self, seeds) -> None:
        B, h = self.B, self.h
        self.sig = np.zeros((B, 3))
        self.a_u = np.zeros(B)
        self.b_u = np.zeros(B)
        # lateral (v) and vertical (w) second-order filters: Ad, chol(Qd), C per row
        self.ad = np.zeros((2, 4, B))
        self.lq = np.zeros((2, 3, B))
        self.c = np.zeros((2, 2, B))
        self.x_u = np.zeros(B)
        self.x_vw = np.zeros((2, 2, B))
        self.dir = np.zeros((B, 2))
        self.rngs = []
        for r, w in enumerate(self.winds):
            tb = w.turbulence
            seed = seeds[r] if tb is None or tb.seed is None else tb.seed
            g = np.random.default_rng([int(seed), 0x77696E64])
            self.rngs.append(g)
            self.dir[r] = w.mean_direction()
            if tb is None:
                continue
            sig, _ = tb.scales()
            T = tb.time_constants_s()
            self.sig[r] = sig
            self.a_u[r] = math.exp(-h / T[0])
            self.b_u[r] = math.sqrt(1.0 - self.a_u[r] ** 2)
            z = g.standard_normal(5)   # the stationary start
            self.x_u[r] = z[0]
            for i, Ti in enumerate(T[1:]):
                Ad, Lq, C, Lp = _second_order(float(Ti), h)
                self.ad[i, :, r] = Ad.ravel()
                self.lq[i, :, r] = Lq[0, 0], Lq[1, 0], Lq[1, 1]
                self.c[i, :, r] = C
                self.x_vw[i, :, r] = Lp @ z[1 + 2 * i:3 + 2 * i]
        self._block = np.zeros((0, 5, B))
        self._bi = 0

    def at(self, t) -> np.ndarray:
        """Steady + steps + gusts at time t (a float or (B,)), (B, 3)."""
        tc = t[:, None] if isinstance(t, np.ndarray) else t
        w = self.steady.copy()
        if self.s_at.shape[1]:
            w += np.sum((self.s_at <= tc)[:, :, None] * self.s_d, axis=1)
        if self.g_t0.shape[1]:
            x = (tc - self.g_t0) / self.g_dur
            on = (x >= 0.0) & (x <= 1.0)
            shape = np.where(on, 0.5 * (1.0 - np.cos(2.0 * math.pi * np.where(on, x, 0.0))), 0.0)
            w += np.sum(shape[:, :, None] * self.g_amp, axis=1)
        return w

    def turbulence(self) -> np.ndarray:
        """The turbulence now (B, 3) NED (zeros without)."""
        if not self.turbulent:
            return np.zeros((self.B, 3))
        u = self.sig[:, 0] * self.x_u
        v = self.sig[:, 1] * (self.c[0, 0] * self.x_vw[0, 0] + self.c[0, 1] * self.x_vw[0, 1])
        w = self.sig[:, 2] * (self.c[1, 0] * self.x_vw[1, 0] + self.c[1, 1] * self.x_vw[1, 1])
        dn, de = self.dir[:, 0], self.dir[:, 1]
        return np.stack((u * dn - v * de, u * de + v * dn, w), axis=1)

    def _step_turbulence(self) -> None:
        if self._bi >= len(self._block):
            self._block = np.stack([g.standard_normal((1024, 5)) for g in self.rngs], axis=2)
            self._bi = 0
        n = self._block[self._bi]
        self._bi += 1
        self.x_u = self.a_u * self.x_u + self.b_u * n[0]
        for i in range(2):
            a, lq, x = self.ad[i], self.lq[i], self.x_vw[i]
            x0 = a[0] * x[0] + a[1] * x[1] + lq[0] * n[1 + 2 * i]
            x1 = a[2] * x[0] + a[3] * x[1] + lq[1] * n[1 + 2 * i] + lq[2] * n[2 + 2 * i]
            self.x_vw[i] = np.stack((x0, x1))

    @property
    def t(self) -> float:
        return self.i * self.h

    def now(self) -> np.ndarray:
        """The air velocity (B, 3) at the current time."""
        w = self.at(self.t)
        return w + self.turbulence() if self.turbulent else w

    def advance(self) -> np.ndarray:
        """One step of h: the air velocity (B, 3) at the new time."""
        self.i += 1
        if self.turbulent:
            self._step_turbulence()
        return self.now()


CALM = Wind()

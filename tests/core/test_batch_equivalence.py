"""One implementation for one flight and for a batch. The property, in one place: a row of a batch
is the flight that row would be if it were flown alone (same commands, same internals), for every
controller, on the axis and the autopilot models, with shared clocks and clocks of their own, and
with each daif+ option whose state lives per row (slow flows, adaptive precisions, position-only
senses, the variance gate). Then: a batch of one matches the one-flight API, and batch shape errors
name the problem."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pytest

from daif_mav.core import CONTROLLERS, AxisModel, ControllerConfig, make_controller, paper_line
from daif_mav.core.autopilot import AutopilotModel, autopilot_params
from daif_mav.core.daif_plus import DAIFPlusConfig, model_error_config

# the per-row horizons of the every-controller cases: a whole step, fractions of steps, and a long one
HORIZONS = np.array([0.1, 0.37, 0.25, 0.5])
SLOW = dict(kappa_x=0.5, kappa_d=30.0)       # daif+ flows that do not converge within a step


def _const_target(state):
    state = np.asarray(state, dtype=float)
    return lambda t: state if np.ndim(t) == 0 else np.broadcast_to(state, (len(t), len(state))).copy()


def _ramp(t):
    """A target moving at (0.5, 0.2) m/s from the origin (one flight or a batch's times)."""
    if np.ndim(t) == 0:
        return np.array([0.5 * t, 0.2 * t, 0.5, 0.2])
    return np.stack([0.5 * t, 0.2 * t, np.full_like(t, 0.5), np.full_like(t, 0.2)], axis=-1)


def _normal(scale, shape):
    """Measurements drawn afresh each step: N(0, scale) of ``shape`` (rows, entries)."""
    return lambda rng, i: rng.normal(scale=scale, size=shape)


@dataclass(frozen=True)
class Case:
    """A batch and its rows flown alone, side by side.

    The rows' sample times at step ``i`` are ``offset + i * dt`` (per row); each row acts at its
    sample time plus ``horizon``. ``one_flight``: the rows alone fly the one-flight API (float
    times, 1-D measurements), else each is a batch of one. ``tol`` None: the same bits, else
    ``(rtol, atol)``. ``compare``: per-row state compared after every step (``batch.attr[r]``
    against ``alone.attr[0]``), each with its own ``(rtol, atol)``. ``then(batch, alone)``: what the
    case must also show (that the rows did differ, that the option was exercised)."""
    controller: str                   # a registry name; "daif+explained": daif+ with the explained rule
    model: Callable[[], object]
    config: Callable[[], object]
    rows: int
    steps: int
    measure: Callable                 # (rng, i) -> (rows, entries)
    target: Callable
    seed: int = 0
    dt: np.ndarray | float = 0.01
    offset: np.ndarray | float = 0.0
    horizon: np.ndarray | float = 0.1
    one_flight: bool = True
    tol: tuple[float, float] | None = (1e-12, 1e-12)
    compare: dict = field(default_factory=dict)
    then: Callable | None = None


def _every_controller_config(name, lag):
    gains = dict(k1=1.0, k2=1.6, max_command=3.0) if lag else dict(k1=20.0, k2=30.0, max_command=50.0)
    if name == "daif+explained":
        return model_error_config(**gains)
    return DAIFPlusConfig(**gains) if name == "daif+" else ControllerConfig(**gains)


def _own_clock_config(name):
    return DAIFPlusConfig(k1=0.5, k2=1.2) if name == "daif+" else ControllerConfig(k1=0.5, k2=1.2)


def _rows_differ(attr):
    def then(bat, alone):
        assert not np.allclose(getattr(bat, attr)[0], getattr(bat, attr)[1])
    return then


def _gate_inflates_row_1_only(bat, alone):
    assert bat.rw_factor[1] > 10 * bat.rw_factor[0]
    # row 1's flow did not converge in the step: the closed form differs from it
    closed = make_controller("daif+", AxisModel(2, 0.0),
                             DAIFPlusConfig(disturbance_rw=1.0, kappa_d=50.0, disturbance_rw_max_factor=100.0,
                                            closed_form=True))
    for i, y in enumerate(_GATE_YS):
        closed.step(0.01 * i, y[1], 0.01 * i + 0.1, _const_target(np.zeros(4)))
    assert not np.allclose(closed.d[0], bat.d[1], rtol=1e-3)


def _each_gate_its_own(bat, alone):
    assert bat.rw_factor.min() > 1.0 and bat.rw_factor[1] > 2.0 * bat.rw_factor[0]   # inflated, each its own


def _internals_and_free_energy_are_each_rows_own(bat, alone):
    it = bat.internals
    B = len(alone)
    assert it.pi_obs.shape == (B, 4) and it.rw_factor.shape == (B,) and it.horizon_s.shape == (B,)
    for r in range(B):
        one = alone[r].internals
        assert isinstance(one.rw_factor, float) and isinstance(one.horizon_s, float)
        np.testing.assert_allclose(it.pi_obs[r], one.pi_obs, rtol=1e-12)
        np.testing.assert_allclose(it.pi_state[r], one.pi_state, rtol=1e-12)
        assert it.rw_factor[r] == pytest.approx(one.rw_factor, rel=1e-12)
        assert it.horizon_s[r] == pytest.approx(one.horizon_s, rel=1e-12)
        for term in ("state", "sensory", "control"):
            assert getattr(it.free_energy, term)[r] == pytest.approx(getattr(one.free_energy, term), rel=1e-9)
    assert it.rw_factor[1] != pytest.approx(it.rw_factor[0], rel=1e-3)


# the variance gate's case: a velocity jump in row 1 only
_GATE_YS = [np.zeros((2, 4)), np.array([[0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 3.0, -3.0]]),
            np.array([[0.0, 0.0, 0.0, 0.01], [0.0, 0.0, 3.5, -2.5]])]
_TARGET = _const_target([1.0, -0.5, 0.2, 0.1])
_D = (1e-12, 1e-12)          # the tolerance of the per-row daif+ state
_PI = (1e-12, 0.0)           # ... and of the learned precisions

CASES: dict[str, Case] = {}
# every controller (and daif+ with the "explained" rule of the hidden cause's precision), with and
# without the lag, rows acting at their own horizons: the same bits as each row alone
for _lag in (0.0, 0.35):
    for _name in list(CONTROLLERS) + ["daif+explained"]:
        CASES[f"{_name}-lag{_lag}-own-horizons"] = Case(
            _name, lambda lag=_lag: AxisModel(2, lag), lambda n=_name, lag=_lag: _every_controller_config(n, lag),
            rows=4, steps=400, measure=_normal(0.5, (4, 4)), target=paper_line().state, horizon=HORIZONS,
            one_flight=False, tol=None)
# rows on their own clocks: row 1 runs 10 s ahead of row 0
for _name in ("daif", "smith", "daif+"):
    CASES[f"{_name}-own-clocks"] = Case(
        _name, lambda: AxisModel(2, 0.3), lambda n=_name: _own_clock_config(n), rows=2, steps=40, seed=7,
        measure=_normal(0.3, (2, 4)), target=paper_line(1.0).state, dt=0.02, offset=np.array([0.0, 10.0]),
        horizon=0.2, one_flight=False, tol=None)
# the autopilot as the generative model
for _name in ("daif", "daif+", "smith"):
    CASES[f"{_name}-autopilot-model"] = Case(
        _name, lambda: AutopilotModel(autopilot_params("ardupilot"), 2),
        lambda: ControllerConfig(k1=0.0, k2=1.6, max_command=5.0), rows=2, steps=60,
        measure=_normal(0.05, (2, 4)), target=_ramp, dt=0.02, horizon=0.35, tol=(0.0, 1e-12))
# daif+'s per-row state
for _rows in (1, 3):
    CASES[f"daif+-slow-flows-{_rows}-rows"] = Case(
        "daif+", lambda: AxisModel(2, 0.4),
        lambda: DAIFPlusConfig(adapt_disturbance=False, disturbance_rw=50.0, **SLOW), rows=_rows, steps=3, seed=2,
        measure=_normal(0.3, (_rows, 4)), target=_TARGET, compare={"d": _D})
CASES["daif+-slow-flows-own-clocks"] = Case(   # each row's e^{-K H dt} over its own dt (a bug mutation testing found)
    "daif+", lambda: AxisModel(2, 0.4),
    lambda: DAIFPlusConfig(adapt_disturbance=False, disturbance_rw=50.0, **SLOW), rows=2, steps=4, seed=3,
    measure=_normal(0.3, (2, 4)), target=_TARGET, dt=np.array([0.01, 0.02]), compare={"d": _D, "belief": _D})
CASES["daif+-adaptive-precisions-own-clocks"] = Case(
    "daif+", lambda: AxisModel(2, 0.4),
    lambda: DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, precision_bound=3.0), rows=3, steps=4, seed=8,
    measure=_normal(0.05, (3, 4)), target=_TARGET, dt=np.array([0.01, 0.02, 0.005]),
    compare={"pi_obs": _PI, "pi_state": _PI}, then=_rows_differ("pi_obs"))
CASES["daif+-one-slow-one-converged-flow"] = Case(   # the variance gate inflates row 1's random walk only
    "daif+", lambda: AxisModel(2, 0.0),
    lambda: DAIFPlusConfig(disturbance_rw=1.0, kappa_d=50.0, disturbance_rw_max_factor=100.0), rows=2, steps=3,
    measure=lambda rng, i: _GATE_YS[i], target=_const_target(np.zeros(4)), compare={"d": _D},
    then=_gate_inflates_row_1_only)
for _closed in (True, False):
    CASES[f"daif+-position-only-closed-form-{_closed}"] = Case(
        "daif+", lambda: AxisModel(2, 0.4, measure="p"),
        lambda c=_closed: DAIFPlusConfig(closed_form=c, disturbance_rw=50.0), rows=3, steps=4, seed=5,
        measure=_normal(0.2, (3, 2)), target=_TARGET, compare={"belief": _D}, then=_rows_differ("belief"))
CASES["daif+-learning-precisions-moving-disturbances"] = Case(
    "daif+", lambda: AxisModel(2, 0.4),
    lambda: DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, disturbance_adapt_time_s=0.02,
                           disturbance_rw_max_factor=1e9), rows=2, steps=5, seed=11,
    measure=_normal([[0.05], [0.6]], (2, 4)), target=_const_target(np.zeros(4)),
    compare={"rw_factor": _PI, "d": _D}, then=_each_gate_its_own)
CASES["daif+-internals-and-free-energy"] = Case(
    "daif+", lambda: AxisModel(2, 0.4),
    lambda: DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, disturbance_adapt_time_s=0.02), rows=2,
    steps=4, seed=12, measure=_normal([[0.05], [0.6]], (2, 4)), target=_const_target([0.5, 0.0, 0.0, 0.0]),
    horizon=np.array([0.1, 0.25]),
    then=_internals_and_free_energy_are_each_rows_own)


@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_a_batch_row_is_the_row_flown_alone(case):
    model, name = case.model(), case.controller.removesuffix("explained")
    bat = make_controller(name, model, case.config(), batch=case.rows)
    alone = [make_controller(name, model, case.config(), batch=1) for _ in range(case.rows)]
    rng = np.random.default_rng(case.seed)
    offset = np.broadcast_to(np.asarray(case.offset, dtype=float), (case.rows,))
    dt = np.broadcast_to(np.asarray(case.dt, dtype=float), (case.rows,))
    h = np.broadcast_to(np.asarray(case.horizon, dtype=float), (case.rows,))
    for i in range(case.steps):
        t = offset + i * dt
        y = np.asarray(case.measure(rng, i), dtype=float)
        u = bat.step(t, y, t + h, case.target)
        assert u.shape == (case.rows, 2)
        for r, row in enumerate(alone):
            if case.one_flight:
                ur = row.step(float(t[r]), y[r], float(t[r]) + float(h[r]), case.target)
            else:
                ur = row.step(t[r:r + 1], y[r:r + 1], t[r:r + 1] + h[r:r + 1], case.target)[0]
            if case.tol is None:
                assert np.array_equal(u[r], ur), (i, r, u[r] - ur)
            else:
                np.testing.assert_allclose(u[r], ur, rtol=case.tol[0], atol=case.tol[1], err_msg=f"step {i} row {r}")
            for attr, (rtol, atol) in case.compare.items():
                np.testing.assert_allclose(getattr(bat, attr)[r], getattr(row, attr)[0], rtol=rtol, atol=atol,
                                           err_msg=f"{attr} step {i} row {r}")
    if case.then is not None:
        case.then(bat, alone)


@pytest.mark.parametrize("name", list(CONTROLLERS) + ["daif+explained"])
def test_one_flight_api_matches_a_batch_of_one(name):
    model = AxisModel(3, 0.4)
    one = make_controller(name.removesuffix("explained"), model, _every_controller_config(name, 0.4))
    bat = make_controller(name.removesuffix("explained"), model, _every_controller_config(name, 0.4), batch=1)
    rng = np.random.default_rng(2)
    path = paper_line().state
    target = lambda t: np.concatenate([path(t)[:2], [0.0], path(t)[2:], [0.0]], axis=-1) \
        if np.ndim(t) == 0 else np.stack([target(float(x)) for x in t])
    t = 0.0
    for i in range(300):
        t += 0.02 + rng.uniform(-0.005, 0.005)
        h = 0.3 + rng.uniform(-0.05, 0.05)
        y = rng.normal(0, 0.3, 6)
        u1 = one.step(t, y, t + h, target)
        ub = bat.step(np.array([t]), y[None], np.array([t + h]), target)
        assert u1.shape == (3,) and ub.shape == (1, 3)
        np.testing.assert_allclose(u1, ub[0], rtol=1e-9, atol=1e-12)
    it = one.internals
    assert it.command.shape == (3,) and it.predicted.shape == (6,)


def test_batch_shape_errors_name_the_problem():
    ctrl = make_controller("daif", AxisModel(2, 0.0), batch=3)
    with pytest.raises(ValueError, match=r"measurement must have \(3, 4\) entries"):
        ctrl.step(np.zeros(3), np.zeros((2, 4)), np.full(3, 0.1), paper_line().state)
    with pytest.raises(ValueError, match="batch must be a positive integer"):
        make_controller("daif", AxisModel(2, 0.0), batch=0)

"""daif+ as behaviour, second pass (issue 12, mutation round 4): the exact flow step wherever
Gershgorin's bound on its rate is loose (so that only the exact eigenvalues tell a slow flow from a
converged one), rows on their own clocks and position-only rows as the rows alone, learned
precisions that stop at their upper bound, the delay bank's hysteresis, warm-up, lagged plant and
batch rows, and the explained gate's significance floor and calm-wander EWMA."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from daif_mav.core import AxisModel
from daif_mav.core.daif_plus import DAIFPlusConfig, DAIFPlusController, DelayBank

from test_core_daif_plus_bite import _explained_gate, _flips, _joint_step, _target

# Flows whose smallest rate is under 36 / dt (not converged within a 10 ms step) while the rows
# of K^1/2 H K^1/2 are dominated by one stiff block: Gershgorin's bound is far below the rate,
# and only its off-diagonal sums (or the exact eigenvalues) say "slow".
LOOSE_BOUND = {
    "stiff state prior, fast d": dict(state_var=1e-5, obs_var=1e-3, disturbance_rw=1e3, kappa_d=5e3),
    "stiff state prior, slow belief": dict(state_var=1e-5, obs_var=1e-3, disturbance_rw=1e3,
                                           kappa_x=0.5, kappa_d=1e5),
    "stiff senses, slow belief": dict(state_var=1e-3, obs_var=1e-5, disturbance_rw=1e3,
                                      kappa_x=0.5, kappa_d=5e3),
    "stiff everything, slow everything": dict(state_var=1e-5, obs_var=1e-5, disturbance_rw=1e-3,
                                              kappa_x=0.01, kappa_d=0.01),
    "vague precisions, stiff d": dict(state_var=100.0, obs_var=100.0, disturbance_rw=1e-3,
                                      kappa_x=100.0, kappa_d=5.0),
}


def _batch_and_rows(model, cfg, B: int):
    """A batch of B flights and B single flights to fly beside its rows."""
    return DAIFPlusController(model, cfg, batch=B), [DAIFPlusController(model, cfg) for _ in range(B)]


@pytest.mark.parametrize("case", list(LOOSE_BOUND))
def test_the_flow_step_is_exact_where_the_rate_bound_is_loose(case):
    """z+ = z* + e^{-K H dt} (z - z*) from the last belief, against scipy's expm, for flows whose
    slowest mode only the exact eigenvalues (not the diagonal of K H) reveal."""
    cfg = DAIFPlusConfig(adapt_disturbance=False, **LOOSE_BOUND[case])
    dt = 0.01
    ctrl, before, H, r, G, mu0 = _joint_step(0.0, "pv", cfg, dt)
    K = np.concatenate([np.full(4, cfg.kappa_x), np.full(2, cfg.kappa_d)])
    KH = K[:, None] * H
    assert np.linalg.eigvals(KH).real.min() * dt < 36.0             # slow: not converged in the step
    z_star = np.linalg.solve(H, r)
    z0 = np.concatenate([before["x"], before["d"]])
    z = z_star + expm(-KH * dt) @ (z0 - z_star)
    it = ctrl.internals
    np.testing.assert_allclose(it.belief, z[:4], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(it.disturbance, z[4:], rtol=1e-9, atol=1e-12)
    assert not np.allclose(z, z_star, rtol=1e-7, atol=1e-10)          # the flow shows, beyond the tolerance


def test_rows_on_their_own_clocks_step_each_slow_flow_as_the_row_alone():
    """Rows whose steps differ (10 ms and 20 ms), each flow too slow to converge within its step:
    each row's e^{-K H dt} is taken over its own dt. (A bug found by mutation testing: every row
    was stepped over row 0's dt.)"""
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_disturbance=False, disturbance_rw=50.0, kappa_x=0.5, kappa_d=30.0)
    B = 2
    bat, alone = _batch_and_rows(model, cfg, B)
    rng = np.random.default_rng(3)
    t, dts = np.zeros(B), np.array([0.01, 0.02])
    target = _target([1.0, -0.5, 0.2, 0.1])
    for _ in range(4):
        ys = rng.normal(scale=0.3, size=(B, 4))
        ub = bat.step(t, ys, t + 0.1, target)
        for r in range(B):
            np.testing.assert_allclose(ub[r], alone[r].step(float(t[r]), ys[r], float(t[r]) + 0.1, target),
                                       rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(bat.d[r], alone[r].d[0], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(bat.belief[r], alone[r].belief[0], rtol=1e-12, atol=1e-12)
        t = t + dts


@pytest.mark.parametrize("closed_form", [True, False])
def test_a_batch_of_position_only_flights_is_the_rows_alone(closed_form):
    model = AxisModel(2, 0.4, measure="p")
    cfg = DAIFPlusConfig(closed_form=closed_form, disturbance_rw=50.0)
    B = 3
    bat, alone = _batch_and_rows(model, cfg, B)
    rng = np.random.default_rng(5)
    target = _target([1.0, -0.5, 0.2, 0.1])
    for i in range(4):
        t = 0.01 * i
        ys = rng.normal(scale=0.2, size=(B, 2))
        ub = bat.step(np.full(B, t), ys, np.full(B, t + 0.1), target)
        for r in range(B):
            np.testing.assert_allclose(ub[r], alone[r].step(t, ys[r], t + 0.1, target), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(bat.belief[r], alone[r].belief[0], rtol=1e-12, atol=1e-12)
    assert not np.allclose(bat.belief[0], bat.belief[1])


def test_precisions_learned_from_vanishing_errors_grow_up_to_their_bound_not_beyond():
    """At rest on a still target every prediction error is 0: each EWMA variance decays by
    (1 - w) a step, its precision grows by 1 / (1 - w) until configured * bound holds it."""
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, precision_bound=3.0, closed_form=True)
    ctrl = DAIFPlusController(model, cfg)
    P_s, P_o = ctrl.prec.state.copy(), ctrl.prec.obs.copy()
    w = 1.0 - math.exp(-0.01 / 0.05)
    target = _target(np.zeros(4))
    ctrl.step(0.0, np.zeros(4), 0.1, target)
    for n in range(1, 10):
        ctrl.step(0.01 * n, np.zeros(4), 0.01 * n + 0.1, target)
        grown = (1.0 - w) ** -n
        np.testing.assert_allclose(ctrl.pi_state[0], P_s * min(grown, 3.0), rtol=1e-12)
        np.testing.assert_allclose(ctrl.pi_obs[0], P_o * min(grown, 3.0), rtol=1e-12)
    assert (1.0 - w) ** -9 > 3.0                                      # the bound was reached


def _still_bank(margin: float | None = None) -> DelayBank:
    """A bank past its warm-up whose commands and measurements are all zero: every hypothesis'
    error is 0, each score only decays (their ratios stay)."""
    cfg = DAIFPlusConfig(delay_warmup_s=0.0, delay_max_s=0.05,
                         **({} if margin is None else {"delay_switch_margin": margin}))
    return DelayBank(AxisModel(1, 0.0), np.array([1e3]), 0.01, [0.02], cfg)


@pytest.mark.parametrize("margin, better, switches", [(None, 0.97, False), (None, 0.90, True),
                                                      (0.0, 0.97, True), (0.2, 0.90, False)])
def test_the_delay_bank_switches_only_to_a_lag_scoring_the_margin_better(margin, better, switches):
    bank = _still_bank(margin)
    assert bank.lag.tolist() == [2]
    bank.S[:, 0] = 1.0
    bank.S[3, 0] = better                                             # lag 3 a little better than 2
    zero = np.zeros((1, 2))
    bank.advance(0.01, zero, zero, np.zeros((1, 1)))
    assert bank.lag.tolist() == ([3] if switches else [2])


def _lagged_velocities(model: AxisModel, dt: float, lags, steps: int, seed: int):
    """Commands (steps, B) and the velocities (steps + 1, B) of v' = -lam v + b u(t - m dt)
    sampled every dt, each row's command acting ``lags[r]`` steps late."""
    e, g1, _ = model.gains(dt)
    u = np.random.default_rng(seed).normal(size=(steps, len(lags)))
    v = np.zeros((steps + 1, len(lags)))
    for i in range(1, steps + 1):
        for r, m in enumerate(lags):
            late = u[i - 1 - m, r] if i - 1 - m >= 0 else 0.0
            v[i, r] = e * v[i - 1, r] + g1 * model.b * late
    return u, v


def _fly_bank(bank: DelayBank, u, v, steps: int) -> list:
    """The bank through the flight (no disturbance); its lags after each step."""
    B = u.shape[1]
    bank.U[0] = u[0][:, None]
    lags = []
    for i in range(1, steps):
        y = np.stack([np.zeros(B), v[i]], axis=1)
        y_prev = np.stack([np.zeros(B), v[i - 1]], axis=1)
        bank.advance(bank.dt, y, y_prev, np.zeros((B, 1)))
        bank.push(u[i][:, None])
        lags.append(bank.lag.tolist())
    return lags


@pytest.mark.parametrize("lag_s", [0.4, 2.0])
def test_the_true_lag_explains_a_first_order_plant_exactly(lag_s):
    """Velocities of a first-order plant (input gain b = 1 / lag, not 1): the hypothesis of the
    true lag predicts each step's velocity exactly (its score stays 0 to rounding), the others
    do not, and the bank settles on it."""
    dt, m = 0.01, 4
    model = AxisModel(1, lag_s)
    assert model.b != 1.0
    cfg = DAIFPlusConfig(delay_max_s=0.06, delay_warmup_s=0.05, delay_score_time_s=0.02)
    bank = DelayBank(model, np.array([1e3]), dt, [0.02], cfg)
    u, v = _lagged_velocities(model, dt, [m], 100, seed=7)
    assert _fly_bank(bank, u, v, 100)[-1] == [m]
    allowed = np.isfinite(bank.pen[:, 0])
    others = allowed & (np.arange(bank.M) != m)
    assert bank.S[m, 0] < 1e-12 * bank.S[others, 0].min()


def test_each_row_of_a_delay_bank_finds_its_own_lag():
    dt = 0.01
    cfg = DAIFPlusConfig(delay_max_s=0.06, delay_warmup_s=0.05, delay_score_time_s=0.02)
    model = AxisModel(1, 0.0)
    bank = DelayBank(model, np.array([1e3]), dt, [0.03, 0.03, 0.03], cfg)
    u, v = _lagged_velocities(model, dt, [1, 5, 3], 150, seed=9)
    assert _fly_bank(bank, u, v, 150)[-1] == [1, 5, 3]


def test_the_delay_bank_holds_the_prior_through_the_warm_up_and_switches_at_its_end():
    """Warm-up 4 steps (1/64 s steps, exact in binary): the prior lag (3) for three steps, the
    evidence's lag (1) from the fourth."""
    dt = 1.0 / 64.0
    cfg = DAIFPlusConfig(delay_max_s=6 * dt, delay_warmup_s=4 * dt, delay_score_time_s=dt / 10.0)
    model = AxisModel(1, 0.0)
    bank = DelayBank(model, np.array([1e3]), dt, [3 * dt], cfg)
    u, v = _lagged_velocities(model, dt, [1], 10, seed=3)
    lags = _fly_bank(bank, u, v, 10)
    assert lags[:3] == [[3]] * 3 and lags[3:] == [[1]] * 6


def test_a_small_flip_with_no_calm_wander_is_significant():
    """With no calm wander learned (variance 0) any d beyond 1e-3 m/s^2 is significant: three
    sign flips of 0.01 m/s^2 quarter the axis' cap."""
    _, gate = _explained_gate()
    assert gate.d_var.tolist() == [[0.0, 0.0]]
    seq = [(10.0 + 0.5 * i, [[0.0, 0.01 * (-1) ** i]]) for i in range(4)]
    assert _flips(gate, seq) == [[1.0, 0.25]]


def test_the_calm_wander_of_d_is_an_ewma_over_the_steps():
    """Two calm steps (the innovation exactly what d explains: z = 0): d's calm variance is the
    EWMA of d_prev^2 with weight 1 - e^{-dt / calm time}, step after step."""
    ctrl, gate = _explained_gate()
    dt = 0.02
    wv = 1.0 - math.exp(-dt / 5.0)
    _, g1, _ = ctrl.model.gains(dt)
    want = np.zeros(2)
    for d_prev in ([0.5, -2.0], [1.0, 0.3], [-0.2, 0.0]):
        d_prev = np.array([d_prev])
        mu0 = ctrl.belief.copy()
        y = mu0.copy()
        y[:, 2:] += g1 * d_prev                                       # nu = 0
        gate.factors(y, mu0, d_prev, dt)
        want = want + wv * (d_prev[0] ** 2 - want)
        np.testing.assert_allclose(gate.d_var[0], want, rtol=1e-12)


# -- the configuration ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["disturbance_rw", "kappa_d", "adapt_time_s", "delay_score_time_s",
                                  "disturbance_adapt_time_s", "disturbance_adapt_power"])
def test_a_rate_or_time_that_must_be_positive_is_refused_naming_it(name):
    with pytest.raises(ValueError, match=rf"^{name} must be > 0, got 0\.0$"):
        DAIFPlusConfig(**{name: 0.0})


@pytest.mark.parametrize("name", ["disturbance_rw_max_factor", "precision_bound"])
def test_a_bound_below_one_is_refused_and_one_holds_the_configured_value(name):
    with pytest.raises(ValueError, match=rf"^{name} must be >= 1, got 0\.9$"):
        DAIFPlusConfig(**{name: 0.9})
    assert getattr(DAIFPlusConfig(**{name: 1.5}), name) == 1.5
    # a bound of exactly 1: the inflation, or the learned precisions, held at the configured value
    cfg = DAIFPlusConfig(**{name: 1.0, "adapt_precision": True, "disturbance_adapt_time_s": 0.01})
    ctrl = DAIFPlusController(AxisModel(2, 0.4), cfg)
    target = _target(np.zeros(4))
    for i, y in enumerate([np.zeros(4), np.array([0.0, 0.1, 2.0, -3.0]), np.array([0.05, 0.1, 4.0, -1.0])]):
        ctrl.step(0.01 * i, y, 0.01 * i + 0.1, target)
    if name == "precision_bound":
        assert ctrl.pi_obs[0].tolist() == ctrl.prec.obs.tolist()
        assert ctrl.pi_state[0].tolist() == ctrl.prec.state.tolist()
        assert ctrl.rw_factor[0] > 1.0
    else:
        assert ctrl.rw_factor[0] == 1.0 and not np.array_equal(ctrl.pi_obs[0], ctrl.prec.obs)


def test_delay_inference_without_velocities_is_refused_saying_so():
    with pytest.raises(ValueError, match=r"^infer_delay needs velocity measurements \(measure='pv'\)$"):
        DAIFPlusController(AxisModel(2, 0.4, measure="p"), DAIFPlusConfig(infer_delay=True))


# -- the variance gate's rest level ---------------------------------------------------------------

def test_the_variance_gates_rest_level_is_the_learned_velocity_precision():
    """With learned precisions the innovation's rest variance is 4/3 of the mean learned
    velocity variance (the positions' do not enter): one gate step from a known ratio."""
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.02, disturbance_adapt_time_s=0.03,
                         disturbance_adapt_power=2.0, disturbance_rw_max_factor=1e9, closed_form=True)
    ctrl = DAIFPlusController(model, cfg)
    target = _target(np.zeros(4))
    for i, y in enumerate([np.zeros(4), np.array([0.2, -0.1, 0.05, 0.0]), np.array([0.3, -0.1, 0.06, 0.01])]):
        ctrl.step(0.01 * i, y, 0.01 * i + 0.1, target)
    var_v = 1.0 / ctrl.pi_obs[0, 2:]
    assert not np.allclose(1.0 / ctrl.pi_obs[0, :2], var_v, rtol=0.1)   # positions learned apart
    gate, ratio = ctrl._gate, float(ctrl._gate.ratio[0])
    dt, d_prev = 0.01, np.array([[0.3, -0.2]])
    mu0 = np.array([[0.0, 0.0, 0.1, -0.05]])
    y = np.array([[0.0, 0.0, 0.25, 0.1]])
    f = gate.factors(y, mu0, d_prev, dt)
    g1 = (1.0 - math.exp(-dt / 0.4)) * 0.4
    nu = y[0, 2:] - mu0[0, 2:] - g1 * d_prev[0]
    w = 1.0 - math.exp(-dt / 0.03)
    want_ratio = ratio + w * (nu @ nu / (2 * (4.0 / 3.0) * var_v.mean()) - ratio)
    assert gate.ratio[0] == pytest.approx(want_ratio, rel=1e-12)
    assert f[0].tolist() == pytest.approx([max(want_ratio, 1.0) ** 2.0] * 2, rel=1e-12)


def test_a_batch_learning_its_precisions_under_moving_disturbances_is_the_rows_alone():
    """Rows whose learned velocity precisions differ, each gate inflating its own random walk."""
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, disturbance_adapt_time_s=0.02,
                         disturbance_rw_max_factor=1e9)
    B = 2
    bat, alone = _batch_and_rows(model, cfg, B)
    rng = np.random.default_rng(11)
    target = _target(np.zeros(4))
    for i in range(5):
        t = 0.01 * i
        ys = rng.normal(scale=[[0.05], [0.6]], size=(B, 4))
        ub = bat.step(np.full(B, t), ys, np.full(B, t + 0.1), target)
        for r in range(B):
            np.testing.assert_allclose(ub[r], alone[r].step(t, ys[r], t + 0.1, target), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(bat.rw_factor[r], alone[r].rw_factor[0], rtol=1e-12)
            np.testing.assert_allclose(bat.d[r], alone[r].d[0], rtol=1e-12, atol=1e-12)
    assert bat.rw_factor.min() > 1.0 and bat.rw_factor[1] > 2.0 * bat.rw_factor[0]   # inflated, each its own


def test_a_position_only_flight_steps_without_numpy_warnings():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = DAIFPlusController(AxisModel(2, 0.4, measure="p"), DAIFPlusConfig(adapt_precision=True))
        for i in range(3):
            ctrl.step(0.01 * i, np.array([0.1 * i, -0.05 * i]), 0.01 * i + 0.1, _target(np.zeros(4)))


# -- internals, the first step, the literal Phi ---------------------------------------------------

def test_a_batchs_internals_and_free_energy_are_each_rows_own():
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, disturbance_adapt_time_s=0.02)
    B = 2
    bat, alone = _batch_and_rows(model, cfg, B)
    rng = np.random.default_rng(12)
    target = _target([0.5, 0.0, 0.0, 0.0])
    h = np.array([0.1, 0.25])
    for i in range(4):
        t = 0.01 * i
        ys = rng.normal(scale=[[0.05], [0.6]], size=(B, 4))
        bat.step(np.full(B, t), ys, t + h, target)
        for r in range(B):
            alone[r].step(t, ys[r], t + h[r], target)
    it = bat.internals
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


def test_one_flight_reports_plain_numbers_when_its_times_are_arrays():
    ctrl = DAIFPlusController(AxisModel(2, 0.4))
    for i in range(2):
        t = np.array([0.01 * i])
        ctrl.step(t, np.array([0.0, 0.0, 0.3 * i, 0.0]), t + 0.1, _target(np.zeros(4)))
    it = ctrl.internals
    assert isinstance(it.horizon_s, float) and it.horizon_s == pytest.approx(0.1)
    assert isinstance(it.rw_factor, float) and it.pi_obs.shape == (4,)


def test_the_first_step_integrates_nothing():
    """No time has passed at the first measurement: the PI law's integral adds nothing, the
    prior is k2 on the predicted position error (plus the target's velocity) alone."""
    lag = 0.4
    model = AxisModel(2, lag)
    cfg = DAIFPlusConfig(k1=3.0, k2=4.0, adapt_disturbance=False)
    ctrl = DAIFPlusController(model, cfg)
    tgt = np.array([1.0, -0.5, 0.2, 0.1])
    y = np.array([0.1, -0.2, 0.3, 0.05])
    ctrl.step(0.0, y, 0.1, _target(tgt))
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), -np.eye(2) / lag]])
    e = expm(A * 0.1) @ y - tgt                                      # no command yet: the free motion
    np.testing.assert_allclose(ctrl.internals.a_bar, tgt[2:] - 4.0 * e[:2], rtol=1e-12)


@pytest.mark.parametrize("lag_s", [0.0, 0.4])
def test_with_the_literal_phi_the_law_acts_on_the_error_taken_back_over_the_horizon(lag_s):
    """eq. 12's Phi = e^{-A h} psi(t + h) for the PI law, with the hidden cause in psi."""
    model = AxisModel(2, lag_s)
    cfg = DAIFPlusConfig(closed_form=True, adapt_disturbance=False, disturbance_rw=50.0, k1=3.0, k2=4.0,
                         phi_literal=True)
    ctrl = DAIFPlusController(model, cfg)
    tgt = np.array([1.0, -0.5, 0.2, 0.1])
    target = _target(tgt)
    ctrl.step(0.0, np.array([0.1, -0.2, 0.3, 0.05]), 0.1, target)
    integral = ctrl.law.integral[0].copy()
    ctrl.step(0.01, np.array([0.13, -0.18, 0.9, -0.4]), 0.11, target)
    it = ctrl.internals
    lam = 0.0 if lag_s == 0.0 else 1.0 / lag_s
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), -lam * np.eye(2)]])
    phi = expm(-A * 0.1) @ (it.predicted - tgt)
    offset = -it.disturbance / model.b
    if lag_s == 0.0:
        a_bar = -3.0 * phi[:2] - 4.0 * phi[2:] + offset
    else:
        a_bar = tgt[2:] - 4.0 * phi[:2] - 3.0 * (integral + phi[:2] * 0.01) + offset
    np.testing.assert_allclose(it.a_bar, a_bar, rtol=1e-9, atol=1e-9)
    assert np.abs(it.disturbance).max() > 1.0

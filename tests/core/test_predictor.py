"""The command buffer and eq. 10's predictor (daif_mav.core.predictor): the prediction equals the
true future state of a noise-free LTI plant; an independent list-based reference of what acts
when (overtaking included), which every lookup of a batch answers whatever the rows' clocks and
the order of the questions (exact activation instants included); a batch's predictor rows bit
for bit against rows alone and the reference; the one-flight vs batch shapes; a too-old time
raises rather than reading another row's history; pruning, also right after an overtaking
command, still ends every window with the newest command; and the error messages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daif_mav.core import (DelayPredictor, LTIModel, double_integrator, first_order_velocity, gamma_phi_sum,
                           AxisModel)
from daif_mav.core.predictor import CommandLine


def _pieces(acts, t0, t1):
    """The reference input signal, independent of the code under test: (duration, command)
    pieces of [t0, t1] from a plain list of (activation time, command), oldest first."""
    out = []
    for j, (ta, u) in enumerate(acts):
        tb = acts[j + 1][0] if j + 1 < len(acts) else math.inf
        lo, hi = max(ta, t0), min(tb, t1)
        if hi > lo:
            out.append((hi - lo, u))
    return out


def _fly(model, delays, dts, seed=0):
    """Drive a noise-free plant with random commands sent at irregular times, each delayed by
    its own (time-varying, fractional) delay; check every prediction of x(t + delay)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=model.n)
    acts = [(0.0, np.zeros(model.m))]
    pred = DelayPredictor(model)
    pred.reset(0.0)
    t, worst, checked = 0.0, 0.0, 0
    last_act = 0.0
    for i, dt in enumerate(dts):
        delay = delays(t)
        u = rng.normal(size=model.m)
        t_act = max(t + delay, last_act)  # activations stay ordered, as on a FIFO link
        acts.append((t_act, u))
        pred.push(t_act, u)
        last_act = t_act
        # prediction across the whole delay horizon, from the current true state
        x_hat = pred.predict(x, t, t_act)
        # truth: integrate the plant exactly through the same input signal
        x_true = x.copy()
        for piece, u_act in _pieces(acts, t, t_act):
            x_true = model.propagate(x_true, u_act, piece)
        worst = max(worst, float(np.max(np.abs(x_hat - x_true))))
        checked += 1
        for piece, u_act in _pieces(acts, t, t + dt):
            x = model.propagate(x, u_act, piece)
        t += dt
        pred.forget_before(t)
    return worst, checked, pred


@pytest.mark.parametrize("model", [double_integrator(2), first_order_velocity(3, 0.4)])
def test_prediction_exact_fractional_and_varying(model):
    rng = np.random.default_rng(5)
    dts = rng.uniform(0.004, 0.016, 600)          # jittery telemetry: step varies every sample
    worst, n, pred = _fly(model, lambda t: 0.1234 if t < 3 else 0.3371, dts)  # fractional, changes
    assert n == 600
    assert worst < 1e-9
    assert len(pred) < 400                         # history is pruned (keep_s), not unbounded


def test_prediction_exact_with_generic_expm_model():
    m = first_order_velocity(2, 0.25)
    generic = LTIModel(m.A, m.B, m.C)
    worst, _, _ = _fly(generic, lambda t: 0.05 + 0.1 * np.sin(t) ** 2, np.full(200, 0.01))
    assert worst < 1e-9


def test_prediction_detects_a_wrong_model():
    # the same check with a mismatched model fails, so the test above can fail
    truth, wrong = first_order_velocity(2, 0.4), first_order_velocity(2, 0.3)
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=4), rng.normal(size=2)
    pred = DelayPredictor(wrong)
    pred.reset(0.0, u)
    assert np.max(np.abs(pred.predict(x, 0.0, 0.5) - truth.propagate(x, u, 0.5))) > 1e-3


@pytest.mark.parametrize("eta", [0.0, 0.0037, 0.0099])
def test_predictor_equals_the_papers_phi_sum(eta):
    """Gamma of eq. 10 (phi1/phi2 expansion, fractional eta) equals the running predictor."""
    T, N = 0.01, 12
    tau = N * T - eta
    m = first_order_velocity(2, 0.4)
    g = LTIModel(m.A, m.B, m.C)
    rng = np.random.default_rng(3)
    cmds = [rng.normal(size=2) for _ in range(N + 3)]
    pred = DelayPredictor(m)
    pred.reset(-1.0)
    # commands issued on the grid k*T act from k*T + tau
    t_now = 0.0
    for k, u in enumerate(cmds):
        pred.push((k - len(cmds) + 1) * T + tau + t_now, u)
    # the window [t_now, t_now + tau]: the first acting command covers T - eta, then N-1 whole steps
    t0, t1 = t_now, t_now + tau
    acting = [pred.command_at(t0 + 1e-12)] + [pred.command_at(t0 + (T - eta) + j * T + 1e-12)
                                                for j in range(N - 1)]
    ref = gamma_phi_sum(g, T, eta, acting)
    np.testing.assert_allclose(pred.gamma(t0, t1), ref, atol=1e-12)


def test_negative_or_nan_horizon_is_a_value_error():
    pred = DelayPredictor(double_integrator(2))
    pred.reset(0.0)
    with pytest.raises(ValueError, match="horizon"):
        pred.predict(np.zeros(4), 1.0, 0.5)
    with pytest.raises(ValueError, match="horizon"):
        pred.predict(np.zeros(4), 1.0, float("nan"))
    with pytest.raises(ValueError, match="older"):
        pred.predict(np.zeros(4), -5.0, 0.5)
    with pytest.raises(ValueError, match="eta"):
        gamma_phi_sum(double_integrator(1), 0.01, 0.02, [np.zeros(1)])


def test_a_shorter_delay_overtakes_queued_commands():
    m = double_integrator(1)
    pred = DelayPredictor(m)
    pred.reset(0.0)
    pred.push(0.5, np.array([1.0]))
    pred.push(0.3, np.array([2.0]))  # delay shrank: this one arrives first and replaces the other
    assert pred.command_at(0.4)[0] == 2.0 and pred.command_at(0.6)[0] == 2.0


class Reference:
    """What acts when, as a plain list of (activation, command): a command whose activation is
    at or before buffered ones overtakes them (they never act)."""

    def __init__(self, t0, u0):
        self.acts = [(float(t0), np.array(u0, dtype=float))]

    def push(self, t, u):
        self.acts = [(ta, ua) for ta, ua in self.acts if ta < t] + [(float(t), np.array(u, dtype=float))]

    def command_at(self, t):
        acting = [ua for ta, ua in self.acts if ta <= t]
        return acting[-1]

    def pieces(self, t0, t1):
        out = []
        for j, (ta, u) in enumerate(self.acts):
            tb = self.acts[j + 1][0] if j + 1 < len(self.acts) else math.inf
            lo, hi = max(ta, t0), min(tb, t1)
            if hi > lo:
                out.append((hi - lo, u))
        return out

    def predict(self, model, x, t0, t1):
        x = np.array(x, dtype=float)
        for dur, u in self.pieces(t0, t1):
            x = model.propagate(x, u, dur)
        return x


MODELS = [double_integrator(2), first_order_velocity(2, 0.4)]


@pytest.mark.parametrize("model", MODELS, ids=["accel", "velocity"])
def test_partial_overtaking_cuts_the_older_command_short_and_drops_the_overtaken(model):
    pred = DelayPredictor(model)
    ref = Reference(0.0, np.zeros(2))
    pred.reset(0.0)
    u1, u2, u3 = np.array([1.0, -0.5]), np.array([2.0, 0.25]), np.array([-3.0, 1.0])
    for t, u in ((0.5, u1), (0.6, u2), (0.55, u3)):
        pred.push(t, u)
        ref.push(t, u)
    assert pred.command_at(0.52).tolist() == u1.tolist()      # u1 acts until u3 takes over
    assert pred.command_at(0.55).tolist() == u3.tolist()
    assert pred.command_at(0.58).tolist() == u3.tolist()      # u2 never acts
    assert pred.command_at(0.7).tolist() == u3.tolist()
    x0 = np.array([0.3, -0.1, 0.7, 0.2])
    for t0, t1 in ((0.0, 1.0), (0.51, 0.56), (0.52, 0.9), (0.4, 0.55)):
        np.testing.assert_allclose(pred.predict(x0, t0, t1), ref.predict(model, x0, t0, t1), atol=1e-12)
        np.testing.assert_allclose(pred.gamma(t0, t1), ref.predict(model, np.zeros(4), t0, t1), atol=1e-12)


@pytest.mark.parametrize("model", MODELS, ids=["accel", "velocity"])
def test_a_command_overtaking_the_whole_history_starts_a_new_one(model):
    pred = DelayPredictor(model)
    pred.reset(1.0, np.array([5.0, 5.0]))
    pred.push(1.5, np.array([1.0, 2.0]))
    u = np.array([-1.0, 0.5])
    pred.push(0.8, u)                                   # before every buffered activation
    assert pred.command_at(0.8).tolist() == u.tolist() and pred.command_at(2.0).tolist() == u.tolist()
    with pytest.raises(ValueError, match=r"time 0\.700000 s is older than the command history"):
        pred.command_at(0.7)
    # the shadow model starts afresh at zero on the new command
    np.testing.assert_allclose(pred.shadow(0.8), np.zeros(4), atol=0)
    np.testing.assert_allclose(pred.shadow(1.3), model.propagate(np.zeros(4), u, 0.5), atol=1e-15)
    x0 = np.array([1.0, 2.0, -0.5, 0.25])
    np.testing.assert_allclose(pred.predict(x0, 0.9, 1.6), model.propagate(x0, u, 0.7), atol=1e-12)


def test_the_shadow_model_is_the_command_driven_state_from_zero():
    model = first_order_velocity(1, 0.3)
    pred = DelayPredictor(model)
    pred.reset(0.0, np.array([1.0]))
    pred.push(0.2, np.array([-2.0]))
    pred.push(0.45, np.array([0.5]))
    pred.push(0.35, np.array([3.0]))                    # overtakes the 0.45 one, cuts -2 at 0.35
    ref = Reference(0.0, [1.0])
    for t, u in ((0.2, [-2.0]), (0.45, [0.5]), (0.35, [3.0])):
        ref.push(t, u)
    for t in (0.0, 0.1, 0.2, 0.3, 0.35, 0.4, 0.6):
        np.testing.assert_allclose(pred.shadow(t), ref.predict(model, np.zeros(2), 0.0, t), atol=1e-14)


def _drive(B, steps, seed, keep_s=0.1):
    """B rows with their own jittered sample times and delays (some shrinking, so commands
    overtake in some rows and not others); per step: (t (B,), t_act (B,), u (B, m))."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, 0.01, B)
    out = []
    for i in range(steps):
        t = t + rng.uniform(0.004, 0.016, B)
        base = np.where(np.arange(B) % 2 == 0, 0.2, 0.12)
        delay = base + 0.1 * np.sin(0.05 * i + np.arange(B)) ** 2 + rng.uniform(0.0, 0.03, B)
        out.append((t.copy(), t + delay, rng.normal(size=(B, 2))))
    return out


@pytest.mark.parametrize("model", MODELS, ids=["accel", "velocity"])
def test_a_batch_row_is_the_row_alone_bit_for_bit_and_matches_the_reference(model):
    B, steps = 3, 260
    drive = _drive(B, steps, seed=4)
    batch = DelayPredictor(model, 0.1, batch=B)
    alone = [DelayPredictor(model, 0.1, batch=1) for _ in range(B)]
    floats = [DelayPredictor(model, 0.1) for _ in range(B)]
    t0 = drive[0][0]
    batch.reset(t0)
    refs = []
    for r in range(B):
        alone[r].reset(t0[r:r + 1])
        floats[r].reset(float(t0[r]))
        refs.append(Reference(t0[r], np.zeros(2)))
    rng = np.random.default_rng(9)
    overtaken = np.zeros(B, dtype=int)
    last = t0.copy()
    for i, (t, t_act, u) in enumerate(drive[1:]):
        overtaken += t_act <= last
        last = np.where(t_act <= last, t_act, np.maximum(last, t_act))
        batch.push(t_act, u)
        for r in range(B):
            alone[r].push(t_act[r:r + 1], u[r:r + 1])
            floats[r].push(float(t_act[r]), u[r])
            refs[r].push(t_act[r], u[r])
        x = rng.normal(size=(B, 4))
        back = t - 0.1 * (i % 3 == 0 and i > 20)   # now and then from further back: the hint walks back
        for t_from in (t, back):
            got = batch.predict(x, t_from, t_act)
            assert got.shape == (B, 4)
            for r in range(B):
                one = alone[r].predict(x[r:r + 1], t_from[r:r + 1], t_act[r:r + 1])
                assert np.array_equal(got[r], one[0]), (i, r)
                np.testing.assert_allclose(floats[r].predict(x[r], float(t_from[r]), float(t_act[r])),
                                           got[r], rtol=1e-12, atol=1e-12)
                np.testing.assert_allclose(got[r], refs[r].predict(model, x[r], t_from[r], t_act[r]),
                                           rtol=1e-9, atol=1e-9)
        mid = t + 0.5 * (t_act - t)
        cmd = batch.command_at(mid)
        for r in range(B):
            assert cmd[r].tolist() == refs[r].command_at(mid[r]).tolist()
            assert cmd[r].tolist() == alone[r].command_at(mid[r:r + 1])[0].tolist()
        batch.forget_before(t)
        for r in range(B):
            alone[r].forget_before(t[r:r + 1])
            floats[r].forget_before(float(t[r]))
    assert (overtaken > 0).any() and (overtaken < steps // 2).all()   # the drive did overtake
    assert len(batch) < 64 and all(len(p) < 64 for p in floats)        # pruned, not unbounded


def test_pruning_keeps_every_lookup_from_forget_time_minus_keep_s_exact():
    model = first_order_velocity(2, 0.4)
    rng = np.random.default_rng(1)
    pruned, full = DelayPredictor(model, keep_s=0.1), DelayPredictor(model, keep_s=1e9)
    for p in (pruned, full):
        p.reset(0.0)
    lengths = []
    for i in range(1, 400):
        t = 0.01 * i
        u = rng.normal(size=2)
        for p in (pruned, full):
            p.push(t + 0.25, u)
            p.forget_before(t)
        x = rng.normal(size=4)
        t_from = max(t - 0.1, 0.0)
        assert np.array_equal(pruned.predict(x, t_from, t + 0.25), full.predict(x, t_from, t + 0.25))
        lengths.append(len(pruned))
    assert len(full) == 400                 # one entry per command: nothing dropped
    assert max(lengths) < 64                 # the pruned one stays within its first capacity
    assert min(lengths[100:]) >= 35          # ... and keeps the keep_s window and the horizon
    assert pruned.start <= 3.99 - 0.1


def test_start_and_len():
    line = CommandLine(2, batch=3)
    assert len(line) == 0 and line.start == math.inf
    with pytest.raises(ValueError, match=r"no commands: call reset\(\) or push\(\) first"):
        line.command_at(0.0)
    line.reset(np.array([0.1, 0.4, 0.2]))
    assert len(line) == 1 and line.start == 0.4          # the latest over the rows
    for k in range(3):
        line._push(1.0 + k, np.ones((3, 2)))
    assert len(line) == 4
    line.clear()
    assert len(line) == 0 and line.start == math.inf


def test_the_first_push_starts_the_history():
    pred = DelayPredictor(double_integrator(1))
    pred.push(0.3, np.array([2.0]))
    assert len(pred) == 1 and pred.start == 0.3
    assert pred.command_at(0.3).tolist() == [2.0] and pred.command_at(9.0).tolist() == [2.0]
    np.testing.assert_array_equal(pred.shadow(0.3), np.zeros(2))
    with pytest.raises(ValueError, match=r"time 0\.200000 s is older than the command history "
                                         r"\(starts at 0\.300000 s\)"):
        pred.command_at(0.2)


def test_reset_sets_the_command_acting_from_t():
    pred = DelayPredictor(double_integrator(2))
    pred.reset(1.0, np.array([0.5, -1.0]))
    assert pred.command_at(1.0).tolist() == [0.5, -1.0]
    pred.reset(2.0)
    assert pred.command_at(3.0).tolist() == [0.0, 0.0] and len(pred) == 1 and pred.start == 2.0
    with pytest.raises(ValueError, match="older"):
        pred.command_at(1.5)


def test_reset_rejects_a_non_finite_time_naming_it():
    with pytest.raises(ValueError, match=r"^t must be finite, got nan$"):
        DelayPredictor(double_integrator(1)).reset(float("nan"))
    with pytest.raises(ValueError, match=r"^t must be finite, got \[ *0\. +inf\]$"):
        DelayPredictor(double_integrator(1), batch=2).reset(np.array([0.0, np.inf]))


def test_too_old_lookups_in_a_batch_name_the_oldest_time():
    pred = DelayPredictor(double_integrator(1), batch=2)
    pred.reset(np.array([0.0, 0.5]))
    for k in range(1, 10):
        pred.push(np.array([0.1 * k, 0.5 + 0.1 * k]), np.ones((2, 1)))
    pred.command_at(np.array([0.85, 1.35]))             # the hint sits near the newest entries
    with pytest.raises(ValueError, match=r"time 0\.300000 s is older than the command history "
                                         r"\(starts at 0\.500000 s\)"):
        pred.command_at(np.array([0.9, 0.3]))
    with pytest.raises(ValueError, match=r"time 0\.400000 s is older"):
        pred.predict(np.zeros((2, 2)), np.array([0.5, 0.4]), np.array([0.6, 0.6]))


def test_horizon_errors_name_the_window():
    pred = DelayPredictor(double_integrator(1), batch=2)
    pred.reset(0.0)
    with pytest.raises(ValueError, match=r"prediction horizon must be >= 0, got t0=array\(\[0\.1, 0\.5\]\)"):
        pred.predict(np.zeros((2, 2)), np.array([0.1, 0.5]), np.array([0.2, 0.4]))   # one row < 0
    with pytest.raises(ValueError, match=r"horizon must be >= 0, got t0=1\.0, t1=0\.5"):
        pred.gamma(1.0, 0.5)
    np.testing.assert_array_equal(pred.gamma(np.array([0.3, 0.3]), np.array([0.3, 0.3])), np.zeros((2, 2)))


def test_answers_come_in_the_callers_shape():
    pred = DelayPredictor(first_order_velocity(3, 0.4))
    pred.reset(0.0, np.ones(3))
    assert pred.predict(np.zeros(6), 0.0, 0.2).shape == (6,)
    assert pred.gamma(0.0, 0.2).shape == (6,) and pred.shadow(0.1).shape == (6,)
    assert pred.command_at(0.1).shape == (3,)
    t = np.array([0.0])
    assert pred.predict(np.zeros((1, 6)), t, t + 0.2).shape == (1, 6)
    assert pred.command_at(t).shape == (1, 3) and pred.shadow(t).shape == (1, 6)
    np.testing.assert_array_equal(pred.predict(np.zeros((1, 6)), t, t + 0.2)[0], pred.predict(np.zeros(6), 0.0, 0.2))
    bat = DelayPredictor(first_order_velocity(3, 0.4), batch=2)
    bat.reset(0.0, np.ones((2, 3)))
    assert bat.predict(np.zeros((2, 6)), 0.0, 0.2).shape == (2, 6) and bat.command_at(0.1).shape == (2, 3)


@pytest.mark.parametrize("floats", [True, False])
def test_pieces_split_the_window_at_activations(floats):
    line = CommandLine(1, batch=1)
    line.reset(0.0, np.array([[1.0]]))
    for t, u in ((0.25, 2.0), (0.5, 3.0), (0.5 + 1e-13, 4.0), (0.8, 5.0)):
        line._push(t, np.array([[u]]))
    got = [(float(np.asarray(d).ravel()[0]), float(u[0, 0])) for _, d, u in line.pieces(0.1, 0.9, floats)]
    want = [(0.15, 1.0), (0.25, 2.0), (0.0, 3.0), (0.3 - 1e-13, 4.0), (0.1, 5.0)]  # the sliver is 0
    assert [u for _, u in got] == [u for _, u in want]
    np.testing.assert_allclose([d for d, _ in got], [d for d, _ in want], rtol=0, atol=1e-15)
    starts = [float(np.asarray(s).ravel()[0]) for s, _, _ in line.pieces(0.1, 0.9, floats)]
    np.testing.assert_allclose(starts, [0.1, 0.25, 0.5, 0.5 + 1e-13, 0.8], atol=1e-15)
    # a window inside one command: one piece
    assert [(float(np.asarray(d).ravel()[0]), float(u[0, 0])) for _, d, u in line.pieces(0.3, 0.4, floats)] \
        == [(pytest.approx(0.1, abs=1e-15), 2.0)]


def test_pieces_of_a_batch_end_each_row_at_t1():
    line = CommandLine(1, batch=2)
    line.reset(np.array([0.0, 0.0]), np.array([[1.0], [10.0]]))
    line._push(np.array([0.2, 0.6]), np.array([[2.0], [20.0]]))
    line._push(np.array([0.4, 0.7]), np.array([[3.0], [30.0]]))
    got = [(np.array(s, dtype=float) * np.ones(2), d.copy(), u[:, 0].copy()) for s, d, u in line.pieces(0.1, 0.5)]
    durations = np.array([d for _, d, _ in got])
    np.testing.assert_allclose(durations.sum(axis=0), [0.4, 0.4], atol=1e-15)
    np.testing.assert_allclose(durations[:, 0], [0.1, 0.2, 0.1], atol=1e-15)
    np.testing.assert_allclose(durations[:, 1], [0.4, 0.0, 0.0], atol=1e-15)   # row 1 is done at once
    assert [u[0] for _, _, u in got] == [1.0, 2.0, 3.0]
    assert all(u[1] == 10.0 for _, _, u in got)
    np.testing.assert_allclose([s[0] for s, _, _ in got], [0.1, 0.2, 0.4], atol=1e-15)


@pytest.mark.parametrize("eta", [0.0, 0.004])
def test_phi_sum_of_one_command_is_its_forced_response(eta):
    model = first_order_velocity(2, 0.4)
    a = np.array([0.7, -1.3])
    T = 0.01
    np.testing.assert_allclose(gamma_phi_sum(model, T, eta, [a]), model.propagate(np.zeros(4), a, T - eta),
                               atol=1e-15)
    b = np.array([2.0, 0.5])
    two = model.propagate(model.propagate(np.zeros(4), a, T - eta), b, T)
    np.testing.assert_allclose(gamma_phi_sum(model, T, eta, [a, b]), two, atol=1e-14)


def test_phi_sum_rejects_eta_outside_0_T_and_no_commands():
    model = double_integrator(1)
    for eta in (0.01, -1e-9, 0.02):
        with pytest.raises(ValueError, match=rf"^eta must be in \[0, T\), got eta={eta}, T=0.01$"):
            gamma_phi_sum(model, 0.01, eta, [np.zeros(1)])
    with pytest.raises(ValueError, match="^need at least one command$"):
        gamma_phi_sum(model, 0.01, 0.0, [])
    assert gamma_phi_sum(AxisModel(1, 0.0), 0.01, 0.0, [np.ones(1)]).shape == (2,)


def test_gamma_answers_in_the_callers_shape_too():
    pred = DelayPredictor(first_order_velocity(2, 0.4))
    pred.reset(0.0, np.ones(2))
    t = np.array([0.1])
    assert pred.gamma(t, t + 0.2).shape == (1, 4) and pred.gamma(0.1, 0.3).shape == (4,)
    np.testing.assert_allclose(pred.gamma(t, t + 0.2)[0], pred.gamma(0.1, 0.3), rtol=1e-14)


@pytest.mark.parametrize("batch", [1, 2])
def test_pieces_after_an_overtaking_command_end_with_it(batch):
    """The plant's delay line after a shorter delay: the overtaken command never acts and the
    newest acts to the end of the window (the buffer stays padded past it)."""
    line = CommandLine(1, batch=batch)
    line.reset(0.0 if batch == 1 else np.zeros(batch), np.ones((batch, 1)))
    for t, u in ((0.4, 2.0), (0.6, 3.0), (0.5, 4.0)):      # 4 overtakes 3
        line._push(t, np.full((batch, 1), u))
    floats = batch == 1
    for t0, t1 in ((0.0, 1.0), (0.55, 1.0), (0.7, 1.2)):
        got = [(float(np.ravel(d)[0]), float(u[0, 0])) for _, d, u in line.pieces(t0, t1, floats)]
        got = [(d, u) for d, u in got if d > 0.0]
        ref = Reference(0.0, [1.0])
        for t, u in ((0.4, [2.0]), (0.6, [3.0]), (0.5, [4.0])):
            ref.push(t, u)
        want = [(d, float(u[0])) for d, u in ref.pieces(t0, t1)]
        assert [u for _, u in got] == [u for _, u in want], (t0, t1, got)
        np.testing.assert_allclose([d for d, _ in got], [d for d, _ in want], atol=1e-15)
    line._push(1.5, np.full((batch, 1), 5.0))                # and the next one follows as usual
    assert line.command_at(1.4)[0, 0] == 4.0 and line.command_at(1.6)[0, 0] == 5.0


@pytest.mark.parametrize("batch", [1, 2])
def test_a_window_ending_at_an_activation_never_yields_the_next_command(batch):
    """Every piece, zero-length ones included, carries a command that acts inside [t0, t1): a
    plant step ending exactly where the next command starts reports the one that acted."""
    line = CommandLine(1, batch=batch)
    line.reset(0.0 if batch == 1 else np.zeros(batch), np.ones((batch, 1)))
    t_next = 0.25 if batch == 1 else np.array([0.25, 0.2])     # row 1 switches earlier
    line._push(t_next, np.full((batch, 1), 2.0))
    floats = batch == 1
    pieces = list(line.pieces(0.1, 0.25, floats))
    if floats:
        assert [(d, u[0, 0]) for _, d, u in pieces] == [(pytest.approx(0.15), 1.0)]
        assert all(isinstance(d, float) for _, d, _ in pieces)      # the float fast path
    else:
        cmds = np.array([u[:, 0] for _, _, u in pieces])
        durs = np.array([d for _, d, _ in pieces])
        assert (cmds[:, 0] == 1.0).all()                   # row 0 never reaches its 2.0
        np.testing.assert_allclose(durs.sum(axis=0), [0.15, 0.15], atol=1e-15)
        assert cmds[-1, 1] == 2.0 and durs[-1, 1] == pytest.approx(0.05)


def _rows_on_their_own_clocks(B: int, n: int, seed: int):
    """B rows of n activations each, rows offset and spaced differently (some far apart)."""
    rng = np.random.default_rng(seed)
    starts = np.array([0.0, 3.0, 0.05, 40.0][:B])
    steps = rng.uniform(0.005, 0.03, (n, B))
    steps[0] = 0.0
    return starts + np.cumsum(steps, axis=0), rng.normal(size=(n, B, 1))   # (n, B), (n, B, 1)


@pytest.mark.parametrize("n", [12, 63])     # 63: the first buffer full up to its spare slot
def test_batch_lookups_in_any_order_answer_what_acts_then(n):
    B = 3
    T, U = _rows_on_their_own_clocks(B, n, seed=n)
    line = CommandLine(1, batch=B)
    line.reset(T[0], U[0])
    refs = [Reference(T[0, r], U[0, r]) for r in range(B)]
    for i in range(1, n):
        line._push(T[i], U[i])
        for r in range(B):
            refs[r].push(T[i, r], U[i, r])
    rng = np.random.default_rng(7)
    # exact activation instants (the new command acts from its instant on), instants in between,
    # and jumps far from the last answer (past the walk from the hint, to the bisection)
    for q in range(300):
        kind = q % 3
        idx = rng.integers(0, n, B)
        if kind == 0:
            t = T[idx, np.arange(B)]
        elif kind == 1:
            nxt = np.where(idx + 1 < n, T[np.minimum(idx + 1, n - 1), np.arange(B)], T[idx, np.arange(B)] + 0.1)
            t = T[idx, np.arange(B)] + rng.uniform(0.0, 1.0, B) * (nxt - T[idx, np.arange(B)])
        else:
            t = np.where(rng.random(B) < 0.5, T[0], T[-1]) + rng.uniform(0.0, 1e-3, B)
        got = line.command_at(t)
        for r in range(B):
            assert got[r].tolist() == refs[r].command_at(t[r]).tolist(), (q, r, t[r])


def test_batch_lookup_at_an_activation_instant_just_past_the_last_answer():
    line = CommandLine(1, batch=2)
    line.reset(np.zeros(2), np.zeros((2, 1)))
    for k in range(1, 5):
        line._push(np.full(2, 0.1 * k), np.full((2, 1), float(k)))
    assert line.command_at(np.array([0.05, 0.05]))[:, 0].tolist() == [0.0, 0.0]
    t = np.array([line._t[0, 2], line._t[1, 2]])               # exactly the third activation
    assert line.command_at(t)[:, 0].tolist() == [2.0, 2.0]    # acts from its instant on


def test_a_too_old_row_raises_when_its_neighbour_holds_a_full_history_before_it():
    """Row 1's time is older than its own history; row 0's (full) history ends before that time.
    The lookup must raise for row 1, not answer from the slots that sit beside its history."""
    n = 63
    line = CommandLine(1, batch=2)
    T = np.stack([0.01 * np.arange(n), 10.0 + 0.01 * np.arange(n)], axis=1)
    line.reset(T[0], np.zeros((2, 1)))
    for i in range(1, n):
        line._push(T[i], np.full((2, 1), float(i)))
    assert len(line) == n
    with pytest.raises(ValueError, match=r"older than the command history"):
        line.command_at(np.array([0.025, 5.0]))
    # the same lookups, each row on its own, answer and raise as they should
    assert line.command_at(np.array([0.025, 10.025]))[:, 0].tolist() == [2.0, 2.0]


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("phase", [0, 1, 2])
def test_every_window_ends_with_the_newest_command_through_pruning_and_overtaking(batch, phase):
    """A long run with the history pruned behind it and a command overtaking its predecessor
    every third step (in each phase, so that one overtakes when the buffer is full and is pruned
    in place): every window from the last lookup to now splits as the plain list says, the
    newest command acting to the window's end."""
    line = CommandLine(1, batch=batch, keep_s=0.02)
    ref = Reference(0.0, [0.0])
    line.reset(0.0)
    t_prev = 0.0
    for i in range(1, 400):
        t = 0.01 * i
        t_act = t + (0.05 if (i + phase) % 3 == 0 else 0.035)     # the next one overtakes a 0.05
        u = float(i)
        line._push(t_act if batch == 1 else np.full(batch, t_act), np.full((batch, 1), u))
        ref.push(t_act, [u])
        line.forget_before(t)
        t_end = t_act + 0.03                                       # past the newest activation
        got = [(float(np.ravel(d)[0]), float(c[0, 0])) for _, d, c in line.pieces(t_prev, t_end, batch == 1)]
        got = [(d, c) for d, c in got if d > 0.0]
        want = [(d, float(c[0])) for d, c in ref.pieces(t_prev, t_end)]
        assert [c for _, c in got] == [c for _, c in want], i
        np.testing.assert_allclose([d for d, _ in got], [d for d, _ in want], rtol=0, atol=1e-12)
        assert line.command_at(t_end if batch == 1 else np.full(batch, t_end))[0, 0] == u
        t_prev = t
    assert len(line) < 64                                          # pruned, never grown


def test_a_batch_stepped_on_one_clock_keeps_each_rows_own_history():
    """Rows whose activations differ, pushed and asked mostly at common (float) instants, some
    overtaking one row's newest command and not the other's: each row's commands and shadow
    model are the row's own, as if it were alone."""
    model = first_order_velocity(2, 0.4)
    starts = np.array([0.0, 0.07])
    batch = DelayPredictor(model, batch=2)
    alone = [DelayPredictor(model) for _ in range(2)]
    rng = np.random.default_rng(5)
    u0 = rng.normal(size=(2, 2))
    batch.reset(starts, u0)
    for r in range(2):
        alone[r].reset(float(starts[r]), u0[r])
    for i in range(1, 30):
        # every fifth push on each row's own clock (row 1 0.007 s later), the others at one
        # instant for all; the one after overtakes row 1's newest command, not row 0's
        t_act = 0.1 + 0.01 * i + (starts / 10 if i % 5 == 0 else 0.0)
        if i % 5 == 1:
            t_act = 0.1 + 0.01 * (i - 1) + 0.003
        u = rng.normal(size=(2, 2))
        batch.push(t_act, u)
        for r in range(2):
            alone[r].push(float(np.broadcast_to(t_act, (2,))[r]), u[r])
        t_act = float(np.max(t_act))
        for t in (t_act, t_act + 0.004):
            got, cmd = batch.shadow(t), batch.command_at(t)
            for r in range(2):
                np.testing.assert_allclose(got[r], alone[r].shadow(t), rtol=0, atol=1e-15)
                assert cmd[r].tolist() == alone[r].command_at(t).tolist()


@pytest.mark.parametrize("batch", [1, 3])
def test_a_history_never_forgotten_grows_and_keeps_every_command(batch):
    """Without forget_before nothing may go: 300 commands (several buffer sizes) all still act
    when they did, the very first one included."""
    line = CommandLine(1, batch=batch)
    line.reset(0.0 if batch == 1 else np.zeros(batch), np.full((batch, 1), -1.0))
    for i in range(1, 300):
        line._push(0.01 * i if batch == 1 else np.full(batch, 0.01 * i), np.full((batch, 1), float(i)))
    assert len(line) == 300 and line.start == 0.0
    for i in (0, 1, 63, 64, 150, 299):
        t = 0.01 * i + 0.002
        got = line.command_at(t if batch == 1 else np.full(batch, t))
        assert got[:, 0].tolist() == [-1.0 if i == 0 else float(i)] * batch


def test_one_flight_lookup_at_an_activation_instant_just_past_the_last_answer():
    line = CommandLine(1)
    line.reset(0.0, np.zeros((1, 1)))
    for k in range(1, 5):
        line._push(0.1 * k, np.full((1, 1), float(k)))
    assert line.command_at(0.05)[0, 0] == 0.0
    assert line.command_at(float(line._t[0, 2]))[0, 0] == 2.0   # acts from its instant on
    assert line.command_at(float(line._t[0, 3]))[0, 0] == 3.0


@pytest.mark.parametrize("batch", [1, 2])
def test_a_lookup_before_any_command_says_what_to_do(batch):
    with pytest.raises(ValueError, match=r"^no commands: call reset\(\) or push\(\) first$"):
        CommandLine(1, batch=batch).command_at(0.0)


@pytest.mark.parametrize("n", [40, 63])
def test_lockstep_rows_answer_from_any_last_answer_to_any_instant(n):
    """Rows on one clock (a sweep, a fleet): from every last answer to every next instant (exact
    activation instants and instants in between), each row gets the command acting then."""
    B = 2
    line = CommandLine(1, batch=B)
    T = 0.01 * np.arange(n)
    line.reset(np.zeros(B), np.array([[0.0], [-0.0]]))
    for i in range(1, n):
        line._push(np.full(B, T[i]), np.array([[float(i)], [-float(i)]]))
    for a0 in range(n):
        for a1 in range(n):
            line.command_at(np.full(B, T[a0] + 0.005))
            t1 = T[a1] + (0.005 if (a0 + a1) % 2 else 0.0)
            assert line.command_at(np.full(B, t1))[:, 0].tolist() == [float(a1), -float(a1)], (a0, a1)

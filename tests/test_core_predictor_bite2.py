"""The command buffer and eq. 10's predictor as behaviour (issue 12, mutation round 2): an
independent list-based reference of what acts when (overtaking included), bit-for-bit batch rows
against rows alone, the one-flight vs batch shapes, history pruning and the error messages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daif_mav.core import AxisModel, DelayPredictor, double_integrator, first_order_velocity, gamma_phi_sum
from daif_mav.core.predictor import CommandLine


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

"""The command buffer's lookups as behaviour (issue 12, mutation round 3): every lookup of a batch,
whatever the rows' clocks and the order of the questions, answers what a plain list says acts then
(exact activation instants included); a too-old time raises rather than reading another row's
history; a full buffer that is pruned right after an overtaking command still ends every window
with the newest command."""

from __future__ import annotations

import numpy as np
import pytest

from daif_mav.core import DelayPredictor, first_order_velocity
from daif_mav.core.predictor import CommandLine

from test_core_predictor_bite2 import Reference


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

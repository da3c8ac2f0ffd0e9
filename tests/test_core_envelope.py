"""The controller's envelope (daif_mav.core.envelope): the PI law's delay margin against closed
forms, and the watch's hysteresis."""

import math

import numpy as np
import pytest

from daif_mav.core.envelope import BEYOND, INSIDE, Envelope, EnvelopeWatch, LinkFigures, delay_margin_s


def test_delay_margin_of_an_integrator_is_a_quarter_turn_over_the_gain():
    for k in (0.5, 1.0, 2.0, 5.0):
        assert delay_margin_s(k) == pytest.approx(math.pi / (2 * k), rel=1e-9)


@pytest.mark.parametrize("k2, lag", [(2.0, 0.4), (1.6, 0.25), (4.0, 0.05)])
def test_delay_margin_with_a_first_order_lag_is_the_closed_form(k2, lag):
    # |k2 / (jw (1 + j lag w))| = 1  ->  w^2 (1 + lag^2 w^2) = k2^2; PM = pi/2 - atan(lag w)
    w = math.sqrt((-1 + math.sqrt(1 + 4 * lag * lag * k2 * k2)) / (2 * lag * lag))
    assert delay_margin_s(k2, 0.0, lag) == pytest.approx((math.pi / 2 - math.atan(lag * w)) / w, rel=1e-9)


def test_delay_margin_is_where_the_loop_loses_stability():
    """A loop with the margin's delay minus/plus 5 %: the first settles, the second grows
    (Euler simulation of e' = -(k2 e + k1 int e) delayed, through the lag)."""
    k2, k1, lag = 2.0, 0.5, 0.3
    margin = delay_margin_s(k2, k1, lag)

    def growth(delay):   # max |e| over the last 10 s / over 10-20 s
        dt, n_delay = 1e-3, int(round(delay / 1e-3))
        e, v, i, hist = 1.0, 0.0, 0.0, [0.0] * n_delay
        early = late = 0.0
        for step in range(50000):
            u = -(k2 * e + k1 * i)
            hist.append(u)
            u_d = hist.pop(0)
            v += dt * (u_d - v) / lag
            e += dt * v
            i += dt * e
            if 10000 <= step < 20000:
                early = max(early, abs(e))
            elif step >= 40000:
                late = max(late, abs(e))
        return late / early

    assert growth(0.9 * margin) < 0.9 and growth(1.1 * margin) > 1.1
    with pytest.raises(ValueError, match="k2 > 0"):
        delay_margin_s(0.0)


def test_envelope_for_a_law_allows_a_share_of_its_margin():
    env = Envelope.for_law(2.0, 0.0, 0.4, share=0.5, max_horizon_s=0.8)
    assert env.max_jitter_s == pytest.approx(0.5 * delay_margin_s(2.0, 0.0, 0.4)) and env.max_horizon_s == 0.8
    assert env.breach(LinkFigures(0.3, 0.01, 0.02, 0.0)) is None
    assert env.breach(LinkFigures(1.5, 0.01, 0.02, 0.0)).startswith("horizon 1.500 s > 0.800 s")
    assert env.breach(LinkFigures(0.3, float("nan"), 0.02, 0.0)).startswith("jitter")   # unknown is not inside


def test_watch_leaves_at_once_and_returns_only_after_a_clear_spell():
    env = Envelope(max_horizon_s=1.0)
    watch = EnvelopeWatch(env, resume_s=3.0, resume_share=0.8)
    ok, far, edge = LinkFigures(0.2, 0.0, 0.02, 0.0), LinkFigures(1.6, 0.0, 0.02, 0.0), LinkFigures(0.9, 0.0, 0.02, 0.0)
    events = []
    for i in range(400):                 # 20 ms steps: ok 2 s, far 2 s, edge 2 s, ok 2 s
        t = i * 0.02
        f = ok if t < 2 else far if t < 4 else edge if t < 6 else ok
        if (e := watch.update(t, f)) is not None:
            events.append((round(t, 2), e[0]))
    # out on the first far sample; 0.9 s is inside the limit but not within 0.8 of it: no return
    # until ok again at 6 s, then 3 s of it
    assert events == [(2.0, BEYOND)]
    assert watch.state == BEYOND and len(watch.switches) == 1     # 8 s: the clear spell is 2 s so far
    for i in range(400, 500):
        watch.update(i * 0.02, ok)
    assert watch.state == INSIDE and watch.switches[-1]["t_s"] == pytest.approx(9.0)
    assert watch.seconds[BEYOND] == pytest.approx(7.0, abs=0.03)
    assert watch.seconds[INSIDE] == pytest.approx(2.0 + (9.98 - 9.0), abs=0.03)
    assert np.isclose(sum(watch.seconds.values()), 9.98)

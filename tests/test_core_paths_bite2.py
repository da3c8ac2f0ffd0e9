"""Paths, round 5 of tools/mutation.py: cross-track against brute-force geometry on lines and
polylines that are neither axis-aligned nor through the origin, a vertical leg of a 3-D path,
and the float-for-one-point contract."""

from __future__ import annotations

import math

import numpy as np

from daif_mav.core import WaypointPath, line_path


def _signed_distance(p, a, b, clip: bool) -> float:
    """Distance from p to segment (or line) ab, positive left of travel (north-east frame)."""
    p, a, b = (np.asarray(v, dtype=float) for v in (p, a, b))
    d = (b - a) / np.linalg.norm(b - a)
    s = float(np.dot(p - a, d))
    if clip:
        s = min(max(s, 0.0), float(np.linalg.norm(b - a)))
    foot = a + s * d
    side = d[0] * (p - a)[1] - d[1] * (p - a)[0]
    return math.copysign(float(np.linalg.norm(p - foot)), side)


POINTS = np.array([[3.0, 2.0], [-1.5, 4.0], [7.0, -6.0], [2.5, 9.0], [0.4, 0.3]])


def test_cross_track_of_a_line_away_from_the_origin():
    a, direction = (5.0, -2.0), (0.6, 0.8)
    path = line_path(a, direction)
    b = (a[0] + direction[0], a[1] + direction[1])
    got = path.cross_track(POINTS)
    np.testing.assert_allclose(got, [_signed_distance(p, a, b, clip=False) for p in POINTS], rtol=1e-12)
    assert isinstance(path.cross_track(POINTS[0]), float)


def test_cross_track_of_a_polyline_with_diagonal_legs():
    pts = [(1.0, 1.0), (4.0, 5.0), (9.0, 2.0)]
    path = WaypointPath(pts)
    for p in POINTS:
        want = min((_signed_distance(p, pts[i], pts[i + 1], clip=True) for i in range(2)), key=abs)
        got = path.cross_track(p)
        assert isinstance(got, float)
        assert math.isclose(got, want, rel_tol=1e-12, abs_tol=1e-12), (p, got, want)
    np.testing.assert_allclose(path.cross_track(POINTS), [path.cross_track(p) for p in POINTS], rtol=1e-15)


def test_along_track_on_a_vertical_leg_and_for_one_point():
    # north 4 m, then straight down 3 m: the second leg has no horizontal direction
    path = WaypointPath([(0.0, 0.0, -5.0), (4.0, 0.0, -5.0), (4.0, 0.0, -2.0)], speed_mps=1.0)
    during_descent = path.along_track(np.array([[4.0, 1.0, -3.0], [3.0, 0.0, -4.0]]), 5.5)
    assert during_descent.shape == (2,)
    np.testing.assert_array_equal(during_descent, [0.0, 0.0])   # nothing ahead or behind horizontally
    alone = path.along_track(np.array([4.0, 1.0, -3.0]), 5.5)
    assert isinstance(alone, float) and alone == 0.0
    one = path.along_track(np.array([2.0, 1.0, -5.0]), 1.0)      # target at 1 m north: 1 m ahead
    assert isinstance(one, float) and one == 1.0


def test_state_at_many_times_is_the_state_at_each_time():
    line = line_path((2.0, -1.0), (3.0, 4.0), speed_mps=2.0, t0_s=1.5)
    polyline = WaypointPath([(0.0, 0.0), (4.0, 0.0), (4.0, 3.0)], speed_mps=1.0, t0_s=0.5)
    for path in (line, polyline):
        for times in ([0.0, 1.5, 4.0], [1.5, 2.0, 9.0], [1.6, 3.0, 7.25]):   # before, at and after t0
            t = np.array(times)
            got = path.state(t)
            assert got.shape == (3, 4)
            np.testing.assert_allclose(got, [path.state(float(ti)) for ti in t], rtol=1e-14, atol=1e-14)
    # at t0 exactly the target waits at the start: no velocity yet
    np.testing.assert_array_equal(line.state(np.array([1.5, 2.5]))[0], [2.0, -1.0, 0.0, 0.0])


def test_cross_track_of_a_climbing_line_is_horizontal():
    # 12 m down for every 5 m across: the horizontal direction of the leg is not a unit vector
    path = line_path((1.0, 2.0, -5.0), (3.0, 4.0, -12.0))
    pts = np.column_stack((POINTS, np.full(len(POINTS), -7.0)))
    want = [_signed_distance(p[:2], (1.0, 2.0), (4.0, 6.0), clip=False) for p in pts]
    np.testing.assert_allclose(path.cross_track(pts), want, rtol=1e-12)

"""Paths (daif_mav/core/paths.py): where the target is and how far off the path a point is,
against hand-computed geometry (tools/mutation.py's survivors)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from daif_mav.core import WaypointPath, line_path, paper_line

# a 4 m x 3 m "U": north 4, east 3, south 4; 11 m long
U = [(0.0, 0.0), (4.0, 0.0), (4.0, 3.0), (0.0, 3.0)]


def test_target_moves_along_each_segment_at_the_speed():
    path = WaypointPath(U, speed_mps=2.0, t0_s=1.0)
    assert path.length_m == 11.0 and path.n_axes == 2
    cases = {  # t: (position, velocity)
        0.0: ((0, 0), (0, 0)),       # before the start: waiting at the first point
        1.0: ((0, 0), (0, 0)),       # at the start instant
        2.0: ((2, 0), (2, 0)),       # 2 m along the first leg
        3.5: ((4, 1), (0, 2)),       # 5 m: 1 m along the second leg
        4.0: ((4, 2), (0, 2)),
        5.5: ((2, 3), (-2, 0)),      # 9 m: 2 m along the third leg
        6.5: ((0, 3), (0, 0)),       # 11 m: at the end, stopped
        99.0: ((0, 3), (0, 0)),
    }
    for t, (pos, vel) in cases.items():
        np.testing.assert_allclose(path.state(t), [*pos, *vel], atol=1e-12, err_msg=f"t={t}")
        np.testing.assert_array_equal(path(t), path.state(t))


def test_at_a_waypoint_the_target_already_heads_for_the_next():
    path = WaypointPath(U, speed_mps=1.0)
    np.testing.assert_allclose(path.state(4.0), [4, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(path.state(7.0), [4, 3, -1, 0], atol=1e-12)


def test_three_axis_path_keeps_the_third_axis():
    path = WaypointPath([(0, 0, -2), (3, 4, -2), (3, 4, -7)], speed_mps=5.0)
    assert path.n_axes == 3 and path.length_m == 10.0
    np.testing.assert_allclose(path.state(0.5), [1.5, 2.0, -2.0, 3.0, 4.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(path.state(1.5), [3.0, 4.0, -4.5, 0.0, 0.0, -5.0], atol=1e-12)


def test_an_extended_path_goes_on_along_its_last_leg():
    path = WaypointPath(U, speed_mps=1.0, extend=True)
    np.testing.assert_allclose(path.state(13.0), [-2, 3, -1, 0], atol=1e-12)
    np.testing.assert_allclose(WaypointPath(U[:3], extend=True).state(9.0), [4, 5, 0, 1], atol=1e-12)
    # before the end it is the same path as without extend
    plain = WaypointPath(U, speed_mps=1.0)
    for t in np.linspace(-1.0, 10.99, 49):
        np.testing.assert_allclose(path.state(t), plain.state(t), atol=1e-12)


def test_endless_line_is_the_two_point_path_up_to_its_end():
    """The straight-line fast path changes nothing but what happens past the last point."""
    a, b = (1.0, -2.0), (4.0, 2.0)   # 5 m
    line = WaypointPath([a, b], speed_mps=2.0, t0_s=0.5, extend=True)
    plain = WaypointPath([a, b], speed_mps=2.0, t0_s=0.5)
    for t in [0.0, 0.5, 0.50001, 1.0, 2.0, 2.999]:
        np.testing.assert_allclose(line.state(t), plain.state(t), atol=1e-12, err_msg=f"t={t}")
    np.testing.assert_allclose(line.state(5.5), [1 + 0.6 * 10, -2 + 0.8 * 10, 1.2, 1.6], atol=1e-12)
    np.testing.assert_allclose(plain.state(5.5), [4.0, 2.0, 0.0, 0.0], atol=1e-12)   # without extend it stops


def test_line_path_normalises_its_direction_and_starts_at_t0():
    for direction in ((0.0, 10.0), (0.0, 0.5)):
        line = line_path((1.0, 1.0), direction, speed_mps=3.0, t0_s=2.0)
        np.testing.assert_allclose(line.state(4.0), [1.0, 7.0, 0.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(line.state(1.0), [1.0, 1.0, 0.0, 0.0], atol=1e-12)
    line3 = line_path((0.0, 0.0, -5.0), (2.0, 0.0, 0.0), 1.5)
    np.testing.assert_allclose(line3.state(2.0), [3.0, 0.0, -5.0, 1.5, 0.0, 0.0], atol=1e-12)


def test_paper_line_is_the_papers_target():
    """Section V: target (sqrt(2)/2 t, sqrt(2)/2 t - 1) on -X + Y + 1 = 0."""
    r = math.sqrt(2) / 2
    for speed in (1.0, 2.5):
        path = paper_line(speed) if speed != 1.0 else paper_line()   # the paper's 1 m/s by default
        for t in (0.0, 0.7, 3.0, 40.0):
            np.testing.assert_allclose(path.state(t), [r * speed * t, r * speed * t - 1,
                                                       r * speed if t > 0 else 0, r * speed if t > 0 else 0],
                                       atol=1e-12)


def test_cross_track_on_the_paper_line_is_its_signed_distance():
    """D = (-X + Y + 1) / sqrt(2): positive on the left of travel (travel is +X+Y)."""
    path = paper_line()
    rng = np.random.default_rng(13)
    P = rng.uniform(-20, 20, (200, 2))
    want = (-P[:, 0] + P[:, 1] + 1) / math.sqrt(2)
    np.testing.assert_allclose(path.cross_track(P), want, atol=1e-12)
    assert path.cross_track([0.0, 0.0]) == pytest.approx(1 / math.sqrt(2), abs=1e-15)
    assert isinstance(path.cross_track([0.0, 0.0]), float)
    assert path.cross_track(P).shape == (200,)


def test_cross_track_on_a_polyline_is_the_distance_to_the_nearest_leg():
    path = WaypointPath(U)
    cases = {  # point: signed distance (travel N, then E, then S: the inside of the U is on the left)
        (2.0, 1.0): 1.0,             # inside, nearest the first leg
        (2.0, -0.5): -0.5,           # outside the first leg
        (3.5, 1.5): 0.5,             # inside, nearest the second leg
        (5.0, 1.5): -1.0,            # outside the second leg
        (1.0, 2.5): 0.5,             # inside, nearest the third leg
        (-3.0, -4.0): -5.0,          # behind the start: the distance to the first point
        (5.0, -1.0): -math.sqrt(2),  # beyond the outer corner: the distance to the corner
        (-1.0, 4.0): -math.sqrt(2),  # past the end: the distance to the last point
    }
    for p, want in cases.items():
        assert path.cross_track(p) == pytest.approx(want, abs=1e-12), p
    np.testing.assert_allclose(path.cross_track(list(cases)), list(cases.values()), atol=1e-12)


def test_cross_track_of_an_extended_path_does_not_clip_at_its_ends():
    two = [(0.0, 0.0), (2.0, 0.0)]
    plain, extended = WaypointPath(two), WaypointPath(two, extend=True)
    assert plain.cross_track((-3.0, 4.0)) == pytest.approx(5.0)
    assert extended.cross_track((-3.0, 4.0)) == pytest.approx(4.0)
    assert plain.cross_track((6.0, -3.0)) == pytest.approx(-5.0)
    assert extended.cross_track((6.0, -3.0)) == pytest.approx(-3.0)
    # a longer extended path: the first leg extends backwards, the last forwards, inner legs not
    path = WaypointPath(U, extend=True)
    assert path.cross_track((-3.0, 0.5)) == pytest.approx(0.5)      # behind the start
    assert path.cross_track((-5.0, 2.5)) == pytest.approx(0.5)      # past the end
    assert path.cross_track((5.0, 1.5)) == pytest.approx(-1.0)      # inner leg, beside it
    assert path.cross_track((4.5, 6.0)) == pytest.approx(-math.hypot(0.5, 3.0))  # not along inner legs


def test_cross_track_on_unit_legs():
    path = WaypointPath([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)])
    assert path.cross_track((0.5, 0.2)) == pytest.approx(0.2)
    assert path.cross_track((1.3, 0.5)) == pytest.approx(-0.3)


def test_cross_track_is_horizontal():
    path = WaypointPath([(0, 0, 0), (10, 0, 0)])
    assert path.cross_track((5.0, 2.0, -30.0)) == pytest.approx(2.0)
    # a leg straight down has no horizontal extent: it is skipped, the others still count
    updown = WaypointPath([(0, 0, 0), (0, 0, -5), (4, 0, -5)])
    assert updown.cross_track((2.0, -1.0, 0.0)) == pytest.approx(-1.0)
    vertical = WaypointPath([(1, 1, 0), (1, 1, -5)])
    assert vertical.cross_track((3.0, 4.0, -1.0)) == 0.0
    assert vertical.along_track((3.0, 4.0, -1.0), 0.5) == 0.0


def test_along_track_is_the_signed_distance_ahead_of_the_target():
    path = WaypointPath(U, speed_mps=1.0)
    assert path.along_track((3.0, 0.0), 2.0) == pytest.approx(1.0)     # target at (2, 0)
    assert path.along_track((0.5, 5.0), 2.0) == pytest.approx(-1.5)    # lateral offset ignored
    assert path.along_track((4.0, 1.0), 6.0) == pytest.approx(-1.0)    # target at (4, 2), heading E
    assert path.along_track((2.0, 3.0), 10.0) == pytest.approx(-1.0)   # target at (1, 3), heading S
    # before the start and after the end the first and last legs' directions hold
    assert path.along_track((1.0, 0.0), -5.0) == pytest.approx(1.0)
    assert path.along_track((-1.0, 3.0), 20.0) == pytest.approx(1.0)
    assert isinstance(path.along_track((1.0, 0.0), 1.0), float)
    # the leg is the one the target is on at time t, at its speed from its start time
    fast = WaypointPath(U, speed_mps=2.0, t0_s=1.0)
    assert fast.along_track((4.0, 2.0), 3.5) == pytest.approx(1.0)     # target at (4, 1), heading E
    assert fast.along_track((2.0, 3.0), 5.0) == pytest.approx(1.0)     # target at (3, 3), heading S
    # the leg is the target's: on a first leg shorter than 1 m, the first leg's direction
    short = WaypointPath([(0.0, 0.0), (0.5, 0.0), (0.5, 2.0)], speed_mps=1.0)
    assert short.along_track((0.3, 0.0), 0.1) == pytest.approx(0.2)
    assert short.along_track((0.5, 1.0), 1.0) == pytest.approx(0.5)
    # on a climbing leg it is the horizontal distance along the leg's horizontal direction
    climb = WaypointPath([(0.0, 0.0, 0.0), (3.0, 0.0, -4.0)], speed_mps=1.0)   # 0.6 m north per m
    assert climb.along_track((3.0, 2.0, 0.0), 0.0) == pytest.approx(3.0)
    line = paper_line(2.0)
    target = line.state(3.0)[:2]
    d = np.array([1.0, 1.0]) / math.sqrt(2)
    assert line.along_track(target + 0.7 * d + 3.0 * np.array([-d[1], d[0]]), 3.0) == pytest.approx(0.7)


def test_waypoint_file(tmp_path):
    f = tmp_path / "wp.txt"
    f.write_text("# a comment line\n0,0\n\n  4 ; 0   # trailing comment # with a second #\n4,3\n")
    path = WaypointPath.from_file(f, speed_mps=2.0)
    np.testing.assert_array_equal(path.points, [[0, 0], [4, 0], [4, 3]])
    assert path.speed_mps == 2.0
    f3 = tmp_path / "wp3.txt"
    f3.write_text("0,0,-1\n1,0,-1\n")
    assert WaypointPath.from_file(str(f3)).n_axes == 3


def test_bad_waypoint_files_say_where(tmp_path):
    f = tmp_path / "bad.txt"
    f.write_text("0,0\n# fine\n1,x\n")
    with pytest.raises(ValueError, match=f"^{re.escape(f'{f}:3: expected ' + chr(39) + 'north,east[,down]' + chr(39) + ' numbers, got ' + repr('1,x'))}$"):
        WaypointPath.from_file(f)
    f.write_text("0,0\n1,1,1\n")
    with pytest.raises(ValueError, match=f"^{re.escape(f'{f}: every point must have the same number of coordinates')}$"):
        WaypointPath.from_file(f)


@pytest.mark.parametrize("args, kwargs, message", [
    (([0.0, 1.0, 2.0],), {}, "points must be a list of finite 2-D or 3-D points, got shape (3,)"),
    (([[0, 0, 0, 0], [1, 1, 1, 1]],), {}, "points must be a list of finite 2-D or 3-D points, got shape (2, 4)"),
    (([[0, 0], [1, np.nan]],), {}, "points: waypoint 2 of 2 is not finite: (1, nan)"),
    (([[0, 0]],), {}, "a path needs at least two points"),
    ((U,), dict(speed_mps=0.0), "speed must be positive, got 0.0"),
    ((U,), dict(speed_mps=-1.0), "speed must be positive, got -1.0"),
    ((U,), dict(speed_mps=float("inf")), "speed must be positive, got inf"),
    (([[0, 0], [1, 1], [1, 1]],), {}, "consecutive path points must differ"),
])
def test_bad_paths_say_what_is_wrong(args, kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        WaypointPath(*args, **kwargs)


@pytest.mark.parametrize("start, direction", [((0.0, 0.0), (0.0, 0.0)), ((0.0, 0.0), (1.0, 0.0, 0.0))])
def test_bad_lines_say_what_is_wrong(start, direction):
    with pytest.raises(ValueError, match="^direction must be a non-zero vector of the same size as start$"):
        line_path(start, direction)

"""The emulated vehicle's compiled loops (sim/emulator/loops.py): numpy's arithmetic operation for
operation (checked against the loops written out with numpy), and one source over the fleet axis
(a fleet's rows fly as the same aircraft alone)."""

import math

import numpy as np
import pytest

from daif_mav.sim.emulator import loops
from daif_mav.sim.emulator.vehicle import Target, Vehicle, VehicleBatch, VehicleParams

DT = 0.004


def _bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=float).tobytes()


def _rows(rng, n):
    R = np.zeros((n, loops.WIDTH))
    R[:, loops.KP:loops.KP + 3] = rng.choice([0.0, 1.0, 1.7], (n, 3))
    for name in ("P_REF", "V_FF", "A_FF"):
        o = getattr(loops, name)
        R[:, o:o + 3] = rng.normal(0, 4, (n, 3)) * rng.integers(0, 2, (n, 3))
    R[:, loops.CLOSED:loops.CLOSED + 3] = rng.integers(0, 2, (n, 3))
    R[:, loops.UP], R[:, loops.DOWN] = rng.uniform(0, 3, n), rng.uniform(0, 2, n)
    R[:, loops.YAW_T], R[:, loops.HAS_YAW] = rng.uniform(-4, 4, n), rng.integers(0, 2, n)
    R[:, loops.RATE_T] = rng.normal(0, 2, n)
    R[:, loops.LAG], R[:, loops.VMAX_XY] = rng.uniform(0.1, 0.5, n), rng.uniform(1, 12, n)
    R[:, loops.AMAX], R[:, loops.YAW_RATE_MAX] = rng.uniform(1, 6, n), rng.uniform(0.5, 2, n)
    return R


def _numpy_loops(R, x, armed, on_ground, yaw, dt, velocity_input):
    """The loops of the vehicle module's docstring, written out with numpy."""
    col = lambda name, w=1: R[:, getattr(loops, name):getattr(loops, name) + w]  # noqa: E731
    v_ref = col("V_FF", 3) + col("KP", 3) * (col("P_REF", 3) - x[:, :3])
    h = np.hypot(v_ref[:, 0], v_ref[:, 1])
    over = h > col("VMAX_XY")[:, 0]
    v_ref[over, :2] *= (col("VMAX_XY")[over, 0] / h[over])[:, None]
    v_ref[:, 2] = np.minimum(np.maximum(v_ref[:, 2], -col("UP")[:, 0]), col("DOWN")[:, 0])
    a = (v_ref - x[:, 3:]) / col("LAG") * col("CLOSED", 3) + col("A_FF", 3)
    amax = col("AMAX")[:, 0]
    h = np.hypot(a[:, 0], a[:, 1])
    over = h > amax
    a[over, :2] *= (amax[over] / h[over])[:, None]
    a[:, 2] = np.minimum(np.maximum(a[:, 2], -amax), amax)
    falling = ~(armed | on_ground)
    resting = on_ground & ~(armed & (a[:, 2] < 0.0))
    a[falling] = (0.0, 0.0, loops.GRAVITY_M_S2)
    a[resting] = 0.0
    x[resting, 3:] = 0.0
    if velocity_input:
        u = np.where((col("CLOSED", 3) > 0) & armed[:, None], v_ref, x[:, 3:] + a * col("LAG"))
        u[resting] = 0.0
    else:
        u = a
    wrap = lambda y: np.mod(y + math.pi, 2 * math.pi) - math.pi  # noqa: E731
    want = np.where(col("HAS_YAW")[:, 0] != 0, wrap(col("YAW_T")[:, 0] - yaw) / max(dt, 1e-9), col("RATE_T")[:, 0])
    rate = np.minimum(np.maximum(want, -col("YAW_RATE_MAX")[:, 0]), col("YAW_RATE_MAX")[:, 0])
    rate[resting] = 0.0
    yaw = wrap(yaw + rate * dt) if np.count_nonzero(rate) else yaw
    return v_ref, a, u, falling, resting, x, yaw, rate


@pytest.mark.parametrize("velocity_input", [False, True])
def test_the_compiled_loops_are_numpys_term_by_term(velocity_input):
    rng = np.random.default_rng(7)
    n = 64
    for _ in range(20):
        R = _rows(rng, n)
        x = rng.normal(0, 5, (n, 6))
        x[0, 3], x[1, 4] = -0.0, 0.0
        armed, on_ground = rng.integers(0, 2, n).astype(bool), rng.integers(0, 2, n).astype(bool)
        yaw = rng.uniform(-math.pi, math.pi, n)
        want = _numpy_loops(R, x.copy(), armed, on_ground.copy(), yaw.copy(), DT, velocity_input)
        got_x, got_ground, got_yaw, got_rate = x.copy(), on_ground.copy(), yaw.copy(), np.zeros(n)
        v_ref, a, u, falling = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, dtype=bool)
        n_falling = loops.loops(R, got_x, armed, got_ground, got_yaw, got_rate, DT, velocity_input,
                                v_ref, a, u, falling)
        for g, w in zip((v_ref, a, u, falling, got_ground, got_x, got_yaw, got_rate), want):
            assert _bits(g) == _bits(w)
        assert n_falling == np.count_nonzero(want[3])


def test_the_attitude_is_the_tilt_of_the_commanded_acceleration():
    yaw, accel = np.array([0.0, math.pi / 2, 1.0]), np.array([[2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    roll, pitch = np.empty(3), np.empty(3)
    loops.attitude(yaw, accel, roll, pitch)
    g = loops.GRAVITY_M_S2
    np.testing.assert_allclose(pitch, [-math.atan2(2.0, g), 0.0, 0.0], atol=1e-15)   # nose down to go north
    np.testing.assert_allclose(roll, [0.0, -math.atan2(2.0, g), 0.0], atol=1e-15)    # facing east: north is left


@pytest.mark.parametrize("plant", ["double-integrator", "paper-uav", "velocity-loop"])
def test_a_fleet_flies_row_for_row_as_single_vehicles(plant):
    """Each row of a VehicleBatch gets the bits of the same aircraft flown alone (position,
    velocity, acceleration, yaw, attitude), whatever the other rows do."""
    P, seeds = VehicleParams.px4(), [1, 2, 3, 4]
    batch = VehicleBatch([P] * 4, plant, process_noise=1e-3, seeds=seeds)
    alone = [Vehicle(P, plant, process_noise=1e-3, seed=s) for s in seeds]
    for fleet in (batch.vehicles, alone):
        fleet[0].target = Target(pos=np.array([3.0, -2.0, -4.0]), yaw=2.5)       # flies to a point
        fleet[1].target = Target(vel=np.array([1.0, 0.5, -1.0]), yaw_rate=0.7)   # climbs, turning
        fleet[2].target = Target(acc=np.array([0.3, np.nan, np.nan]),            # open loop on x
                                 pos=np.array([np.nan, 1.0, -3.0]))
        fleet[3].plant.states[fleet[3].i, 2] = -3.0                              # in the air, disarmed
        fleet[3].on_ground = False
    armed = [True, True, True, False]
    for k in range(1, 751):
        batch.step(k * DT, armed)
        for v, a in zip(alone, armed):
            v.step(k * DT, a)
        if k % 25 == 0:
            for row, v in zip(batch.vehicles, alone):
                assert row.attitude() == v.attitude()
    for row, v in zip(batch.vehicles, alone):
        assert _bits(row.position) == _bits(v.position) and _bits(row.velocity) == _bits(v.velocity)
        assert _bits(row.accel_cmd) == _bits(v.accel_cmd) and row.yaw == v.yaw and row.yaw_rate == v.yaw_rate
    v0, v1, v3 = batch.vehicles[0], batch.vehicles[1], batch.vehicles[3]
    assert np.linalg.norm(v0.position - [3.0, -2.0, -4.0]) < 0.25 and abs(v0.yaw - 2.5) < 1e-6
    assert v1.position[2] < -2.0 and v1.yaw_rate == pytest.approx(0.7)
    assert v3.on_ground and v3.touchdown_t is not None   # fell and landed

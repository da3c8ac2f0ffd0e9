"""The emulated vehicle's loops without sockets: limits, position shaping, ground, falling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daif_mav.sim.emulator.vehicle import Target, Vehicle, VehicleParams

DT = 0.004


def airborne(params: VehicleParams, plant: str = "double-integrator") -> Vehicle:
    v = Vehicle(params, plant)
    v.plant.state[2] = -10.0
    v.on_ground = False
    v.hold_here()
    return v


def fly(v: Vehicle, seconds: float, armed: bool = True, target_fn=None):
    n = int(round(seconds / DT))
    t0 = v.t
    for k in range(1, n + 1):
        t = t0 + k * DT
        if target_fn is not None:
            v.target = target_fn(t)
        v.step(t, armed)
    return v


@pytest.mark.parametrize("plant", ["double-integrator", "paper-uav", "velocity-loop"])
def test_speed_limit_and_first_order_velocity(plant):
    p = VehicleParams.px4()
    v = airborne(p, plant)
    v.target = Target(vel=np.array([100.0, 0.0, 0.0]))
    accels = []
    for k in range(1, 1001):
        v.step(k * DT, True)
        accels.append(np.linalg.norm(v.accel_cmd[:2]))
    assert v.velocity[0] == pytest.approx(p.max_speed_xy_m_s, rel=0.01)
    if plant != "velocity-loop":  # that plant has no acceleration limit (documented)
        assert max(accels) <= p.max_accel_m_s2 + 1e-9


def test_position_only_trails_a_moving_target_by_gain_and_feedforward_removes_it():
    """ArduPilot notes: position-only setpoints of a 1 m/s target trail by ~1 m (1 s^-1 gain);
    position + velocity setpoints remove the lag."""
    p = VehicleParams.ardupilot()
    for with_ff, lag_m in ((False, 1.0), (True, 0.0)):
        v = airborne(p)

        def moving(t):
            vel = np.array([1.0, np.nan, np.nan]) if with_ff else np.full(3, np.nan)
            return Target(pos=np.array([t, 0.0, -10.0]), vel=vel)

        fly(v, 15.0, target_fn=moving)
        assert v.t - v.position[0] == pytest.approx(lag_m, abs=0.02)
        assert v.velocity[0] == pytest.approx(1.0, abs=0.01)


def test_ground_contact_and_takeoff_only_when_asked():
    v = Vehicle(VehicleParams.px4())
    v.target = Target(vel=np.array([2.0, 0.0, 0.0]))  # horizontal only: stays on the ground
    fly(v, 1.0)
    assert v.on_ground and np.all(v.position == 0.0)
    v.target = Target(vel=np.array([1.0, 0.0, -1.0]))  # climb: lifts off and moves
    fly(v, 2.0)
    assert not v.on_ground and v.position[2] < -1.0 and v.position[0] > 1.0


def test_disarmed_in_the_air_falls_and_lands():
    v = airborne(VehicleParams.px4())
    fly(v, 0.5, armed=False)
    assert v.velocity[2] == pytest.approx(9.80665 * 0.5, rel=0.02)
    fly(v, 2.0, armed=False)
    assert v.on_ground and v.position[2] == 0.0 and v.touchdown_t is not None


def test_yaw_slews_at_rate_limit_and_body_rotation():
    p = VehicleParams.px4()
    v = airborne(p)
    v.target = Target.hold_at(v.position.copy(), yaw=math.pi / 2)
    fly(v, 0.5)
    assert v.yaw == pytest.approx(p.max_yaw_rate_rad_s * 0.5, abs=0.01)
    fly(v, 1.0)
    assert v.yaw == pytest.approx(math.pi / 2, abs=1e-6)
    n, e = v.body_to_ned(1.0, 0.0)
    assert n == pytest.approx(0.0, abs=1e-9) and e == pytest.approx(1.0)


def test_params_validation():
    with pytest.raises(ValueError, match="vel_lag_s"):
        Vehicle(VehicleParams(vel_lag_s=0.0))
    with pytest.raises(ValueError, match="plant"):
        Vehicle(VehicleParams(), "rocket")


def test_a_fleet_flies_an_airframe_in_wind_row_for_row_as_single_vehicles():
    """One VehicleBatch on a preset (its batch axis the fleet's): each row's bits are those of
    the same aircraft flown alone, whatever the others do (resting, climbing, falling)."""
    from daif_mav.sim.emulator.vehicle import VehicleBatch
    from daif_mav.sim.wind import Gust, Turbulence, Wind, wind_from

    wind = Wind(wind_from(3.0, 90.0), gusts=(Gust(0.5, 1.0, wind_from(4.0, 180.0)),),
                turbulence=Turbulence("light"))
    P, seeds = VehicleParams.px4(), [3, 4, 5]
    batch = VehicleBatch([P] * 3, seeds=seeds, airframe="racer", wind=wind)
    alone = [Vehicle(P, seed=s, airframe="racer", wind=wind) for s in seeds]
    for fleet in (batch.vehicles, alone):
        fleet[1].target = Target(vel=np.array([1.0, 0.0, -1.0]))   # climbs away
        fleet[2].plant.states[fleet[2].i, 2] = -5.0                  # in the air, disarmed
        fleet[2].on_ground = False
    armed = [True, True, False]
    for k in range(1, 501):
        t = k * DT
        batch.step(t, armed)
        for v, a in zip(alone, armed):
            v.step(t, a)
    for row, v in zip(batch.vehicles, alone):
        np.testing.assert_array_equal(row.position, v.position)
        np.testing.assert_array_equal(row.velocity, v.velocity)
        np.testing.assert_array_equal(row.accel_cmd, v.accel_cmd)
    assert batch.vehicles[0].on_ground and batch.vehicles[0].position[1] == 0.0  # rested, wind or not
    assert batch.vehicles[1].position[2] < -0.5 and not batch.vehicles[1].on_ground
    assert batch.vehicles[2].on_ground  # fell and landed
    assert batch.plant_kind == "airframe" and batch.vehicles[1].airframe.name == "racer"
    with pytest.raises(ValueError, match="choose an airframe"):
        VehicleBatch([P] * 2, wind=wind)

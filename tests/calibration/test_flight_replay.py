"""daif_mav.calibration.replay: a flight's tlog read back on the autopilot's clock and its setpoints
replayed into a preset. The flight here is flown by the preset itself (a delayed proportional
loop through a 150 ms link, a 6 m/s side step), so replaying it into the same preset must give
the same track, and into another preset a different one."""


import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from daif_mav.calibration import replay as flight_replay
from daif_mav.link.tlog import TlogWriter
from daif_mav.sim.airframes import AIRFRAMES, H_MAX_S, AirframePlant, trim
from daif_mav.sim.wind import Wind, WindStep, wind_from


LATENCY_S, WALL0_S, T_WIND_S = 0.15, 1.7e9, 10.01
TANGENT = np.array([1.0, 1.0]) / np.sqrt(2.0)
NORMAL = np.array([-TANGENT[1], TANGENT[0]])


def fly(path, af):
    """16 s along the 45 deg line at 1 m/s: each 50 Hz sample reaches the companion after the
    downlink, its setpoint (1 m/s along, -1.5 x the sample's cross-track across) the autopilot
    after the uplink. The tlog stamps what the companion saw: receipt and send times."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    plant = AirframePlant(af, n_axes=2, wind=Wind(steps=(WindStep(T_WIND_S, wind_from(6.0, 135.0)),)))
    trim(plant, TANGENT)
    plant.command(TANGENT, 0.0)
    per_sample = int(round(0.02 / H_MAX_S))
    with TlogWriter(path) as log:
        for k in range(int(16.0 / 0.02)):
            t = k * 0.02
            p, v = np.reshape(plant.position, -1), np.reshape(plant.velocity, -1)
            wall = WALL0_S + t + LATENCY_S
            log.write(mav.local_position_ned_encode(int(round(t * 1000)), p[0], p[1], -5.0, v[0], v[1], 0.0).pack(mav),
                      int(wall * 1e6))
            u = TANGENT - 1.5 * float(p @ NORMAL) * NORMAL
            plant.command(u, t + 2 * LATENCY_S)
            log.write(mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DC7, 0, 0, 0, u[0], u[1], 0.0,
                                                                0, 0, 0, 0, 0).pack(mav), int(wall * 1e6) + 1)
            for _ in range(per_sample):
                plant.step(H_MAX_S)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "flight.tlog"
    fly(path, AIRFRAMES["arducopter"])
    return flight_replay.read_flight(str(path), LATENCY_S)


def test_the_autopilots_clock_and_the_onset(flight):
    assert flight["normal"] @ NORMAL == pytest.approx(1.0, abs=1e-3)
    # the first setpoint was sent on the first sample's receipt: it reached the autopilot 2 x 150 ms on
    assert flight["t_cmd_s"][0] == pytest.approx(2 * LATENCY_S, abs=1e-4)
    i_on, i_seen = flight_replay.wind_onset(flight)
    # the onset walked back to the calm: within a sample of the step (10.01 s, between samples)
    assert T_WIND_S - 0.02 <= flight["t_s"][i_on] <= T_WIND_S + 0.02 and i_seen == i_on + 1


def test_replay_into_the_preset_that_flew_gives_its_track(flight):
    t, real, sim = flight_replay.replay(flight, AIRFRAMES["arducopter"], 6.0, 135.0)
    assert t[0] == pytest.approx(0.0, abs=1e-9) and t[-1] > 2.9
    assert np.max(np.abs(real)) > 0.3                    # the step pushed it
    assert np.sqrt(np.mean((real - sim) ** 2)) < 0.01    # the same track, to the float32 frames


def test_replay_into_another_loop_differs(flight):
    af = AIRFRAMES["arducopter"]
    # its loop's output limited to the shaper's acceleration (a 14 deg lean angle)
    capped = af.with_params(ANGLE_MAX=100.0 * np.degrees(np.arctan(af.loops.horizontal.accel_max_m_s2 / 9.80665)))
    _, real, sim = flight_replay.replay(flight, capped, 6.0, 135.0)
    assert np.sqrt(np.mean((real - sim) ** 2)) > 0.05


def test_a_flight_without_a_path_or_a_gust_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        flight_replay.read_flight(str(tmp_path / "none.tlog"))
    calm = tmp_path / "calm.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(calm) as log:
        for k in range(300):
            log.write(mav.local_position_ned_encode(20 * k, 0, 0, -5, 0, 0, 0).pack(mav), int((WALL0_S + 0.02 * k) * 1e6))
            log.write(mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DC7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),
                      int((WALL0_S + 0.02 * k) * 1e6) + 1)
    with pytest.raises(ValueError, match="no path flown"):
        flight_replay.read_flight(str(calm))

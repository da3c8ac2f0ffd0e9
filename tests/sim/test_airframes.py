"""Airframe presets and wind: documented step-response features, limits, drag in wind, Dryden
statistics, batch independence, the emulator flying a preset over MAVLink, bad names."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from daif_mav.cli import main as cli_main
from daif_mav.sim.airframes import AIRFRAMES, GRAVITY_M_S2, AirframePlant, airframe, trim
from daif_mav.sim.closed_loop import airframe_scenario, simulate_batch
from daif_mav.sim.wind import Gust, Turbulence, Wind, WindField, WindStep, wind_from

from tests.emulator import test_autopilot as ea
from tests.emulator_fixture import lockstep_test


@pytest.mark.parametrize("name", list(AIRFRAMES))
def test_documented_dead_time_and_time_constant_are_the_step_response(name):
    af = AIRFRAMES[name]
    t, v = af.step_response(1.0, 0, duration_s=6.0)
    assert np.all(v[t < af.dead_time_s - 1e-9] == 0.0)   # nothing before the dead time
    t63 = t[np.argmax(v >= 1 - math.exp(-1))]
    assert t63 - af.dead_time_s == pytest.approx(af.dominant_time_constant_s(), abs=0.005)
    # unequal axes: the vertical loop's step is not the horizontal one's, in its time constant or
    # in its overshoot (real ArduCopter SITL: 0.50 / 0.59 s, 0.25 / 8.65 %)
    h, z = af.figures(), af.figures("vertical")
    assert abs(z["tau63_s"] / h["tau63_s"] - 1) > 0.03 or abs(z["overshoot_pct"] - h["overshoot_pct"]) > 3.0


def test_overshoot_where_documented():
    assert AIRFRAMES["racer"].figures()["overshoot_pct"] > 8.0
    assert AIRFRAMES["arducopter"].figures()["overshoot_pct"] < 3.0     # SITL: 0.3 %
    assert AIRFRAMES["heavy-lift"].figures()["tau63_s"] > 1.0   # the sluggish one


@pytest.mark.parametrize("name", ["arducopter", "racer", "heavy-lift"])
def test_acceleration_jerk_and_tilt_rate_limits_hold_on_a_large_step(name):
    af = AIRFRAMES[name]
    pl = AirframePlant(af, 3)
    pl.command([8.0, -6.0, -2.0], 0.0)
    tilt, a_s, thrust = [], [], []
    for _ in range(1000):
        pl.step(pl.h)
        tilt.append(pl.tilt[0].copy())
        a_s.append(pl.a_s[0].copy())
        thrust.append(pl.thrust[0].copy())
    tilt, a_s, thrust = map(np.array, (tilt, a_s, thrust))
    # the loop's output within the lean angle's limit, the shaper (ArduCopter's) within its own
    amax = af.loop_accel_m_s2
    assert amax == pytest.approx(GRAVITY_M_S2 * math.tan(af.max_tilt_rad))
    assert np.max(np.hypot(thrust[:, 0], thrust[:, 1])) <= amax * (1 + 1e-9)
    assert np.max(np.abs(thrust[:, 2])) <= af.loops.vertical.accel_max_m_s2 * (1 + 1e-9)
    h = af.loops.horizontal
    if h.shaped:
        assert np.max(np.hypot(a_s[:, 0], a_s[:, 1])) <= h.accel_max_m_s2 * (1 + 1e-9)
        assert np.max(np.abs(np.diff(a_s[:, :2], axis=0))) / pl.h <= h.jerk_max_m_s3 * (1 + 1e-9)
        assert np.max(np.hypot(a_s[:, 0], a_s[:, 1])) > 0.9 * h.accel_max_m_s2
    else:   # PX4 OFFBOARD: the setpoint reaches the loop unshaped
        assert np.all(a_s == 0.0)
    assert np.max(np.abs(np.diff(tilt, axis=0))) / pl.h <= af.max_tilt_rate_rad_s * (1 + 1e-9)
    # the limits bite: the large step reaches them
    assert np.max(np.hypot(thrust[:, 0], thrust[:, 1])) > 0.9 * amax


def test_arducopter_holds_a_wind_whose_drag_is_beyond_its_shapers_limit():
    """ArduCopter limits its setpoint shaper to WPNAV_ACCEL (2.5 m/s^2) but its loop's output only
    to the lean angle: hovering in a 9 m/s wind (drag ~3.4 m/s^2) it stops where it was (its
    position target); with a lean angle whose acceleration is the shaper's limit it is blown away."""
    af = AIRFRAMES["arducopter"]
    b, shaper = af.body, af.loops.horizontal.accel_max_m_s2
    assert shaper < b.drag_lin_1_s * 9.0 + b.drag_quad_1_m * 81.0 < af.loop_accel_m_s2
    capped = af.with_params(ANGLE_MAX=100.0 * math.degrees(math.atan(shaper / GRAVITY_M_S2)))
    assert capped.loop_accel_m_s2 == pytest.approx(shaper)
    drift = {}
    for name, a in (("loop", af), ("capped", capped)):
        pl = AirframePlant(a, 2, wind=Wind(steps=(WindStep(0.5, wind_from(9.0, 90.0)),)))
        pl.command([0.0, 0.0], 0.0)
        for _ in range(int(12.0 / pl.h)):
            pl.step(pl.h)
        drift[name] = (abs(float(pl.position[1])), abs(float(pl.velocity[1])))
    assert drift["loop"][0] < 0.05 and drift["loop"][1] < 0.05    # stopped, back on its target
    assert drift["capped"][0] > 5.0 and drift["capped"][1] > 0.5    # still being blown west


def test_wind_acts_through_drag_held_within_authority_terminal_velocity_beyond():
    af = AIRFRAMES["heavy-lift"]
    lin, quad = af.body.drag_lin_1_s, af.body.drag_quad_1_m
    amax = af.loop_accel_m_s2
    # within authority: the integral holds the vehicle still in a 4 m/s wind
    pl = AirframePlant(af, 2, wind=Wind(steady=wind_from(4.0, 180.0)))   # from the south: blows north
    for _ in range(int(40 / pl.h)):
        pl.step(pl.h)
    assert abs(pl.velocity[0]) < 0.01
    # beyond it: it drifts downwind at the ground speed where drag equals the acceleration limit
    w = 14.0
    s = (-lin + math.sqrt(lin * lin + 4 * quad * amax)) / (2 * quad)   # (lin + quad s) s = amax
    pl = AirframePlant(af, 2, wind=Wind(steady=wind_from(w, 180.0)))
    for _ in range(int(60 / pl.h)):
        pl.step(pl.h)
    assert pl.velocity[0] == pytest.approx(w - s, rel=0.01)
    assert abs(pl.velocity[1]) < 1e-9


def test_trim_is_steady_flight_in_wind():
    af = AIRFRAMES["px4-sih"]
    pl = AirframePlant(af, 2, wind=Wind(steady=(2.0, -1.0, 0.0)))
    trim(pl, [1.0, 0.5])
    for _ in range(500):
        pl.step(pl.h)
    np.testing.assert_allclose(pl.velocity, [1.0, 0.5], atol=1e-9)


def test_steps_and_one_minus_cosine_gusts():
    w = Wind(steady=(1.0, 0.0, 0.0), steps=(WindStep(2.0, (0.0, 3.0, 0.0)),),
             gusts=(Gust(4.0, 2.0, (0.0, 0.0, -2.0)),))
    f = WindField(w, 0.01)
    np.testing.assert_allclose(f.at(1.0)[0], [1, 0, 0])
    np.testing.assert_allclose(f.at(2.5)[0], [1, 3, 0])
    np.testing.assert_allclose(f.at(5.0)[0], [1, 3, -2])      # the peak, mid-gust
    np.testing.assert_allclose(f.at(4.5)[0], [1, 3, -1], atol=1e-12)
    np.testing.assert_allclose(f.at(6.5)[0], [1, 3, 0])
    assert w.event_window() == (2.0, math.inf)
    assert wind_from(6.0, 135.0) == pytest.approx((6 / math.sqrt(2), -6 / math.sqrt(2), 0.0))


def test_dryden_turbulence_variance_and_correlation_seeded():
    tb = Turbulence("moderate", altitude_m=10.0, advection_m_s=10.0)
    sig, _ = tb.scales()
    T = tb.time_constants_s()
    h, n, B = 0.05, 6000, 64
    f = WindField(Wind(steady=wind_from(5.0, 270.0), turbulence=tb), h, batch=B, seeds=range(B))
    x = np.array([f.advance() for _ in range(n)]) - np.array(wind_from(5.0, 270.0))   # (n, B, 3)
    # the mean wind blows east: longitudinal is east, lateral north
    u, v, w = x[:, :, 1], x[:, :, 0], x[:, :, 2]
    for series, s, Tc, rho in ((u, sig[0], T[0], math.exp(-1)), (v, sig[1], T[1], 0.5 * math.exp(-1)),
                               (w, sig[2], T[2], 0.5 * math.exp(-1))):
        assert np.mean(series ** 2) == pytest.approx(s * s, rel=0.12)
        lag = int(round(Tc / h))
        r = np.mean(series[lag:] * series[:-lag]) / np.mean(series ** 2)
        assert r == pytest.approx(rho, abs=0.06)
    g = WindField(Wind(turbulence=tb), h, batch=2, seeds=[0, 1])
    g2 = WindField(Wind(turbulence=tb), h, batch=1, seeds=[1])
    a, b = g.advance(), g2.advance()
    assert np.array_equal(a[1], b[0]) and not np.array_equal(a[0], a[1])


def test_airframe_runs_do_not_depend_on_their_batch():
    side = Wind(steps=(WindStep(3.0, wind_from(6.0, 135.0)),), turbulence=Turbulence("light"))
    scs = [airframe_scenario("daif+", "racer", d, wind=w, seed=s, duration_s=6.0, settle_s=1.0)
           for d, w, s in ((0.2, Wind(), 0), (0.6, side, 1), (1.0, side, 2))]
    together = simulate_batch(scs)
    alone = [simulate_batch([sc])[0] for sc in scs]
    assert together == alone
    assert together[1]["disturbance_peak_m"] > together[0]["rms_cross_track_m"]
    assert together[0]["plant"] == "racer" and not any(m["diverged"] for m in together)


@pytest.mark.timeout(60)
@lockstep_test
async def test_emulator_flies_the_preset_over_mavlink():
    """A velocity step over real MAVLink on loopback: the racer overshoots as documented."""
    async with ea.running(autopilot="px4", airframe="racer", speedup=4) as (emu, cli):
        assert emu.vehicle.params.dead_time_s == AIRFRAMES["racer"].dead_time_s
        assert await ea.command(cli, 400, 1) == 0
        async with ea.streaming(cli, emu, 0x0DC7, vz=-2.0):
            assert await ea.command(cli, 176, 1, 6, 0) == 0
            await ea.until(emu, lambda t: t.position[2] < -3.0, 15)
        rec = []

        def record(e):
            rec.append(e.truth().velocity[0])
            return False

        recorder = asyncio.ensure_future(emu.wait_for(record, timeout_s=None))
        t0 = emu.now()
        async with ea.streaming(cli, emu, 0x0DC7, vx=1.0):
            await ea.until(emu, lambda t: t.t_s > t0 + 2.0)
        recorder.cancel()
        v = np.array(rec)
        assert v.max() > 1.06 and v[-1] == pytest.approx(1.0, abs=0.03)


@pytest.mark.parametrize("argv, message", [
    (["sim", "--airframe", "nope"], "--airframe must be one of arducopter"),
    (["demo", "--airframe", "nope"], "--airframe must be one of arducopter"),
    (["sim", "--airframe", "racer", "--turbulence", "wild"], "--turbulence must be one of light"),
    (["sim", "--gust", "6,135,3,2"], "wind options need --airframe"),
    (["sweep", "--airframes", "nope", "--out", "x"], "unknown airframe 'nope'; choose from arducopter"),
    (["sweep", "--airframes", "racer", "--winds", "hurricane", "--out", "x"], "unknown wind 'hurricane'"),
])
def test_bad_names_are_one_line_errors(argv, message, capsys):
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_airframe_by_name():
    assert airframe("racer") is AIRFRAMES["racer"]
    with pytest.raises(ValueError, match="choose one of arducopter"):
        airframe("nope")


def test_sim_cli_builds_the_airframe_and_its_wind():
    import argparse
    from daif_mav.sim.emulator import cli as emu_cli
    parser = argparse.ArgumentParser()
    emu_cli.register(parser.add_subparsers())
    args = parser.parse_args(["sim", "--airframe", "heavy-lift", "--wind-steady", "2,90",
                              "--wind-step", "6,135,12", "--gust", "4,180,20,3", "--turbulence", "light",
                              "--wind", "0.5,0"])
    cfg, _ = emu_cli.config_from_args(args)
    assert cfg.airframe == "heavy-lift"
    w = cfg.wind
    assert w.steady == pytest.approx(wind_from(2.0, 90.0))
    assert w.steps == (WindStep(12.0, wind_from(6.0, 135.0)),)
    assert w.gusts == (Gust(20.0, 3.0, wind_from(4.0, 180.0)),)
    assert w.turbulence.intensity == "light" and w.turbulence.altitude_m == 10.0
    assert cfg.disturbances[0].accel == (0.5, 0.0, 0.0)   # --wind stays an acceleration


@pytest.mark.timeout(60)
@pytest.mark.parametrize("autopilot, params", [("ardupilot", (("SIM_WIND_DIR", 90.0), ("SIM_WIND_SPD", 5.0))),
                                               ("px4", (("SIH_WIND_N", 0.0), ("SIH_WIND_E", 5.0)))])
@lockstep_test
async def test_the_sitls_wind_parameters_set_the_emulators_wind(autopilot, params):
    from daif_mav.link import mavlink as mav
    async with ea.running(autopilot=autopilot, airframe="racer", speedup=4) as (emu, cli):
        for name, value in params:
            cli.send(cli.mav.param_set_encode(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32))
            rx = await cli.recv_match(lambda m: m.get_type() == "PARAM_VALUE"
                                      and m.param_id.rstrip("\0") == name, 3)
            assert rx.msg.param_value == value
        np.testing.assert_allclose(emu.vehicle.plant.wind.steady[0], wind_from(5.0, 90.0), atol=1e-12)

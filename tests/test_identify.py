"""`daif-mav identify` end to end: live against the emulator on loopback (real UDP, real MAVLink),
from tlogs (the companion's own, and synthetic ones with a known clock and link), the profile
file and `companion --profile`, and the operator's takeover during the excitation.

Live flights run at a speedup; every time below is simulated seconds.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink import mavutil
from scipy import signal

from daif_mav.cli import main
from daif_mav.companion import CompanionConfig, Companion
from daif_mav.companion.config import ConfigError, from_args
from daif_mav.companion.sequence import profile_for
from daif_mav.companion.vehicle import Vehicle
from daif_mav.companion.flightlog import read_tlog
from daif_mav.companion.identify import identify_sitl
from daif_mav.companion.profile_file import load_profile
from daif_mav.core.identify import fit_velocity_loop
from daif_mav.core.responses import first_order_filter
from daif_mav.link import TlogWriter, mavlink as mav
from daif_mav.link import modes, open_endpoint
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sim.emulator.vehicle import VehicleParams
from daif_mav.sitl import fly_sitl
from daif_mav.link import lockstep

# lockstep flights are CPU-bound: on a host at load 10 a flight's wall time grows, not its result
pytestmark = pytest.mark.timeout(600)


def identify_flight(vehicle, latency_s, autopilot="px4", speedup=2.0, tlog=None, during=None, gcs=None):
    cfg = CompanionConfig(arm=True, quiet=True, tlog=tlog).validate()
    emu = EmulatorConfig(autopilot=autopilot, speedup=speedup, seed=1, vehicle=vehicle,
                         link=LinkParams(latency_up_s=latency_s, latency_down_s=latency_s),
                         sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                         gcs_connect=None if gcs is None else f"udpout:127.0.0.1:{gcs.local_address[1]}")
    return identify_sitl(cfg, emu, during=during)


@pytest.mark.parametrize("autopilot,vehicle,latency_s", [
    ("px4", VehicleParams.px4(), 0.1),                                   # 50 ms + 250 ms
    ("ardupilot", VehicleParams.ardupilot(), 0.25),                      # 280 ms + 400 ms
    ("px4", VehicleParams(dead_time_s=0.15, vel_lag_s=0.6, max_accel_m_s2=8.0), 0.2),
])
def test_live_identification_recovers_the_autopilot_dead_time_without_the_link(tmp_path, autopilot, vehicle, latency_s):
    tlog = str(tmp_path / "live.tlog")
    f, data = lockstep.run(asyncio.wait_for(identify_flight(vehicle, latency_s, autopilot, tlog=tlog), 90))
    fit = fit_velocity_loop(data.t_s, data.v_cmd, data.v_meas, t_cmd_s=data.t_cmd_s)
    assert fit.ok, fit.refused
    span = data.t_s[-1] - data.t_s[0]
    assert 9.0 < span <= 10.05  # the excitation: at most 10 s
    assert np.abs(data.v_cmd).max() <= 1.0
    # the link (latency each way) is measured apart, and not in the dead time
    assert data.link_one_way_s == pytest.approx(latency_s, abs=0.02)
    assert abs(fit.dead_time_s - vehicle.dead_time_s) < 0.02, fit.summary()
    assert abs(fit.lag_s / vehicle.vel_lag_s - 1.0) < 0.15, fit.summary()
    # it ended where it began (the steps integrate to zero) and holds there
    truth = f.emulator.truth()
    assert math.hypot(*truth.position[:2]) < 0.5
    assert truth.mode == modes.HOLD_MODE[autopilot]
    # the same from the companion's tlog of that flight, through the command line
    out = tmp_path / "p.toml"
    assert main(["identify", "--log", tlog, "--out", str(out)]) == 0
    prof = load_profile(str(out))
    assert abs(prof["dead_time_s"] - vehicle.dead_time_s) < 0.02
    assert abs(prof["lag_s"] / vehicle.vel_lag_s - 1.0) < 0.15
    assert prof["autopilot"] == autopilot


def test_an_ordinary_flight_log_is_enough(tmp_path):
    """The companion's tlog of a daif flight along the line (with its side gust): no designed
    excitation."""
    from daif_mav.sim.plants import Disturbance

    tlog = str(tmp_path / "flight.tlog")
    # the lag model, as the identified profile would be flown (the emulator's ArduPilot flavour is a
    # dead time + first-order lag, not ArduCopter's shaper and loops)
    cfg = CompanionConfig(controller="daif", arm=True, duration=25.0, quiet=True, tlog=tlog, model="lag").validate()
    vehicle = VehicleParams.ardupilot()
    emu = EmulatorConfig(autopilot="ardupilot", speedup=4.0, seed=2, link=LinkParams(latency_up_s=0.15, latency_down_s=0.15),
                         sensor_noise=(0.02, 0.02), arm_delay_s=1.0, disturbances=[Disturbance(20.0, 22.0, (-1.0, 1.0, 0.0))])
    lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu), 90))
    data = read_tlog(tlog)
    fit = fit_velocity_loop(data.t_s, data.v_cmd, data.v_meas, t_cmd_s=data.t_cmd_s)
    assert fit.ok, fit.refused
    assert data.t_s[-1] - data.t_s[0] > 20.0
    assert abs(fit.dead_time_s - vehicle.dead_time_s) < 0.02, fit.summary()
    assert abs(fit.lag_s / vehicle.vel_lag_s - 1.0) < 0.15, fit.summary()


def test_operator_mode_change_aborts_the_excitation_at_once(tmp_path):
    async def run():
        op = await open_endpoint("udpin:127.0.0.1:0", source_system=255, source_component=190)

        async def operator(companion, emu):
            while companion.phase != "tracking":
                await asyncio.sleep(0.01)
            t0 = emu.now()
            await emu.wait_for(lambda e: e.now() >= t0 + 3.0, timeout_s=30)
            op.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                                     *modes.set_mode_params("ardupilot", "LOITER"), 0, 0, 0, 0))

        try:
            return await asyncio.wait_for(identify_flight(VehicleParams.ardupilot(), 0.1, "ardupilot", speedup=4.0,
                                                          tlog=str(tmp_path / "f.tlog"), during=operator, gcs=op), 90)
        finally:
            await op.close()

    f, data = lockstep.run(run())
    assert data is None  # nothing to fit: no profile
    assert f.metrics["operator_takeover"]["reason"] == "mode changed to LOITER"
    assert f.metrics["operator_takeover"]["flight_time_s"] < 4.0
    # nothing sent after the operator's mode showed
    want = modes.custom_mode("ardupilot", "LOITER")
    seen, after = False, []
    log = mavutil.mavlink_connection(str(tmp_path / "f.tlog"))
    while (m := log.recv_match()) is not None:
        if m.get_srcSystem() == 1 and m.get_type() == "HEARTBEAT" and m.custom_mode == want:
            seen = True
        elif seen and m.get_srcSystem() == 245 and m.get_type() in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"):
            after.append(m.get_type())
    assert seen and after == []


# -- synthetic tlogs: a known clock, link and loop -------------------------------------------------

def synthetic_tlog(path, dead_time_s=0.1, lag_s=0.3, up_s=0.15, down_s=0.15, timesync=True, seed=0):
    """A tlog as the companion would write it against a loop of known dead time and lag: the
    autopilot's clock runs 1.0x from 100 s at the log's unix time BASE, setpoints (steps) leave
    at 50 Hz and arrive ``up_s`` later, telemetry is stamped at the autopilot and arrives
    ``down_s`` later; TIMESYNC round trips at 10 Hz."""
    base, off = 1.7e9, 100.0
    ap = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    me = mav.MAVLink(None, srcSystem=245, srcComponent=191)
    rows = []  # (unix s, bytes)

    def log(unix, link, msg):
        rows.append((unix, msg.pack(link)))

    dt, T = 0.001, 14.0
    t_send = np.arange(0.0, T, 0.02)  # unix - base
    steps = np.array([0.0, 1.0, 0.0, -1.0, 0.0, 0.5, 0.0, -0.7, 0.0])
    v_sp = steps[np.minimum((t_send / 1.5).astype(int), len(steps) - 1)]
    # the loop at the autopilot: setpoint k holds from arrival (send + up) + dead time
    tg = np.arange(0.0, T + 1.0, dt)
    j = np.searchsorted(t_send + up_s + dead_time_s, tg, side="right") - 1
    u = np.where(j >= 0, v_sp[np.clip(j, 0, None)], 0.0)
    v = signal.lfilter(*first_order_filter(lag_s, dt), u)
    rng = np.random.default_rng(seed)
    hb_mode = modes.custom_mode("px4", "OFFBOARD")
    for k in range(int(T)):
        log(base + k + down_s, ap, mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                                                 mav.MAV_MODE_FLAG_SAFETY_ARMED | 1, hb_mode, 4, 3))
    for ts, vn in zip(t_send, v_sp):
        log(base + ts, me, mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, vn, -vn, 0, 0, 0, 0, 0, 0))
    for i in range(0, int(T / dt), 20):  # telemetry at 50 Hz, stamped at the autopilot
        t_ap = i * dt
        noise = rng.normal(0.0, 0.02, 2)
        log(base + t_ap + down_s, ap, mav.MAVLink_local_position_ned_message(
            int((t_ap + off) * 1000), 0, 0, -5, v[i] + noise[0], -v[i] + noise[1], 0))
    if timesync:
        for ts in np.arange(0.0, T, 0.1):
            ts1 = int((base + ts) * 1e9)
            log(base + ts, me, mav.MAVLink_timesync_message(0, ts1))
            log(base + ts + up_s + down_s, ap, mav.MAVLink_timesync_message(int((ts + up_s + off) * 1e9), ts1))
    rows.sort(key=lambda r: r[0])
    w = TlogWriter(str(path))
    for unix, frame in rows:
        w.write(frame, unix_usec=int(unix * 1e6))
    w.close()


def test_tlog_with_timesync_keeps_the_link_out_of_the_dead_time(tmp_path):
    synthetic_tlog(tmp_path / "s.tlog", dead_time_s=0.1, lag_s=0.3, up_s=0.2, down_s=0.2)
    data = read_tlog(str(tmp_path / "s.tlog"))
    assert data.link_one_way_s == pytest.approx(0.2, abs=1e-3)
    assert data.autopilot == "px4" and not data.notes
    fit = fit_velocity_loop(data.t_s, data.v_cmd, data.v_meas, t_cmd_s=data.t_cmd_s)
    assert fit.ok and abs(fit.dead_time_s - 0.1) < 0.01 and abs(fit.lag_s / 0.3 - 1) < 0.05, fit.summary()


def test_tlog_without_timesync_says_the_dead_time_includes_the_link(tmp_path):
    synthetic_tlog(tmp_path / "s.tlog", dead_time_s=0.1, lag_s=0.3, up_s=0.2, down_s=0.1, timesync=False)
    data = read_tlog(str(tmp_path / "s.tlog"))
    assert data.link_one_way_s is None and "round trip" in data.dead_time_includes
    fit = fit_velocity_loop(data.t_s, data.v_cmd, data.v_meas, t_cmd_s=data.t_cmd_s)
    assert fit.ok and abs(fit.dead_time_s - (0.1 + 0.3)) < 0.01, fit.summary()


def test_identify_refuses_a_hovering_log_and_writes_nothing(tmp_path, capsys):
    synthetic_tlog(tmp_path / "s.tlog")
    # the same log with every setpoint zero: rewrite it through pymavlink
    log = mavutil.mavlink_connection(str(tmp_path / "s.tlog"))
    w = TlogWriter(str(tmp_path / "flat.tlog"))
    me = mav.MAVLink(None, srcSystem=245, srcComponent=191)
    while (m := log.recv_match()) is not None:
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            m.vx = m.vy = 0.0
            frame = m.pack(me)
        else:
            frame = m.get_msgbuf()
        w.write(frame, unix_usec=int(m._timestamp * 1e6))
    w.close()
    out = tmp_path / "p.toml"
    assert main(["identify", "--log", str(tmp_path / "flat.tlog"), "--out", str(out)]) == 1
    assert "too little excitation" in capsys.readouterr().out
    assert not out.exists()


def test_identify_json_output(tmp_path, capsys):
    import json
    synthetic_tlog(tmp_path / "s.tlog")
    out = tmp_path / "p.toml"
    assert main(["identify", "--log", str(tmp_path / "s.tlog"), "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] and doc["profile"]["dead_time_s"] == pytest.approx(0.1, abs=0.01)
    assert doc["profile"]["fit"]["link_one_way_s"] == pytest.approx(0.15, abs=1e-3)
    assert load_profile(str(out))["lag_s"] == pytest.approx(0.3, rel=0.05)


@pytest.mark.parametrize("argv,needle", [
    (["--duration", "20"], "--duration"),
    (["--log", "/nonexistent.tlog"], "no such file"),
    (["--log", "x.tlog", "--arm"], "choose one"),
    (["--step-speed", "-1"], "--step-speed"),
])
def test_identify_usage_errors_are_one_line(argv, needle, capsys):
    assert main(["identify", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err


# -- the profile file and companion --profile ---------------------------------------------------

def _companion_args(*argv):
    import argparse
    from daif_mav.companion.config import add_arguments
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_companion_profile_overrides_the_built_in_and_model_options_still_win(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('setpoint = "velocity"\nautopilot = "ardupilot"\ndead_time_s = 0.2\nlag_s = 0.55\n[fit]\nr2 = 0.99\n')
    cfg = from_args(_companion_args("--profile", str(path)))
    c = Vehicle(cfg, 1)  # the unit the companion flies per autopilot
    c.flavour = "ardupilot"
    prof = profile_for(c.cfg, c.flavour)
    assert (prof.dead_time_s, prof.lag_s) == (0.2, 0.55)
    assert prof.k1 == 1.0  # the gains stay the built-in profile's
    cfg = from_args(_companion_args("--profile", str(path), "--model-lag", "0.3"))
    c = Vehicle(cfg, 1)
    c.flavour = "ardupilot"
    assert (profile_for(c.cfg, c.flavour).dead_time_s, profile_for(c.cfg, c.flavour).lag_s) == (0.2, 0.3)


@pytest.mark.parametrize("text,needle", [
    ("dead_time_s = 0.2\nlag_s = 0.5\n", "setpoint"),
    ('setpoint = "velocity"\nlag_s = 0.5\n', "dead_time_s"),
    ('setpoint = "velocity"\ndead_time_s = 5.0\nlag_s = 0.5\n', "dead_time_s"),
    ('setpoint = "velocity"\ndead_time_s = 0.1\nlag_s = "fast"\n', "lag_s"),
    ('setpoint = "velocity"\ndead_time_s = 0.1\nlag_s = 0.5\nautopilot = "inav"\n', "autopilot"),
    ("this is [not toml", "not valid TOML"),
])
def test_bad_profile_file_is_a_one_line_error(tmp_path, capsys, text, needle):
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        from_args(_companion_args("--profile", str(path)))
    assert main(["companion", "--profile", str(path)]) == 2
    err = capsys.readouterr().err
    assert "--profile" in err and needle in err and len(err.strip().splitlines()) == 1, err


def test_profile_for_another_autopilot_or_setpoint_is_refused(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('setpoint = "velocity"\nautopilot = "px4"\ndead_time_s = 0.05\nlag_s = 0.25\n')
    with pytest.raises(ConfigError, match="identified on px4"):
        from_args(_companion_args("--profile", str(path), "--autopilot", "ardupilot"))
    with pytest.raises(ConfigError, match="acceleration"):
        from_args(_companion_args("--profile", str(path), "--setpoint", "acceleration"))
    with pytest.raises(ConfigError, match="no such file|No such file"):
        from_args(_companion_args("--profile", str(tmp_path / "missing.toml")))


# -- PX4 ULog (pyulog) ------------------------------------------------------------------------------

def write_ulog(path, topics):
    """A minimal ULog file: ``topics`` maps a name to (format fields, rows of values); every
    row's first value is the timestamp (us). Header, formats, subscriptions, data (ULog spec)."""
    import struct
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))

    def msg(kind, payload):
        out.extend(struct.pack("<HB", len(payload), ord(kind)) + payload)

    msg("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    for name, (fields, _) in topics.items():
        msg("F", f"{name}:uint64_t timestamp;{''.join(f'{t} {n};' for t, n in fields)}".encode())
    packers = {}
    for i, (name, (fields, _)) in enumerate(topics.items()):
        msg("A", struct.pack("<BH", 0, i) + name.encode())
        count = sum(int(t.split("[")[1][:-1]) if "[" in t else 1 for t, _ in fields)
        packers[name] = (i, struct.Struct("<Q" + "f" * count))
    rows = sorted((row[0], name, row) for name, (_, rs) in topics.items() for row in rs)
    for _, name, row in rows:
        i, st = packers[name]
        msg("D", struct.pack("<H", i) + st.pack(int(row[0]), *row[1:]))
    path.write_bytes(bytes(out))


@pytest.mark.parametrize("setpoint_rate_hz", [50.0, 10.0])
def test_px4_ulog_setpoint_against_local_position(tmp_path, setpoint_rate_hz):
    pytest.importorskip("pyulog")
    from daif_mav.companion.flightlog import read_log
    from daif_mav.core.excitation import excitation_at, step_excitation

    dead, lag, dt = 0.08, 0.3, 0.001
    sched = step_excitation(1.0, 10.0)
    t = np.arange(0.0, 12.0, dt)
    u = np.array([excitation_at(sched, x - dead) if x >= dead else np.zeros(2) for x in t])
    v = signal.lfilter(*first_order_filter(lag, dt), u, axis=0)
    rng = np.random.default_rng(3)
    t0_us = 30e6
    sp_every = int(round(1.0 / setpoint_rate_hz / dt))
    sp = [(t0_us + x * 1e6, *excitation_at(sched, x), 0.0) for x in t[::sp_every]]
    lp = [(t0_us + x * 1e6, *(vv + rng.normal(0.0, 0.02, 2))) for x, vv in zip(t[::8], v[::8])]
    write_ulog(tmp_path / "f.ulg", {
        "vehicle_local_position_setpoint": ([("float", "vx"), ("float", "vy"), ("float", "vz")], sp),
        "vehicle_local_position": ([("float", "vx"), ("float", "vy")], lp),
    })
    data = read_log(str(tmp_path / "f.ulg"))
    assert data.autopilot == "px4" and data.link_one_way_s is None
    fit = fit_velocity_loop(data.t_s, data.v_cmd, data.v_meas, t_cmd_s=data.t_cmd_s,
                            t_cmd_uncertainty_s=data.t_cmd_uncertainty_s)
    assert abs(fit.lag_s / lag - 1.0) < 0.15, fit.summary()
    if setpoint_rate_hz >= 50:
        assert fit.ok and abs(fit.dead_time_s - dead) < 0.02 and not data.notes, fit.summary()
    else:  # logged every 100 ms: said, and in the dead time's interval
        assert data.notes and data.t_cmd_uncertainty_s == pytest.approx(0.1, abs=0.01)
        assert fit.dead_time_ci_s >= 0.045


def test_window_takes_the_longest_stretch_of_usable_setpoints():
    from daif_mav.companion.flightlog import VelocityData
    t_all = np.concatenate((np.arange(0.0, 3.0, 0.02), np.arange(5.0, 12.0, 0.02), np.arange(12.0, 14.0, 0.02)))
    bad = (t_all >= 12.0)  # e.g. position setpoints: they end the stretch though no gap is there
    bad[:10] = True
    good = ~bad
    t_meas = np.arange(0.0, 14.0, 0.02)
    data = VelocityData(t_meas, np.zeros((len(t_meas), 2)), t_all[good], np.zeros((good.sum(), 2)), "test")
    w = data.window(bad)
    assert w.t_cmd_s[0] == pytest.approx(5.0) and w.t_cmd_s[-1] == pytest.approx(11.98)
    assert w.t_s[0] >= 5.0 and w.t_s[-1] <= 12.5
    assert "longest of 2 stretches" in w.notes[0]  # the unusable ones at the ends split nothing


def test_profile_toml_round_trips(tmp_path):
    import tomllib
    from daif_mav.companion.profile_file import write_profile
    doc = {"setpoint": "velocity", "autopilot": "px4", "dead_time_s": 0.05, "lag_s": 0.25, "note": None,
           "fit": {"model": "first-order", "r2": 0.99, "source": 'tlog "a\\b".tlog', "r2_per_axis": [0.9, 1.0],
                   "second_order": {"zeta": 0.7, "at_bound": None}}}
    write_profile(str(tmp_path / "p.toml"), doc, comment="two\nlines")
    back = tomllib.loads((tmp_path / "p.toml").read_text())
    assert back["fit"]["source"] == 'tlog "a\\b".tlog' and back["fit"]["second_order"] == {"zeta": 0.7}
    assert "note" not in back and load_profile(str(tmp_path / "p.toml"))["lag_s"] == 0.25

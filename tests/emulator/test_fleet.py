"""A fleet in one emulator (issue 13): N aircraft, each with its own system id, autopilot, link
model and home, on one endpoint (as behind a MAVLink router) or one port each (PX4's and
ArduPilot's multi-instance conventions); per-vehicle faults touch only their vehicle.

Real UDP on loopback, real MAVLink bytes; the clients are pymavlink's own mavutil (independent
of daif_mav's endpoint) and daif_mav endpoints.
"""

from __future__ import annotations

import asyncio
import collections
import socket

import numpy as np
import pytest
from pymavlink import mavutil

from daif_mav.cli import main as cli_main
from daif_mav.link import mavlink as mav
from daif_mav.link import open_endpoint
from daif_mav.link.linkmodel import LinkParams
from daif_mav.link.timesync import timesync_request
from tests.emulator_fixture import collect
from daif_mav.sim.emulator import Emulator, EmulatorConfig, Fault, fleet_offsets, instance_connection
from daif_mav.link import timebase
from tests.emulator_fixture import lockstep_test

pytestmark = pytest.mark.timeout(60)
VEL_MASK = 0x09C7


def _fleet(connect, n=3, **kw):
    kw.setdefault("speedup", 4.0)
    return Emulator(EmulatorConfig(connect=connect, vehicles=n, seed=5, **kw))


async def _gather(cli, seconds, want=None):
    """(message, rx_ns) received within ``seconds`` wall, of the types in ``want``."""
    return [(rx.msg, rx.rx_ns) for rx in await collect(cli, seconds, want)]


async def _acks(cli, cmd, n, timeout_s=10.0, resend=None, resend_s=1.0):
    """{sysid: result} of the first ``n`` COMMAND_ACKs of ``cmd``. With ``resend`` (a callable
    that sends the command again), it is retransmitted every ``resend_s`` until all are in, as a
    GCS does (MAVLink's command protocol): a datagram lost on a loaded host is not a failure."""
    got = {}
    deadline = timebase.monotonic() + timeout_s
    while len(got) < n:
        wait = max(0.0, deadline - timebase.monotonic())
        try:
            rx = await cli.recv_match(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd,
                                      wait if resend is None else min(wait, resend_s))
        except asyncio.TimeoutError:
            if resend is None or timebase.monotonic() >= deadline:
                raise
            resend()
            continue
        got[rx.msg.get_srcSystem()] = rx.msg.result
    return got


def _command(cli, target, cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    cli.send(cli.mav.command_long_encode(target, 1, cmd, 0, *p))


def _velocity(cli, target, vx):
    cli.send(cli.mav.set_position_target_local_ned_encode(
        0, target, 1, mav.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0))


# ------------------------------------------------------------------------------- layout
def test_instance_ports_and_home_grid():
    assert instance_connection("udpout:127.0.0.1:14540", "px4", 3) == "udpout:127.0.0.1:14543"
    assert instance_connection("udpout:127.0.0.1:14540", "px4", 12) == "udpout:127.0.0.1:14549"
    assert instance_connection("tcpin:0.0.0.0:5760", "ardupilot", 2) == "tcpin:0.0.0.0:5780"
    assert instance_connection("udpin:127.0.0.1:0", "px4", 5) == "udpin:127.0.0.1:0"
    with pytest.raises(ValueError, match="serial"):
        instance_connection("serial:/dev/ttyUSB0:57600", "px4", 1)
    assert fleet_offsets(3, 5.0) == [(0.0, 0.0), (0.0, 5.0), (0.0, 10.0)]
    grid = fleet_offsets(10, 4.0)  # 4 columns
    assert grid[3] == (0.0, 12.0) and grid[4] == (4.0, 0.0) and grid[9] == (8.0, 4.0)
    assert len(set(grid)) == 10
    cfg = EmulatorConfig(vehicles=3, sysid=7, seed=2, wiring="per-port",
                         per_vehicle=[{"link": LinkParams(latency_up_s=0.1 * (i + 1))} for i in range(3)])
    v = cfg.for_vehicle(2)
    assert (v.sysid, v.seed, v.connect) == (9, 4, "udpout:127.0.0.1:14542")
    assert v.link.latency_up_s == pytest.approx(0.3)
    assert v.home.lon_deg > cfg.home.lon_deg and v.home.lat_deg == pytest.approx(cfg.home.lat_deg)


def test_cli_rejects_bad_fleet_options_with_one_line(capsys):
    cases = [
        (["--vehicles", "3", "--latency", "0.1,0.2"], "--latency needs one value or one per vehicle (3)"),
        (["--vehicles", "2", "--loss-down", "0.1,2"], "--loss-down"),
        (["--vehicles", "0"], "--vehicles"),
        (["--vehicles", "2", "--wiring", "mesh"], "--wiring"),
        (["--vehicles", "2", "--fault", "3:reboot:1"], "sysid 3 is not one of the vehicles"),
        (["--vehicles", "2", "--fault", "1:link-down:1"], "--fault link-down needs"),
        (["--vehicles", "2", "--fault", "1:melt:1"], "--fault needs"),
        (["--vehicles", "2", "--wiring", "per-port", "--connect", "serial:/dev/ttyS0:57600"],
         "--wiring per-port"),
        (["--sysid", "250", "--vehicles", "9"], "--vehicles"),
        (["--vehicles", "3", "--airframe", "nope"], "--airframe must be one of"),
        (["--vehicles", "3", "--turbulence", "light"], "wind options need --airframe"),
    ]
    for argv, words in cases:
        assert cli_main(["sim", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and "\n" not in err, err


# ------------------------------------------------------------------------------ wirings
@lockstep_test
async def test_shared_wiring_every_sysid_streams_and_routing_by_target():
    """One endpoint: each aircraft's own sysid and sequence; a command or setpoint for S
    reaches S only; target 0 reaches all. An independent pymavlink client sees all three."""
    cli = await open_endpoint("udpin:127.0.0.1:0")
    port = cli.local_address[1]
    emu = _fleet(f"udpout:127.0.0.1:{port}", arm_delay_s=0.0)
    await emu.start()
    try:
        # 1 s of simulated main loop done (truth: the last tick), whatever the machine's load
        await emu.wait_for(lambda e: e.truth().t_s > 1.0, 10)
        seen = await _gather(cli, 0.3)
        lpn = collections.Counter(m.get_srcSystem() for m, _ in seen
                                  if m.get_type() == "LOCAL_POSITION_NED")
        assert set(lpn) == {1, 2, 3} and min(lpn.values()) > 5, lpn
        seqs = collections.defaultdict(list)
        for m, _ in seen:
            seqs[m.get_srcSystem()].append(m.get_seq())
        for s in seqs.values():  # each system's own sequence: no gaps
            assert all((b - a) % 256 == 1 for a, b in zip(s, s[1:]))
        _command(cli, 2, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert await _acks(cli, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == {2: mav.MAV_RESULT_ACCEPTED}
        assert [emu.truth(s).armed for s in (1, 2, 3)] == [False, True, False]
        for _ in range(5):
            _velocity(cli, 3, 1.0)
        await emu.wait_for(lambda e: e.counters(3).get("setpoints_valid", 0) == 5, 3)
        assert emu.counters(1).get("setpoints_received", 0) == 0
        assert emu.counters(2).get("setpoints_received", 0) == 0
        def interval():
            _command(cli, 0, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HEARTBEAT, 5e5)
        interval()
        assert set(await _acks(cli, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 3, resend=interval)) == {1, 2, 3}
        _command(cli, 9, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # not in the fleet: dropped
        await emu.wait_for(lambda e: e.counters().get("routed.unknown_target", 0) == 1, 3)
    finally:
        await emu.stop()
        await cli.close()


@pytest.mark.wallclock
async def test_shared_wiring_heard_by_a_plain_pymavlink_client():
    """Real sockets, wall clock (not lockstep): pymavlink's own connection as the client hears
    every system's HEARTBEAT (generous margin: 5 s of wall time for the first of each)."""
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=254)
    emu = _fleet(f"udpout:127.0.0.1:{conn.port.getsockname()[1]}")
    await emu.start()
    try:
        systems, deadline = set(), timebase.monotonic() + 5
        while systems != {1, 2, 3} and timebase.monotonic() < deadline:
            m = conn.recv_match(type="HEARTBEAT", blocking=False)
            if m is None:
                await asyncio.sleep(0.01)
            else:
                systems.add(m.get_srcSystem())
                assert m.autopilot == mav.MAV_AUTOPILOT_PX4
        assert systems == {1, 2, 3}
    finally:
        await emu.stop()
        conn.close()


def _free_udp_ports(step: int, n: int) -> int:
    """A base port with base + step * i free for i < n (UDP, loopback)."""
    for _ in range(50):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        base = probe.getsockname()[1]
        probe.close()
        if base + step * (n - 1) > 65535:
            continue
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + step * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


@pytest.mark.parametrize("autopilot,step", [("px4", 1), ("ardupilot", 10)])
@lockstep_test
async def test_per_port_wiring_follows_the_instance_convention(autopilot, step):
    """Instance i on the --connect port + i (PX4) or + 10 i (ArduPilot -I); each port carries
    its own sysid only, and a command on a port reaches that port's vehicle."""
    base = _free_udp_ports(step, 3)
    clis = [await open_endpoint(f"udpin:127.0.0.1:{base + step * i}") for i in range(3)]
    emu = _fleet(f"udpout:127.0.0.1:{base}", autopilot=autopilot, wiring="per-port",
                 position_rate_hz=20.0)
    await emu.start()
    try:
        assert [v["connect"] for v in emu.layout()] == [
            f"udpout:127.0.0.1:{base + step * i}" for i in range(3)]
        for i, cli in enumerate(clis):
            seen = await _gather(cli, 0.4, {"LOCAL_POSITION_NED", "HEARTBEAT"})
            assert seen and {m.get_srcSystem() for m, _ in seen} == {i + 1}
        _command(clis[1], 0, mav.MAV_CMD_DO_SET_MODE, 1, 4 if autopilot == "ardupilot" else 3)
        assert await _acks(clis[1], mav.MAV_CMD_DO_SET_MODE, 1) == {2: mav.MAV_RESULT_ACCEPTED}
        modes = [emu.truth(s).mode for s in (1, 2, 3)]
        assert modes[1] != modes[0] and modes[0] == modes[2]
        assert emu.counters(2)["commands"] == 1 and emu.counters(1).get("commands", 0) == 0
    finally:
        await emu.stop()
        for cli in clis:
            await cli.close()


# ---------------------------------------------------------------------- per-vehicle links
@pytest.mark.timing
async def test_per_vehicle_latency_differs_measurably():
    """--latency 0.02,0.1: each system's TIMESYNC round trip is twice its own latency."""
    cli = await open_endpoint("udpin:127.0.0.1:0")
    emu = _fleet(f"udpout:127.0.0.1:{cli.local_address[1]}", n=2, speedup=1.0,
                 per_vehicle=[{"link": LinkParams(latency_up_s=lat, latency_down_s=lat)}
                              for lat in (0.02, 0.1)])
    await emu.start()
    try:
        await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)
        rtts = collections.defaultdict(list)
        for _ in range(8):
            ts1 = timebase.monotonic_ns()
            cli.send(timesync_request(ts1))  # no target field: reaches both
            for m, rx_ns in await _gather(cli, 0.25, {"TIMESYNC"}):
                if m.tc1 != 0 and m.ts1 == ts1:
                    rtts[m.get_srcSystem()].append((rx_ns - ts1) / 1e9)
        assert len(rtts[1]) >= 6 and len(rtts[2]) >= 6
        assert np.median(rtts[1]) == pytest.approx(0.04, abs=0.006)
        assert np.median(rtts[2]) == pytest.approx(0.2, abs=0.006)
    finally:
        await emu.stop()
        await cli.close()


# --------------------------------------------------------------------------------- faults
@lockstep_test
async def test_faults_touch_only_their_vehicle():
    """Vehicle 2's link dies for 1 s, 3 reboots, 4 is taken over, 5 refuses to arm; 1 flies on
    as if nothing happened (streams without gaps, armed, its mode kept)."""
    cli = await open_endpoint("udpin:127.0.0.1:0")
    emu = _fleet(f"udpout:127.0.0.1:{cli.local_address[1]}", n=5, arm_delay_s=0.0, speedup=2.0,
                 faults=[Fault(2, "link-down", 1.0, 1.0), Fault(3, "reboot", 1.0, 0.5),
                         Fault(4, "takeover", 1.5), Fault(5, "refuse-arm")])
    await emu.start()
    try:
        await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)  # the client's peer
        for s in range(1, 6):
            _command(cli, s, mav.MAV_CMD_DO_SET_MODE, 1, 3)  # POSCTL, then armed
            _command(cli, s, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        acks = await _acks(cli, mav.MAV_CMD_COMPONENT_ARM_DISARM, 5)
        assert acks == {1: 0, 2: 0, 3: 0, 4: 0, 5: mav.MAV_RESULT_TEMPORARILY_REJECTED}
        assert emu.now() < 1.0
        lpn = collections.defaultdict(list)  # sysid -> [(sim arrival, time_boot_ms)]
        while emu.now() < 3.0:
            for m, rx_ns in await _gather(cli, 0.1, {"LOCAL_POSITION_NED"}):
                lpn[m.get_srcSystem()].append((emu.clock.from_mono_ns(rx_ns), m.time_boot_ms))

        def gaps(s):
            arrivals = [a for a, _ in lpn[s]]
            return np.diff(arrivals).max()

        def boot_jumps_back(s):
            stamps = [b for _, b in lpn[s]]
            return any(b < a for a, b in zip(stamps, stamps[1:]))

        # (bounds with room for a loaded machine's stalls: 30 Hz streams, 1 s and 0.5 s faults)
        assert gaps(1) < 0.35 and gaps(4) < 0.35 and gaps(5) < 0.35
        assert 0.95 < gaps(2) < 1.4  # its link was down for 1 s
        assert 0.45 < gaps(3) < 0.9 and boot_jumps_back(3)  # silent, then a fresh boot clock
        assert not any(boot_jumps_back(s) for s in (1, 2, 4, 5))
        tr = {s: emu.truth(s) for s in range(1, 6)}
        assert [tr[s].armed for s in range(1, 6)] == [True, True, False, True, False]
        assert [tr[s].mode for s in range(1, 6)] == ["POSCTL", "POSCTL", "HOLD", "HOLD", "POSCTL"]
        assert emu.counters(2)["link.down.outage"] > 0 and emu.counters(1).get("link.down.outage", 0) == 0
        assert emu.counters(3)["reboots"] == 1 and emu.counters(4)["takeovers"] == 1
    finally:
        await emu.stop()
        await cli.close()


@pytest.mark.wallclock
def test_fleet_cli_prints_which_sysid_is_where(tmp_path, capsys):
    truth = tmp_path / "truth.csv"
    rc = cli_main(["sim", "--vehicles", "3", "--sysid", "4", "--connect", "udpin:127.0.0.1:0",
                   "--duration", "1", "--speedup", "8", "--latency", "0.1,0.2,0.3",
                   "--fault", "5:reboot:0.2", "--truth", str(truth), "--json", "--quiet"])
    assert rc == 0
    import json
    out = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    start, stop = out[0], out[-1]
    assert [v["sysid"] for v in start["vehicles"]] == [4, 5, 6]
    assert [v["latency_up_s"] for v in start["vehicles"]] == [0.1, 0.2, 0.3]
    assert [v["home_offset_ned_m"][1] for v in start["vehicles"]] == [0.0, 5.0, 10.0]
    assert start["vehicles"][1]["faults"][0]["duration_s"] == 3.0
    assert stop["vehicles"]["5"]["reboots"] == 1 and "reboots" not in stop["vehicles"]["4"]
    rows = truth.read_text().splitlines()
    assert rows[0].startswith("sysid,t_s,x_m")
    per = collections.Counter(r.split(",")[0] for r in rows[1:])
    assert set(per) == {"4", "5", "6"} and len(set(per.values())) == 1  # a row each per instant
    assert per["4"] >= 10  # 50 Hz (--duration is the clock's: a starved loop writes fewer)


@lockstep_test
async def test_signed_fleet_each_system_signs_and_checks():
    """--signing-key on a shared endpoint: every aircraft's frames are signed (its own stream),
    a signed setpoint reaches its aircraft, an unsigned one is refused."""
    key = "b2" * 32
    cli = await open_endpoint("udpin:127.0.0.1:0")
    cli.setup_signing(bytes.fromhex(key))
    emu = _fleet(f"udpout:127.0.0.1:{cli.local_address[1]}", n=2, signing_key=key)
    await emu.start()
    try:
        seen = await _gather(cli, 0.4, {"HEARTBEAT", "LOCAL_POSITION_NED"})
        assert {m.get_srcSystem() for m, _ in seen} == {1, 2}
        assert all(m.get_signed() for m, _ in seen) and cli.counters["malformed.bad_signature"] == 0
        _velocity(cli, 2, 1.0)
        await emu.wait_for(lambda e: e.counters(2).get("setpoints_valid", 0) == 1, 3)
        plain = await open_endpoint(f"udpout:127.0.0.1:{emu.local_address[1]}")
        _velocity(plain, 1, 1.0)
        await emu.wait_for(lambda e: e.counters().get("signing.unsigned", 0) >= 1, 3)
        await plain.close()
        assert emu.counters(1).get("setpoints_received", 0) == 0
    finally:
        await emu.stop()
        await cli.close()


@lockstep_test
async def test_one_vehicle_takes_faults_too():
    """--vehicles 1 is the plain emulator, and its faults work the same."""
    cli = await open_endpoint("udpin:127.0.0.1:0")
    emu = _fleet(f"udpout:127.0.0.1:{cli.local_address[1]}", n=1, arm_delay_s=0.0,
                 faults=[Fault(1, "refuse-arm")])
    await emu.start()
    try:
        await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)
        _command(cli, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert await _acks(cli, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == {
            1: mav.MAV_RESULT_TEMPORARILY_REJECTED}
        assert emu.vehicle is emu.aircraft[0].vehicle and emu.counters() == emu.counters(1)
    finally:
        await emu.stop()
        await cli.close()

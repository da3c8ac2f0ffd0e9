"""MAVLink 2 signing: keys, replay protection, and an attacker on the link.

The attacker sends from its own socket to both the emulator's and the companion's ports:
unsigned setpoints (5 m/s east) and DISARM / LAND commands with the companion's ids, the same
signed with another key, replays of frames the companion and the emulator really sent (read
from the companion's tlog), and fake unsigned telemetry. Without signing the aircraft is
diverted (the test of the test); with signing on both sides nothing of it acts.
"""

import asyncio
import os
import subprocess
import sys

import numpy as np
import pytest
from pymavlink import mavutil

from daif_mav.companion import CompanionConfig
from daif_mav.companion.config import ConfigError
from daif_mav.link import FrameParser, mavlink as mav, open_endpoint
from daif_mav.link.signing import SigningKeyError, load_signing_key
from daif_mav.sitl import fly_sitl
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.link.linkmodel import LinkParams
from daif_mav.link import lockstep

# lockstep flights are CPU-bound: on a host at load 10 a flight's wall time grows, not its result
pytestmark = pytest.mark.timeout(600)

KEY_HEX = "a1" * 32
OTHER_KEY = bytes(range(32))


# -- keys ------------------------------------------------------------------------------------
def test_key_from_hex_and_from_a_0600_file(tmp_path):
    assert load_signing_key(KEY_HEX) == bytes.fromhex(KEY_HEX)
    f = tmp_path / "key"
    f.write_text(KEY_HEX + "\n")
    f.chmod(0o600)
    assert load_signing_key(str(f)) == bytes.fromhex(KEY_HEX)
    f.write_bytes(OTHER_KEY)
    assert load_signing_key(str(f)) == OTHER_KEY


def test_bad_keys_are_refused_without_showing_them(tmp_path):
    f = tmp_path / "key"
    f.write_text(KEY_HEX)
    f.chmod(0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_signing_key(str(f))
    typo = KEY_HEX[:-1] + "z"
    with pytest.raises(SigningKeyError) as exc:
        load_signing_key(typo)
    assert typo not in str(exc.value) and KEY_HEX[:16] not in str(exc.value)
    f.chmod(0o600)
    f.write_text("short")
    with pytest.raises(SigningKeyError, match="64 hex"):
        load_signing_key(str(f))


def test_key_is_masked_in_config_repr_and_errors():
    cfg = CompanionConfig(signing_key=KEY_HEX).validate()
    assert KEY_HEX not in repr(cfg) and "a1a1" not in repr(cfg)
    assert KEY_HEX not in repr(EmulatorConfig(signing_key=KEY_HEX))
    with pytest.raises(ConfigError, match="^--signing-key: ") as exc:
        CompanionConfig(signing_key=KEY_HEX[:-2]).validate()
    assert KEY_HEX[:-2] not in str(exc.value)


@pytest.mark.parametrize("command", ["sim", "companion"])
def test_cli_refuses_a_world_readable_key_file_in_one_line(tmp_path, command):
    f = tmp_path / "key"
    f.write_text(KEY_HEX)
    f.chmod(0o644)
    r = subprocess.run([sys.executable, "-m", "daif_mav", command, "--signing-key", str(f),
                        "--connect", "udpin:127.0.0.1:0"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--signing-key" in lines[0] and "chmod 600" in lines[0], r.stderr
    assert "Traceback" not in r.stderr and KEY_HEX not in r.stderr + r.stdout


# -- the parser ------------------------------------------------------------------------------
def _parser(key):
    signing = mav.MAVLinkSigning()
    p = FrameParser(signing, __import__("collections").Counter(), datagram=True)
    signing.secret_key, signing.timestamp = key, 10**12
    return p


def _frame(key, ts, link_id=0, sysid=245, msg=None):
    enc = mav.MAVLink(None, srcSystem=sysid, srcComponent=191)
    if key is not None:
        enc.signing.secret_key, enc.signing.sign_outgoing = key, True
        enc.signing.timestamp, enc.signing.link_id = ts, link_id
    return bytes((msg or mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)).pack(enc))


def test_replays_unsigned_and_forged_frames_are_refused_and_counted():
    key = bytes.fromhex(KEY_HEX)
    p = _parser(key)
    good = _frame(key, 10**12 + 5)
    assert len(p.feed(good)) == 1
    assert p.feed(good) == []                                     # the same frame again
    assert p.feed(_frame(key, 10**12 + 4)) == []                  # an older timestamp
    assert p.feed(_frame(None, 0)) == []                          # unsigned
    assert p.feed(_frame(OTHER_KEY, 10**12 + 99)) == []           # another key
    assert p.feed(_frame(key, 10**12 - 7_000_000, link_id=3)) == []  # new stream 70 s behind
    assert len(p.feed(_frame(key, 10**12 + 6))) == 1
    c = p.counters
    assert (c["signing.replayed"], c["signing.unsigned"], c["signing.bad_mac"]) == (3, 1, 1)
    assert c["malformed.bad_signature"] == 5


def test_a_forged_frame_cannot_poison_a_streams_timestamp():
    """pymavlink 2.4.50 stores a frame's timestamp before checking its MAC: a forged frame
    with a huge timestamp then makes every genuine one look replayed. Ours checks the MAC first."""
    key = bytes.fromhex(KEY_HEX)
    forged = bytearray(_frame(OTHER_KEY, 2**47))
    p = _parser(key)
    p.feed(_frame(key, 10**12 + 1))
    assert p.feed(bytes(forged)) == []
    assert len(p.feed(_frame(key, 10**12 + 2))) == 1
    plain = mav.MAVLink(None)  # the upstream parser, for the record
    plain.robust_parsing = True
    plain.signing.secret_key, plain.signing.timestamp = key, 10**12
    plain.parse_buffer(_frame(key, 10**12 + 1))
    plain.parse_buffer(bytes(forged))
    out = plain.parse_buffer(_frame(key, 10**12 + 2)) or []
    assert [m.get_type() for m in out] == ["BAD_DATA"]


# -- an attacker on a live flight ------------------------------------------------------------
async def _attack(companion, emu, tlog_path, stats):
    """Runs during tracking: 50 Hz of hostile frames at both ends; records what the aircraft did."""
    while companion.phase != "tracking":
        await asyncio.sleep(0.01)
    companion_port = companion.ep.local_address[1]
    a = await open_endpoint(f"udpout:127.0.0.1:{emu.local_address[1]}", source_system=245,
                            source_component=mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    b = await open_endpoint(f"udpout:127.0.0.1:{companion_port}", source_system=1, source_component=1)
    w = await open_endpoint(f"udpout:127.0.0.1:{emu.local_address[1]}", source_system=245,
                            source_component=mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    w.setup_signing(OTHER_KEY)  # the attacker's guess at a key
    companion.ep.tlog.flush()
    recorded = mavutil.mavlink_connection(tlog_path)
    replay_up, replay_down = [], []
    while (m := recorded.recv_msg()) is not None:
        (replay_up if m.get_srcSystem() == 245 else replay_down).append(bytes(m.get_msgbuf()))
    stats["replayable"] = (len(replay_up), len(replay_down))
    t0 = emu.now()
    east = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 0.0, 5.0, 0.0, 0, 0, 0, 0, 0)
    disarm = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                              0, 21196, 0, 0, 0, 0, 0)
    land = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0)
    fake = mav.MAVLink_local_position_ned_message(0, 50.0, 50.0, -5.0, 0, 0, 0)
    i = 0
    try:
        while True:
            for ep in (a, w):
                ep.send(east)
            if i % 25 == 0:
                for ep in (a, w):
                    ep.send(disarm)
                    ep.send(land)
            a.send_bytes(replay_up[i % len(replay_up)])
            b.send_bytes(replay_down[i % len(replay_down)])
            fake.time_boot_ms = int(emu.now() * 1000)
            b.send(fake)
            i += 1
            if companion.phase != "tracking":  # the companion's own hold at the end
                break
            tr = emu.truth()
            stats["max_east_speed"] = max(stats.get("max_east_speed", 0.0), tr.velocity[1])
            stats["modes"].add(tr.mode)
            stats["disarmed"] |= not tr.armed
            stats["sent"] = i
            stats["sim_s"] = emu.now() - t0
            await asyncio.sleep(0.02 / emu.config.speedup)
    finally:
        for ep in (a, b, w):
            await ep.close()


def _attacked_flight(tmp_path, signed: bool):
    key = KEY_HEX if signed else None
    tlog = str(tmp_path / "companion.tlog")
    cfg = CompanionConfig(arm=True, duration=14.0, quiet=True, tlog=tlog, signing_key=key).validate()
    # at 3x: at 6x, with the host at load 2.5 on 2 cores (the attack sends every 3 ms of wall
    # time), one run flew 1.59 m/s east; at 3x under the same load it passed twice
    emu = EmulatorConfig(autopilot="px4", speedup=3.0, seed=3, arm_delay_s=1.0,
                         link=LinkParams(latency_up_s=0.05, latency_down_s=0.05), signing_key=key)
    stats = {"modes": set(), "disarmed": False}
    f = lockstep.run(asyncio.wait_for(
        fly_sitl(cfg, emu, during=lambda c, e: _attack(c, e, tlog, stats)), 60.0))
    return f, stats


def test_without_signing_the_attacker_takes_over(tmp_path):
    """Unsigned, the attacker's mode change or disarm is indistinguishable from an operator's:
    the aircraft obeys it, and the companion, which never fights a takeover, stops."""
    f, stats = _attacked_flight(tmp_path, signed=False)
    assert stats["sent"] > 0
    assert stats["disarmed"] or stats["modes"] - {"OFFBOARD"} or stats["max_east_speed"] > 2.0, stats
    assert f.metrics["operator_takeover"] is not None, f.metrics


def test_with_signing_the_attacker_cannot_move_the_aircraft(tmp_path):
    f, stats = _attacked_flight(tmp_path, signed=True)
    m, emu_c, comp_c = f.metrics, f.emulator.counters(), f.companion.ep.counters
    assert stats["sent"] > 100 and stats["sim_s"] > 6.0, stats
    assert stats["modes"] == {"OFFBOARD"} and not stats["disarmed"], stats
    assert stats["max_east_speed"] < 1.0, stats      # the path itself: 0.75 m/s east; 5 m/s never came
    # the same bound as an unattacked flight at this latency (test_companion_sitl: 0.35 m)
    assert m["rms_cross_track_m"] < 0.35, m
    assert m["telemetry_rejected"] == 0              # fake telemetry never reached validation
    n = stats["sent"]
    assert emu_c["signing.unsigned"] >= n * 0.8                  # setpoints and commands
    assert emu_c["signing.bad_mac"] >= n * 0.8                   # the wrong key
    assert emu_c["signing.replayed"] >= n * 0.8                  # the companion's own frames
    assert comp_c["signing.unsigned"] >= n * 0.8                 # fake telemetry
    assert comp_c["signing.replayed"] >= n * 0.8                 # the emulator's own frames
    assert np.isfinite(f.emulator.truth().position).all()
    tlog = open(tmp_path / "companion.tlog", "rb").read()
    assert bytes.fromhex(KEY_HEX) not in tlog and KEY_HEX.encode() not in tlog


def test_a_wrong_key_says_so_in_one_line():
    from daif_mav.errors import CompanionError
    cfg = CompanionConfig(arm=True, duration=5.0, quiet=True, connect_timeout=1.0,
                          signing_key="c3" * 32).validate()
    emu = EmulatorConfig(autopilot="px4", speedup=4.0, signing_key=KEY_HEX)
    with pytest.raises(CompanionError, match=r"frames refused by signing") as exc:
        lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu), 30.0))
    assert "\n" not in str(exc.value) and "c3c3" not in str(exc.value)

"""`daif-mav companion` as a real process: options, config file, errors, SIGTERM."""

import argparse
import asyncio
import json
import signal
import subprocess
import sys

import pytest
from pymavlink import mavutil

from daif_mav.companion.config import CompanionConfig, ConfigError, add_arguments, from_args
from daif_mav.sim.emulator.emulator import Emulator, EmulatorConfig
from daif_mav.link.linkmodel import LinkParams
from daif_mav.link import free_udp_port


def run_cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "daif_mav", "companion", *args],
                          capture_output=True, text=True, timeout=timeout)


def parse(*argv):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return from_args(p.parse_args(list(argv)))



@pytest.mark.parametrize("args, needle", [
    (["--controller", "lqr"], "--controller"),
    (["--connect", "bogus:1:2:3"], "--connect"),
    (["--setpoint", "jerk"], "--setpoint"),
    (["--delay", "soon"], "--delay"),
    (["--max-speed", "-1"], "--max-speed"),
    (["--path", "/no/such/file.csv"], "--path"),
    (["--viewer", "vr"], "--viewer"),
])
def test_bad_options_give_one_line_naming_the_option(args, needle):
    proc = run_cli(*args)
    assert proc.returncode == 2
    assert needle in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_config_file_keys_match_options_and_the_command_line_wins(tmp_path):
    toml = tmp_path / "flight.toml"
    toml.write_text('controller = "smith"\nsetpoint = "acceleration"\nmax-speed = 3.0\ndelay = 0.4\n'
                    'altitude = 12\npath = "line:0,0,10,10"\n')
    cfg = parse("--config", str(toml), "--controller", "pi")
    assert (cfg.controller, cfg.setpoint, cfg.max_speed, cfg.fixed_delay_s, cfg.altitude) == \
        ("pi", "acceleration", 3.0, 0.4, 12)
    assert cfg.make_path().state(0.0)[:2].tolist() == [0.0, 0.0]
    bad = tmp_path / "bad.toml"
    bad.write_text("warp_speed = 9\n")
    with pytest.raises(ConfigError, match="unknown key 'warp_speed'"):
        parse("--config", str(bad))
    bad.write_text("controller = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse("--config", str(bad))


def test_waypoint_file_format(tmp_path):
    wp = tmp_path / "square.csv"
    wp.write_text("# north,east in metres\n0,0\n10,0\n10,10\n")
    path = CompanionConfig(path=str(wp)).validate().make_path()
    assert path.length_m == pytest.approx(20.0)
    assert path.state(15.0)[:2].tolist() == pytest.approx([10.0, 5.0])
    wp.write_text("0,0\nten,0\n")
    with pytest.raises(ConfigError, match=r"square.csv:2"):
        CompanionConfig(path=str(wp)).validate()


def test_no_autopilot_is_a_clear_error():
    port = free_udp_port()
    proc = run_cli("--connect", f"udpin://127.0.0.1:{port}", "--connect-timeout", "1", "--quiet")
    assert proc.returncode == 1
    assert "no autopilot HEARTBEAT" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.wallclock
@pytest.mark.timeout(300)  # wall timeouts generous for a busy host
def test_sigterm_sends_hold_and_leaves_complete_logs(tmp_path):
    """A companion process flying the emulator gets SIGTERM mid-flight: it commands Hold,
    writes its metrics and a readable tlog, and exits 0."""
    port = free_udp_port()
    tlog, metrics = tmp_path / "f.tlog", tmp_path / "m.json"

    async def scenario():
        comp = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "daif_mav", "companion", "--connect", f"udpin://127.0.0.1:{port}",
            "--arm", "--quiet", "--tlog", str(tlog), "--metrics", str(metrics),
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        emu = Emulator(EmulatorConfig(connect=f"udpout:127.0.0.1:{port}", speedup=2.0,
                                      link=LinkParams(latency_up_s=0.05, latency_down_s=0.05)))
        await emu.start()
        try:
            await emu.wait_for(lambda e: e.truth().mode == "OFFBOARD", timeout_s=120)
            t_offboard = emu.now()
            await emu.wait_for(lambda e: e.now() > t_offboard + 3.0, timeout_s=30)
            comp.send_signal(signal.SIGTERM)
            t_term = emu.now()
            out, err = await asyncio.wait_for(comp.communicate(), 60)
            # Hold comes from the companion's command, well before PX4's offboard-loss failsafe
            await emu.wait_for(lambda e: e.truth().mode == "HOLD", timeout_s=15)
            return comp.returncode, out.decode(), err.decode(), emu.now() - t_term, emu.counters()
        finally:
            if comp.returncode is None:
                comp.kill()
            await emu.stop()

    code, out, err, hold_after_s, counters = asyncio.run(scenario())
    assert code == 0, err
    # the emulator acknowledged the companion's own Hold command (not its offboard-loss failsafe)
    assert "sent hold (HOLD): accepted" in err
    assert "Failsafe" not in err
    doc = json.loads(metrics.read_text())
    assert doc["telemetry_received"] > 50 and doc["setpoints_sent"] > 20
    assert "rms_cross_track_m" in out  # the summary table
    log = mavutil.mavlink_connection(str(tlog))
    msgs = []
    while (m := log.recv_match()) is not None:
        msgs.append(m)
    types = [m.get_type() for m in msgs]
    assert "LOCAL_POSITION_NED" in types and "SET_POSITION_TARGET_LOCAL_NED" in types
    # the hold command (the last DO_SET_MODE) is in the log, and after it the companion sent no motion: at
    # most the zero-velocity stream that keeps PX4 in OFFBOARD until Hold takes over
    holds = [i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG" and m.command == 176]
    assert holds, "no DO_SET_MODE in the tlog"
    after = [m for m in msgs[holds[-1]:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert all(m.vx == m.vy == m.vz == 0.0 for m in after), after[:3]


def _cli_with_path(tmp_path, *argv):
    return subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); "
                           "from daif_mav.cli import main; sys.exit(main(sys.argv[2:]))", str(tmp_path), *argv],
                          capture_output=True, text=True, timeout=60)


def test_a_subcommand_that_cannot_import_fails_loudly(tmp_path):
    """A broken import (a user's folder shadowing numpy) is reported by the subcommand that
    needs it, never silently dropped (`invalid choice: 'paper'`)."""
    (tmp_path / "numpy").mkdir()
    (tmp_path / "numpy" / "__init__.py").write_text("raise ImportError('a user folder called numpy')\n")
    proc = _cli_with_path(tmp_path, "paper", "--out", str(tmp_path / "out"))  # its options too
    assert proc.returncode == 1, proc.stderr
    assert "daif-mav paper: cannot import daif_mav.sim.paper" in proc.stderr, proc.stderr
    assert "a user folder called numpy" in proc.stderr and "invalid choice" not in proc.stderr


def test_a_user_folder_named_sim_changes_nothing(tmp_path):
    """One top-level package: the repo's sim/ ships as daif_mav.sim, so another `sim` on the
    path (a user's folder, another distribution) is not ours."""
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "__init__.py").write_text("raise ImportError('not daif-mav')\n")
    proc = _cli_with_path(tmp_path, "paper", "--help")
    assert proc.returncode == 0 and "usage: daif-mav paper" in proc.stdout, proc.stderr

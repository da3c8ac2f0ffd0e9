"""What a new user meets first: the help lists every controller and the choices of an option,
``--version`` answers, a file that cannot be written is one line naming its option (exit 2),
only a user's mistake is exit 2, a bad waypoint is named, the served viewer stays on this
machine, ``identify`` leads with the model the companion flies, and the emulator and the fleet
share one Earth."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import struct

import numpy as np
import pytest
from scipy import signal

from daif_mav import __version__
from daif_mav.cli import main
from daif_mav.companion import Companion, CompanionConfig, ConfigError
from daif_mav.companion.config import CONTROLLER_NAMES
from daif_mav.companion.fleet import home_from_global
from daif_mav.companion.flightlog import VelocityData
from daif_mav.companion.identify import MODELS, IdentifyingCompanion, human_summary, profile_document
from daif_mav.core import CONTROLLERS
from daif_mav.core.excitation import step_excitation
from daif_mav.core.geodesy import WGS84_A
from daif_mav.core.identify import fit_velocity_loop
from daif_mav.core.responses import higher_order_filter
from daif_mav.link import free_udp_port, mavlink as mav
from daif_mav.sim.emulator.autopilot import Home
from daif_mav.viz import RerunSink
from daif_mav.viz.sink import free_port


def _help(capsys, *argv) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse's line breaks aside


@pytest.mark.parametrize("command", ["companion", "demo"])
def test_help_lists_every_controller_of_the_registry_and_the_choices(capsys, command):
    text = _help(capsys, command)
    assert "{" + ",".join(CONTROLLER_NAMES) + "}" in text
    assert {"daif+", "ppd"} <= set(CONTROLLERS) and set(CONTROLLERS) <= set(CONTROLLER_NAMES)
    for choices in ("{velocity,acceleration}", "{spawn,serve}"):
        assert choices in text
    assert ("{auto,px4,ardupilot}" if command == "companion" else "{px4,ardupilot}") in text


def test_version_answers_without_a_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"daif-mav {__version__}"


def _tlog(path) -> None:
    """A short tlog of real MAVLink bytes: one autopilot's HEARTBEAT and positions."""
    ap = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    with open(path, "wb") as f:
        f.write(struct.pack(">Q", 1_700_000_000_000_000) + mav.MAVLink_heartbeat_message(2, 12, 129, 393216, 4, 3).pack(ap))
        for i in range(20):
            msg = mav.MAVLink_local_position_ned_message(1000 + 20 * i, 0.1 * i, 0.0, -2.0, 1.0, 0.0, 0.0)
            f.write(struct.pack(">Q", 1_700_000_000_000_000 + 20_000 * i) + msg.pack(ap))


@pytest.mark.parametrize("argv, option", [
    (["companion", "--metrics", "/nonexistent/m.json"], "--metrics"),
    (["companion", "--tlog", "/nonexistent/f.tlog"], "--tlog"),
    (["companion", "--rrd", "/nonexistent/x.rrd"], "--rrd"),
    (["replay", "{tlog}", "--rrd", "/nonexistent/x.rrd"], "--rrd"),
    (["identify", "--log", "{tlog}", "--out", "/nonexistent/p.toml"], "--out"),
    (["demo", "--out", "/proc/nope", "--duration", "1"], "--out"),
    (["sim", "--truth", "/nonexistent/t.csv", "--duration", "1"], "--truth"),
    (["sim", "--tlog", "/nonexistent/t.tlog", "--duration", "1"], "--tlog"),
])
def test_a_file_that_cannot_be_written_is_one_line_naming_its_option(capsys, tmp_path, argv, option):
    tlog = tmp_path / "f.tlog"
    _tlog(tlog)
    argv = [a.replace("{tlog}", str(tlog)) for a in argv]
    if argv[0] == "companion":
        argv += ["--connect", f"udpin://127.0.0.1:{free_udp_port()}", "--connect-timeout", "1", "--quiet"]
    if argv[0] == "sim":
        argv += ["--connect", f"udpout:127.0.0.1:{free_udp_port()}"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    path = argv[argv.index(option) + 1]
    assert err.count("\n") == 1 and f"{option} {path}" in err and "--connect" not in err, err


def test_only_a_users_mistake_is_exit_2(monkeypatch, capsys):
    """A ValueError out of a subcommand is a bug (its traceback), not "usage error, exit 2";
    a user's mistake is a UsageError raised where the input is checked."""
    from daif_mav.companion import cli

    def bug(args):
        raise ValueError("an internal bug")

    monkeypatch.setattr(cli, "run", bug)
    with pytest.raises(ValueError, match="an internal bug"):
        main(["companion"])
    monkeypatch.undo()
    assert main(["companion", "--rate", "-1"]) == 2
    assert "--rate" in capsys.readouterr().err


def test_a_waypoint_that_is_not_finite_is_named(tmp_path):
    path = tmp_path / "wp.txt"
    path.write_text("0,0\n5,0\n5,nan\n")
    with pytest.raises(ConfigError) as exc:
        CompanionConfig(path=str(path), quiet=True).validate()
    assert "waypoint 3" in str(exc.value) and "not finite" in str(exc.value) and ":3:" in str(exc.value)
    with pytest.raises(ValueError, match=r"^points: waypoint 2 of 2 is not finite: \(5, nan\)$"):
        from daif_mav.core import WaypointPath
        WaypointPath([[0.0, 0.0], [5.0, math.nan]])


def _listening(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp*) listening on TCP ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in fh.read().splitlines()[1:]:
                fields = line.split()
                addr, hex_port = fields[1].split(":")
                if int(hex_port, 16) == port and fields[3] == "0A":  # LISTEN
                    found.add(addr)
    return found


@pytest.mark.wallclock
def test_the_served_viewer_listens_on_this_machine_only_unless_opened_up():
    web, grpc = free_port(), free_port()
    sink = RerunSink("test", viewer="serve", web_port=web, grpc_port=grpc, out=open("/dev/null", "w"))
    try:
        assert sink.url.startswith(f"http://127.0.0.1:{web}/")
        assert _listening(web) == {"0100007F"} and _listening(grpc) == {"0100007F"}  # 127.0.0.1
    finally:
        sink.close()
    assert _listening(web) == set() and _listening(grpc) == set()  # stopped with the sink
    web, grpc = free_port(), free_port()
    sink = RerunSink("test", viewer="serve", web_port=web, grpc_port=grpc, serve_host="0.0.0.0",
                     out=open("/dev/null", "w"))
    try:
        assert _listening(web) == {"00000000"} and _listening(grpc) == {"00000000"}  # every interface
    finally:
        sink.close()


def test_identify_leads_with_the_first_order_fit_and_names_the_others():
    """A loop the fit explains better with a higher order: the profile still carries the
    first-order dead time and lag (the model the companion flies), the best one named beside."""
    t_cmd, v_cmd = step_excitation(1.0, 10.0)
    dt = 0.001
    tg = np.arange(0.0, 10.0, dt)
    j = np.clip(np.searchsorted(t_cmd, tg - 0.02, side="right") - 1, 0, len(t_cmd) - 1)
    u = v_cmd[j]
    v = signal.lfilter(*higher_order_filter(6.0, 0.6, 0.08, dt), u, axis=0)
    rng = np.random.default_rng(1)
    t, v = tg[::20], v[::20] + rng.normal(0.0, 0.005, v[::20].shape)
    fit = fit_velocity_loop(t, v_cmd, v, t_cmd_s=t_cmd)
    assert fit.model != "first-order"   # the case: a higher order is best by its residuals
    data = VelocityData(t, v, t_cmd, v_cmd, "synthetic", "px4")
    doc = profile_document(fit, data)
    theta, tau = fit.first_order
    assert (doc["dead_time_s"], doc["lag_s"]) == (round(theta, 4), round(tau, 4))
    assert doc["fit"]["model"] == "first-order" and doc["fit"]["best_by_residuals"] == fit.model
    assert doc["fit"]["best_dead_time_s"] == round(fit.dead_time_s, 4) != doc["dead_time_s"]
    assert set(doc["fit"]["models"]) == set(MODELS) >= {fit.model}
    text = human_summary(fit, data)
    assert f"dead time {theta * 1000:.0f} ms + lag {tau * 1000:.0f} ms: the first-order fit" in text
    assert f"best by residuals: {fit.model}" in text and MODELS[fit.model] in text


def test_a_config_copied_keeps_what_validate_derived_and_identify_leaves_its_callers(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('setpoint = "velocity"\ndead_time_s = 0.2\nlag_s = 0.55\n')
    cfg = CompanionConfig(profile=str(path), quiet=True).validate()
    copy = dataclasses.replace(cfg, workers=1)  # what a fleet worker and a fleet file do
    assert copy.profile_values == cfg.profile_values == {"setpoint": "velocity", "dead_time_s": 0.2, "lag_s": 0.55}
    before = dataclasses.asdict(cfg)

    async def build():
        return IdentifyingCompanion(cfg, duration_s=4.0)

    companion = asyncio.run(build())
    assert dataclasses.asdict(cfg) == before  # the caller's options unchanged
    assert (companion.cfg.duration, companion.cfg.settle) == (4.0, 0.0)


def test_the_metrics_document_counts_frames_from_another_address():
    cfg = CompanionConfig(quiet=True).validate()

    async def documents():
        one = Companion(cfg)
        one.counters["ignored_other_address"] += 3
        fleet = Companion(dataclasses.replace(cfg, fleet=True))
        fleet.counters["ignored_other_address"] += 2
        return one.document(), fleet.document()

    one, fleet = asyncio.run(documents())
    assert one["ignored_other_address"] == 3 and fleet["fleet"]["ignored_other_address"] == 2


@pytest.mark.parametrize("lat", [0.0, 47.397742, -70.0])
def test_the_emulator_and_the_fleet_share_one_earth(lat):
    """The emulator's GLOBAL_POSITION_INT of a local position, read back by the fleet as the
    vehicle's home: the home it started from, to a millimetre, a kilometre out."""
    home = Home(lat, 8.545594, 488.0)
    for n, e in ((1000.0, 0.0), (0.0, 1000.0), (-700.0, 700.0)):
        la, lo, _ = home.to_global(n, e, -5.0)
        back = home_from_global(la, lo, (n, e, -5.0))
        err_n = math.radians(back[0] - home.lat_deg) * WGS84_A
        err_e = math.radians(back[1] - home.lon_deg) * WGS84_A * math.cos(math.radians(lat))
        assert math.hypot(err_n, err_e) < 1e-3, (n, e, err_n, err_e)

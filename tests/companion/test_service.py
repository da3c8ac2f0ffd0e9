"""The companion as a service: systemd's notification protocol (readiness, watchdog, stopping)
against a local NOTIFY_SOCKET, the unit file checked by systemd-analyze, and a config file whose
relative file names resolve against the file's own folder from any working directory."""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import socket
import subprocess
from pathlib import Path

import pytest

from daif_mav.companion import CompanionConfig
from daif_mav.companion.config import add_arguments, from_args
from daif_mav.companion.notify import Notifier
from daif_mav.errors import UsageError
from daif_mav.link import lockstep
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sitl import fly_sitl

UNIT = Path(__file__).resolve().parents[2] / "contrib" / "daif-mav.service"


def _listener(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)
    return path, sock


def _received(sock) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_notifier_speaks_the_protocol_and_is_silent_without_a_socket(tmp_path):
    path, sock = _listener(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    assert n.enabled and n.watchdog_s == 2.0
    n.ready("autopilot heard")
    n.ready("again")                # once only
    n.watchdog()
    n.watchdog()                    # within half the period: not again
    n.stopping()
    assert _received(sock) == ["READY=1\nSTATUS=autopilot heard", "WATCHDOG=1", "STOPPING=1"]
    quiet = Notifier({})
    assert not quiet.enabled and quiet.send("READY=1") is False
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody.sock")})
    assert gone.send("READY=1") is False and gone.failures == 1     # counted, never raised
    sock.close()


def test_a_flight_says_ready_once_the_autopilot_is_heard_and_feeds_the_watchdog(tmp_path, monkeypatch):
    path, sock = _listener(tmp_path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    cfg = CompanionConfig(controller="daif", arm=True, duration=4.0, quiet=True, autopilot="px4").validate()
    emu = EmulatorConfig(autopilot="px4", seed=2, arm_delay_s=1.0, link=LinkParams(latency_up_s=0.05, latency_down_s=0.05))
    got: list[str] = []

    async def drain(companion, emulator):   # as systemd does: read as it comes (the queue is short)
        while True:
            got.extend(_received(sock))
            await asyncio.sleep(0.1)

    flight = lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu, during=drain), 300.0))
    got.extend(_received(sock))
    sock.close()
    assert flight.metrics["duration_s"] > 3.0
    ready = [g for g in got if g.startswith("READY=1")]
    assert ready == ["READY=1\nSTATUS=autopilot system 1 heard (px4)"]
    dogs = [g for g in got if g == "WATCHDOG=1"]
    assert len(dogs) >= 10          # every 0.5 s of a flight of ~15 s, boot and take-off included
    assert got[-1] == "STOPPING=1", got[-4:]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_unit_file_verifies(tmp_path):
    exe = shutil.which("daif-mav") or shutil.which("python3")
    unit = tmp_path / "daif-mav.service"
    unit.write_text(UNIT.read_text().replace("/usr/local/bin/daif-mav", exe))
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    text = UNIT.read_text()
    for line in ("Type=notify", "Restart=always", "WatchdogSec=", "--config /etc/daif-mav/companion.toml", "companion --serve"):
        assert line in text


def test_relative_names_in_a_config_file_are_the_files_own(tmp_path, monkeypatch):
    conf_dir = tmp_path / "etc"
    (conf_dir / "logs").mkdir(parents=True)
    (conf_dir / "route.txt").write_text("0,0\n10,0\n")
    conf = conf_dir / "companion.toml"
    conf.write_text('tlog = "logs/flight.tlog"\nmetrics = "logs/metrics.json"\npath = "route.txt"\n'
                    'rrd = "/abs/elsewhere.rrd"\n')
    elsewhere = tmp_path / "somewhere" / "else"
    elsewhere.mkdir(parents=True)
    monkeypatch.chdir(elsewhere)
    p = argparse.ArgumentParser()
    add_arguments(p)
    with pytest.raises(UsageError, match="rrd"):      # its folder does not exist: named, not ignored
        from_args(p.parse_args(["--config", str(conf)]))
    conf.write_text(conf.read_text().replace('rrd = "/abs/elsewhere.rrd"\n', ""))
    cfg = from_args(p.parse_args(["--config", os.path.relpath(conf)]))
    assert cfg.tlog == str(conf_dir / "logs" / "flight.tlog")
    assert cfg.metrics == str(conf_dir / "logs" / "metrics.json")
    assert cfg.path == str(conf_dir / "route.txt")
    cli = from_args(p.parse_args(["--config", str(conf), "--tlog", "here.tlog"]))
    assert cli.tlog == "here.tlog"                     # the command line's own: the working directory's

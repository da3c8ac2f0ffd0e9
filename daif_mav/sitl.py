"""SITL flights on loopback: the bundled emulator(s) and the companion in one asyncio loop.

Used by ``daif-mav demo`` and the SITL tests. The companion binds free UDP ports first, the
emulators then send to them (as PX4 SITL sends to 14540), so flights can run side by side.
Run on a :class:`daif_mav.link.lockstep.LockstepLoop` (``lockstep.run(fly_sitl(...))``) a
flight is in lockstep: simulated time, in-process UDP, the same flight for the same seed.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

from daif_mav.companion import Companion, CompanionConfig
from daif_mav.companion.daemon import fly
from daif_mav.link import mavlink as mav, modes, open_endpoint
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim.emulator.autopilot import Home
from daif_mav.sim.emulator.emulator import Emulator, EmulatorConfig

WIRINGS = ("shared", "per-port")


@dataclass
class Flight:
    metrics: dict
    companion: Companion
    emulator: object                                # the (first) emulator
    emulators: dict = field(default_factory=dict)   # system id -> emulator


async def fly_sitl(cfg: CompanionConfig, emulator_config, sink=None, during=None,
                   companion_class=Companion) -> Flight:
    """Fly ``cfg`` (its ``connect`` is replaced by a free loopback port) against an emulator
    built from ``emulator_config`` (an ``EmulatorConfig`` whose ``connect`` is filled in).

    ``during(companion, emulator)``, if given, is a coroutine run alongside the flight (to change
    the link mid-flight, say). Ground truth and the configured latency go to the dashboard.
    ``companion_class``: what to build instead of :class:`Companion` (same arguments; e.g.
    identification's).
    """
    side = (lambda companion, emus: during(companion, next(iter(emus.values())))) if during else None
    return await fly_emulated(cfg, [emulator_config], sink=sink, during=side,
                              companion_class=companion_class)


async def fly_emulated(cfg: CompanionConfig, emulator_configs: list, wiring: str = "shared",
                       sink=None, during=None, companion_class=Companion) -> Flight:
    """Fly ``cfg`` against one in-process emulator per config (each its own vehicle, link
    model and system id). ``wiring``: ``shared`` - every emulator sends to one companion port
    (a MAVLink router's view); ``per-port`` - each to a port of its own. ``cfg.connect`` is
    replaced by free loopback ports; ``during(companion, {sysid: emulator})`` runs alongside;
    ``companion_class`` as :func:`fly_sitl`'s."""
    if wiring not in WIRINGS:
        raise ValueError(f"wiring must be one of {', '.join(WIRINGS)}, got {wiring!r}")
    n_ports = 1 if wiring == "shared" else len(emulator_configs)
    cfg.connect = " ".join(["udpin://127.0.0.1:0"] * n_ports)
    link = emulator_configs[0].link
    emus: dict = {}
    owner: dict = {}  # system id -> the emulator flying it (a fleet emulator flies several)
    companion = companion_class(cfg, sink=sink, truth=lambda sysid: owner[sysid].truth(sysid),
                                configured_delay_s=link.latency_up_s + link.latency_down_s)
    task = asyncio.create_task(fly(companion))
    while len(companion.endpoints) < n_ports or None in companion.endpoints:
        if task.done():
            task.result()  # raises what went wrong
            raise RuntimeError("the companion stopped before opening its ports")
        await asyncio.sleep(0.005)
    for k, ecfg in enumerate(emulator_configs):
        ecfg.connect = f"udpout:127.0.0.1:{companion.endpoints[k % n_ports].local_address[1]}"
        emu = Emulator(ecfg)
        emus[ecfg.sysid] = emu
        owner.update((sysid, emu) for sysid in ecfg.sysids())
        await emu.start()
    side = asyncio.create_task(during(companion, emus)) if during is not None else None
    try:
        metrics = await task
    finally:
        if side is not None:
            side.cancel()
            await asyncio.gather(side, return_exceptions=True)
        for emu in emus.values():
            await emu.stop()
    return Flight(metrics, companion, next(iter(emus.values())), emus)


# -- fault isolation ---------------------------------------------------------------------------
#: the faults of :func:`fault_isolation`: system id -> (kind, simulated seconds into tracking)
FAULTS = {1: ("link", 6.0), 2: ("reboot", 8.0), 3: ("takeover", 10.0)}
LINK_OUTAGE_S = 3.0


def fleet_emulators(n: int, speedup: float = 1.0, latency_s: float = 0.15, rate_hz: float = 50.0,
                    seed: int = 0, spacing_m: float = 10.0, **kw) -> list:
    """``EmulatorConfig`` of ``n`` vehicles, system ids 1..n, each with its own link model and
    noise (seed + id) and its home on a grid ``spacing_m`` apart (10 per row)."""
    home = Home()
    out = []
    for k in range(n):
        lat, lon, alt = home.to_global((k // 10) * spacing_m, (k % 10) * spacing_m, 0.0)
        out.append(EmulatorConfig(sysid=k + 1, speedup=speedup, seed=seed + k + 1, arm_delay_s=1.0,
                                  position_rate_hz=rate_hz, sensor_noise=(0.02, 0.02),
                                  link=LinkParams(latency_up_s=latency_s, latency_down_s=latency_s),
                                  home=Home(lat, lon, alt), **kw))
    return out


async def _inject(companion, emus: dict, faults: dict, operator, log: dict) -> None:
    """Run ``faults`` ({sysid: (kind, t into tracking)}) on a flying fleet: ``link`` - both
    directions lost for LINK_OUTAGE_S; ``reboot`` - the emulator stopped and a new boot started
    (same port and system id); ``takeover`` - the operator switches it to POSCTL (GCS port)."""
    while len(companion.vehicles) < len(emus) or any(
            v.phase != "tracking" for v in companion.vehicles.values()):
        await asyncio.sleep(0.02)
    clock = next(e for s, e in emus.items() if s not in faults)
    t0 = clock.now()
    for sysid, (kind, at) in sorted(faults.items(), key=lambda kv: kv[1][1]):
        while clock.now() < t0 + at:
            await asyncio.sleep(0.01)
        emu = emus[sysid]
        log[sysid] = {"kind": kind, "t_s": clock.now() - t0}
        if kind == "link":
            emu.uplink.loss = emu.downlink.loss = 1.0
            t1 = clock.now()
            while clock.now() < t1 + LINK_OUTAGE_S:
                await asyncio.sleep(0.01)
            emu.uplink.loss = emu.downlink.loss = 0.0
        elif kind == "reboot":
            await emu.stop()
            new = Emulator(emu.config)
            emus[sysid] = new
            await new.start()
        elif kind == "takeover":
            operator.send(mav.MAVLink_command_long_message(
                sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, *modes.set_mode_params("px4", "POSCTL"), 0, 0, 0, 0),
                system=sysid)  # to that vehicle's GCS port (every emulator's GCS link is on this one)
        else:
            raise ValueError(f"unknown fault {kind!r}")


async def fly_fleet_faults(n: int, faults: dict | None, duration_s: float = 20.0, speedup: float = 1.0,
                           latency_s: float = 0.15, rate_hz: float = 50.0, wiring: str = "shared",
                           seed: int = 0) -> tuple[dict, dict]:
    """One fleet flight on in-process emulators, with ``faults`` (None: clean); returns the
    fleet metrics document and what was injected when."""
    operator = await open_endpoint("udpin:127.0.0.1:0", source_system=255, source_component=190)
    try:
        configs = fleet_emulators(n, speedup, latency_s, rate_hz, seed,
                                  gcs_connect=f"udpout:127.0.0.1:{operator.local_address[1]}")
        cfg = CompanionConfig(fleet=True, arm=True, duration=duration_s, rate=rate_hz, quiet=True,
                              settle=5.0).validate()
        log: dict = {}
        during = (lambda companion, emus: _inject(companion, emus, faults, operator, log)) if faults else None
        flight = await fly_emulated(cfg, configs, wiring, during=during)
    finally:
        await operator.close()
    return flight.metrics, log


async def fault_isolation(n: int = 10, duration_s: float = 20.0, speedup: float = 1.0, latency_s: float = 0.15,
                          rate_hz: float = 50.0, wiring: str = "shared", faults: dict | None = None) -> dict:
    """The fleet flown clean, then with ``faults`` (default :data:`FAULTS`: one link dark for
    3 s, one reboot, one operator takeover): each unfaulted vehicle's RMS cross-track in both
    runs, their ratio, and whether every one (and their pooled RMS) is within 10 %."""
    faults = FAULTS if faults is None else faults
    clean, _ = await fly_fleet_faults(n, None, duration_s, speedup, latency_s, rate_hz, wiring)
    faulty, log = await fly_fleet_faults(n, faults, duration_s, speedup, latency_s, rate_hz, wiring)

    def rms(doc):
        return {v["sysid"]: v["rms_cross_track_m"] for v in doc["vehicles"]}

    rc, rf = rms(clean), rms(faulty)
    others = [s for s in sorted(rc) if s not in faults]
    ratio = {s: (rf[s] / rc[s]) if rc.get(s) and rf.get(s) is not None else None for s in others}

    def pooled(r):
        vals = [r[s] for s in others if r.get(s) is not None]
        return math.sqrt(sum(v * v for v in vals) / len(vals)) if vals else None

    pc, pf = pooled(rc), pooled(rf)
    ok = bool(others) and all(x is not None and abs(x - 1) <= 0.10 for x in ratio.values())
    faulted = {v["sysid"]: {"phase": v["phase"], "operator_takeover": v["operator_takeover"],
                            "error": v["error"], "rms_cross_track_m": v["rms_cross_track_m"]}
               for v in faulty["vehicles"] if v["sysid"] in faults}
    return {"vehicles": n, "faults": {s: f"{k} at +{t:g} s" for s, (k, t) in faults.items()},
            "injected": log, "others": others,
            "rms_clean_m": {s: rc[s] for s in others}, "rms_faulted_m": {s: rf[s] for s in others},
            "ratio": ratio, "worst_ratio": max((abs(x - 1) for x in ratio.values() if x is not None), default=None),
            "pooled_rms_clean_m": pc, "pooled_rms_faulted_m": pf,
            "pooled_ratio": (pf / pc) if pc and pf is not None else None,
            "faulted_vehicles": faulted,
            "within_10_percent": ok}

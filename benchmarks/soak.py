"""Soak: a long SITL flight on a lossy, jittery link; memory, loop latency, setpoint accounting.

    python benchmarks/soak.py                       # 600 simulated s at speedup 10 (~65 s wall)
    python benchmarks/soak.py --minutes 2 --json    # shorter, JSON on stdout

Figures: RSS of the process at the start of tracking, after the first simulated minute and at
the end; the companion's loop latency (telemetry arrival -> setpoint sent) in the first vs the
last simulated minute; every setpoint the companion sent, found at the emulator's socket and
then either dropped by the link model, delivered to the autopilot, or still in flight.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import sys

import numpy as np

from daif_mav.companion import CompanionConfig
from daif_mav.sitl import fly_sitl
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.link.linkmodel import LinkParams

SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class LatencySink:
    """A dashboard sink that keeps the loop latency (ms) of the control steps of the first
    and of the latest simulated minute (constant memory: it must not blur the RSS figure)."""

    def __init__(self):
        self.first: list[float] = []
        self.last: collections.deque = collections.deque()
        self.t0: float | None = None
        self.t = 0.0

    def log_step(self, rec) -> None:
        if self.t0 is None:
            self.t0 = rec.t_flight_s
        self.t = t = rec.t_flight_s - self.t0
        if t < 60.0:
            self.first.append(rec.loop_latency_ms)
        self.last.append((t, rec.loop_latency_ms))
        while self.last[0][0] < t - 60.0:
            self.last.popleft()

    def log_event(self, event) -> None:
        pass

    def log_path(self, points) -> None:
        pass

    def close(self) -> None:
        pass


def count_setpoints(emu, tally: dict) -> None:
    """Count setpoints at the emulator's socket and what its uplink model does with them."""
    on_rx = emu._on_rx

    def counted_rx(rx):
        if rx.msg.get_type() == SETPOINT:
            tally["at_socket"] += 1
        on_rx(rx)

    emu.endpoint.on_message = counted_rx
    up = emu.uplink
    offer = up.offer

    def counted_offer(item, t_send):
        if item.get_type() != SETPOINT:
            return offer(item, t_send)
        dropped = up.counters["link.up.dropped"]
        offer(item, t_send)
        tally["dropped"] += up.counters["link.up.dropped"] > dropped

    up.offer = counted_offer
    close = up.close

    def counted_close():
        tally["in_flight_at_stop"] = sum(item.get_type() == SETPOINT for item in up.in_flight_items())
        close()

    up.close = counted_close


async def soak(minutes: float, speedup: float, latency: float, jitter: float, loss: float,
               seed: int) -> dict:
    duration = 60.0 * minutes
    sink = LatencySink()
    tally = {"at_socket": 0, "dropped": 0, "in_flight_at_stop": 0}
    rss = {}

    async def during(companion, emu):
        count_setpoints(emu, tally)
        while companion.phase != "tracking":
            await asyncio.sleep(0.05)
        rss["start"] = rss_mb()
        t0 = emu.now()
        await emu.wait_for(lambda e: e.now() >= t0 + 60.0, timeout_s=None)
        rss["after_1_min"] = rss_mb()
        while True:
            rss["end"] = rss_mb()
            await asyncio.sleep(0.2)

    cfg = CompanionConfig(arm=True, duration=duration, quiet=True).validate()
    emu_cfg = EmulatorConfig(autopilot="px4", speedup=speedup, seed=seed, arm_delay_s=1.0,
                             sensor_noise=(0.02, 0.02),
                             link=LinkParams(latency_up_s=latency, latency_down_s=latency,
                                             jitter_s=jitter, loss_up=loss, loss_down=loss))
    f = await fly_sitl(cfg, emu_cfg, sink=sink, during=during)
    m, comp = f.metrics, f.companion
    sent = comp.metrics.setpoints
    tally["delivered"] = f.emulator.counters().get("setpoints_received", 0)
    at = tally["at_socket"]
    last = sink.t
    first_min = np.array(sink.first)
    last_min = np.array([lat for _, lat in sink.last])

    def pct(a, q):
        return float(np.percentile(a, q))

    return {
        "simulated_s": float(last), "speedup": speedup,
        "link": {"latency_s": latency, "jitter_s": jitter, "loss": loss},
        "rss_mb": rss,
        "rss_growth_mb": rss["end"] - rss["after_1_min"],
        "loop_latency_ms": {
            "first_minute": {"p50": pct(first_min, 50), "p99": pct(first_min, 99), "n": len(first_min)},
            "last_minute": {"p50": pct(last_min, 50), "p99": pct(last_min, 99), "n": len(last_min)},
        },
        "loop_latency_drift_ms_p50": pct(last_min, 50) - pct(first_min, 50),
        "setpoints": {
            "sent_by_companion": sent,
            "at_emulator_socket": tally["at_socket"], "dropped_by_link_model": tally["dropped"],
            "delivered_to_autopilot": tally["delivered"], "in_flight_at_stop": tally["in_flight_at_stop"],
            "lost_between_processes": sent - at,
            "unaccounted_at_emulator": at - tally["dropped"] - tally["delivered"] - tally["in_flight_at_stop"],
        },
        "rms_cross_track_m": m["rms_cross_track_m"], "telemetry_received": m["telemetry_received"],
        "telemetry_rejected": m["telemetry_rejected"],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="simulated minutes (default 10)")
    p.add_argument("--speedup", type=float, default=10.0, help="simulated/wall time (default 10)")
    p.add_argument("--latency", type=float, default=0.1, help="one-way latency, s (default 0.1)")
    p.add_argument("--jitter", type=float, default=0.02, help="+- jitter, s (default 0.02)")
    p.add_argument("--loss", type=float, default=0.1, help="loss each way (default 0.1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the JSON document only")
    a = p.parse_args(argv)
    if not (a.minutes >= 2 and 0 < a.speedup <= 50 and 0 <= a.loss < 1):
        p.error("--minutes must be >= 2, --speedup in (0, 50], --loss in [0, 1)")
    doc = asyncio.run(soak(a.minutes, a.speedup, a.latency, a.jitter, a.loss, a.seed))
    if a.json:
        print(json.dumps(doc, indent=2))
        return 0
    r, ll, sp = doc["rss_mb"], doc["loop_latency_ms"], doc["setpoints"]
    print(f"soak: {doc['simulated_s']:.0f} simulated s at x{a.speedup:g}, latency {a.latency:g} s, "
          f"jitter {a.jitter:g} s, loss {a.loss:g} each way")
    print(f"RSS MB: start {r['start']:.1f}, after 1 min {r['after_1_min']:.1f}, end {r['end']:.1f} "
          f"(growth after warm-up {doc['rss_growth_mb']:+.1f})")
    print(f"loop latency ms: first minute p50 {ll['first_minute']['p50']:.3f} p99 {ll['first_minute']['p99']:.3f}; "
          f"last minute p50 {ll['last_minute']['p50']:.3f} p99 {ll['last_minute']['p99']:.3f}")
    print(f"setpoints: sent {sp['sent_by_companion']} = at emulator "
          f"{sp['at_emulator_socket']} + lost {sp['lost_between_processes']}; at emulator = dropped "
          f"{sp['dropped_by_link_model']} + delivered {sp['delivered_to_autopilot']} + in flight "
          f"{sp['in_flight_at_stop']} + unaccounted {sp['unaccounted_at_emulator']}")
    print(f"tracking: RMS cross-track {doc['rms_cross_track_m']:.3f} m, telemetry "
          f"{doc['telemetry_received']} received, {doc['telemetry_rejected']} rejected")
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The SITL emulator: socket <-> link model <-> autopilot + vehicle, on one asyncio loop.

In-process use (tests, ``daif-mav demo``)::

    emu = Emulator(EmulatorConfig(connect="udpout:127.0.0.1:14540", autopilot="px4"))
    await emu.start()
    ...                       # emu.truth(), emu.counters(), emu.local_address, emu.now()
    await emu.wait_for(lambda e: e.truth().position[2] < -2.0, timeout_s=10)
    await emu.stop()

Time: simulated seconds since boot, ``speedup`` times wall time. Latencies, durations, the
setpoint timeout and the arm delay are simulated seconds; so is every MAVLink timestamp sent.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from daif_mav.link import Received, open_endpoint, parse_connection
from daif_mav.link.signing import load_signing_key

from . import flavours as fl
from .autopilot import Autopilot, Home
from daif_mav.link.linkmodel import TIMER_LEAD_S, LinkDirection, LinkParams, SimClock
from .vehicle import PLANT_KINDS, Vehicle, VehicleParams
from daif_mav.sim.airframes import airframe as airframe_by_name
from daif_mav.sim.wind import CALM, Wind


@dataclass
class EmulatorConfig:
    """Everything the emulator needs; defaults imitate PX4 SITL's offboard link.

    ``vehicle`` None -> :meth:`VehicleParams.for_flavour`; ``position_rate_hz``,
    ``arm_delay_s``, ``setpoint_timeout_s`` None -> the flavour's defaults (PX4: 30 Hz, 0 s,
    COM_OF_LOSS_T 1 s; ArduPilot: nothing until SET_MESSAGE_INTERVAL, 2 s, GUID_TIMEOUT 3 s).
    ``disturbances``: :class:`sim.plants.Disturbance` windows (acceleration, m/s^2, NED).
    ``airframe``: a preset of :mod:`sim.airframes` flies instead of ``plant`` (its dead time
    and acceleration limit replace the flavour's); ``wind``: a :class:`sim.wind.Wind` (air
    velocity, acting through the airframe's drag).
    ``process_noise``: q (m^2/s^3) of white acceleration noise on the body;
    ``sensor_noise``: (position m, velocity m/s) std added to position telemetry.
    ``truth_path``: CSV of the true state at ``truth_rate_hz`` (flushed each second and on stop).
    ``gcs_connect``: a second MAVLink port without the link model (a GCS or an operator's
    MAVProxy beside the companion): it hears everything the autopilot sends, and what it sends is
    handled at once.
    ``signing_key``: MAVLink 2 signing (64 hex digits or a 0600 key file): everything sent is
    signed, unsigned / wrongly signed / replayed input is dropped and counted
    (``malformed.bad_signature``, ``signing.*``). Not shown in ``repr``.
    """

    connect: str = "udpout:127.0.0.1:14540"
    autopilot: str = "px4"
    sysid: int = 1
    compid: int = 1
    speedup: float = 1.0
    link: LinkParams = field(default_factory=LinkParams)
    vehicle: VehicleParams | None = None
    plant: str = "double-integrator"
    process_noise: float = 0.0
    sensor_noise: tuple[float, float] = (0.0, 0.0)
    disturbances: list = field(default_factory=list)
    seed: int = 0
    home: Home = field(default_factory=Home)
    position_rate_hz: float | None = None
    arm_delay_s: float | None = None
    setpoint_timeout_s: float | None = None
    loop_rate_hz: float = 250.0
    truth_path: str | None = None
    truth_rate_hz: float = 50.0
    tlog_path: str | None = None
    signing_key: str | None = field(default=None, repr=False)
    gcs_connect: str | None = None  # a second, direct MAVLink port (PX4's 14550, Copter's SERIAL1)
    ekf_origin_s: float = 0.0  # no position estimate before (a cold-booted Copter: 30-40 s)
    airframe: str | None = None
    wind: Wind = CALM

    def validate(self) -> None:
        parse_connection(self.connect)
        if self.gcs_connect is not None:
            parse_connection(self.gcs_connect)
        if self.signing_key is not None:
            load_signing_key(self.signing_key)
        if self.autopilot not in fl.FLAVOURS:
            raise ValueError(f"autopilot must be one of {', '.join(fl.FLAVOURS)}, got {self.autopilot!r}")
        if not 1 <= int(self.sysid) <= 255:
            raise ValueError(f"sysid must be between 1 and 255, got {self.sysid}")
        if not (self.speedup > 0 and math.isfinite(self.speedup)):
            raise ValueError(f"speedup must be > 0, got {self.speedup}")
        if self.plant not in PLANT_KINDS:
            raise ValueError(f"plant must be one of {', '.join(PLANT_KINDS)}, got {self.plant!r}")
        if self.airframe is not None:
            airframe_by_name(self.airframe)
        elif not self.wind.calm:
            raise ValueError("wind acts through an airframe's drag: choose an airframe")
        self.link.validate()
        if not 10 <= self.loop_rate_hz <= 2000:
            raise ValueError(f"loop_rate_hz must be between 10 and 2000, got {self.loop_rate_hz}")
        for name in ("position_rate_hz", "arm_delay_s", "setpoint_timeout_s"):
            v = getattr(self, name)
            if v is not None and not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if not self.process_noise >= 0:
            raise ValueError(f"process_noise must be >= 0, got {self.process_noise}")
        if not self.truth_rate_hz > 0:
            raise ValueError(f"truth_rate_hz must be > 0, got {self.truth_rate_hz}")


@dataclass(frozen=True)
class Truth:
    """The true state at simulated time ``t_s`` (NED, m, m/s, m/s^2, rad)."""

    t_s: float
    position: np.ndarray
    velocity: np.ndarray
    accel_cmd: np.ndarray
    yaw_rad: float
    mode: str
    armed: bool
    on_ground: bool


TRUTH_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "ax_m_s2", "ay_m_s2",
                 "az_m_s2", "yaw_rad", "mode", "armed", "on_ground")


class Emulator:
    """The running emulator. ``await start()`` opens the socket and starts the clock."""

    def __init__(self, config: EmulatorConfig | None = None, **overrides):
        config = config or EmulatorConfig()
        for k, v in overrides.items():
            if not hasattr(config, k):
                raise TypeError(f"unknown EmulatorConfig field {k!r}")
            setattr(config, k, v)
        config.validate()
        self.config = config
        self._signing_key = load_signing_key(config.signing_key) if config.signing_key else None
        self.flavour = fl.FLAVOURS[config.autopilot]
        self.params = config.vehicle or VehicleParams.for_flavour(config.autopilot)
        if config.airframe is not None:
            af = airframe_by_name(config.airframe)
            self.params = replace(self.params, dead_time_s=af.dead_time_s,
                                  max_accel_m_s2=af.horizontal.max_accel_m_s2)
        rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(config.seed).spawn(4)]
        self._rng_up, self._rng_down, rng_plant, rng_sensor = rngs
        self._counters: collections.Counter = collections.Counter()
        self.vehicle = Vehicle(self.params, config.plant, process_noise=config.process_noise,
                               disturbances=config.disturbances,
                               seed=int(rng_plant.integers(2**31)), airframe=config.airframe,
                               wind=config.wind, step_s=1.0 / config.loop_rate_hz)
        self.autopilot = Autopilot(
            self.flavour, self.vehicle, self._send_down, sysid=config.sysid, compid=config.compid,
            position_rate_hz=config.position_rate_hz, arm_delay_s=config.arm_delay_s,
            setpoint_timeout_s=config.setpoint_timeout_s, home=config.home,
            unix_boot_s=time.time(), sensor_noise=tuple(config.sensor_noise), rng=rng_sensor,
            counters=self._counters, loop_rate_hz=config.loop_rate_hz, ekf_origin_s=config.ekf_origin_s)
        self.clock: SimClock | None = None
        self.endpoint = None
        self.gcs_endpoint = None
        self.uplink: LinkDirection | None = None
        self.downlink: LinkDirection | None = None
        self._dt = 1.0 / config.loop_rate_hz
        self._tick_index = 0
        self._tick_handle = None
        self._waiters: list = []
        self._truth_file = None
        self._truth_every = max(1, int(round(config.loop_rate_hz / config.truth_rate_hz)))
        self._last_truth_flush = 0.0
        self._running = False
        self.stopped = asyncio.Event()

    # -- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        cfg = self.config
        self.endpoint = await open_endpoint(cfg.connect, source_system=cfg.sysid,
                                            source_component=cfg.compid, on_message=self._on_rx,
                                            tlog=cfg.tlog_path)
        if cfg.gcs_connect is not None:
            self.gcs_endpoint = await open_endpoint(
                cfg.gcs_connect, source_system=cfg.sysid, source_component=cfg.compid,
                on_message=lambda rx: self._on_rx(rx, direct=True))
        if self._signing_key is not None:
            for ep in (self.endpoint, self.gcs_endpoint):
                if ep is not None:
                    ep.setup_signing(self._signing_key, sign_outgoing=True)
        if cfg.truth_path:
            self._truth_file = open(cfg.truth_path, "w", buffering=1 << 16)
            self._truth_file.write(",".join(TRUTH_COLUMNS) + "\n")
        self.clock = SimClock(cfg.speedup)
        L = cfg.link
        self.uplink = LinkDirection("up", L.latency_up_s, L.jitter_s, L.loss_up, self._rng_up,
                                    self.clock, self.autopilot.handle, self._counters)
        self.downlink = LinkDirection("down", L.latency_down_s, L.jitter_s, L.loss_down,
                                      self._rng_down, self.clock, self._transmit, self._counters)
        self._running = True
        self._on_tick()

    async def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        if self._tick_handle is not None:
            self._tick_handle.cancel()
        for link in (self.uplink, self.downlink):
            link.close()
        await self.endpoint.close()
        if self.gcs_endpoint is not None:
            await self.gcs_endpoint.close()
        if self._truth_file is not None:
            self._truth_file.close()
        for _, fut in self._waiters:
            if not fut.done():
                fut.cancel()
        self.stopped.set()

    async def run(self, duration_s: float | None = None,
                  stop_event: asyncio.Event | None = None) -> None:
        """start(), run until ``duration_s`` simulated seconds or ``stop_event``, stop()."""
        await self.start()
        try:
            waits = []
            if duration_s is not None:
                waits.append(asyncio.ensure_future(
                    self.wait_for(lambda e: e.now() >= duration_s, timeout_s=None)))
            if stop_event is not None:
                waits.append(asyncio.ensure_future(stop_event.wait()))
            if waits:
                done, pending = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
                for p in pending:
                    p.cancel()
            else:
                await asyncio.Event().wait()
        finally:
            await self.stop()

    async def __aenter__(self) -> "Emulator":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    # -- the main loop -------------------------------------------------------------------------
    def _on_tick(self) -> None:
        if not self._running:
            return
        now = self.clock.now() + TIMER_LEAD_S * self.clock.speedup
        n = 0
        ap = self.autopilot
        while self._tick_index * self._dt <= now and n < 1000:
            t = self._tick_index * self._dt
            ap.tick(t)
            if self._truth_file is not None and self._tick_index % self._truth_every == 0:
                self._write_truth(t)
            self._tick_index += 1
            n += 1
        if n > 1:
            self._counters["ticks_late"] += n - 1
        if self._waiters:
            self._check_waiters()
        loop = asyncio.get_running_loop()
        self._tick_handle = loop.call_at(
            self.clock.to_mono_s(self._tick_index * self._dt) - TIMER_LEAD_S, self._on_tick)

    def _write_truth(self, t: float) -> None:
        tr = self.truth()
        p, v, a = tr.position, tr.velocity, tr.accel_cmd
        self._truth_file.write(
            f"{t:.4f},{p[0]:.5f},{p[1]:.5f},{p[2]:.5f},{v[0]:.5f},{v[1]:.5f},{v[2]:.5f},"
            f"{a[0]:.4f},{a[1]:.4f},{a[2]:.4f},{tr.yaw_rad:.5f},{tr.mode},{int(tr.armed)},"
            f"{int(tr.on_ground)}\n")
        if t - self._last_truth_flush >= 1.0:
            self._truth_file.flush()
            self._last_truth_flush = t

    def _check_waiters(self) -> None:
        keep = []
        for pred, fut in self._waiters:
            if fut.done():
                continue
            try:
                ok = pred(self)
            except Exception as exc:
                fut.set_exception(exc)
                continue
            if ok:
                fut.set_result(True)
            else:
                keep.append((pred, fut))
        self._waiters = keep

    async def wait_for(self, predicate, timeout_s: float | None = 10.0) -> None:
        """Wait (checked after every main-loop wake-up) until ``predicate(emulator)`` is true;
        ``timeout_s`` is wall seconds (raises ``asyncio.TimeoutError``)."""
        if predicate(self):
            return
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((predicate, fut))
        await asyncio.wait_for(fut, timeout_s)

    # -- links ---------------------------------------------------------------------------------
    def _on_rx(self, rx: Received, direct: bool = False) -> None:
        msg = rx.msg
        if msg.get_srcSystem() == self.config.sysid and msg.get_srcComponent() == self.config.compid:
            self._counters["ignored.own_echo"] += 1
            return
        t = self.clock.from_mono_ns(rx.rx_ns)
        if direct:
            self._counters["gcs.rx"] += 1
            self.autopilot.handle(msg, t)
        else:
            self.uplink.offer(msg, t)

    def _send_down(self, msg, t: float) -> None:
        if self.endpoint is None or not self._running:
            return
        frame = self.endpoint.encode(msg)
        self.downlink.offer(frame, t)
        if self.gcs_endpoint is not None:
            self.gcs_endpoint.send_bytes(frame)

    def _transmit(self, frame: bytes, t: float) -> None:
        self.endpoint.send_bytes(frame)

    # -- observation ---------------------------------------------------------------------------
    def now(self) -> float:
        """Simulated time now (s since boot)."""
        return self.clock.now() if self.clock is not None else 0.0

    @property
    def local_address(self) -> tuple | None:
        return self.endpoint.local_address if self.endpoint is not None else None

    def truth(self) -> Truth:
        """The true state as of the last main-loop tick (not what the telemetry says)."""
        v, ap = self.vehicle, self.autopilot
        return Truth(v.t, v.position.copy(), v.velocity.copy(), v.accel_cmd.copy(), v.yaw,
                     ap.mode.name, ap.armed, v.on_ground)

    def counters(self) -> dict:
        """Flat counters: endpoint (rx_messages = received, malformed.<reason>, tx_*), link
        model (link.up|down.offered/dropped/delivered), autopilot (setpoints_received,
        setpoints_valid, setpoints_applied, ignored.<reason>, commands, ...)."""
        out = dict(self.endpoint.counters) if self.endpoint is not None else {}
        out.update(self._counters)
        out["received"] = out.get("rx_messages", 0)
        out["malformed"] = sum(v for k, v in out.items() if k.startswith("malformed."))
        return out

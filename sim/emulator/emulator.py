"""The SITL emulator: socket <-> link model <-> autopilot + vehicle, on one asyncio loop; or a
fleet of them (``vehicles=N``) in one process.

In-process use (tests, ``daif-mav demo``)::

    emu = Emulator(EmulatorConfig(connect="udpout:127.0.0.1:14540", autopilot="px4"))
    await emu.start()
    ...                       # emu.truth(), emu.counters(), emu.local_address, emu.now()
    await emu.wait_for(lambda e: e.truth().position[2] < -2.0, timeout_s=10)
    await emu.stop()

Time: simulated seconds since boot, ``speedup`` times the loop's clock (:mod:`daif_mav.link.timebase`:
wall time, or on a :class:`daif_mav.link.lockstep.LockstepLoop` its simulated clock). Latencies, durations, the
setpoint timeout and the arm delay are simulated seconds; so is every MAVLink timestamp sent.

A fleet (``vehicles=N``): system ids ``sysid .. sysid+N-1``, each aircraft with its own autopilot
state machine, link model (seeded ``seed + index``), home (a grid ``spacing_m`` apart, see
:func:`fleet_offsets`) and noise; their physics is one :class:`VehicleBatch` stepped together,
every link's items wait on one shared :class:`DeliveryQueue` (one timer). Wirings:

* ``shared``: one endpoint for all, as behind a MAVLink router: each aircraft's messages carry
  its own system id (and sequence numbers); a message addressed to ``target_system`` S reaches
  aircraft S only, one with target 0 or no target field (HEARTBEAT, TIMESYNC) reaches all, one
  for a system not in the fleet is dropped (counted ``routed.unknown_target``).
* ``per-port``: one endpoint per aircraft, the ``connect`` port moved as real multi-instance
  SITL moves it (:func:`instance_connection`: PX4 ``-i i`` port + i, ArduPilot ``-I i``
  port + 10 i).

The GCS port (``gcs_connect``) is one for the fleet in both wirings (as every PX4 instance's GCS
link goes to 14550). ``per_vehicle``: per-aircraft overrides of config fields (``link``,
``arm_delay_s``, ``disturbances``, ...); ``faults``: :class:`Fault` s.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import math
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from daif_mav.link import Received, mavlink, open_endpoint, parse_connection, timebase
from daif_mav.link.frames import encode_message
from daif_mav.link.transports import UDP_DRAIN_MAX
from daif_mav.link.signing import load_signing_key

from . import flavours as fl
from .autopilot import Autopilot, Home, Packed
from daif_mav.link.linkmodel import DeliveryQueue, LinkDirection, LinkParams, SimClock
from .vehicle import PLANT_KINDS, VehicleBatch, VehicleParams
from daif_mav.sim.airframes import airframe as airframe_by_name
from daif_mav.sim.wind import CALM, Wind

WIRINGS = ("shared", "per-port")
FAULT_KINDS = ("link-down", "reboot", "takeover", "refuse-arm")
#: the most wall time one main-loop wake-up spends catching up on late ticks before it lets
#: the event loop read the sockets (the rest follows at once)
TICK_BUDGET_S = 0.02
FLEET_SOCKET_BUFFER_BYTES = 1 << 22
REBOOT_DOWN_S = 3.0  # a reboot's silence when none is given (PX4 SITL is back in ~2-3 s)
#: per-port wiring: how far each instance's port moves (PX4 -i: +1; ArduPilot -I: +10)
INSTANCE_PORT_STEP = {"px4": 1, "ardupilot": 10}
#: PX4's px4-rc.mavlink: instances above 9 all send to 14549 (the port of instance 9)
PX4_LAST_OWN_PORT_INSTANCE = 9


@dataclass(frozen=True)
class Fault:
    """A scripted fault of one aircraft (simulated seconds):

    * ``link-down``: its link drops everything sent in [at_s, at_s + duration_s), both ways
      (the GCS port is not affected);
    * ``reboot``: at at_s its autopilot power-cycles (:meth:`Autopilot.reboot`), silent for
      ``duration_s`` (the command line's default: :data:`REBOOT_DOWN_S`);
    * ``takeover``: at at_s its operator switches it to the hold mode (PX4 Hold, Copter LOITER);
    * ``refuse-arm``: it refuses to arm (its arm delay is infinite; the refusal of a missing
      position estimate).
    """

    sysid: int
    kind: str
    at_s: float = 0.0
    duration_s: float = 0.0


def fleet_offsets(n: int, spacing_m: float) -> list[tuple[float, float]]:
    """(north, east) m of each aircraft's home from the first's: a grid of ceil(sqrt(n))
    columns eastwards, rows northwards, ``spacing_m`` apart (n <= 3: a line eastwards)."""
    cols = max(1, math.ceil(math.sqrt(n))) if n > 3 else n
    return [((i // cols) * spacing_m, (i % cols) * spacing_m) for i in range(n)]


def instance_connection(connect: str, flavour: str, index: int) -> str:
    """The connection of instance ``index`` in the per-port wiring: ``connect``'s port + index
    (PX4 multi-instance SITL, px4-rc.mavlink: instance i's offboard link sends to UDP
    14540 + i, and every instance from 10 on to 14549, so those share the port of instance 9;
    sysid i + 1) or + 10 index (ArduPilot ``-I i`` moves every port by 10 i: TCP 5760 + 10 i;
    its sysid stays 1 unless ``--sysid`` sets it, here it is SYSID + i). Port 0 (a free port)
    stays 0 for every instance."""
    spec = parse_connection(connect)
    if spec.kind == "serial":
        raise ValueError("the per-port wiring needs a UDP or TCP connection, not a serial port")
    if spec.port == 0:
        return str(spec)
    if flavour == "px4":
        index = min(index, PX4_LAST_OWN_PORT_INSTANCE)
    port = spec.port + INSTANCE_PORT_STEP[flavour] * index
    if port > 65535:
        raise ValueError(f"instance {index} would need port {port} (> 65535)")
    return str(dataclasses.replace(spec, port=port))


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
    ``vehicles``, ``wiring``, ``spacing_m``, ``per_vehicle``, ``faults``: a fleet (module
    docstring); ``sysid`` is the first aircraft's.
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
    vehicles: int = 1
    wiring: str = "shared"
    spacing_m: float = 5.0
    per_vehicle: list = field(default_factory=list)  # [{field: value}] per aircraft, or empty
    faults: list = field(default_factory=list)

    #: fields an aircraft of a fleet may have of its own (``per_vehicle``)
    PER_VEHICLE_FIELDS = ("link", "vehicle", "sensor_noise", "disturbances", "wind",
                          "position_rate_hz", "arm_delay_s", "setpoint_timeout_s", "ekf_origin_s")

    def sysids(self) -> list[int]:
        return list(range(int(self.sysid), int(self.sysid) + int(self.vehicles)))

    def for_vehicle(self, index: int) -> "EmulatorConfig":
        """Aircraft ``index`` as a one-vehicle config: its system id, seed (seed + index; its
        turbulence's own seed too), home
        (moved by :func:`fleet_offsets`), connection (per-port wiring), overrides and faults
        (refuse-arm: an infinite arm delay)."""
        n_off, e_off = fleet_offsets(self.vehicles, self.spacing_m)[index]
        lat, lon, alt = self.home.to_global(n_off, e_off, 0.0)
        sysid = int(self.sysid) + index
        over = dict(self.per_vehicle[index]) if self.per_vehicle else {}
        if any(f.sysid == sysid and f.kind == "refuse-arm" for f in self.faults):
            over["arm_delay_s"] = math.inf
        connect = (instance_connection(self.connect, self.autopilot, index)
                   if self.wiring == "per-port" else self.connect)
        tb = self.wind.turbulence
        if "wind" not in over and tb is not None and tb.seed is not None:  # its own turbulence
            over["wind"] = dataclasses.replace(
                self.wind, turbulence=dataclasses.replace(tb, seed=tb.seed + index))
        return dataclasses.replace(
            self, sysid=sysid, seed=self.seed + index, home=Home(lat, lon, alt), connect=connect,
            vehicles=1, per_vehicle=[], faults=[f for f in self.faults if f.sysid == sysid],
            **over)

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
        n = int(self.vehicles)
        if n != self.vehicles or not 1 <= n <= 255 or int(self.sysid) + n - 1 > 255:
            raise ValueError(f"vehicles must be an integer with sysid + vehicles - 1 <= 255, got "
                             f"{self.vehicles} vehicles from sysid {self.sysid}")
        if self.wiring not in WIRINGS:
            raise ValueError(f"wiring must be one of {', '.join(WIRINGS)}, got {self.wiring!r}")
        if not (self.spacing_m >= 0 and math.isfinite(self.spacing_m)):
            raise ValueError(f"spacing_m must be >= 0, got {self.spacing_m}")
        if self.per_vehicle and len(self.per_vehicle) != n:
            raise ValueError(f"per_vehicle needs one entry per vehicle ({n}), got "
                             f"{len(self.per_vehicle)}")
        for over in self.per_vehicle:
            bad = set(over) - set(self.PER_VEHICLE_FIELDS)
            if bad:
                raise ValueError(f"per_vehicle: not a per-vehicle field: {', '.join(sorted(bad))}")
        ids = self.sysids()
        for f in self.faults:
            if f.sysid not in ids:
                raise ValueError(f"fault for sysid {f.sysid}: not in the fleet ({ids[0]}..{ids[-1]})")
            if f.kind not in FAULT_KINDS:
                raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {f.kind!r}")
            if not (f.at_s >= 0 and f.duration_s >= 0 and math.isfinite(f.at_s)):
                raise ValueError(f"fault times must be >= 0, got {f}")
        if n > 1 or self.per_vehicle:
            for i in range(n):
                cfg = self.for_vehicle(i)  # each aircraft's own values, checked the same way
                cfg.link.validate()
                if cfg.airframe is None and not cfg.wind.calm:
                    raise ValueError(f"wind of sysid {cfg.sysid} acts through an airframe's drag: "
                                     "choose an airframe")
                for name in ("position_rate_hz", "setpoint_timeout_s", "ekf_origin_s"):
                    v = getattr(cfg, name)
                    if v is not None and not (v >= 0 and math.isfinite(v)):
                        raise ValueError(f"{name} of sysid {cfg.sysid} must be >= 0, got {v}")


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


class Aircraft:
    """One aircraft of the emulator: its config (:meth:`EmulatorConfig.for_vehicle`), vehicle,
    autopilot, counters, links and endpoint (shared in the shared wiring)."""

    def __init__(self, config: EmulatorConfig, vehicle, autopilot: Autopilot, counters,
                 rng_up, rng_down):
        self.config, self.sysid = config, config.sysid
        self.vehicle, self.autopilot, self.counters = vehicle, autopilot, counters
        self.rng_up, self.rng_down = rng_up, rng_down
        self.uplink: LinkDirection | None = None
        self.downlink: LinkDirection | None = None
        self.endpoint = None
        self.encoder = None  # the MAVLink encoder of its messages (its ids and sequence)


class Emulator:
    """The running emulator (one aircraft or a fleet). ``await start()`` opens the socket(s) and
    starts the clock. ``vehicle``, ``autopilot``, ``uplink``, ``downlink``, ``truth()``: the
    first aircraft's; ``aircraft`` / ``by_sysid``: all of them."""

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
        n = config.vehicles
        cfgs = [config.for_vehicle(i) for i in range(n)]
        self._counters: collections.Counter = collections.Counter()  # the fleet's own
        seeded = []
        for c in cfgs:
            rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(c.seed).spawn(4)]
            seeded.append((rngs, int(rngs[2].integers(2**31))))
        params = [c.vehicle or VehicleParams.for_flavour(c.autopilot) for c in cfgs]
        if config.airframe is not None:  # the preset's dead time and acceleration limit
            af = airframe_by_name(config.airframe)
            params = [dataclasses.replace(p, dead_time_s=af.dead_time_s,
                                          max_accel_m_s2=af.loops.horizontal.accel_max_m_s2)
                      for p in params]
        self.params = params[0]
        self.batch = VehicleBatch(params, config.plant, process_noise=config.process_noise,
                                  disturbances=[list(c.disturbances) for c in cfgs] if n > 1
                                  else list(config.disturbances),
                                  seeds=[seed for _, seed in seeded], airframe=config.airframe,
                                  wind=[c.wind for c in cfgs], step_s=1.0 / config.loop_rate_hz)
        unix_boot_s = timebase.unix_ns() / 1e9
        self.aircraft: list[Aircraft] = []
        for c, v, ((rng_up, rng_down, _, rng_sensor), _) in zip(cfgs, self.batch.vehicles, seeded):
            counters = self._counters if n == 1 else collections.Counter()
            ac = Aircraft(c, v, None, counters, rng_up, rng_down)
            ac.autopilot = Autopilot(
                self.flavour, v, partial(self._send_down, ac), sysid=c.sysid,
                compid=config.compid, position_rate_hz=c.position_rate_hz,
                arm_delay_s=c.arm_delay_s, setpoint_timeout_s=c.setpoint_timeout_s, home=c.home,
                unix_boot_s=unix_boot_s, sensor_noise=tuple(c.sensor_noise), rng=rng_sensor,
                counters=counters, loop_rate_hz=config.loop_rate_hz, ekf_origin_s=c.ekf_origin_s)
            self.aircraft.append(ac)
        self.by_sysid = {ac.sysid: ac for ac in self.aircraft}
        self._autopilots = [ac.autopilot for ac in self.aircraft]
        self.vehicle, self.autopilot = self.aircraft[0].vehicle, self.aircraft[0].autopilot
        self._faults = sorted((f for f in config.faults if f.kind in ("reboot", "takeover")),
                              key=lambda f: f.at_s)
        self.clock: SimClock | None = None
        self.endpoint = None
        self.endpoints: list = []
        self.gcs_endpoint = None
        self._dt = 1.0 / config.loop_rate_hz
        self._tick_index = 0
        self._tick_handle = None
        self._waiters: list = []
        self._truth_file = None
        self._truth_every = max(1, int(round(config.loop_rate_hz / config.truth_rate_hz)))
        self._last_truth_flush = 0.0
        self._running = False
        self.stopped = asyncio.Event()
        #: no main-loop tick after this simulated time (a run of ``duration_s``: a late wake-up
        #: catching up does not fly past the end)
        self.end_s = math.inf

    @property
    def uplink(self) -> LinkDirection | None:
        return self.aircraft[0].uplink

    @property
    def downlink(self) -> LinkDirection | None:
        return self.aircraft[0].downlink

    # -- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        cfg = self.config
        fleet = len(self.aircraft) > 1
        first = self.aircraft[0]
        drain = UDP_DRAIN_MAX if fleet else 0  # a fleet's setpoints come in bursts
        try:
            if cfg.wiring == "per-port" and fleet:
                for ac in self.aircraft:
                    tlog = (None if cfg.tlog_path is None
                            else _with_suffix(cfg.tlog_path, f".{ac.sysid}"))
                    ac.endpoint = await open_endpoint(
                        ac.config.connect, source_system=ac.sysid, source_component=cfg.compid,
                        on_message=partial(self._on_rx, only=ac), tlog=tlog, udp_drain=drain)
                    self.endpoints.append(ac.endpoint)
            else:
                ep = await open_endpoint(cfg.connect, source_system=cfg.sysid,
                                         source_component=cfg.compid, on_message=self._on_rx,
                                         tlog=cfg.tlog_path, udp_drain=drain)
                self.endpoints.append(ep)
                for ac in self.aircraft:
                    ac.endpoint = ep
            self.endpoint = first.endpoint
            if cfg.gcs_connect is not None:
                self.gcs_endpoint = await open_endpoint(
                    cfg.gcs_connect, source_system=cfg.sysid, source_component=cfg.compid,
                    on_message=partial(self._on_rx, direct=True))
        except BaseException:
            for ep in self.endpoints + [self.gcs_endpoint]:
                if ep is not None:
                    await ep.close()
            raise
        if fleet:  # a fleet's telemetry leaves in bursts (every vehicle's ATTITUDE at once)
            for ep in self.endpoints + [self.gcs_endpoint]:
                if ep is not None:
                    ep.set_socket_buffers(FLEET_SOCKET_BUFFER_BYTES)
        if self._signing_key is not None:
            for ep in self.endpoints + [self.gcs_endpoint]:
                if ep is not None:
                    ep.setup_signing(self._signing_key, sign_outgoing=True)
        for ac in self.aircraft:
            if ac.endpoint.mav.srcSystem == ac.sysid:
                ac.encoder = ac.endpoint.mav
            else:  # another system on the shared endpoint: its own ids and sequence
                ac.encoder = mavlink.MAVLink(None, srcSystem=ac.sysid, srcComponent=cfg.compid)
                ac.encoder.signing = ac.endpoint.mav.signing
        if cfg.truth_path:
            self._truth_file = open(cfg.truth_path, "w", buffering=1 << 16)
            self._truth_file.write(",".join(("sysid",) * fleet + TRUTH_COLUMNS) + "\n")
        self.clock = SimClock(cfg.speedup)
        queue = DeliveryQueue(self.clock)  # one timer for every link of the fleet
        for ac in self.aircraft:
            L = ac.config.link
            ac.uplink = LinkDirection("up", L.latency_up_s, L.jitter_s, L.loss_up, ac.rng_up,
                                      self.clock, ac.autopilot.handle, ac.counters, queue,
                                      trace=L.trace_up)
            ac.downlink = LinkDirection("down", L.latency_down_s, L.jitter_s, L.loss_down,
                                        ac.rng_down, self.clock, partial(_transmit, ac),
                                        ac.counters, queue, trace=L.trace_down)
            for f in ac.config.faults:
                if f.kind == "link-down":
                    for link in (ac.uplink, ac.downlink):
                        link.outages.append((f.at_s, f.at_s + f.duration_s))
        self._running = True
        self._on_tick()

    async def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        if self._tick_handle is not None:
            self._tick_handle.cancel()
        for ac in self.aircraft:
            for link in (ac.uplink, ac.downlink):
                link.close()
        for ep in self.endpoints:
            await ep.close()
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
                self.end_s = duration_s
                waits.append(asyncio.ensure_future(
                    self.wait_for(lambda e: e.ticked_s >= duration_s, timeout_s=None)))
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
        lead = self.clock.lead_s
        now = self.clock.now() + self.clock.slack_s * self.clock.speedup
        n = 0
        aps, batch, faults = self._autopilots, self.batch, self._faults
        # behind: catch up, but let input in (the loop's clock: a lockstep tick is never late)
        budget_end = timebase.monotonic() + TICK_BUDGET_S
        now = min(now, self.end_s)
        while self._tick_index * self._dt <= now and (n == 0 or timebase.monotonic() < budget_end):
            t = self._tick_index * self._dt
            for ap in aps:
                ap.tick_before(t)
            batch.step(t, [ap.armed for ap in aps])  # every aircraft's physics at once
            for ap in aps:
                ap.tick_after(t)
            while faults and faults[0].at_s <= t:
                self._apply(faults.pop(0), t)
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
            self.clock.to_mono_s(self._tick_index * self._dt) - lead, self._on_tick)

    def _apply(self, fault: Fault, t: float) -> None:
        ap = self.by_sysid[fault.sysid].autopilot
        if fault.kind == "reboot":
            ap.reboot(t, fault.duration_s)
        elif fault.kind == "takeover":
            ap.take_over()

    def _write_truth(self, t: float) -> None:
        fleet = len(self.aircraft) > 1
        for ac in self.aircraft:
            tr = self.truth(ac.sysid)
            p, v, a = tr.position, tr.velocity, tr.accel_cmd
            self._truth_file.write(
                f"{f'{ac.sysid},' if fleet else ''}"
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
    def _on_rx(self, rx: Received, direct: bool = False, only: Aircraft | None = None) -> None:
        """A message from a socket, to the aircraft it is for: ``only`` (its own port), or by
        ``target_system`` (shared endpoint, GCS port), everything to a lone aircraft."""
        msg = rx.msg
        if msg.get_srcComponent() == self.config.compid and msg.get_srcSystem() in self.by_sysid:
            self._counters["ignored.own_echo"] += 1
            return
        if only is not None or len(self.aircraft) == 1:
            to = (only or self.aircraft[0],)
        else:
            target = getattr(msg, "target_system", 0)
            if target == 0:
                to = self.aircraft
            elif target in self.by_sysid:
                to = (self.by_sysid[target],)
            else:
                self._counters["routed.unknown_target"] += 1
                return
        t = self.clock.from_mono_ns(rx.rx_ns)
        for ac in to:
            if direct:
                ac.counters["gcs.rx"] += 1
                ac.autopilot.handle(msg, t)
            else:
                ac.uplink.offer(msg, t)

    def _send_down(self, ac: Aircraft, msg, t: float) -> None:
        if ac.encoder is None or not self._running:
            return
        if type(msg) is Packed:
            frame = msg.packer.pack(ac.encoder, *msg.fields)
        else:
            frame = encode_message(ac.encoder, msg)
        ac.downlink.offer(frame, t)
        if self.gcs_endpoint is not None:
            self.gcs_endpoint.send_bytes(frame)

    # -- observation ---------------------------------------------------------------------------
    @property
    def ticked_s(self) -> float:
        """Simulated time of the last main-loop tick run (behind :meth:`now` while a busy host
        keeps the loop catching up)."""
        return (self._tick_index - 1) * self._dt

    def now(self) -> float:
        """Simulated time now (s since boot)."""
        return self.clock.now() if self.clock is not None else 0.0

    @property
    def local_address(self) -> tuple | None:
        return self.endpoint.local_address if self.endpoint is not None else None

    def layout(self) -> list[dict]:
        """Which system id is on which endpoint (bound address once started), its home and
        offset from the first aircraft's, its link."""
        out = []
        for ac, (n_off, e_off) in zip(self.aircraft, fleet_offsets(len(self.aircraft),
                                                                   self.config.spacing_m)):
            c, L = ac.config, ac.config.link
            bound = ac.endpoint.local_address if ac.endpoint is not None else None
            out.append({"sysid": ac.sysid, "connect": c.connect,
                        "bound": list(bound) if bound else None,
                        "home": [c.home.lat_deg, c.home.lon_deg, c.home.alt_m],
                        "home_offset_ned_m": [n_off, e_off, 0.0],
                        "latency_up_s": L.latency_up_s, "latency_down_s": L.latency_down_s,
                        "jitter_s": L.jitter_s, "loss_up": L.loss_up, "loss_down": L.loss_down,
                        "trace_up": L.trace_up and L.trace_up.name, "trace_down": L.trace_down and L.trace_down.name,
                        "faults": [dataclasses.asdict(f) for f in c.faults]})
        return out

    def truth(self, sysid: int | None = None) -> Truth:
        """The true state (of the first aircraft or ``sysid``) as of the last main-loop tick (not
        what the telemetry says), in that aircraft's local frame (origin at its home)."""
        ac = self.aircraft[0] if sysid is None else self.by_sysid[sysid]
        v, ap = ac.vehicle, ac.autopilot
        return Truth(v.t, v.position.copy(), v.velocity.copy(), v.accel_cmd.copy(), v.yaw,
                     ap.mode.name, ap.armed, v.on_ground)

    def counters(self, sysid: int | None = None) -> dict:
        """Flat counters: endpoint (rx_messages = received, malformed.<reason>, tx_*), link
        model (link.up|down.offered/dropped/outage/delivered), autopilot (setpoints_received,
        setpoints_valid, setpoints_applied, ignored.<reason>, commands, ...). A fleet: the sums
        over its aircraft and endpoints, or those of aircraft ``sysid`` (with its own
        endpoint's in the per-port wiring)."""
        if len(self.aircraft) == 1 or sysid is not None:
            ac = self.aircraft[0] if sysid is None else self.by_sysid[sysid]
            own_ep = len(self.aircraft) == 1 or self.config.wiring == "per-port"
            out = dict(ac.endpoint.counters) if ac.endpoint is not None and own_ep else {}
            out.update(ac.counters)
        else:
            total: collections.Counter = collections.Counter()
            for ep in self.endpoints:
                total.update(ep.counters)
            for ac in self.aircraft:
                total.update(ac.counters)
            total.update(self._counters)
            out = dict(total)
        out["received"] = out.get("rx_messages", 0)
        out["malformed"] = sum(v for k, v in out.items() if k.startswith("malformed."))
        return out


def _transmit(ac: Aircraft, frame: bytes, t: float) -> None:
    ac.endpoint.send_bytes(frame)


def _with_suffix(path: str, suffix: str) -> str:
    """``a/b.tlog`` + ``.3`` -> ``a/b.3.tlog``."""
    stem, dot, ext = path.rpartition(".")
    return f"{stem}{suffix}.{ext}" if dot and "/" not in ext else path + suffix

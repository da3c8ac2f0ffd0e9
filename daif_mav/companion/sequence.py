"""One vehicle's flight sequence, as an explicit table of phases (:data:`FlightSequence.PHASES`).

:class:`FlightSequence` owns what happens between the autopilot's first HEARTBEAT and the
final hold: readiness (a position estimate, TIMESYNC, the mission's origin, with what the
autopilot says it waits for), the model flown (:func:`profile_for` and the autopilot's
parameters), getting airborne in the setpoint mode (``--arm``: arm, take off, switch mode;
otherwise the operator does it), tracking until stopped, and :meth:`FlightSequence.finish`:
the hold (or the mission's end action) on every exit path.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math

import numpy as np

from daif_mav.core.autopilot import MODEL_PARAMS
from daif_mav.core.profiles import PROFILES, Profile, flies_autopilot_model
from daif_mav.errors import CompanionError
from daif_mav.link import mavlink as mav
from daif_mav.link import modes, timebase

from .flight import DONE, HOLDING, PREPARING, TAKING_OFF, TRACKING, WAITING
from .offboard import mask_for
from .parameters import model_from_parameters

#: an autopilot silent for this long (s) while the companion waits for it to be ready is gone
SILENT_AUTOPILOT_S = 5.0


def profile_for(cfg, flavour: str) -> Profile:
    """The built-in profile of ``flavour`` and ``--setpoint``, with ``--profile FILE``'s dead
    time and lag, then ``--model-lag`` / ``--model-dead-time`` and the gain options over it."""
    prof = PROFILES[(flavour, cfg.setpoint)]
    changes = {}
    if cfg.profile_values is not None:  # --profile FILE (validated with the options)
        changes["lag_s"], changes["dead_time_s"] = cfg.profile_values["lag_s"], cfg.profile_values["dead_time_s"]
    if cfg.model_lag is not None:
        changes["lag_s"] = cfg.model_lag
    if cfg.model_dead_time is not None:
        changes["dead_time_s"] = cfg.model_dead_time
    for name in ("k1", "k2", "disturbance_rw"):
        if getattr(cfg, name) is not None:   # on either model
            changes[name] = changes[f"autopilot_{name}"] = getattr(cfg, name)
    return dataclasses.replace(prof, **changes) if changes else prof


class FlightSequence:
    """The sequence of ``vehicle`` (a :class:`~daif_mav.companion.vehicle.Vehicle`): its own
    task, phase by phase; each step may raise :class:`CompanionError` (not ready, refused)."""

    #: (phase entered, what the step waits for or does, its method)
    PHASES = (
        (WAITING, "the autopilot's first HEARTBEAT", "heard"),
        (PREPARING, "a position estimate, the clock, the mission", "get_ready"),
        (PREPARING, "the model and the flight built", "build_flight"),
        (PREPARING, "airborne in the setpoint mode", "get_airborne"),
        (TRACKING, "tracking until stopped", "track"),
    )

    def __init__(self, vehicle):
        self.v = vehicle
        self.ready_by = math.inf      # monotonic s: --ready-timeout from the first HEARTBEAT
        self.profile: Profile | None = None
        #: get_airborne arms and takes off itself (--arm; ``--serve`` clears it for a hand-back)
        self.may_arm = vehicle.cfg.arm

    async def run(self, steps: tuple[str, ...] | None = None) -> None:
        """The phases in order (``steps``: only those methods; default every one)."""
        for phase, _what, step in self.PHASES:
            if steps is not None and step not in steps:
                continue
            if self.v.stopping:
                return
            self.v.phase = phase
            await getattr(self, step)()

    # -- the phases ------------------------------------------------------------------------
    async def heard(self) -> None:
        v = self.v
        await v.heartbeat_seen.wait()  # the companion creates a vehicle on its first HEARTBEAT
        v.say(f"autopilot: system {v.target_sysid}, {v.flavour}, mode {v.mode}")

    async def get_ready(self) -> None:
        v, cfg = self.v, self.v.cfg
        self.ready_by = timebase.monotonic() + cfg.ready_timeout
        await self.wait_ready(lambda: v.telemetry.position is not None, self.ready_by,
                              "a position estimate (LOCAL_POSITION_NED)", request=v.commands.request_streams)
        if cfg.fixed_delay_s is None:
            await self.wait_ready(lambda: v.clock.synced, self.ready_by, "TIMESYNC replies")
            v.say(f"link delay ~{v.clock.one_way_s * 1000:.0f} ms each way (clock rate x{v.clock.rate:.2f})", "delay")
        await v.mission.prepare(self.ready_by)

    async def build_flight(self) -> None:
        v, cfg = self.v, self.v.cfg
        self.profile = await self.autopilot_model(profile_for(cfg, v.flavour))
        if cfg.profile_values is not None:
            v.say(f"model from --profile {cfg.profile}: dead time {self.profile.dead_time_s * 1000:.0f} ms, "
                  f"lag {self.profile.lag_s * 1000:.0f} ms")
        v.flight = v.make_flight(self.profile)
        v.mission.check_start()
        v.offboard.mask = mask_for(v.flight.kind)
        if v.sink is not None:
            v.sink.log_path(self.path_points())

    async def get_airborne(self) -> None:
        v = self.v
        want = modes.SETPOINT_MODE[v.flavour]
        if self.may_arm:
            await self.arm_and_take_off(want)
        else:
            def handed_over() -> bool:
                return v.armed and v.mode == want and v.telemetry.airborne()

            if not handed_over():   # (--serve's hand-back: it already is)
                v.say(f"waiting for the operator: arm, take off, switch to {want}")
                await self.wait(handed_over, 24 * 3600.0, f"{want}, armed and airborne")
            v.supervisor.in_command = True  # from here on, a disarm or a mode we did not ask for is a takeover
        v.supervisor.expected_modes = {want}

    async def track(self) -> None:
        v = self.v
        v.t_track0 = v.telemetry.last_t_s
        v.flight.begin(v.t_track0)
        v.t_track0 += v.mission.begin()  # an approach first: flight time starts after it
        v.say(f"tracking with {v.flight.name} ({self.profile.setpoint} setpoints)", "mode")
        await v.stopped.wait()

    # -- the model ---------------------------------------------------------------------------
    async def autopilot_model(self, profile: Profile) -> Profile:
        """The profile with the autopilot's own model (:mod:`daif_mav.core.autopilot`) built from
        the parameters read from it (the built-in values for any it does not answer, with one
        warning), or as it is (``--model lag``, acceleration setpoints). Recorded in the
        metrics (``autopilot_model``); the PARAM_VALUEs are in the tlog."""
        v, cfg = self.v, self.v.cfg
        model = cfg.model
        if model == "auto" and (cfg.profile_values is not None or cfg.model_lag is not None
                                or cfg.model_dead_time is not None):
            model = "lag"   # an identified or given lag and dead time: the user's model
        if not flies_autopilot_model(model, v.flavour, cfg.setpoint, mission=cfg.is_mission):
            v.metrics.autopilot_model = {"model": "lag", "lag_s": profile.lag_s, "dead_time_s": profile.dead_time_s}
            return profile
        names = MODEL_PARAMS[v.flavour]
        v.parameters.sysid = v.target_sysid or 1
        timeout = max(3.0, 10.0 * (v.clock.rtt_s or 0.0) / max(v.clock.rate, 1e-3))
        read = await v.parameters.read(v.send, names, timeout_s=timeout)
        params, missing = model_from_parameters(v.flavour, read)
        if missing:
            v.say(f"could not read {', '.join(missing)} from the autopilot: built-in values for "
                  f"{'them' if len(missing) > 1 else 'it'}", "info", "WARN")
        if read:
            v.say("autopilot model from its parameters: " + ", ".join(f"{n} {x:g}" for n, x in read.items()))
        v.metrics.autopilot_model = {
            "model": "autopilot", "autopilot": v.flavour, "parameters": read, "missing": missing,
            "dead_time_s": params.dead_time_s, "loop_rate_hz": params.loop_rate_hz,
            "horizontal": dataclasses.asdict(params.horizontal), "vertical": dataclasses.asdict(params.vertical)}
        return dataclasses.replace(profile, autopilot=params)

    def path_points(self) -> np.ndarray:
        """The path's horizontal points for the dashboard (an endless line: its first minute)."""
        path = self.v.flight.path
        if path.extend:
            s = path.state(0.0)[: path.n_axes]
            e = path.state(self.v.cfg.duration or 60.0)[: path.n_axes]
            return np.array([s, e])[:, :2]
        return path.points[:, :2]

    # -- waiting -----------------------------------------------------------------------------
    async def wait(self, predicate, timeout_s: float, what: str) -> None:
        deadline = timebase.monotonic() + timeout_s
        while not predicate():
            if timebase.monotonic() > deadline:
                raise CompanionError(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(0.02)

    def check_alive(self, doing: str) -> None:
        if (timebase.monotonic_ns() - self.v.telemetry.last_heartbeat_ns) / 1e9 > SILENT_AUTOPILOT_S:
            raise CompanionError(f"the autopilot went silent (no HEARTBEAT for {SILENT_AUTOPILOT_S:g} s) while {doing}")

    async def wait_ready(self, predicate, deadline: float, what: str, request=None) -> None:
        """Wait for ``predicate`` until ``deadline`` (monotonic s) while the autopilot keeps
        talking: silent for SILENT_AUTOPILOT_S is an error at once. Every 10 s says what the
        autopilot reports it waits for; ``request()`` is sent at once, whether or not
        ``predicate`` already holds (PX4 streams position unasked, at its own rate), and repeated
        every 5 s while waiting."""
        v = self.v
        if request is not None:
            request()
        next_request = timebase.monotonic() + 5.0
        next_say = timebase.monotonic() + 10.0
        while not predicate():
            now = timebase.monotonic()
            self.check_alive(f"waiting for {what}")
            if now > deadline:
                raise CompanionError(f"autopilot not ready after --ready-timeout {v.cfg.ready_timeout:g} s: "
                                     f"still waiting for {what} ({v.telemetry.readiness()})")
            if request is not None and now >= next_request:
                request()
                next_request = now + 5.0
            if now >= next_say:
                v.say(f"waiting for {what} ({v.telemetry.readiness()})", "info")
                next_say = now + 10.0
            await asyncio.sleep(0.02)

    # -- --arm -------------------------------------------------------------------------------
    async def arm_and_take_off(self, want: str) -> None:
        v, cfg, sup, cmds, tel = self.v, self.v.cfg, self.v.supervisor, self.v.commands, self.v.telemetry
        px4 = v.flavour == "px4"
        # PX4 takes off in its TAKEOFF mode and holds (HOLD) before OFFBOARD; Copter stays in GUIDED
        sup.expected_modes = {want, "TAKEOFF", "HOLD"} if px4 else {want}
        # from its first mode or arm command on, the companion commands the vehicle: a mode it
        # did not ask for (the operator's, even before arming) or a disarm is a takeover
        sup.in_command = True
        if v.flavour == "ardupilot":
            await cmds.set_mode("GUIDED")
        shown = 0
        while True:
            result = await cmds.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if result == mav.MAV_RESULT_ACCEPTED:
                await self.wait(lambda: v.armed, 5.0 + 5 * (v.clock.rtt_s or 0), "the armed HEARTBEAT")
                break
            reason = tel.statustext[-1] if len(tel.statustext) > shown else f"result {result}"
            shown = len(tel.statustext)
            if timebase.monotonic() > self.ready_by:
                raise CompanionError(f"arming refused until --ready-timeout {cfg.ready_timeout:g} s (last: {reason})")
            self.check_alive("arming")
            v.say(f"arming refused ({reason}); retrying", "arm", "WARN")
            await asyncio.sleep(1.0)
        v.phase = TAKING_OFF
        # ArduPilot takes a relative altitude; PX4 an AMSL one (NaN: its MIS_TAKEOFF_ALT)
        alt = cfg.altitude
        if px4:
            alt = tel.home_amsl_m + cfg.altitude if tel.home_amsl_m is not None else math.nan
        result = await cmds.until_accepted(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)
        if result != mav.MAV_RESULT_ACCEPTED:
            raise CompanionError(f"takeoff refused (result {result})")
        v.say(f"taking off to {cfg.altitude:g} m")
        await self.wait(lambda: v.mode == "TAKEOFF" or tel.altitude_m > 0.3, 10.0, "the takeoff")
        # done when at altitude, or when PX4 leaves its TAKEOFF mode (at its own default altitude;
        # the controller then climbs the rest)
        await self.wait(lambda: tel.altitude_m >= 0.9 * cfg.altitude
                        or (px4 and v.mode != "TAKEOFF" and tel.altitude_m > 1.0),
                        120.0, "the takeoff altitude")
        if px4:
            v.phase = PREPARING  # stream setpoints first: PX4 refuses OFFBOARD otherwise
            await asyncio.sleep(0.3)
            if not await cmds.set_mode(want):
                raise CompanionError(f"the autopilot refused {want}")
        await self.wait(lambda: v.mode == want, 10.0, f"mode {want} in HEARTBEAT")

    # -- the end -----------------------------------------------------------------------------
    async def finish(self) -> None:
        """Hold: runs on every exit path of the vehicle's run (end, Ctrl-C, SIGTERM, error)."""
        v = self.v
        v.control.active = False  # no control step from here on
        was_flying = v.phase in (TRACKING, TAKING_OFF, HOLDING)  # not after a takeover
        v.supervisor.in_command = False
        if v.ep is not None and v.flavour is not None and was_flying and not await v.mission.end_action():
            v.phase = HOLDING  # the mission's end action (land, RTL) was not sent: hold
            v.offboard.stop()
            await v.commands.hold()
        v.phase = DONE

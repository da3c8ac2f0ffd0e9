"""One vehicle's control step: a fresh sample in, its setpoint out at once, bookkeeping after.
It owns the delay horizon, the activation time, the step's metrics and dashboard record:

* :class:`DelayHorizon` - how far ahead a sample's command acts: telemetry age + uplink delay
  (from the clock fit), never below the measured round trip; a jump is a dashboard event;
* :class:`ControlStep` - per datagram read, one step on the newest fresh sample while tracking:
  the activation time (horizon + the autopilot's dead time), the separation and fence holds, the
  link fallback (:mod:`~daif_mav.companion.fallback`), the setpoint through the vehicle's :class:`~daif_mav.companion.offboard.OffboardSender`, then the
  step's record: loop latency, metrics after ``--settle``, the dashboard, the mission's
  progress, the end of ``--duration``; and the stopping point the separation watch reads.
  A failed step ends the vehicle's run with its exception (:meth:`ControlStep.failed`).
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from daif_mav.core.envelope import Envelope
from daif_mav.core.fence import stopping_point
from daif_mav.link import timebase

from .fallback import LinkFallback
from .flight import FlightLoop

#: a change of the predictor horizon by more than this (s, and 25 %) is a dashboard event
HORIZON_JUMP_S = 0.05


class DelayHorizon:
    """The predictor's horizon per sample (autopilot seconds), from the autopilot's clock fit."""

    def __init__(self, clock, counters, say):
        self.clock, self.counters, self.say = clock, counters, say
        self.ref_s: float | None = None  # slow average of the horizon (jump events)

    def __call__(self, t_s: float) -> tuple[float, float]:
        """(telemetry age, horizon) of a sample taken at ``t_s``: age + uplink delay, never
        less than the measured round trip (a sample cannot be younger than the downlink, nor a
        command faster than the uplink). A jump of the horizon is an event."""
        clock = self.clock
        age = max(0.0, clock.to_remote_s(timebase.monotonic_ns()) - t_s)
        rtt = clock.rate * (clock.rtt_s or 0.0)
        horizon = age + (clock.one_way_s or 0.0)
        if horizon < rtt:
            self.counters["horizon_floored"] += 1
            horizon = rtt
        ref = self.ref_s
        if ref is None:
            self.ref_s = horizon
        elif abs(horizon - ref) > max(HORIZON_JUMP_S, 0.25 * ref):
            self.say(f"delay estimate jumped: horizon {ref * 1000:.0f} -> {horizon * 1000:.0f} ms "
                     f"(round trip {rtt * 1000:.0f} ms)", "delay", "WARN")
            self.ref_s = horizon
        else:
            self.ref_s = ref + 0.02 * (horizon - ref)
        return age, horizon


class ControlStep:
    """The control step of ``vehicle`` (a :class:`~daif_mav.companion.vehicle.Vehicle`)."""

    def __init__(self, vehicle):
        self.v = vehicle
        self.horizon = DelayHorizon(vehicle.clock, vehicle.counters, vehicle.say)
        self.active = True            # steps run (off once shutting down or after a fault)
        self.fault: asyncio.Future | None = None  # a step's exception, for the vehicle's run
        self.virtual_clock = False    # a lockstep loop's clock (host figures: CPU time)
        self.fallback: LinkFallback | None = None   # the link's envelope watch, once flying
        self._fallback_made = False
        self._was_held = False

    def _make_fallback(self) -> LinkFallback | None:
        """The envelope of the flight's law and its fallback (none for ``onboard``: it is one;
        none for a flight that is not a controller's, as identify's excitation)."""
        v = self.v
        fl, cfg = v.flight, v.cfg
        self._fallback_made = True
        if not isinstance(fl, FlightLoop) or fl.ctrl is None:   # identify's excitation, onboard
            return None
        kind = "acceleration" if fl.kind == "acceleration" else "velocity"
        env = Envelope.for_law(fl.config.k2, fl.config.k1, fl.lag_s, kind, max_horizon_s=cfg.max_horizon,
                               max_gap_s=cfg.telemetry_timeout)
        self.fallback = LinkFallback(v, env, cfg.fallback)
        v.metrics.link_envelope = self.fallback
        return self.fallback

    def start(self) -> None:
        """The vehicle's run starts (inside its event loop)."""
        self.fault = asyncio.get_running_loop().create_future()
        self.virtual_clock = timebase.is_virtual()

    def new_segment(self) -> None:
        """``--serve``: steps run again, with a new envelope watch (the next segment's metrics)."""
        self.active = True
        self.fallback = None
        self._fallback_made = False
        self._was_held = False

    async def failed(self) -> None:
        """Returns, raising it, only when a step failed (the steps run in the reader). The
        fault itself outlives a cancelled wait (``--serve``: the next segment waits on it)."""
        await asyncio.shield(self.fault)

    def on_batch_end(self) -> None:
        """After each datagram (stream chunk) is read: one step for a fresh sample, at once.
        Several samples in one chunk are one step, on the newest."""
        v = self.v
        tel = v.telemetry
        if not tel.sample_fresh:
            return
        tel.sample_fresh = False
        if not self.active or not v.supervisor.steps:
            return
        v.metrics.tracking_samples += 1
        try:
            self.step()
        except Exception as exc:  # the run ends with it (the endpoint would only count it)
            self.active = False
            if self.fault is not None and not self.fault.done():
                self.fault.set_exception(exc)
            else:
                raise

    def step(self) -> None:
        """One step on the newest sample: the setpoint out first, then the bookkeeping."""
        cpu0_ns = time.thread_time_ns() if self.virtual_clock else None
        v = self.v
        cfg, fl, mission, m = v.cfg, v.flight, v.mission, v.metrics
        t_s, y, rx_ns = v.telemetry.sample
        if cfg.fixed_delay_s is not None:
            horizon, age = cfg.fixed_delay_s, None
        else:
            age, horizon = self.horizon(t_s)
        t_act = t_s + horizon + fl.dead_time_s
        holding = v.held or mission.fence_holding
        if self._was_held and not holding:  # released: the commands in flight were stops, not
            fl.reset()                      # the controller's; restart it from the measurement
        self._was_held = holding
        try:
            cmd = fl.command_state(t_s, y, t_act)
        except ValueError as exc:  # a sample the controller cannot use: drop, restart it
            m.rejected += 1
            v.counters[f"controller: {exc}"] += 1
            fl.reset()
            return
        fenced = mission.guard is not None and mission.guard.blocks(t_s, y, cmd, t_act - t_s)
        fb = self.fallback if self._fallback_made else self._make_fallback()
        falling_back = fb is not None and fb.update(t_s, age, t_act - t_s)
        if v.held or fenced:  # the separation watch / the fence: stay put until clear again
            v.offboard.stop()
        elif falling_back:    # the link is beyond the envelope: the autopilot's own loops fly
            fb.command(t_act)
        else:
            v.offboard.command(cmd)
        m.control_setpoints += 1
        if cpu0_ns is None:
            latency_ms = (timebase.monotonic_ns() - rx_ns) / 1e6
        else:  # lockstep: the clock stands still during a step; its host figure is its CPU time
            latency_ms = (time.thread_time_ns() - cpu0_ns) / 1e6
        rec = fl.record()  # bookkeeping after the setpoint is out
        if cfg.min_separation:  # only the separation watch reads the stopping point
            v.stop_point_ned, v.velocity_ned = self.predicted_stop(rec.predicted, y, t_act - t_s, fl.lag_s)
        if mission.approaching(t_s):  # approaching the path (or rejoining it): not its metrics
            mission.approach_step(rec)
            if v.sink is not None:
                v.sink.log_step(rec)
            return
        rec.loop_latency_ms = latency_ms
        rec.telemetry_age_s = age
        rec.configured_delay_s = v.configured_delay_s
        t_track = t_s - v.t_track0
        if latency_ms > m.window_latency_max_ms:
            m.window_latency_max_ms = latency_ms
        if t_track >= cfg.settle:
            m.latency_ms.append(latency_ms)
        if v.truth is not None:
            tr = v.truth()
            rec.truth = np.concatenate((tr.position, tr.velocity))
        m.add(rec, t_track)
        if v.sink is not None:
            v.sink.log_step(rec)
        mission.step(t_track, y)
        if cfg.duration is not None and t_track >= cfg.duration:
            mission.duration_ended()
            v.stop(f"flew {cfg.duration:g} s")

    def predicted_stop(self, predicted, y: np.ndarray, horizon_s: float, lag_s: float,
                       velocity=None) -> tuple[np.ndarray, np.ndarray]:
        """(stopping point, velocity then): where the vehicle comes to rest if a stop acts at
        the delay horizon, the one prediction the separation watch and the fence share. The
        position and velocity at the horizon come from the controller's prediction, or, while
        held (that prediction assumes the controller's own commands went out) or with no
        prediction (onboard), from the measurement carried over the horizon; ``velocity``
        (default: that one) is the velocity braked from, :func:`daif_mav.core.fence.stopping_point`
        at --max-accel (an autopilot brakes at a bounded deceleration: ArduCopter's WPNAV_ACCEL
        defaults to 2.5 m/s^2, PX4's MPC_ACC_HOR to 3; PX4's OFFBOARD velocity control may brake
        harder, so the default 2.5 errs long)."""
        v = self.v
        if predicted is not None and not (v.held or v.mission.fence_holding):
            pos, vel = predicted[:3], predicted[3:6]
        else:
            pos, vel = y[:3] + y[3:6] * horizon_s, y[3:6]
        brake_from = vel if velocity is None else velocity
        return stopping_point(pos, brake_from, lag_s, v.cfg.max_accel), vel

"""`daif-mav identify`: measure the autopilot's velocity loop (dead time + lag) and write a
profile that `daif-mav companion --profile FILE` flies with.

Live (``--connect``): the companion's own connection, readiness and takeoff sequence (it waits
for the operator to have the vehicle flying in OFFBOARD / GUIDED, or takes off itself with
``--arm``), then a bounded step excitation around the current position (at most 10 s, steps of
``--step-speed`` within ``--max-speed`` on N then E, integrating to zero), then a hold. The
operator stays in command: a mode change, a disarm or a landing aborts at once, with nothing
more sent (exit 3).

From a log (``--log FILE``): .tlog, ArduPilot .bin, PX4 .ulg (see :mod:`.flightlog`); an
ordinary flight does when its setpoints move enough.

What the fitted dead time is: from the instant a setpoint reaches the autopilot to its first
effect on the reported velocity. Live, the arrival is the companion's own estimate (sample time
+ telemetry age + uplink delay, from TIMESYNC: the horizon the companion predicts across), so
the number is exactly the ``dead_time_s`` the companion adds on top of its link-delay estimate.

Exit status: 0 profile written; 1 no fit (refused: the reason is printed) or the flight could
not go on; 2 usage error; 3 the operator took over.
"""

from __future__ import annotations

import asyncio
import functools
import json
import math
import sys
import time
from dataclasses import replace

import numpy as np

from daif_mav.core.autopilot import MODEL_PARAMS, autopilot_params, predict_velocity
from daif_mav.core.excitation import excitation_at, step_excitation
from daif_mav.core.identify import fit_velocity_loop, FitLimits
from daif_mav.errors import CompanionError, UsageError
from daif_mav.outputs import check_file
from daif_mav.records import StepRecord
from daif_mav.sitl import fly_sitl

from .config import ConfigError, add_arguments, from_args
from .daemon import EXIT_TAKEOVER, Companion, fly
from .flightlog import LogError, VelocityData, read_log
from .profile_file import write_profile
from .vehicle import Vehicle

#: the longest live excitation, s
MAX_EXCITATION_S = 10.0
#: the companion's options identification uses (same names, same checks)
LIVE_OPTIONS = ("connect", "arm", "altitude", "autopilot", "max_speed", "rate", "telemetry_timeout",
                "connect_timeout", "ready_timeout", "sysid", "target_sysid", "target_compid", "tlog",
                "signing_key", "quiet")


class ExcitationLoop:
    """Flies a :func:`step_excitation` in place of the companion's controller (the
    :class:`FlightLoop` interface the daemon steps), and records what it sent and saw.

    Its profile has no dead time, so the daemon's ``t_act`` is the instant the companion
    estimates the setpoint reaches the autopilot: the command times the fit needs.
    """

    kind = "velocity"
    name = "identify"

    def __init__(self, profile, schedule):
        self.profile = replace(profile, dead_time_s=0.0)
        self.dead_time_s, self.lag_s = 0.0, profile.lag_s
        self.schedule = schedule
        self.t0_s = 0.0  # autopilot time of the excitation's start
        self.samples: list = []   # (t_s, vn, ve)
        self.commands: list = []  # (t_act, vn, ve)

    def begin(self, t0_s: float) -> None:
        self.t0_s = t0_s

    def shift_time(self, jump_s: float) -> None:
        """The autopilot's clock jumped (a reboot): the excitation carries on where it was."""
        self.t0_s += jump_s

    def reset(self) -> None:
        pass

    def command_state(self, t_s: float, y: np.ndarray, t_act: float) -> np.ndarray:
        v = excitation_at(self.schedule, t_s - self.t0_s)
        self._last = (t_s, y, np.array([v[0], v[1], 0.0]), t_act)
        self.samples.append((t_s, y[3], y[4]))
        self.commands.append((t_act, v[0], v[1]))
        return self._last[2]

    def record(self) -> StepRecord:
        t_s, y, cmd, t_act = self._last
        return StepRecord(t_s, self.name, y, np.zeros(6), cmd, "velocity", 0.0, 0.0,
                          delay_estimate_s=t_act - t_s)

    def data(self, source: str, autopilot: str | None, one_way_s: float | None) -> VelocityData:
        S, C = np.array(self.samples).reshape(-1, 3), np.array(self.commands).reshape(-1, 3)
        return VelocityData(S[:, 0], S[:, 1:], C[:, 0], C[:, 1:], source, autopilot, one_way_s,
                            "the autopilot only (arrival estimated with TIMESYNC: the link's delay kept apart)")


class IdentifyingVehicle(Vehicle):
    """A vehicle flying an excitation (``schedule``) instead of tracking a path."""

    def __init__(self, *args, schedule, **kw):
        super().__init__(*args, **kw)
        self.schedule = schedule
        self.excitation: ExcitationLoop | None = None

    def make_flight(self, profile) -> ExcitationLoop:
        self.excitation = ExcitationLoop(profile, self.schedule)
        self.say(f"identification: steps of {np.abs(self.schedule[1]).max():g} m/s on N then E, "
                 f"{self.cfg.duration:g} s, then hold")
        return self.excitation


class IdentifyingCompanion(Companion):
    """The companion flying an excitation instead of tracking a path (one vehicle)."""

    def __init__(self, config, *args, step_speed_m_s: float = 1.0, duration_s: float = MAX_EXCITATION_S, **kw):
        config = replace(config, duration=duration_s, settle=0.0)  # the caller's config unchanged
        self.schedule = step_excitation(min(step_speed_m_s, config.max_speed), duration_s)
        super().__init__(config, *args, vehicle_class=functools.partial(IdentifyingVehicle, schedule=self.schedule),
                         **kw)

    @property
    def excitation(self) -> ExcitationLoop | None:
        v = self.vehicle
        return v.excitation if v is not None else None


async def identify_live(cfg, step_speed_m_s: float, duration_s: float, companion=None):
    """Fly the excitation; returns ``(VelocityData | None, companion)`` (None: no excitation
    flown: the operator took over before, or nothing was recorded)."""
    companion = companion or IdentifyingCompanion(cfg, step_speed_m_s=step_speed_m_s, duration_s=duration_s)
    doc = await fly(companion)
    exc = companion.excitation
    if doc["operator_takeover"] or exc is None or not exc.samples:
        return None, companion
    return exc.data(f"live {cfg.connect}", companion.flavour, companion.clock.one_way_s), companion


async def identify_sitl(cfg, emulator_config, step_speed_m_s: float = 1.0, duration_s: float = MAX_EXCITATION_S,
                        during=None):
    """Identification against the bundled emulator on loopback (:func:`daif_mav.sitl.fly_sitl`):
    ``(Flight, VelocityData | None)``."""
    make = functools.partial(IdentifyingCompanion, step_speed_m_s=step_speed_m_s, duration_s=duration_s)
    flight = await fly_sitl(cfg, emulator_config, during=during, companion_class=make)
    c = flight.companion
    exc = c.excitation
    if flight.metrics["operator_takeover"] or exc is None or not exc.samples:
        return flight, None
    return flight, exc.data(f"live {cfg.connect}", c.flavour, c.clock.one_way_s)


def parameter_model_check(data: VelocityData, fit, read: dict | None = None) -> dict | None:
    """What the autopilot's parameter model (:mod:`daif_mav.core.autopilot`, from ``read``
    over its defaults) predicts of the measured velocity for the logged setpoints, against the
    fitted first order's prediction: the model judged by what it predicts (RMS, % of the step)."""
    if data.autopilot not in MODEL_PARAMS or len(data.t_s) < 10:
        return None
    params = autopilot_params(data.autopilot, read)
    v0 = data.v_meas[0]
    pred = predict_velocity(params, data.t_cmd_s, data.v_cmd, data.t_s, v0)
    step = float(np.max(np.abs(data.v_cmd - v0))) or 1.0
    rms = float(np.sqrt(np.mean(np.sum((pred - data.v_meas) ** 2, axis=1) / 2)))
    out = {"autopilot": data.autopilot, "parameters": read or "defaults", "step_m_s": round(step, 3),
           "rms_error_m_s": round(rms, 4), "rms_error_pct_of_step": round(100 * rms / step, 2),
           "first_order_pct_of_step": None}
    theta, tau = fit.first_order
    if math.isfinite(theta) and math.isfinite(tau) and tau > 0:
        fo = _first_order_response(data, theta, tau, v0)
        out["first_order_pct_of_step"] = round(100 * float(np.sqrt(np.mean(np.sum((fo - data.v_meas) ** 2, axis=1) / 2))) / step, 2)
    return out


def _first_order_response(data: VelocityData, dead_time_s: float, lag_s: float, v0, h: float = 0.005) -> np.ndarray:
    """The fitted first order's velocity at the measurement times, from v0 (exact ZOH on a grid)."""
    t = np.arange(data.t_s[0], data.t_s[-1] + h, h)
    idx = np.searchsorted(data.t_cmd_s + dead_time_s, t, side="right") - 1
    u = np.where(idx[:, None] >= 0, data.v_cmd[np.clip(idx, 0, None)], v0)
    a = math.exp(-h / lag_s)
    v = np.empty_like(u)
    cur = np.asarray(v0, dtype=float)
    for i in range(len(t)):
        v[i] = cur
        cur = a * cur + (1 - a) * u[i]
    return np.stack([np.interp(data.t_s, t, v[:, j]) for j in range(2)], axis=1)


#: what each fitted model is, in the profile and the printed summary
MODELS = {
    "first-order": "dead time + first-order lag: the model the companion flies with (the profile's numbers)",
    "second-order": "dead time + a second order (wn, zeta): its 63 % time as the lag; a check, not flown",
    "third-order": "dead time + a second order times a first-order lag tau3: a check, not flown",
}


def profile_document(fit, data: VelocityData, setpoint: str = "velocity") -> dict:
    """The profile TOML's content: what the companion reads (the first-order fit: the model it
    flies with), then how it was obtained and what the other models say (named, not flown)."""
    s = fit.summary()
    theta, tau = fit.first_order
    doc = {
        "setpoint": setpoint,
        "autopilot": data.autopilot,
        "dead_time_s": round(theta, 4),
        "lag_s": round(tau, 4),
        "fit": {
            "model": "first-order",
            "models": dict(MODELS),
            "best_by_residuals": fit.model,
            "best_dead_time_s": round(fit.dead_time_s, 4),
            "best_lag_s": round(fit.lag_s, 4),
            "source": data.source,
            "dead_time_includes": data.dead_time_includes,
            "link_one_way_s": None if data.link_one_way_s is None else round(data.link_one_way_s, 4),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **{k: v for k, v in s.items() if k not in ("dead_time_s", "lag_s", "model", "refused", "second_order",
                                                       "third_order", "first_order_dead_time_s", "first_order_lag_s")},
        },
    }
    for name in ("second_order", "third_order"):
        if s.get(name):
            doc["fit"][name] = s[name]
    if data.notes:
        doc["fit"]["notes"] = list(data.notes)
    return doc


def human_summary(fit, data: VelocityData) -> str:
    lines = []
    head = f"{data.source}: {fit.n_samples} samples over {fit.span_s:.1f} s, setpoints moving {fit.excitation_m_s:.2f} m/s"
    lines.append(head)
    if not math.isnan(fit.dead_time_s):
        fo = fit.first_order
        lines.append(f"  dead time {fo[0] * 1000:.0f} ms + lag {fo[1] * 1000:.0f} ms: the first-order fit, "
                     f"{MODELS['first-order']}; dead time: {data.dead_time_includes}")
        lines.append(f"  best by residuals: {fit.model}, dead time {fit.dead_time_s * 1000:.0f} ms +/- "
                     f"{fit.dead_time_ci_s * 1000:.0f} ms, dominant time constant {fit.lag_s * 1000:.0f} ms +/- "
                     f"{100 * fit.lag_ci_s / fit.lag_s:.0f} %, R^2 {fit.r2:.3f}, NRMSE {fit.nrmse:.3f}, "
                     f"residual autocorrelation {fit.residual_autocorr:.2f}")
        for name, h in (("second-order", fit.second_order), ("third-order", fit.third_order)):
            if h is not None:
                lines.append(f"  {name} ({MODELS[name]}): {h.dead_time_s * 1000:.0f} ms + 63 % in "
                             f"{h.dominant_time_constant_s * 1000:.0f} ms "
                             f"(wn {h.wn_rad_s:.2f} rad/s, zeta {h.zeta:.2f}"
                             + (f", tau3 {h.tau3_s * 1000:.0f} ms" if h.tau3_s is not None else "")
                             + f"), overshoot {100 * h.overshoot:.0f} %, R^2 {h.r2:.3f}"
                             + (f", at its bound: {h.at_bound}" if h.at_bound else ""))
    if fit.excluded_s > 0:
        lines.append(f"  left out {fit.excluded_s:.1f} s of disturbance the setpoints did not cause (a gust?)")
    if data.link_one_way_s is not None:
        lines.append(f"  link: {data.link_one_way_s * 1000:.0f} ms each way (TIMESYNC), not in the dead time")
    for note in data.notes:
        lines.append(f"  note: {note}")
    if fit.refused:
        lines.append(f"  REFUSED: {fit.refused}")
    return "\n".join(lines)


def run(args) -> int:
    check_file("--out", args.out)
    if args.duration is not None and not (0 < args.duration <= MAX_EXCITATION_S):
        raise UsageError(f"--duration must be > 0 and at most {MAX_EXCITATION_S:g} s, got {args.duration:g}")
    if not (args.step_speed > 0 and math.isfinite(args.step_speed)):
        raise UsageError(f"--step-speed must be a positive number, got {args.step_speed:g}")
    read = None   # the model's parameters as the autopilot answered them (live)
    if args.log:
        if args.arm:
            raise UsageError("--log reads a log: --arm flies, choose one")
        try:
            data = read_log(args.log)
        except LogError as exc:
            raise UsageError(str(exc)) from None
    else:
        try:
            cfg = from_args(args)
        except ConfigError as exc:
            raise UsageError(str(exc)) from None
        if args.step_speed > cfg.max_speed:
            print(f"daif-mav identify: --step-speed {args.step_speed:g} above --max-speed {cfg.max_speed:g}: "
                  f"steps of {cfg.max_speed:g} m/s", file=sys.stderr)
        try:
            data, companion = asyncio.run(identify_live(cfg, args.step_speed, args.duration or MAX_EXCITATION_S))
        except CompanionError as exc:
            print(f"daif-mav identify: {exc}", file=sys.stderr)
            return 1
        except OSError as exc:
            raise UsageError(f"--connect {cfg.connect}: {exc.strerror or exc}") from None
        if companion.metrics.operator_takeover:
            print(f"daif-mav identify: aborted: operator takeover "
                  f"({companion.metrics.operator_takeover['reason']}); no profile written", file=sys.stderr)
            return EXIT_TAKEOVER
        if data is None:
            print(f"daif-mav identify: no excitation flown ({companion.exit_reason or 'stopped'})", file=sys.stderr)
            return 1
        model_doc = companion.vehicle.metrics.autopilot_model if companion.vehicle is not None else None
        read = (model_doc or {}).get("parameters") or None
    fit = fit_velocity_loop(data.t_s, data.v_cmd, data.v_meas, t_cmd_s=data.t_cmd_s, limits=FitLimits(),
                            t_cmd_uncertainty_s=data.t_cmd_uncertainty_s)
    doc = profile_document(fit, data)
    check = parameter_model_check(data, fit, read)
    if check is not None:
        doc["fit"]["parameter_model"] = check
    if args.json:
        print(json.dumps({"ok": fit.ok, "refused": fit.refused, "profile": doc,
                          "out": args.out if fit.ok else None}, indent=2, default=str))
    else:
        print(human_summary(fit, data))
        if check is not None:
            print(f"  parameter model ({check['autopilot']} defaults where unread): velocity RMS error "
                  f"{check['rms_error_m_s']:.3f} m/s = {check['rms_error_pct_of_step']:.1f} % of the "
                  f"{check['step_m_s']:g} m/s step; the fitted first order's: {check['first_order_pct_of_step']}")
    if not fit.ok:
        if not args.json:
            print("no profile written", file=sys.stderr)
        return 1
    write_profile(args.out, doc, comment="daif-mav identify: the velocity loop's dead time and lag\n"
                                         f"use: daif-mav companion --profile {args.out}")
    if not args.json:
        print(f"wrote {args.out} (daif-mav companion --profile {args.out})")
    return 0


def register(sub) -> None:
    p = sub.add_parser("identify", help="measure the autopilot's velocity loop (live or from a log) and write a profile",
                       description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("--log", metavar="FILE", help="identify from a log (.tlog, ArduPilot .bin, PX4 .ulg) instead of flying")
    p.add_argument("--out", default="profile.toml", metavar="FILE", help="the profile TOML to write (default profile.toml)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--step-speed", type=float, default=1.0, metavar="M_S",
                   help="live: the excitation's step size, m/s (default 1; never above --max-speed)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help=f"live: the excitation's length, s (default and at most {MAX_EXCITATION_S:g})")
    add_arguments(p, only=LIVE_OPTIONS)
    p.set_defaults(func=run)

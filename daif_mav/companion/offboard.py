"""The setpoints that leave for one autopilot: bounded, encoded, never after a takeover.

:class:`OffboardSender` owns the setpoint type mask of the flight and every
SET_POSITION_TARGET_LOCAL_NED sent: bounded where it leaves (:func:`~daif_mav.companion.flight.
bound_values`: finite, ``--max-speed`` / ``--max-accel``, whatever the controller computed),
counted in the metrics, stamped with the autopilot's clock; the zero-velocity stop (the hold
stream, the failsafe, the separation and fence holds) is one of them.
"""

from __future__ import annotations

import numpy as np

from daif_mav.link import mavlink as mav
from daif_mav.link import timebase
from daif_mav.link.fastpack import SET_POSITION_TARGET_LOCAL_NED

from .flight import MASK_ACCELERATION, MASK_POS_VEL, MASK_VELOCITY, bound_values

_ZERO = np.zeros(3)


def mask_for(kind: str) -> int:
    """The type mask of a flight's setpoints (``FlightLoop.kind``)."""
    return {"velocity": MASK_VELOCITY, "acceleration": MASK_ACCELERATION}.get(kind, MASK_POS_VEL)


class OffboardSender:
    """One vehicle's setpoint stream (``ep``: its link, set once it has one).

    Args:
        cfg: the vehicle's options (limits, ``target_compid``).
        telemetry: system id of the autopilot flown.
        supervisor: whether setpoints may leave.
        clock: the autopilot's clock (``time_boot_ms`` of each setpoint).
        metrics: counts sent, clamped and non-finite setpoints.
        say: ``say(text, kind, level)``.
    """

    def __init__(self, cfg, telemetry, supervisor, clock, metrics, say):
        self.cfg, self.telemetry, self.supervisor, self.clock, self.metrics, self.say = (
            cfg, telemetry, supervisor, clock, metrics, say)
        self.ep = None
        self.mask = MASK_VELOCITY  # the flight's (mask_for its kind), once it is built

    def remote_ms(self) -> int:
        """Now on the autopilot's clock, ms (its uint32 ``time_boot_ms``)."""
        return max(0, int(self.clock.to_remote_s(timebase.monotonic_ns()) * 1000)) & 0xFFFFFFFF

    def send(self, mask: int, values) -> None:
        """Bound (finite, --max-speed / --max-accel) and send one setpoint; never after a takeover."""
        if not self.supervisor.may_stream:
            return
        values = values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]
        cfg, m = self.cfg, self.metrics
        mask, values, why = bound_values(mask, values, cfg.max_speed, cfg.max_accel)
        if why == "clamped":
            m.setpoints_clamped += 1
        elif why == "non-finite":
            m.setpoints_nonfinite += 1
            if m.setpoints_nonfinite in (1, 10, 100, 1000):
                self.say(f"non-finite command replaced by zero velocity ({m.setpoints_nonfinite} so far)",
                         "reject", "WARN")
        x = y = z = vx = vy = vz = ax = ay = az = 0.0
        if mask == MASK_VELOCITY:
            vx, vy, vz = values
        elif mask == MASK_ACCELERATION:
            ax, ay, az = values
        else:  # position + velocity
            x, y, z, vx, vy, vz = values
        # SET_POSITION_TARGET_LOCAL_NED, pre-compiled (fields in wire order)
        self.ep.send_packed(SET_POSITION_TARGET_LOCAL_NED, self.remote_ms(), x, y, z, vx, vy, vz,
                            ax, ay, az, 0.0, 0.0, mask, self.telemetry.target_sysid or 1, cfg.target_compid,
                            mav.MAV_FRAME_LOCAL_NED)
        m.setpoints += 1

    def command(self, values) -> None:
        """The controller's command, as the flight's setpoint type."""
        self.send(self.mask, values)

    def stop(self) -> None:
        """Zero velocity: stop where the vehicle is."""
        self.send(MASK_VELOCITY, _ZERO)

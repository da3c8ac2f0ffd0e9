"""SITL MAVLink plant emulator: an autopilot stand-in (PX4 or ArduPilot Copter flavour) that
speaks MAVLink 2 over real sockets through a configurable laggy, lossy link.

In-process::

    from daif_mav.sim.emulator import Emulator, EmulatorConfig, LinkParams
    emu = Emulator(EmulatorConfig(connect="udpout:127.0.0.1:14540",
                                  link=LinkParams(latency_up_s=0.15, latency_down_s=0.15)))
    await emu.start()          # emu.local_address, emu.now(), emu.truth(), emu.counters()
    await emu.wait_for(lambda e: e.truth().armed, timeout_s=10)
    await emu.stop()

Command line: ``daif-mav sim --help``. Vehicle dynamics: :class:`VehicleParams` (``.px4()``,
``.ardupilot()``); modes and defaults per flavour: :mod:`sim.emulator.flavours`.
"""

from .autopilot import Autopilot, Home
from .emulator import TRUTH_COLUMNS, Emulator, EmulatorConfig, Fault, Truth, fleet_offsets, instance_connection
from .flavours import ARDUPILOT, FLAVOURS, PX4
from daif_mav.link.linkmodel import LinkDirection, LinkParams, SimClock
from .vehicle import PLANT_KINDS, Vehicle, VehicleParams

__all__ = ["Emulator", "EmulatorConfig", "Fault", "fleet_offsets", "instance_connection", "Truth", "TRUTH_COLUMNS", "LinkParams", "LinkDirection",
           "SimClock", "VehicleParams", "Vehicle", "PLANT_KINDS", "Autopilot", "Home", "PX4",
           "ARDUPILOT", "FLAVOURS"]

"""The suite's one session hook: the compiled kernels loaded (from numba's disk cache, or
compiled on a fresh clone) once, in pytest's own process, before any test starts. A fresh clone
compiles them in about 45 s of CPU; inside a test that would count against its 120 s timeout
and, on a busy machine, fail it."""

from __future__ import annotations

import dataclasses

import pytest

from daif_mav.companion.flight import FlightLoop
from daif_mav.core import CONTROLLERS, paper_line
from daif_mav.core.autopilot import autopilot_params
from daif_mav.core.profiles import PROFILES
from daif_mav.sim.closed_loop import airframe_scenario, simulate_batch
from daif_mav.sim.emulator import loops


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    if hasattr(session.config, "workerinput"):   # an xdist worker: the controller warmed the disk cache
        return
    for family in ("px4", "ardupilot"):
        lag = PROFILES[(family, "velocity")]
        for profile in (lag, dataclasses.replace(lag, autopilot=autopilot_params(family))):
            for name in CONTROLLERS:
                FlightLoop(name, profile, paper_line(1.0), 5.0, 5.0, 2.5)
    for name in ("daif", "daif+"):
        simulate_batch([airframe_scenario(name, "arducopter", 0.3, duration_s=0.5, settle_s=0.1)])
    loops.warm()

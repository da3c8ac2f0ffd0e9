"""Dashboard of a short SITL flight (companion + emulator over loopback), read back with rerun's
reader: every documented entity, one sample per telemetry message received (within loss), on
the flight_time timeline."""

import importlib.util

import pytest


@pytest.mark.skipif(importlib.util.find_spec("daif_mav.companion") is None,
                    reason="waits for the companion daemon (issue 4, daif_mav/companion): "
                           "the flight that produces StepRecords does not exist yet")
def test_sitl_flight_recording_has_every_entity():
    pytest.skip("waits for the companion's API (issue 4) to be written against")

"""Dashboard of a short SITL flight (companion + emulator on loopback, real UDP and MAVLink),
read back with rerun's reader: every documented entity, one sample per control step (one per
telemetry sample used, so as many as received within loss), on the flight_time timeline."""

import asyncio

import numpy as np
import pytest

from daif_mav.viz import RerunSink
from daif_mav.viz import rerun_api as rx
from daif_mav.viz.dashboard import Layout
from daif_mav.link import lockstep

# lockstep flights are CPU-bound: on a host at load 10 a flight's wall time grows, not its result
pytestmark = pytest.mark.timeout(600)

sitl = pytest.importorskip("daif_mav.sitl", reason="waits for the companion's SITL harness "
                           "(issue 4: daif_mav/sitl.py fly_sitl)")
CompanionConfig = pytest.importorskip("daif_mav.companion").CompanionConfig
EmulatorConfig = pytest.importorskip("daif_mav.sim.emulator.emulator").EmulatorConfig
LinkParams = pytest.importorskip("daif_mav.link.linkmodel").LinkParams


class CountingSink(RerunSink):
    """A RerunSink that also keeps what the companion handed it."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.records = []

    def log_step(self, record):
        self.records.append(record)
        super().log_step(record)


def test_sitl_flight_recording_has_every_entity(tmp_path):
    rrd = tmp_path / "flight.rrd"
    duration_s = 6.0
    cfg = CompanionConfig(controller="daif", setpoint="velocity", arm=True, duration=duration_s,
                          quiet=True, autopilot="auto").validate()  # --delay auto: age measured
    emu = EmulatorConfig(autopilot="px4", speedup=8.0, seed=3,
                         link=LinkParams(latency_up_s=0.1, latency_down_s=0.1),
                         sensor_noise=(0.02, 0.02), arm_delay_s=1.0)
    sink = CountingSink("daif-mav", rrd_path=rrd)

    async def bound(companion, emulator):  # a flight that goes wrong ends in bounded time
        t0 = emulator.now()
        while emulator.now() < t0 + 60.0:
            await asyncio.sleep(0.05)
        companion.stop("test time bound")

    flight = lockstep.run(asyncio.wait_for(sitl.fly_sitl(cfg, emu, sink=sink, during=bound), 40.0))
    sink.close()  # the companion closes it too; idempotent
    m = flight.metrics
    n = len(sink.records)
    # one record per control step while tracking, and the loop kept up with the telemetry
    assert flight.companion.exit_reason == f"flew {duration_s:g} s", (
        f"the flight itself failed ({flight.companion.exit_reason}); {n} steps logged")
    assert n >= 0.8 * duration_s * cfg.rate, (n, cfg.rate)
    assert n <= m["telemetry_received"]

    info = rx.read_rrd(rrd)
    ents = info["entities"]
    assert info["blueprints"] == 1
    for path in Layout("", "ned").entity_paths():
        e = ents.get("/" + path)
        assert e is not None, path
        if path == "map/target_path":
            assert e["static"] >= 1
            continue
        assert e["timelines"] == {rx.TIMELINE}, path
        if path != "events":
            assert e["rows"] == n, (path, e["rows"], n)  # nothing lost between log_step and the file
    assert ents["/events"]["rows"] >= 3  # delay measured, tracking, ... (the companion's messages)
    # times are the samples' own (autopilot seconds), values as logged
    t, pts = rx.read_column(rrd, "map/measured", "Points2D:positions")
    np.testing.assert_allclose(t, [r.t_flight_s for r in sink.records], atol=1e-6)
    assert np.all(np.diff(t) > 0)
    assert t[-1] - t[0] >= 0.9 * duration_s
    xy = np.array([p[0] for p in pts])
    meas = np.array([r.measured for r in sink.records])
    np.testing.assert_allclose(xy, np.column_stack((meas[:, 1], -meas[:, 0])), atol=1e-4)
    _, truth = rx.read_column(rrd, "map/truth", "Points2D:positions")
    assert len(truth) == n
    _, lat = rx.read_column(rrd, "timing/loop_latency_ms", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for v in lat], [r.loop_latency_ms for r in sink.records], rtol=1e-6)

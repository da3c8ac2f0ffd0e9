"""The companion's flight metrics keep constant memory over a long flight, and stay right."""

import tracemalloc

import numpy as np
import pytest

from daif_mav.companion.flight import FlightMetrics
from daif_mav.records import StepRecord


def _rec(t, cross, along):
    rec = StepRecord(t, "daif", np.zeros(6), np.zeros(6), np.zeros(3), "velocity", cross, along)
    rec.spe, rec.free_energy = abs(cross), -cross
    return rec


def test_metrics_memory_is_constant_and_the_figures_exact():
    rng = np.random.default_rng(0)
    cross, along, lat = rng.normal(0, 0.2, 120_000), rng.normal(0, 0.1, 120_000), rng.gamma(2, 0.1, 120_000)
    m = FlightMetrics(settle_s=0.0)
    tracemalloc.start()
    for i in range(120_000):
        m.add(_rec(i * 0.02, cross[i], along[i]), i * 0.02)
        m.latency_ms.append(lat[i])
        if i == 50_000:
            base = tracemalloc.get_traced_memory()[0]
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert grown < 100_000, grown          # a list per series would hold 4 x 100k floats (~13 MB)
    doc = m.document("daif")
    assert doc["rms_cross_track_m"] == pytest.approx(np.sqrt(np.mean(cross ** 2)), rel=1e-9)
    assert doc["max_cross_track_m"] == pytest.approx(np.abs(cross).max())
    assert doc["rms_along_track_m"] == pytest.approx(np.sqrt(np.mean(along ** 2)), rel=1e-9)
    assert doc["mean_free_energy"] == pytest.approx(-cross.mean(), abs=1e-9)
    assert doc["duration_s"] == pytest.approx(119_999 * 0.02)
    # percentiles from a 20000-value reservoir: within a few % of the exact ones
    assert doc["loop_latency_ms_p50"] == pytest.approx(np.percentile(lat, 50), rel=0.03)
    assert doc["loop_latency_ms_p99"] == pytest.approx(np.percentile(lat, 99), rel=0.05)

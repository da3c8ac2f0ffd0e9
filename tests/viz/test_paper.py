"""``daif-mav paper --rrd`` records every run, each under its own prefix, on one time axis."""

import numpy as np
import pytest

from daif_mav.cli import main
from daif_mav.viz import rerun_api as rx
from daif_mav.viz.dashboard import Layout
from daif_mav.viz.paper import record_paper_runs, run_prefix
from daif_mav.sim.closed_loop import Scenario, simulate


def test_paper_rrd_records_every_run(tmp_path, capsys):
    rrd = tmp_path / "paper.rrd"
    assert main(["paper", "--out", str(tmp_path / "out"), "--controllers", "daif,pi",
                 "--delays", "0.1,0.3", "--jobs", "2", "--rrd", str(rrd)]) == 0
    capsys.readouterr()
    info = rx.read_rrd(rrd)
    assert len(info["recordings"]) == 1 and info["recordings"][0][0] == "daif-mav-paper"
    assert info["blueprints"] == 1
    ents = info["entities"]
    runs = {"/".join(p.split("/")[2:4]) for p in ents if p.startswith("/runs/")}
    assert runs == {"daif/delay_100ms", "daif/delay_300ms", "pi/delay_100ms", "pi/delay_300ms"}
    for run in sorted(runs):  # (a diverged run stops early, but every entity has all its rows)
        lay = Layout("runs/" + run, "xy")
        n = ents["/" + lay.path("map/truth")]["rows"]
        assert n >= 20
        for name in ("map/measured", "map/target", "map/setpoint", "command/x", "command/y",
                     "errors/cross_track_m", "errors/along_track_m", "delay/configured_s"):
            e = ents["/" + lay.path(name)]
            assert e["rows"] == n and e["timelines"] == {rx.TIMELINE}, name
        assert ents["/" + lay.path("map/target_path")]["static"] >= 1
    # belief and free energy only where the controller has them
    assert ents["/runs/daif/delay_100ms/map/belief"]["rows"] > 100
    assert ents["/runs/daif/delay_100ms/free_energy/total"]["rows"] > 100
    assert ents["/runs/pi/delay_100ms/map/belief"]["rows"] == 0


def test_run_prefix_is_a_plain_entity_path():
    assert run_prefix("daif", 0.1) == "runs/daif/delay_100ms"
    assert run_prefix("daif+", 0.25) == "runs/daif_plus/delay_250ms"


def test_paper_run_values_and_shared_time_axis(tmp_path):
    results = [simulate(Scenario(controller=c, delay_s=0.2, duration_s=2.0, record_every=20))
               for c in ("daif", "aifc")]
    rrd = tmp_path / "p.rrd"
    record_paper_runs(results, rrd)
    times = []
    for r in results:
        prefix = run_prefix(r.scenario.controller, 0.2)
        t, pts = rx.read_column(rrd, f"{prefix}/map/truth", "Points2D:positions")
        xy = np.array([p[0] for p in pts])
        np.testing.assert_allclose(xy, np.column_stack((r.x_true[:, 0], -r.x_true[:, 1])), rtol=1e-5, atol=1e-5)
        _, d = rx.read_column(rrd, f"{prefix}/errors/cross_track_m", "Scalars:scalars")
        np.testing.assert_allclose([v[0] for v in d], r.cross_track, rtol=1e-6, atol=1e-9)
        times.append(t)
    n = min(len(t) for t in times)  # a diverged run stops early; the axis is shared
    assert n > 10
    np.testing.assert_allclose(times[0][:n], times[1][:n])
    np.testing.assert_allclose(times[0], results[0].t, atol=1e-9)
    with pytest.raises(ValueError):
        record_paper_runs([], tmp_path / "none.rrd")

"""A batch of runs against each run alone (a batch of one takes the one-flight paths: float
times, scalar gains), and `daif-mav sweep` (grid, outputs, CLI)."""

import csv
import io
import json
import math

import pytest

from daif_mav.cli import main
from daif_mav.sim.closed_loop import Scenario, simulate, simulate_batch
from daif_mav.sim.plants import Disturbance
from daif_mav.sim.sweep import COLUMNS, Progress, SweepSpec, batches, run_sweep

SHORT = dict(duration_s=2.5, settle_s=1.0, disturbances=(Disturbance(1.0, 1.8, (-40.0, -50.0)),))
# (true delay, assumed delay, seed): a whole-step delay, a mismatch, and fractional delays on
# both sides (eta != 0 in the plant's input line and in the controller's shadow model)
CASES = [(0.1, None, 0), (0.2, 0.3, 1), (0.1234, 0.0567, 2)]


def close(a, b, rel):
    if isinstance(b, bool) or a is None or b is None or isinstance(b, (int, str)):
        return a == b
    if math.isnan(b):
        return math.isnan(a)
    return math.isclose(a, b, rel_tol=rel, abs_tol=1e-12)


@pytest.mark.parametrize("name", ["daif", "daif+", "aifc", "pi", "smith", "ppd"])
def test_batch_matches_each_run_alone(name):
    scs = [Scenario(controller=name, delay_s=d, assumed_delay_s=a, seed=s, **SHORT) for d, a, s in CASES]
    got = simulate_batch(scs)
    for sc, b in zip(scs, got):
        ref = simulate(sc).metrics
        # tolerance: rounding only; runs the delay mismatch drives unstable grow large numbers
        rel = 1e-9 if not ref["diverged"] and ref["control_energy"] < 1e6 else 1e-6
        for key, want in ref.items():
            assert close(b[key], want, rel), (name, sc.delay_s, key, b[key], want)
    if name in ("aifc", "pi"):
        assert all(m["diverged"] for m in got)  # the paper's gains without prediction: flagged


def test_batch_matches_each_run_alone_with_delay_inference():
    from daif_mav.core.daif_plus import DAIFPlusConfig, infer_delay_config
    full = infer_delay_config()
    decimated = DAIFPlusConfig(infer_delay=True, delay_score_every=3)   # adaptive d; own batch
    batches = [[Scenario(controller="daif+", config=full, delay_s=0.1, assumed_delay_s=0.2, seed=0, **SHORT),
                Scenario(controller="daif+", config=full, delay_s=0.15, assumed_delay_s=0.075, seed=1, **SHORT)],
               [Scenario(controller="daif+", config=decimated, delay_s=0.2, assumed_delay_s=0.3, seed=2, **SHORT)]]
    for group in batches:
        for sc, b in zip(group, simulate_batch(group)):
            ref = simulate(sc).metrics
            assert not ref["diverged"]
            for key, want in ref.items():
                assert close(b[key], want, 1e-9), (sc.delay_s, key, b[key], want)


def test_batch_daif_plus_reports_spe_and_free_energy():
    m = simulate_batch([Scenario(controller="daif+", **SHORT)])[0]
    assert 0 < m["rms_spe"] < 0.2 and math.isfinite(m["mean_free_energy"])


def test_a_run_does_not_depend_on_its_batch():
    scs = [Scenario(controller="daif+", delay_s=d, seed=s, duration_s=1.5, settle_s=0.5)
           for d, s in [(0.1, 0), (0.37, 4), (0.25, 9), (0.5, 1)]]
    together = simulate_batch(scs)
    alone = [simulate_batch([sc])[0] for sc in (scs[1], scs[3])]
    assert together[1] == alone[0] and together[3] == alone[1]


def test_batch_rejects_mixed_scenarios():
    with pytest.raises(ValueError, match="differ only"):
        simulate_batch([Scenario(controller="daif"), Scenario(controller="smith")])
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        simulate_batch([Scenario(controller="nope")])


def test_grid_order_and_batches():
    spec = SweepSpec(controllers=("daif", "smith"), delays_s=(0.1, 0.2), mismatch=(-0.5, 0.0),
                     disturbance=(0.0, 1.0), seeds=(0, 1, 2))
    runs = spec.runs()
    assert len(runs) == spec.n_runs == 48 and [r["run"] for r in runs] == list(range(48))
    assert {(r["controller"], r["delay_s"], r["mismatch"], r["disturbance_scale"], r["seed"])
            for r in runs}.__len__() == 48
    assert runs[5]["assumed_delay_s"] == pytest.approx(runs[5]["delay_s"] * 0.5)
    bs = batches(spec, 7)
    assert all(len({r["controller"] for r in b}) == 1 and len(b) <= 7 for b in bs)
    assert sorted(r["run"] for b in bs for r in b) == list(range(48))
    assert spec.scenario(runs[0]).disturbances == ()
    assert spec.scenario(runs[-1]).disturbances[0].accel == (-40.0, -50.0)


SMALL = SweepSpec(controllers=("daif", "daif+"), delays_s=(0.1, 0.3), mismatch=(0.0, 0.5),
                  seeds=(0, 1), duration_s=1.5)


def test_serial_and_processes_give_identical_rows():
    serial = run_sweep(SMALL, workers=1, batch_size=16)
    procs = run_sweep(SMALL, workers=2, batch_size=3)
    assert serial == procs
    assert len(serial) == SMALL.n_runs and set(serial[0]) == set(COLUMNS)


def test_cli_writes_table_and_figures(tmp_path, capsys):
    out = tmp_path / "sw"
    rc = main(["sweep", "--controllers", "daif,smith", "--delays", "0.1,0.2", "--mismatch", "-0.5,0",
               "--disturbance", "0,1", "--seeds", "2", "--duration", "3.5", "--workers", "1",
               "--no-progress", "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert len(rows) == 2 * 2 * 2 * 2 * 2 and list(rows[0]) == list(COLUMNS)
    doc = json.loads((out / "runs.json").read_text())
    assert len(doc["runs"]) == len(rows) and doc["grid"]["mismatch"] == [-0.5, 0.0]
    assert all(r["disturbance_peak_m"] is None for r in doc["runs"] if r["disturbance_scale"] == 0)
    for png in ("error_vs_delay.png", "mismatch_heatmap.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any(r["rms_cross_track_m"] for r in doc["runs"])  # settled metrics after 3 s
    assert "32 runs" in capsys.readouterr().out


def test_toml_config_and_flag_override(tmp_path):
    cfg = tmp_path / "grid.toml"
    cfg.write_text('controllers = ["smith"]\ndelays = [0.1, 0.2]\nmismatch = [0.0]\nseeds = [3, 4]\n'
                   'duration_s = 1.0\nworkers = 1\n')
    out = tmp_path / "o"
    assert main(["sweep", "--config", str(cfg), "--delays", "0.15", "--no-progress", "--out", str(out)]) == 0
    runs = json.loads((out / "runs.json").read_text())["runs"]
    assert {r["delay_s"] for r in runs} == {0.15} and {r["seed"] for r in runs} == {3, 4}
    assert {r["controller"] for r in runs} == {"smith"}


@pytest.mark.parametrize("argv, message", [
    (["--controllers", "daif,nope"], "unknown controller"),
    (["--delays", "0.1,x"], "comma-separated numbers"),
    (["--mismatch", "-2"], "mismatch must be >= -1"),
    (["--seeds", "0"], "at least 1"),
    (["--config", "/nonexistent.toml"], "not found"),
])
def test_cli_usage_errors_are_one_line(tmp_path, capsys, argv, message):
    rc = main(["sweep", *argv, "--no-progress", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and "\n" not in err and "Traceback" not in err


def test_progress_bar_shows_rate_and_eta():
    buf = io.StringIO()
    bar = Progress(10, stream=buf, enabled=True)
    bar.update(4)
    bar.update(6)
    bar.close()
    text = buf.getvalue()
    assert "40.0% 4/10 runs" in text and "ETA" in text and "100.0% 10/10" in text
    silent = io.StringIO()
    Progress(3, stream=silent).update(3)  # StringIO is not a terminal
    assert silent.getvalue() == ""

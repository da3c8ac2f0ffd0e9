"""`daif-mav sweep --dask`: the same rows on a Dask cluster as locally."""

import pytest

distributed = pytest.importorskip("distributed")

from daif_mav.sim.sweep import SweepSpec, run_sweep  # noqa: E402

SPEC = SweepSpec(controllers=("daif+", "smith"), delays_s=(0.1, 0.25), mismatch=(-0.2, 0.0),
                 seeds=(0, 3), duration_s=1.2)


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as c:
        yield c


def test_dask_cluster_gives_the_local_rows(cluster):
    local = run_sweep(SPEC, workers=1)
    remote = run_sweep(SPEC, dask_address=cluster.scheduler_address, batch_size=3)
    assert remote == local and len(remote) == SPEC.n_runs


def test_dask_via_cli(cluster, tmp_path):
    from daif_mav.cli import main
    import json
    out = tmp_path / "d"
    assert main(["sweep", "--controllers", "smith", "--delays", "0.1", "--seeds", "2", "--duration", "1",
                 "--dask", cluster.scheduler_address, "--no-progress", "--out", str(out)]) == 0
    assert len(json.loads((out / "runs.json").read_text())["runs"]) == 2


def test_unreachable_scheduler_is_a_clear_error():
    from daif_mav.sim.sweep import SweepError
    with pytest.raises(SweepError, match="Dask scheduler at tcp://127.0.0.1:9"):
        run_sweep(SPEC, dask_address="tcp://127.0.0.1:9", dask_timeout_s=1.0)

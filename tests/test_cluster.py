"""Studies on a dask.distributed cluster: the same results as local workers, and workers checked first."""

from __future__ import annotations

import distributed
import pytest

from turret_stab.execution import DaskCluster, check_workers


def test_workers_are_checked_for_version_and_threads():
    assert check_workers({"tcp://a:1": "1.0", "tcp://b:2": "1.0"}, {"tcp://a:1": 1, "tcp://b:2": 1}, "1.0") == []
    assert check_workers({"tcp://a:1": "0.9", "tcp://b:2": "1.0"}, {"tcp://a:1": 1, "tcp://b:2": 4}, "1.0") == [
        "worker tcp://a:1 runs turret-stab 0.9, expected 1.0 (install the same version everywhere)",
        "worker tcp://b:2 has 4 threads, expected 1 (start it with --nthreads 1)",
    ]
    assert check_workers({}, {}, "1.0") == [
        "the cluster has no workers (start some: dask worker tcp://SCHEDULER:8786 --nthreads 1)"
    ]


@pytest.mark.processes
def test_a_study_on_a_local_cluster_writes_the_bytes_of_a_study_run_here(tmp_path, monkeypatch):
    """``compare --cluster`` against ``compare --jobs 1``: results.json, results.csv and runs.csv equal."""
    from turret_stab.cli import main

    monkeypatch.chdir(tmp_path)
    args = ["compare", "paper_seeds", "--seeds", "3", "--duration", "0.05"]
    assert main([*args, "--out", "here", "--jobs", "1"]) == 0
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
    ) as lc:
        assert main([*args, "--out", "there", "--cluster", lc.scheduler_address]) == 0
    for name in ("results.json", "results.csv", "runs.csv"):
        assert (tmp_path / "there" / name).read_bytes() == (tmp_path / "here" / name).read_bytes(), name


@pytest.mark.processes
def test_a_cluster_with_threaded_workers_is_refused_before_anything_runs():
    from turret_stab.errors import ScenarioError

    cluster = distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
    )
    with cluster, pytest.raises(ScenarioError, match="has 2 threads, expected 1"):
        DaskCluster(cluster)

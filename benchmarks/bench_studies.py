"""Study execution speed: a Monte Carlo on one process, on local workers and on a dask LocalCluster.

    python benchmarks/bench_studies.py              # 200 runs of 1 s (paper_monte_carlo, 100 seeds)
    python benchmarks/bench_studies.py --quick      # 20 runs of 0.1 s (a smoke run)

Each case runs on each backend (``--backends``, default ``python,compiled``).
Measures (median of ``--repeats`` interleaved repeats, 3 by default), for ``--jobs 1`` (in this
process), ``--jobs 2`` (two spawned workers) and a two-worker dask ``LocalCluster`` (if dask is
installed): the wall time of the whole study (worker start-up included), the speed-up against
``--jobs 1``, the overhead per run and the start-up (the slope and intercept of the wall time of
studies of 10-step runs against their number of runs; such a run is nearly all overhead: scenario
loading, pre-check, model compilation, dispatch), and the peak memory (max RSS) of the study process
and of each worker. Results go to
``runs/benchmarks/bench_studies.json`` (untracked; ``--out PATH`` elsewhere). It asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")  # as the CLI does, before numpy loads: the in-process case is fair

from turret_stab.execution import InProcess, LocalPool, available_cores  # noqa: E402
from turret_stab.study import load_study, run_study  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def max_rss_mib(who: int = resource.RUSAGE_SELF) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0


def _worker_rss() -> float:
    return max_rss_mib()


def timed(study, duration: float, make, backend: str | None = None) -> tuple[float, dict]:
    """(wall s, extra facts) of ``run_study`` on the executor ``make()`` gives, every run on ``backend``."""
    start = time.perf_counter()
    executor, cleanup = make()
    facts: dict = {}
    try:
        run_study(study, duration=duration, executor=executor, backend=backend)
        if hasattr(executor, "client"):
            facts["worker_max_rss_mib"] = sorted(executor.client.run(_worker_rss).values())
    finally:
        cleanup()
    return time.perf_counter() - start, facts


def executors():
    """(name, factory) of each executor; a factory returns (executor, cleanup)."""
    yield "jobs1", lambda: (InProcess(), lambda: None)

    def pool():
        executor = LocalPool(2)
        return executor, executor.close

    yield "jobs2", pool
    try:
        import distributed
    except ImportError:
        return

    def dask():
        from turret_stab.execution import DaskCluster

        cluster = distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
        )
        executor = DaskCluster(cluster)

        def cleanup():
            executor.close()
            cluster.close()

        return executor, cleanup

    yield "dask_local_cluster2", dask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="20 runs of 0.1 s")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the median is reported")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "benchmarks" / "bench_studies.json")
    parser.add_argument("--backends", default="python,compiled", help="comma-separated backends to measure")
    args = parser.parse_args()
    backends = args.backends.split(",")
    seeds, duration = (10, 0.1) if args.quick else (100, 1.0)
    study = load_study("paper_monte_carlo", seeds=seeds)
    runs = len(study.variants) * seeds
    results = {"runs": runs, "run_duration_s": duration, "cores": available_cores(),
               "python": platform.python_version(), "cases": {}}  # fmt: skip
    tiny = 10 * 1e-4  # 10 steps: a run that is nearly all overhead
    small, large = load_study("paper_monte_carlo", seeds=seeds // 2), study
    cases = [(f"{name}_{backend}", make, backend) for backend in backends for name, make in executors()]
    walls: dict[str, list[float]] = {name: [] for name, _, _ in cases}
    facts_of: dict[str, dict] = {}
    for _ in range(args.repeats):  # interleaved: a slow spell of the machine hits every case alike
        for name, make, backend in cases:
            wall, facts_of[name] = timed(study, duration, make, backend)
            walls[name].append(wall)
    for name, make, backend in cases:
        wall, facts = statistics.median(walls[name]), facts_of[name]
        # per-run overhead = the slope of the wall time of 10-step studies against their run count; the
        # intercept is the start-up (spawning the workers, importing MuJoCo there)
        w_small, _ = timed(small, tiny, make, backend)
        w_large, _ = timed(large, tiny, make, backend)
        n_small = len(small.variants) * small.seeds
        workers = 1 if name.startswith("jobs1") else 2
        per_run = (w_large - w_small) / (runs - n_small)
        case = {"wall_s": wall, "wall_s_repeats": walls[name], "per_run_ms": 1e3 * wall / runs,
                "overhead_per_run_ms": 1e3 * per_run * workers,
                "startup_s": w_small - per_run * n_small, **facts}  # fmt: skip
        results["cases"][name] = case
        overhead = case["overhead_per_run_ms"]
        print(f"{name:>28}: {wall:7.1f} s for {runs} runs of {duration:g} s; overhead {overhead:.0f} ms per run "
              f"(worker time), start-up {case['startup_s']:.1f} s", flush=True)  # fmt: skip
    base = results["cases"][f"jobs1_{backends[0]}"]["wall_s"]
    for case in results["cases"].values():
        case["speedup_vs_jobs1"] = base / case["wall_s"]  # against --jobs 1 on the first backend
    results["study_process_max_rss_mib"] = max_rss_mib()
    results["local_workers_max_rss_mib"] = max_rss_mib(resource.RUSAGE_CHILDREN)
    for name, case in results["cases"].items():
        print(f"{name:>28}: speed-up {case['speedup_vs_jobs1']:.2f}x against jobs1_{backends[0]}")
    print(f"peak memory: study process {results['study_process_max_rss_mib']:.0f} MiB, largest local worker "
          f"{results['local_workers_max_rss_mib']:.0f} MiB", flush=True)  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

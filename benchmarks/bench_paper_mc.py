"""A 10,000-run Monte Carlo of the paper's loop: its wall time, and its throughput against bare MuJoCo.

    python benchmarks/bench_paper_mc.py                  # 10,000 runs of 2 s, --executor batch, 2 threads
    python benchmarks/bench_paper_mc.py --duration 10    # the paper's 10 s runs (five times as long)
    python benchmarks/bench_paper_mc.py --executors batch,local --runs 2000
    python benchmarks/bench_paper_mc.py --quick          # 40 runs of 0.2 s (a smoke run)

The study: ``paper_monte_carlo`` (the paper's Fig. 5 scenario, feedback alone against observer 2's
compensation, paired seed by seed) with ``--runs / 2`` seeds, compiled backend. Cases, interleaved in each
repeat: bare ``mj_step`` of the paper's model (no callbacks) for one run's steps on one thread, then the study
on each executor (``--jobs`` threads for the batch, worker processes for local, started in the timing).
Reported: the wall time, runs per second, the study's MuJoCo steps per wall-clock second and its ratio to
the bare steps/s times ``--jobs`` (the efficiency: 1.0 is the physics alone on every core), and the batch's
wall per run by phase. Results go to ``runs/benchmarks/bench_paper_mc.json`` (untracked; ``--out PATH``
elsewhere). It asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import mujoco  # noqa: E402
from _results import print_phases, write  # noqa: E402

from turret_stab.batch import BatchExecutor  # noqa: E402
from turret_stab.execution import LocalPool  # noqa: E402
from turret_stab.scenario import load_model, load_scenario  # noqa: E402
from turret_stab.study import load_study, run_study  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
STUDY = ROOT / "scenarios" / "studies" / "paper_monte_carlo.toml"
BASE = ROOT / "scenarios" / "paper_fig5.toml"


def bare(duration: float) -> float:
    """s per MuJoCo step of bare ``mj_step`` of the paper's model (one run's steps, one thread)."""
    s = load_scenario(BASE, duration=duration)
    tm = load_model(s)
    d = mujoco.MjData(tm.model)
    steps = round(duration / s.sim.timestep)
    start = time.perf_counter()
    mujoco.mj_step(tm.model, d, nstep=steps)
    return (time.perf_counter() - start) / steps


def study_wall(study, duration: float, executor) -> tuple[float, int]:
    """(wall s, runs that ended ok) of the study on ``executor``."""
    start = time.perf_counter()
    try:
        rows = run_study(study, duration=duration, executor=executor, backend="compiled")
    finally:
        executor.close()
    wall = time.perf_counter() - start
    failures = [f for r in rows for f in r["failures"]]
    if failures:
        raise SystemExit(f"benchmark study had failed runs: {failures[:2]}")
    return wall, sum(len(r["runs"]) for r in rows)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10_000, help="runs (two variants: runs / 2 seeds; default 10000)")
    p.add_argument("--duration", type=float, default=2.0, help="simulated s per run (default 2; the paper's: 10)")
    p.add_argument("--jobs", type=int, default=2, help="threads (batch) and worker processes (local)")
    p.add_argument("--executors", default="batch", help="comma-separated: batch, local (default batch)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="40 runs of 0.2 s")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "benchmarks" / "bench_paper_mc.json")
    args = p.parse_args()
    if args.quick:
        args.runs, args.duration = 40, 0.2
    executors = [e.strip() for e in args.executors.split(",") if e.strip()]
    if any(e not in ("batch", "local") for e in executors):
        raise SystemExit(f"--executors: expected batch and/or local (got {args.executors!r})")
    seeds = max(1, args.runs // 2)
    study = load_study(STUDY, allow_large=True, seeds=seeds)
    runs = 2 * seeds
    steps_per_run = round(args.duration / load_scenario(BASE).sim.timestep)
    total_steps = steps_per_run * runs
    # warm-up: numba in this process, the batch callbacks
    study_wall(load_study(STUDY, seeds=2), 0.05, BatchExecutor(args.jobs, "batch"))
    walls: dict[str, list[float]] = {"bare_per_step": [], **{e: [] for e in executors}}
    phases: dict[str, float] = {}
    for _ in range(args.repeats):
        walls["bare_per_step"].append(bare(args.duration))
        for name in executors:
            executor = BatchExecutor(args.jobs, "batch") if name == "batch" else LocalPool(args.jobs)
            wall, done = study_wall(study, args.duration, executor)
            if done != runs:
                raise SystemExit(f"{name}: {done} of {runs} runs ended ok")
            walls[name].append(wall)
            if name == "batch":
                phases = {k: v / runs for k, v in executor.timings.items()}
    bare_rate = 1.0 / statistics.median(walls["bare_per_step"])
    machine = {"platform": platform.platform(), "cores": len(os.sched_getaffinity(0)), "load_avg": os.getloadavg()}
    result = {"machine": machine, "runs": runs, "duration_s": args.duration, "jobs": args.jobs,
              "repeats": args.repeats, "bare_steps_per_s_one_thread": bare_rate}  # fmt: skip
    print(f"paper Monte Carlo: {runs:,} runs of {args.duration:g} s ({total_steps:.3g} steps), --jobs {args.jobs}; "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    print(f"  bare mj_step, one thread: {bare_rate:,.0f} steps/s; x {args.jobs} = {bare_rate * args.jobs:,.0f}")
    for name in executors:
        wall = statistics.median(walls[name])
        rate = total_steps / wall
        efficiency = rate / (bare_rate * args.jobs)
        result[name] = {"wall_s": walls[name], "runs_per_s": runs / wall, "steps_per_s": rate,
                        "efficiency": efficiency, "wall_per_run_s": wall / runs}  # fmt: skip
        print(f"  --executor {name:<6} wall {wall:8.1f} s ({wall / 60:.1f} min)  {runs / wall:7.1f} runs/s  "
              f"{rate:>10,.0f} steps/s  efficiency {efficiency:.2f}  ({1e3 * wall / runs:.1f} ms per run)")  # fmt: skip
    if phases:
        result["batch_phases_s_per_run"] = phases
        print_phases(phases, 1)
    write(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

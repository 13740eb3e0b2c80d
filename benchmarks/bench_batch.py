"""Study throughput against bare MuJoCo: the batch executor and the local workers on a two-axis Monte Carlo.

    python benchmarks/bench_batch.py                    # 1,000 runs of 2 s (issue 26), 2 threads, 1 repeat
    python benchmarks/bench_batch.py --runs 64 --repeats 3
    python benchmarks/bench_batch.py --quick            # 8 runs of 0.2 s (a smoke run)

The study: ``two_axis_terrain`` (its model, compiled backend) as a Monte Carlo of ``--runs`` seeds with the
gun's unbalance drawn uniform in [0, 0.1] m per replicate (each run its own model: the batch's set_models).
Cases, interleaved in each repeat: (a) bare ``mj_step`` of the same model (its suspension held by
constant road forces, no callbacks) for one run's steps on one thread, and (a2) the same as a bare
``mujoco.batch`` on N threads (what a busy machine gives N threads); (a3) the study's own simulations (built as
the batch executor builds them) with their compiled callbacks, a block of steps each and no Python between
blocks (the ceiling of the executor: the physics with the callbacks); (b) the study with
``--executor batch --jobs N`` (``BatchExecutor``); (c) the same with ``--executor local --jobs N``
(``LocalPool``: spawned workers, started in the timing). Throughput is the study's MuJoCo steps per
wall-clock second; its ratio to (a)'s steps/s times N is the efficiency (1.0: the physics alone on N
cores). Also the wall per run, and the batch's by phase (``BatchExecutor.timings``: parsing and
pre-checks, models, building the runs' loops, per-block Python work, the batch's steps). Results go to
``runs/benchmarks/bench_batch.json`` (untracked; ``--out PATH`` elsewhere). It asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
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
BASE = ROOT / "scenarios" / "two_axis_terrain.toml"
STUDY = """name = "bench-batch"
kind = "monte_carlo"
base = "{base}"
seeds = {runs}

[[variant]]
name = "obs2"
overrides = {{ "sim.backend" = "compiled" }}

[uncertain."gun.unbalance"]
distribution = "uniform"
low = 0.0
high = 0.1
"""


def bare(duration: float) -> tuple[float, int]:
    """(wall s, steps) of bare mj_step of the two-axis model for one run, road forces held constant (as
    bench_loop.py's case (e))."""
    from turret_stab.vehicle import VehicleSpec, static_preload

    s = load_scenario(BASE, duration=duration)
    tm = load_model(s)
    d = mujoco.MjData(tm.model)
    preload = static_preload(tm, VehicleSpec())
    d.ctrl[tm.model.nu - len(preload) :] = VehicleSpec().spring * preload
    steps = round(duration / s.sim.timestep)
    start = time.perf_counter()
    mujoco.mj_step(tm.model, d, nstep=steps)
    return time.perf_counter() - start, steps


def bare_batch(duration: float, jobs: int, nsim: int) -> tuple[float, int]:
    """(wall s, steps) of a bare ``mujoco.batch`` of ``nsim`` such simulations on ``jobs`` threads: what the
    machine gives N threads of bare physics right now."""
    import mujoco.batch as mb

    from turret_stab.vehicle import VehicleSpec, static_preload

    s = load_scenario(BASE, duration=duration)
    tm = load_model(s, userdata=1)
    preload = static_preload(tm, VehicleSpec())
    b = mb.Batch(tm.model, nsim, nthread=jobs, persistent=True)
    b.bind("ctrl")[:, tm.model.nu - len(preload) :] = VehicleSpec().spring * preload
    steps = round(duration / s.sim.timestep)
    start = time.perf_counter()
    b.step(nstep=steps)
    return time.perf_counter() - start, steps * nsim


def callbacks_batch(jobs: int, nsim: int) -> tuple[float, int]:
    """(wall s, steps) of ``nsim`` of the study's simulations (two-axis runs with drawn unbalances, as the batch
    executor sets them up) stepping one block each on ``jobs`` threads with the compiled callbacks."""
    import mujoco.batch as mb
    import numpy as np

    from turret_stab import batch as executor
    from turret_stab.loop import ClosedLoop
    from turret_stab.model import installed_callbacks

    loops = []
    for i in range(nsim):
        s = load_scenario(BASE, {"sim.backend": "compiled", "seed": i + 1, "gun.unbalance": 0.1 * i / nsim},
                          duration=1.0)  # fmt: skip
        loops.append(ClosedLoop(s, turret=load_model(s, userdata=1)))
    first = loops[0].model
    b = mb.Batch(first, nsim, nthread=jobs, persistent=True)
    rows = np.array([loop.native.plan.address for loop in loops], dtype=np.int64)
    executor.point_table(rows, first)
    userdata = b.bind("userdata")
    for i, loop in enumerate(loops):
        loop.prepare_block(0)
        mujoco.mj_getState(loop.model, loop.data, b.state[i], mujoco.mjtState.mjSTATE_INTEGRATION)
        userdata[i, -1] = i + 1
    b.set_models([loop.model for loop in loops])
    passive, control = executor.batch_callbacks()
    steps = loops[0].steps_per_block
    try:
        with installed_callbacks(passive.ctypes, control.ctypes, []):
            start = time.perf_counter()
            b.step(nstep=steps)
            wall = time.perf_counter() - start
    finally:
        executor.TABLE[:] = 0
    if any(loop.native.plan.status() for loop in loops):
        raise SystemExit("benchmark (a3): a simulation diverged")
    return wall, steps * nsim


THIS_THREAD_CPU: list[float] = []
"""CPU s of this thread (time.thread_time) in each study of :func:`study_wall`: the batch's Python, not its steps."""


def study_wall(study, duration: float, executor) -> float:
    start, cpu = time.perf_counter(), time.thread_time()
    try:
        rows = run_study(study, duration=duration, executor=executor)
    finally:
        executor.close()
    wall = time.perf_counter() - start
    THIS_THREAD_CPU.append(time.thread_time() - cpu)
    failures = [f for r in rows for f in r["failures"]]
    if failures:
        raise SystemExit(f"benchmark study had failed runs: {failures[:2]}")
    return wall


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1000, help="Monte Carlo runs (default 1000, the issue's)")
    p.add_argument("--duration", type=float, default=2.0, help="simulated s per run (default 2)")
    p.add_argument("--jobs", type=int, default=2, help="threads (batch) and worker processes (local)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--skip-local", action="store_true", help="only bare and batch")
    p.add_argument("--quick", action="store_true", help="8 runs of 0.2 s")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "benchmarks" / "bench_batch.json")
    args = p.parse_args()
    if args.quick:
        args.runs, args.duration = 8, 0.2
    folder = Path(tempfile.mkdtemp())
    (folder / "study.toml").write_text(STUDY.format(base=BASE, runs=args.runs))
    study = load_study(folder / "study.toml", allow_large=True)
    steps_per_run = round(args.duration / 1e-4)
    total_steps = steps_per_run * args.runs
    # warm-up: numba in this process, the batch callbacks
    study_wall(load_study(folder / "study.toml", allow_large=True, seeds=2), 0.05, BatchExecutor(args.jobs, "batch"))
    walls: dict[str, list[float]] = {"a_bare_per_step": [], "a2_bare_batch_per_step": [],
                                     "a3_callbacks_batch_per_step": [], "b_batch": [], "c_local": []}  # fmt: skip
    for _ in range(args.repeats):
        wall, steps = bare(args.duration)
        walls["a_bare_per_step"].append(wall / steps)
        wall, steps = bare_batch(args.duration, args.jobs, 4 * args.jobs)
        walls["a2_bare_batch_per_step"].append(wall / steps)
        wall, steps = callbacks_batch(args.jobs, 4 * args.jobs)
        walls["a3_callbacks_batch_per_step"].append(wall / steps)
        executor = BatchExecutor(args.jobs, "batch")
        walls["b_batch"].append(study_wall(study, args.duration, executor))
        batch_cpu = THIS_THREAD_CPU[-1]
        if not args.skip_local:
            walls["c_local"].append(study_wall(study, args.duration, LocalPool(args.jobs)))
    bare_rate = 1.0 / statistics.median(walls["a_bare_per_step"])
    bare_threads = 1.0 / statistics.median(walls["a2_bare_batch_per_step"])
    callbacks_threads = 1.0 / statistics.median(walls["a3_callbacks_batch_per_step"])
    machine = {"platform": platform.platform(), "cores": len(os.sched_getaffinity(0)), "load_avg": os.getloadavg()}
    result = {"machine": machine, "runs": args.runs, "duration_s": args.duration, "jobs": args.jobs}
    result.update(repeats=args.repeats, bare_steps_per_s_one_thread=bare_rate, bare_batch_steps_per_s=bare_threads,
                  callbacks_batch_steps_per_s=callbacks_threads)  # fmt: skip
    print(f"two-axis Monte Carlo, {args.runs} runs of {args.duration:g} s ({total_steps:.3g} steps), "
          f"--jobs {args.jobs}; load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    print(f"  (a) bare mj_step, one thread: {bare_rate:,.0f} steps/s; x {args.jobs} = {bare_rate * args.jobs:,.0f}")
    print(f"  (a2) bare mujoco.batch, {args.jobs} threads: {bare_threads:,.0f} steps/s "
          f"({bare_threads / (bare_rate * args.jobs):.2f} of (a) x {args.jobs}: what the machine gives)")  # fmt: skip
    ceiling = callbacks_threads / (bare_rate * args.jobs)
    print(f"  (a3) the study's simulations with their callbacks, no Python between blocks: {callbacks_threads:,.0f} "
          f"steps/s ({ceiling:.2f} of (a) x {args.jobs}: the executor's ceiling)")  # fmt: skip
    for key, label in (("b_batch", "(b) --executor batch"), ("c_local", "(c) --executor local")):
        if not walls[key]:
            continue
        wall = statistics.median(walls[key])
        rate = total_steps / wall
        efficiency = rate / (bare_rate * args.jobs)
        result[key] = {"wall_s": walls[key], "steps_per_s": rate, "efficiency": efficiency,
                       "of_bare_batch": rate / bare_threads, "wall_per_run_s": wall / args.runs}  # fmt: skip
        print(f"  {label:<22} wall {wall:8.1f} s  {rate:>10,.0f} steps/s  {efficiency:.2f} of (a) x {args.jobs}, "
              f"{rate / bare_threads:.2f} of (a2)  ({1e3 * wall / args.runs:.0f} ms per run)")  # fmt: skip
    phases = {k: v / args.runs for k, v in executor.timings.items()}
    result["batch_phases_s_per_run"] = phases
    print_phases(phases, 0)
    result["batch_this_thread_cpu_s_per_run"] = batch_cpu / args.runs
    print(f"  batch: this thread's CPU {1e3 * batch_cpu / args.runs:.1f} ms per run (last repeat; its Python, "
          "overlapped with the steps)")  # fmt: skip
    if walls["c_local"]:
        ratio = statistics.median(walls["c_local"]) / statistics.median(walls["b_batch"])
        result["batch_speedup_over_local"] = ratio
        print(f"  batch is {ratio:.2f}x the local executor's throughput")
    write(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

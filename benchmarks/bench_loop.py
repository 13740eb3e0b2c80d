"""Closed-loop speed against bare MuJoCo: steps per second, ratios and real-time factors.

    python benchmarks/bench_loop.py            # 10 s simulated per case, median of 5 repeats
    python benchmarks/bench_loop.py --quick    # a few thousand steps (CI smoke run)
    python benchmarks/bench_loop.py --scaling  # also cost per step and peak memory at 1, 10, 100 s

Cases, run interleaved in one process (each repeat runs every case in turn); (b), (c) and (f) on
each backend (``python``, and ``compiled`` when numba is installed):

  (a) bare ``mj_step`` of the same model, no callbacks (the ceiling)
  (b) the paper's Fig. 5 loop: friction callback, controller, both observers, noise, trace, metrics
  (c) the same with the rerun recording
  (d) ``turret_stab.reference``: plain-Python integration of the same one-axis equations
  (e) bare ``mj_step`` of the two-axis vehicle on its suspension (``two_axis_terrain``'s model)
  (f) the two-axis terrain loop (``two_axis_terrain``): both axes, road forces, LOS columns, metrics

(b)-(d) and (f) are timed as a user pays for them: a whole ``turret_stab.run`` (model compile
included; the compiled callbacks are built once per process, in the warm-up). Without ``--quick``
the compiled backend's start-up is measured too, in fresh processes: cold (empty numba cache) and
warm.
Results also go to ``runs/benchmarks/bench_loop.json`` (untracked; ``--out PATH`` elsewhere). It
asserts nothing about speed.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mujoco

from turret_stab import load_scenario, reference, run
from turret_stab.model import TurretModel

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_fig5.toml"
TWO_AXIS = ROOT / "scenarios" / "two_axis_terrain.toml"


def scenario_for(duration: float):
    return load_scenario(SCENARIO, duration=duration)


def bare_steps(duration: float, timestep: float) -> float:
    """Wall time of bare mj_step for the run's number of steps (hull drive at a constant torque)."""
    tm = TurretModel.load("turret_azimuth", timestep)
    d = mujoco.MjData(tm.model)
    d.ctrl[tm.hull_actuator] = 0.01
    n = round(duration / timestep)
    start = time.perf_counter()
    mujoco.mj_step(tm.model, d, nstep=n)
    return time.perf_counter() - start


def bare_two_axis(duration: float) -> float:
    """Wall time of bare mj_step of the two-axis model with its suspension, held by constant road forces."""
    from turret_stab.scenario import load_model
    from turret_stab.vehicle import VehicleSpec, static_preload

    s = load_scenario(TWO_AXIS, duration=duration)
    tm = load_model(s)
    d = mujoco.MjData(tm.model)
    preload = static_preload(tm, VehicleSpec())
    first = tm.model.nu - len(preload)
    d.ctrl[first:] = VehicleSpec().spring * preload
    n = round(duration / s.sim.timestep)
    start = time.perf_counter()
    mujoco.mj_step(tm.model, d, nstep=n)
    return time.perf_counter() - start


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(duration: float, repeats: int, backends: tuple[str, ...]) -> dict:
    s = scenario_for(duration)
    steps = round(duration / s.sim.timestep)
    two_axis = load_scenario(TWO_AXIS, duration=duration)
    with_backend = {b: load_scenario(SCENARIO, {"sim.backend": b}, duration=duration) for b in backends}
    two_axis_with = {b: load_scenario(TWO_AXIS, {"sim.backend": b}, duration=duration) for b in backends}
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "bench.rrd"
        cases = {"a_bare": lambda: bare_steps(duration, s.sim.timestep)}
        for b in backends:
            cases[f"b_loop_{b}"] = lambda b=b: timed(lambda: run(with_backend[b]))
            cases[f"c_loop_recording_{b}"] = lambda b=b: timed(lambda: run(with_backend[b], recording=rrd))
        cases["d_plain_python"] = lambda: timed(lambda: reference.integrate(s))
        cases["e_bare_two_axis"] = lambda: bare_two_axis(duration)
        for b in backends:
            cases[f"f_two_axis_loop_{b}"] = lambda b=b: timed(lambda: run(two_axis_with[b]))
        for b in backends:  # warm-up: imports, the compiled callbacks, first model compile
            run(load_scenario(SCENARIO, {"sim.backend": b}, duration=min(duration, 0.1)))
            run(load_scenario(TWO_AXIS, {"sim.backend": b}, duration=min(duration, 0.1)))
        times: dict[str, list[float]] = {k: [] for k in cases}
        for _ in range(repeats):  # interleaved: each repeat runs every case in turn
            for key, case in cases.items():
                times[key].append(case())
    del two_axis
    median = {k: statistics.median(v) for k, v in times.items()}
    rate = {k: steps / v for k, v in median.items()}
    ratio = {k: rate[k] / rate["a_bare"] for k in median if k.startswith(("b_", "c_", "d_"))}
    ratio.update({k: rate[k] / rate["e_bare_two_axis"] for k in median if k.startswith("f_")})  # its own model
    return {
        "duration_s": duration,
        "steps": steps,
        "repeats": repeats,
        "median_wall_s": median,
        "steps_per_s": rate,
        "ratio_to_bare": ratio,
        "real_time_factor": {k: duration / median[k] for k in median if k.startswith(("b_", "c_", "f_"))},
        "recording_overhead": {b: median[f"c_loop_recording_{b}"] / median[f"b_loop_{b}"] - 1.0 for b in backends},
    }


COMPILE_PROBE = (
    "import time; t = time.perf_counter(); from turret_stab import jitcache; jitcache.load(); "
    "print(time.perf_counter() - t)"
)


def compile_cost() -> dict:
    """Wall time of importing the compiled backend and building its callbacks in a fresh process:
    with an empty numba cache (cold: the kernels compile) and then with the cache it left (warm)."""
    import os

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        probe = [sys.executable, "-c", COMPILE_PROBE]
        cold = float(subprocess.run(probe, env=env, capture_output=True, text=True, check=True).stdout)
        warm = [float(subprocess.run(probe, env=env, capture_output=True, text=True, check=True).stdout)
                for _ in range(3)]  # fmt: skip
    bare = [sys.executable, "-c", "import time; t = time.perf_counter(); import turret_stab.loop; "
            "print(time.perf_counter() - t)"]  # fmt: skip
    python = statistics.median(float(subprocess.run(bare, capture_output=True, text=True, check=True).stdout)
                               for _ in range(3))  # fmt: skip
    return {"cold_s": cold, "warm_s": statistics.median(warm), "python_backend_import_s": python}


def one(duration: float) -> dict:
    """One run of (b) in this process: cost per step (whole run, and stepping alone) and peak memory."""
    import resource

    from turret_stab.loop import ClosedLoop
    from turret_stab.metrics import MetricsAccumulator
    from turret_stab.trace import TraceKeeper

    s = scenario_for(duration)
    steps = round(duration / s.sim.timestep)
    wall = timed(lambda: run(s))
    loop = ClosedLoop(s)
    keeper = TraceKeeper(loop.n_samples, [o.name for o in s.observers])
    stepping = timed(lambda: loop.run(sinks=[keeper.add, MetricsAccumulator(s).add]))
    return {
        "duration_s": duration,
        "us_per_step": 1e6 * wall / steps,
        "us_per_step_stepping": 1e6 * stepping / steps,
        "trace_mb": sum(a.nbytes for _, a in keeper.result().columns()) / 1e6,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


LABELS = {"a_bare": "(a) bare mj_step", "b_loop": "(b) Fig. 5 loop", "c_loop_recording": "(c) loop + recording",
          "d_plain_python": "(d) plain Python", "e_bare_two_axis": "(e) bare, two-axis model",
          "f_two_axis_loop": "(f) two-axis terrain loop"}  # fmt: skip


def print_table(result: dict) -> None:
    print(f"{result['steps']:,} steps ({result['duration_s']:g} s simulated), median of {result['repeats']}")
    print(f"  {'case':<40}{'steps/s':>12}{'ratio to bare':>14}{'real-time x':>13}   (f) against (e)")
    for key, steps_per_s in result["steps_per_s"].items():
        split = key.startswith(("b_", "c_", "f_"))
        stem, _, backend = key.rpartition("_") if split else (key, "", "")
        label = LABELS[stem] + (f", {backend}" if backend else "")
        ratio = result["ratio_to_bare"].get(key)
        rtf = result["real_time_factor"].get(key)
        ratio_text = f"{ratio:.3f}" if ratio is not None else "1"
        rtf_text = f"{rtf:.1f}" if rtf is not None else ""
        print(f"  {label:<40}{steps_per_s:>12,.0f}{ratio_text:>14}{rtf_text:>13}")
    for backend, overhead in result["recording_overhead"].items():
        print(f"  recording overhead, {backend}: {100 * overhead:.1f}% of the loop's wall time")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few thousand steps, 3 repeats (smoke run)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s per case (default 10)")
    parser.add_argument("--scaling", action="store_true", help="cost per step and memory at 1, 10, 100 s")
    parser.add_argument("--one", type=float, help=argparse.SUPPRESS)
    parser.add_argument(
        "--out", type=Path, default=ROOT / "runs" / "benchmarks" / "bench_loop.json", help="results JSON (untracked)"
    )
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(one(args.one)))
        return 0
    duration, repeats = (0.5, 3) if args.quick else (args.duration, max(5, args.repeats))
    from turret_stab.loop import numba_installed

    backends = ("python", "compiled") if numba_installed() else ("python",)
    result = {
        "machine": {"python": platform.python_version(), "mujoco": mujoco.__version__, "cpu": platform.processor()},
        "loop": measure(duration, repeats, backends),
    }
    print_table(result["loop"])
    if "compiled" in backends and not args.quick:
        result["compile"] = cost = compile_cost()
        print(f"compiled backend, import and callbacks in a fresh process: cold (empty numba cache) "
              f"{cost['cold_s']:.2f} s, warm {cost['warm_s']:.2f} s (the Python backend's import: "
              f"{cost['python_backend_import_s']:.2f} s)")  # fmt: skip
    if args.scaling:
        rows = []
        for d in (1.0, 10.0, 100.0):
            proc = subprocess.run(
                [sys.executable, __file__, "--one", str(d)], capture_output=True, text=True, check=True
            )
            rows.append(json.loads(proc.stdout))
        result["scaling"] = rows
        print("scaling of (b), one fresh process per duration (us/step: whole run, and stepping alone):")
        print(f"  {'simulated s':>12}{'us/step':>10}{'stepping':>10}{'trace MB':>10}{'peak RSS MB':>13}")
        for row in rows:
            print(
                f"  {row['duration_s']:>12g}{row['us_per_step']:>10.2f}{row['us_per_step_stepping']:>10.2f}"
                f"{row['trace_mb']:>10.1f}{row['peak_rss_mb']:>13.0f}"
            )
    if not args.quick:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

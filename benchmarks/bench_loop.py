"""Closed-loop speed against bare MuJoCo: steps per second, ratios and real-time factors.

    python benchmarks/bench_loop.py            # 10 s simulated per case, median of 5 repeats
    python benchmarks/bench_loop.py --quick    # a few thousand steps (CI smoke run)
    python benchmarks/bench_loop.py --scaling  # also cost per step and peak memory at 1, 10, 100 s

Cases, run interleaved in one process (each repeat runs a, b, c, d in turn):

  (a) bare ``mj_step`` of the same model, no callbacks (the ceiling)
  (b) the paper's Fig. 5 loop: friction callback, controller, both observers, noise, trace, metrics
  (c) the same with the rerun recording
  (d) ``turret_stab.reference``: plain-Python integration of the same one-axis equations
  (e) bare ``mj_step`` of the two-axis vehicle on its suspension (``two_axis_terrain``'s model)
  (f) the two-axis terrain loop (``two_axis_terrain``): both axes, road forces, LOS columns, metrics

(b)-(d) are timed as a user pays for them: a whole ``turret_stab.run`` (model compile included).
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


def measure(duration: float, repeats: int) -> dict:
    s = scenario_for(duration)
    steps = round(duration / s.sim.timestep)
    times: dict[str, list[float]] = {
        "a_bare": [], "b_loop": [], "c_loop_recording": [], "d_plain_python": [], "e_bare_two_axis": [],
        "f_two_axis_loop": [],
    }  # fmt: skip
    two_axis = load_scenario(TWO_AXIS, duration=duration)
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "bench.rrd"
        run(scenario_for(min(duration, 0.1)))  # warm-up: imports, first compile
        for _ in range(repeats):
            times["a_bare"].append(bare_steps(duration, s.sim.timestep))
            times["b_loop"].append(timed(lambda: run(s)))
            times["c_loop_recording"].append(timed(lambda: run(s, recording=rrd)))
            times["d_plain_python"].append(timed(lambda: reference.integrate(s)))
            times["e_bare_two_axis"].append(bare_two_axis(duration))
            times["f_two_axis_loop"].append(timed(lambda: run(two_axis)))
    median = {k: statistics.median(v) for k, v in times.items()}
    rate = {k: steps / v for k, v in median.items()}
    return {
        "duration_s": duration,
        "steps": steps,
        "repeats": repeats,
        "median_wall_s": median,
        "steps_per_s": rate,
        "ratio_to_bare": {
            **{k: rate[k] / rate["a_bare"] for k in ("b_loop", "c_loop_recording", "d_plain_python")},
            "f_two_axis_loop": rate["f_two_axis_loop"] / rate["e_bare_two_axis"],  # against its own model
        },
        "real_time_factor": {k: duration / median[k] for k in ("b_loop", "c_loop_recording", "f_two_axis_loop")},
        "recording_overhead": median["c_loop_recording"] / median["b_loop"] - 1.0,
    }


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


def print_table(result: dict) -> None:
    names = {"a_bare": "(a) bare mj_step", "b_loop": "(b) Fig. 5 loop", "c_loop_recording": "(c) loop + recording",
             "d_plain_python": "(d) plain Python", "e_bare_two_axis": "(e) bare, two-axis model",
             "f_two_axis_loop": "(f) two-axis terrain loop"}  # fmt: skip
    print(f"{result['steps']:,} steps ({result['duration_s']:g} s simulated), median of {result['repeats']}")
    print(f"  {'case':<28}{'steps/s':>12}{'ratio to bare':>14}{'real-time x':>13}   (f) against (e)")
    for key, label in names.items():
        ratio = result["ratio_to_bare"].get(key)
        rtf = result["real_time_factor"].get(key)
        ratio_text = f"{ratio:.3f}" if ratio is not None else "1"
        rtf_text = f"{rtf:.1f}" if rtf is not None else ""
        print(f"  {label:<28}{result['steps_per_s'][key]:>12,.0f}{ratio_text:>14}{rtf_text:>13}")
    print(f"  recording overhead: {100 * result['recording_overhead']:.1f}% of the loop's wall time")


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
    result = {
        "machine": {"python": platform.python_version(), "mujoco": mujoco.__version__, "cpu": platform.processor()},
        "loop": measure(duration, repeats),
    }
    print_table(result["loop"])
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

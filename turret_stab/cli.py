"""Command line: ``turret-stab run SCENARIO --out DIR``.

Exit codes: 0 success, 2 bad input (invalid scenario or model; one line per problem on stderr),
3 the simulation became unstable (no metrics written).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .loop import SimulationError
from .model import ModelError
from .runner import run
from .scenario import ScenarioError, load_scenario

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3


def _progress_printer(label: str):
    """A progress callback drawing one updating line on stderr, or None when not a terminal."""
    if not sys.stderr.isatty():
        return None
    start = time.perf_counter()

    def show(sim_time: float, duration: float) -> None:
        frac = sim_time / duration
        elapsed = time.perf_counter() - start
        sys.stderr.write(
            f"\r{label}: {sim_time:7.2f} / {duration:.2f} s simulated ({frac:4.0%}), {elapsed:5.1f} s wall"
        )
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def format_metrics(metrics: dict) -> str:
    """A short human-readable table of a run's metrics."""

    def num(x: float | None, fmt: str = ".4g") -> str:
        return "n/a" if x is None else format(x, fmt)

    rows = [
        ("rate_rms", num(metrics["rate_rms"]), "rad/s"),
        ("rate_peak", num(metrics["rate_peak"]), "rad/s"),
        ("angle_rms", num(metrics["angle_rms"]), "rad"),
        ("angle_peak", num(metrics["angle_peak"]), "rad"),
        ("control_rms", num(metrics["control_rms"]), "N m"),
        ("hull_tracking_error", num(metrics["hull_tracking_error"]), "rad/s"),
        ("isolation_db", num(metrics["isolation_db"], ".1f"), "dB"),
        ("gyro_noise_rms", num(metrics["gyro_noise_rms"]), "rad/s"),
    ]
    for name, obs in metrics["observers"].items():
        rows.append((f"{name} estimate mean", num(obs["estimate_mean"]), "N m"))
        rows.append((f"{name} estimate std", num(obs["estimate_std"]), "N m"))
    start, end = metrics["window"]
    lines = [f"scenario {metrics['scenario']}, metrics window {start:g}-{end:g} s"]
    width = max(len(r[0]) for r in rows)
    lines += [f"  {name:<{width}}  {value:>11}  {unit}" for name, value, unit in rows]
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    out = Path(args.out)
    start = time.perf_counter()
    result = run(scenario, progress=_progress_printer(scenario.name))
    wall = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n", encoding="utf-8")
    print(format_metrics(result.metrics))
    print(f"  wall time {wall:.2f} s; wrote {out / 'metrics.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="turret-stab",
        description="Gun-turret motion stabilization with friction compensation, simulated in MuJoCo.",
        epilog="Exit codes: 0 success, 2 bad input (invalid scenario or MJCF model), 3 unstable simulation.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p_run = sub.add_parser(
        "run",
        help="run one scenario headless and write its metrics",
        description="Run one scenario TOML file headless; write DIR/metrics.json and print a table.",
    )
    p_run.add_argument("scenario", help="scenario TOML file (see scenarios/ and the README schema)")
    p_run.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p_run.set_defaults(func=cmd_run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ScenarioError, ModelError) as exc:
        for line in str(exc).splitlines():
            print(f"turret-stab: error: {line}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SimulationError as exc:
        print(f"turret-stab: simulation failed: {exc}", file=sys.stderr)
        return EXIT_DIVERGED


if __name__ == "__main__":
    sys.exit(main())

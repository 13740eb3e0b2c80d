"""Command line: ``turret-stab run``, ``turret-stab reproduce`` and ``turret-stab compare``.

Exit codes: 0 success; 2 bad input (invalid scenario or model, unusable --out, or a linear closed loop
that the stability pre-check finds unstable; one line per problem on stderr); 3 the simulation
diverged (no results written); 130 interrupted (SIGINT); 128 + n on SIGTERM, SIGHUP or SIGQUIT
(no results written). MuJoCo, numpy and matplotlib are imported only once the arguments and
``--out`` have been checked, inside the handlers of these exits.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import ModelError, OutputError, PrecheckError, ScenarioError, SimulationError, safe_text
from .outputs import RECORDING_FILE, atomic_dir, check_target

if TYPE_CHECKING:
    from .scenario import Scenario

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130
TERMINATING_SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


def _shipped() -> list[Path]:
    """Shipped folders an ``--out`` must not contain."""
    from .shipped import shipped_dir

    return [shipped_dir("mjcf"), shipped_dir("scenarios")]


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
        ("gyro_noise_angle_rms", num(metrics["gyro_noise_angle_rms"]), "rad"),
    ]
    for name, obs in metrics["observers"].items():
        rows.append((f"{name} estimate mean", num(obs["estimate_mean"]), "N m"))
        rows.append((f"{name} estimate std", num(obs["estimate_std"]), "N m"))
    start, end = metrics["window"]
    lines = [f"scenario {metrics['scenario']}, metrics window {start:g}-{end:g} s"]
    width = max(len(r[0]) for r in rows)
    lines += [f"  {name:<{width}}  {value:>11}  {unit}" for name, value, unit in rows]
    return "\n".join(lines)


def _precheck(scenario: Scenario, force: bool) -> None:
    """Refuse an unstable closed loop (exit 2) unless ``force``; then only warn."""
    from .stability import closed_loop_poles

    report = closed_loop_poles(scenario)
    if report.stable:
        return
    if not force:
        raise PrecheckError(f"{scenario.source}: {report.message()}; use --force to run anyway")
    print(f"turret-stab: warning: {scenario.name}: {report.message()} (running anyway: --force)", file=sys.stderr)


def cmd_run(args: argparse.Namespace) -> int:
    protect = [args.scenario, *_shipped()]
    check_target(args.out, args.force, protect)
    from .model import resolve_mjcf
    from .outputs import run_to_dir
    from .scenario import load_scenario

    scenario = load_scenario(args.scenario)
    _precheck(scenario, args.force)
    out = Path(args.out)
    start = time.perf_counter()
    with atomic_dir(out, force=args.force, protect=[*protect, resolve_mjcf(scenario.sim.model)]) as tmp:
        result, written = run_to_dir(
            scenario,
            tmp,
            recording=not args.no_recording,
            figure=not args.no_figures,
            progress=_progress_printer(scenario.name),
            record_every=args.record_every,
        )
    wall = time.perf_counter() - start
    print(format_metrics(result.metrics))
    print(f"  wall time {wall:.2f} s; wrote {', '.join(written)} in {out}")
    if RECORDING_FILE in written:
        print(f"  view: rerun {out / RECORDING_FILE}")
    return 0


def _stderr_reporter():
    """A progress reporter: one line per call on stderr, with the elapsed wall time."""
    start = time.perf_counter()

    def report(line: str) -> None:
        print(f"turret-stab: {line} ({time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)

    return report


def cmd_reproduce(args: argparse.Namespace) -> int:
    check_target(args.out, args.force, _shipped())
    from .reproduce import format_summary, reproduce

    out = Path(args.out)
    report = _stderr_reporter()
    with atomic_dir(out, force=args.force, protect=_shipped()) as tmp:
        summary = reproduce(tmp, duration=args.duration, recording=not args.no_recording, report=report)
    print(format_summary(summary))
    print(f"wrote fig3.png, fig4.png, fig5.png, comparison.png, summary.json and one folder per run in {out}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    protect = [args.study, *_shipped()]
    check_target(args.out, args.force, protect)
    from .scenario import load_scenario
    from .stability import closed_loop_poles
    from .study import format_table, load_study, run_study, write_results

    study = load_study(args.study, allow_large=args.allow_large, seeds=args.seeds)
    out = Path(args.out)
    start = time.perf_counter()
    report = _stderr_reporter()
    unstable = []
    for variant in study.variants:
        check = closed_loop_poles(load_scenario(study.base, variant.overrides))
        if not check.stable:
            unstable.append(f"{args.study}: variant {variant.name!r}: {check.message()}")
    if unstable and not args.force:
        raise PrecheckError("\n".join([*unstable, "use --force to run anyway"]))
    report(f"study {study.name}: {len(study.variants)} variants, {study.seeds} seed(s) each, {args.jobs} job(s)")
    with atomic_dir(out, force=args.force, protect=[*protect, study.base]) as tmp:
        rows = run_study(study, jobs=args.jobs, duration=args.duration, report=report)
        write_results(study, rows, tmp)
    print(format_table(study, rows))
    print(f"wall time {time.perf_counter() - start:.1f} s; wrote results.csv, results.json, runs.csv, "
          f"rate_rms.png, angle_rms.png in {out}")  # fmt: skip
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (got {text})")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number of seconds (got {text})")
    return value


def _output_options(p: argparse.ArgumentParser, force_help: str, duration: bool = False) -> None:
    """--out and --force (and --duration) as every command has them."""
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    if duration:
        p.add_argument("--duration", type=_positive_float, metavar="S", help="shorten every run to S simulated seconds")
    p.add_argument("--force", action="store_true", help=force_help)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="turret-stab",
        description="Gun-turret motion stabilization with friction compensation, simulated in MuJoCo.",
        epilog="Exit codes: 0 success, 2 bad input (scenario, MJCF, --out, unstable linear loop), "
        "3 the simulation diverged, 130 interrupted. Outputs appear only when complete.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p_run = sub.add_parser(
        "run",
        help="run one scenario headless and write its metrics",
        description="Run one scenario TOML file headless; write DIR/metrics.json, DIR/recording.rrd (rerun) and "
        "DIR/summary.png, and print a table. A progress line is drawn on a terminal.",
    )
    p_run.add_argument("scenario", help="scenario TOML file (see scenarios/ and the README schema)")
    _output_options(
        p_run, "replace a non-empty DIR; run even if the stability pre-check finds the linear loop unstable"
    )
    p_run.add_argument("--no-recording", action="store_true", help="do not write DIR/recording.rrd")
    p_run.add_argument(
        "--record-every",
        type=_positive_int,
        default=1,
        metavar="N",
        help="record every N-th control sample (default 1: all; 10 min at 1e-4 s make 1.7 GB)",
    )
    p_run.add_argument("--no-figures", action="store_true", help="do not draw DIR/summary.png")
    p_run.set_defaults(func=cmd_run)

    p_rep = sub.add_parser(
        "reproduce",
        help="run the paper's Fig. 3-5 scenarios and redraw the figures",
        description="Run scenarios paper_fig3/4/5 and write fig3.png, fig4.png, fig5.png, comparison.png, "
        "summary.json and, per run, metrics.json and recording.rrd into DIR.",
    )
    _output_options(p_rep, "replace a non-empty DIR", duration=True)
    p_rep.add_argument("--no-recording", action="store_true", help="do not write the runs' .rrd files")
    p_rep.set_defaults(func=cmd_reproduce)

    p_cmp = sub.add_parser(
        "compare",
        help="run a study: a base scenario and its variants, side by side",
        description="Run every variant of STUDY.toml (see scenarios/studies/) over its noise seeds and write "
        "results.csv (mean, std, 95%% interval per variant), runs.csv (one row per run), results.json, rate_rms.png "
        "and angle_rms.png into DIR; print the table.",
    )
    p_cmp.add_argument("study", help="study TOML file")
    _output_options(p_cmp, "replace a non-empty DIR; run variants the stability pre-check refuses", duration=True)
    p_cmp.add_argument("--jobs", type=_positive_int, default=1, metavar="N", help="parallel processes (default 1)")
    p_cmp.add_argument(
        "--seeds", type=_positive_int, metavar="N", help="noise seeds per noisy variant (default: the study's seeds)"
    )
    p_cmp.add_argument(
        "--allow-large",
        action="store_true",
        help="run a study of more than 1000 variants or 10000 runs (refused otherwise)",
    )
    p_cmp.set_defaults(func=cmd_compare)
    return parser


def _terminate(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    main_thread = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, _terminate) for sig in TERMINATING_SIGNALS} if main_thread else {}
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (ScenarioError, ModelError, OutputError, PrecheckError) as exc:
        for line in str(exc).splitlines():
            print(f"turret-stab: error: {safe_text(line)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SimulationError as exc:
        print(f"turret-stab: simulation failed: {safe_text(str(exc))}; no results written", file=sys.stderr)
        return EXIT_DIVERGED
    except KeyboardInterrupt:
        print("turret-stab: interrupted; no results written", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())

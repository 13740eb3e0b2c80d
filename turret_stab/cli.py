"""Command line: ``turret-stab run``, ``reproduce``, ``compare``, ``response`` and ``list``.

Exit codes: 0 success; 2 bad input (invalid scenario or model, unusable --out, or a scenario whose
linear closed loop the stability pre-check finds unstable; one line per problem on stderr); 3 the
simulation diverged (no results written); 4 a study finished but some of its runs failed (each named
on stderr, a study's unstable variants among them, left out of the results); 5 a study on a
``--cluster`` stopped because the cluster failed (its scheduler was lost, or no usable worker was left;
one line on stderr; no results written, its finished runs kept in results.jsonl and none of its pending
runs recorded, so ``--resume`` finishes it, on this or another cluster); 130 interrupted (SIGINT);
128 + n on SIGTERM, SIGHUP or SIGQUIT (no results written; a study keeps its finished runs in
results.jsonl for ``--resume``). A signal ends the command so wherever it lands, with one line on
stderr: during numba's compilation or a block of MuJoCo steps it waits for their end; once the
results are in place it changes nothing (:mod:`turret_stab.interrupts`). MuJoCo, numpy and
matplotlib are imported only once the arguments and ``--out`` have been checked, inside the
handlers of these exits.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from . import interrupts
from .errors import ClusterError, ModelError, OutputError, PrecheckError, ScenarioError, SimulationError, safe_text
from .outputs import RECORDING_FILE, atomic_dir, check_study_target, check_target

if TYPE_CHECKING:
    from .scenario import Scenario

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_RUNS_FAILED = 4
EXIT_CLUSTER_LOST = 5
EXIT_INTERRUPTED = 130
"""SIGINT; SIGTERM, SIGHUP and SIGQUIT exit with 128 + n (:mod:`turret_stab.interrupts`)."""


def _study_files(name: str) -> list[Path]:
    """The study file ``name`` stands for and, if it can be read as TOML, its base scenario: the inputs that
    are known before anything heavy loads (the rest, every MJCF and hull CSV, once the study is loaded)."""
    import tomllib

    from .inputs import read_text_file, study_base
    from .shipped import resolve

    path = resolve(name, "study")
    try:
        base = tomllib.loads(read_text_file(path, "study")).get("base")
    except (ScenarioError, tomllib.TOMLDecodeError, RecursionError):
        return [path]  # load_study says what is wrong with it
    return [path, study_base(path, base)] if isinstance(base, str) else [path]


PROGRESS_EVERY = 10.0
"""s of wall time between progress lines off a terminal (a log file, a CI job)."""


def _progress_printer(label: str, stream=None):
    """A progress callback: one updating line on a terminal, else a line every :data:`PROGRESS_EVERY` s of
    wall time (and none for a run shorter than that)."""
    stream = stream if stream is not None else sys.stderr
    live = bool(getattr(stream, "isatty", lambda: False)())
    start = last = time.monotonic()

    def show(sim_time: float, duration: float) -> None:
        nonlocal last
        frac = sim_time / duration
        now = time.monotonic()
        text = f"{label}: {sim_time:7.2f} / {duration:.2f} s simulated ({frac:4.0%}), {now - start:5.1f} s wall"
        if live:
            stream.write(f"\r{text}" + ("\n" if frac >= 1.0 else ""))
        elif now - last >= PROGRESS_EVERY and frac < 1.0:
            last = now
            stream.write(f"turret-stab: {text}\n")
        stream.flush()

    return show


def _true_level(friction: object) -> str:
    """The true Coulomb level beside an estimate: ``true Coulomb level 0.05 N m``."""
    level = 0.0 if friction is None else friction.coulomb_level  # None: an ideal bearing
    return f"true Coulomb level {level:.3g} N m"


def format_vehicle_metrics(metrics: dict, scenario: Scenario) -> str:
    """The printed table of a two-axis run: line of sight, each axis, the hull; in the display units of
    :mod:`turret_stab.units` (angles mrad, rates mrad/s, torques N m), each Coulomb estimate beside the
    axis's true level."""
    from .units import shown

    def num(x: float | None, key: str = "") -> str:
        return shown(x, key)

    start, end = metrics["window_s"]
    los, hull = metrics["los"], metrics["hull"]
    lines = [f"scenario {safe_text(metrics['scenario'])}, metrics window {start:g}-{end:g} s",
             f"  line of sight: {num(los['std_mrad'])} mrad 1-sigma (traverse {num(los['traverse_std_mrad'])}, "
             f"elevation {num(los['elevation_std_mrad'])}); jitter traverse {num(los['traverse_jitter_mrad'])}, "
             f"elevation {num(los['elevation_jitter_mrad'])} mrad; drift traverse {num(los['traverse_drift_mrad_s'])}"
             f", elevation {num(los['elevation_drift_mrad_s'])} mrad/s",
             f"  from the bore at the window's start: rms {num(los['rms_mrad'])} mrad, peak "
             f"{num(los['peak_mrad'])} mrad"]  # fmt: skip
    for name, a in metrics["axes"].items():
        iso = "n/a" if a["isolation_db"] is None else f"{a['isolation_db']:.1f}"
        lines.append(f"  {name}: rate_rms {num(a['rate_rms'], 'rate_rms')} mrad/s, isolation {iso} dB, "
                     f"control_rms {num(a['control_rms'], 'control_rms')} N m")  # fmt: skip
        axis = scenario.axis(name)
        for obs, o in a["observers"].items():
            error = num(o["estimate_error_rms"], "estimate_error_rms")
            if type(axis.observer(obs)).estimates == "disturbance":
                lines.append(f"    {obs}: error rms {error} N m against the applied friction")
                continue
            lines.append(f"    {obs}: estimate mean {num(o['estimate_mean'], 'estimate_mean')} N m "
                         f"({_true_level(axis.friction)}), std {num(o['estimate_std'], 'estimate_std')} N m, "
                         f"error rms {error} N m")  # fmt: skip
    bounce, accel = num(hull["bounce_velocity_rms"]), num(hull["bounce_acceleration_rms"])
    lift_off = hull.get("lift_off_fraction")  # None: no suspension
    lines.append(f"  hull: steering {num(hull['steering_rate_rms'], 'rate_rms')}, pitch "
                 f"{num(hull['pitch_rate_rms'], 'rate_rms')}, roll {num(hull['roll_rate_rms'], 'rate_rms')} mrad/s "
                 f"rms; bounce {bounce} m/s, {accel} m/s^2 rms"
                 + ("" if lift_off is None else f"; lift-off {100 * lift_off:.3g}% of station-samples"))  # fmt: skip
    return "\n".join(lines)


def format_metrics(metrics: dict, scenario: Scenario | None = None) -> str:
    """A short human-readable table of a run's metrics, in the display units of :mod:`turret_stab.units`
    (rates mrad/s, angles mrad, torques N m; metrics.json stays SI).

    Coulomb observers show their estimate's mean and std, the mean beside the true level; disturbance
    observers (DOB, ESO), whose estimate is a signed torque, show only its error against the
    applied friction.
    """
    if "axes" in metrics and scenario is not None:
        return format_vehicle_metrics(metrics, scenario)
    from .units import metric_unit, shown

    def row(label: str, value: float | None, key: str, note: str = "") -> tuple[str, str, str]:
        text = ("n/a" if value is None else f"{value:.1f}") if key == "isolation_db" else shown(value, key)
        return label, text, metric_unit(key)[0] + note

    keys = ("rate_rms", "rate_peak", "angle_rms", "angle_peak", "control_rms", "hull_tracking_error", "isolation_db",
            "gyro_noise_rms", "gyro_noise_angle_rms")  # fmt: skip
    rows = [row(k, metrics[k], k) for k in keys]
    for name, obs in metrics["observers"].items():
        spec = scenario.observer(name) if scenario is not None else None
        if spec is not None and type(spec).estimates == "disturbance":
            rows.append(row(f"{name} error vs applied friction (rms)", obs["estimate_error_rms"], "estimate_error_rms"))
            continue
        level = f"  ({_true_level(scenario.friction)})" if scenario is not None else ""
        rows.append(row(f"{name} estimate mean", obs["estimate_mean"], "estimate_mean", level))
        rows.append(row(f"{name} estimate std", obs["estimate_std"], "estimate_std"))
        rows.append(row(f"{name} error vs Coulomb level (rms)", obs["estimate_error_rms"], "estimate_error_rms"))
    start, end = metrics["window_s"]
    lines = [f"scenario {safe_text(metrics['scenario'])}, metrics window {start:g}-{end:g} s"]
    width = max(len(r[0]) for r in rows)
    lines += [f"  {name:<{width}}  {value:>11}  {unit}" for name, value, unit in rows]
    return "\n".join(lines)


def parse_set(items: list[str]) -> dict:
    """``--set key=value`` options as scenario overrides; the value is TOML (a bare word is a string)."""
    import tomllib

    overrides = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ScenarioError(
                [f"--set {safe_text(item)!r}: expected key=value, e.g. --set sensors.turret_gyro_noise=0"]
            )
        if any(not c.isprintable() for c in item):  # a newline would start a second TOML line, dropped unseen
            raise ScenarioError(
                [f"--set '{safe_text(item)}': a line break or control character (expected one TOML value on one line)"]
            )
        try:
            doc = tomllib.loads(f"v = {text.strip()}")
        except tomllib.TOMLDecodeError:
            value: object = text.strip()  # a bare word: friction.kind=lugre
        else:
            value = doc["v"]
        overrides[key] = value
    return overrides


def _overrides_from_args(args: argparse.Namespace) -> tuple[dict, dict[str, str]]:
    """(the overrides of ``run``: ``--set``, --seed, --backend; the option each came from, for messages)."""
    overrides = parse_set(args.set or [])
    labels = {item.partition("=")[0].strip(): f"--set {item.strip()}" for item in args.set or []}
    if args.seed is not None:
        overrides["seed"] = args.seed
        labels["seed"] = f"--seed {args.seed}"
    if args.backend is not None:
        overrides["sim.backend"] = args.backend
        labels["sim.backend"] = f"--backend {args.backend}"
    if args.duration is not None:
        labels["duration"] = f"--duration {args.duration:g}"
    return overrides, labels


def _scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario of ``run``: the file (or shipped name), ``--set`` overrides, --seed, --duration; a problem in
    a key an option set names that option (``--set sensors.x=0: unknown key ...``)."""
    from .scenario import load_scenario

    overrides, labels = _overrides_from_args(args)
    return load_scenario(args.scenario, overrides or None, duration=args.duration, labels=labels)


def _plugin_specs(args: argparse.Namespace) -> tuple[str, ...]:
    """``--plugin``'s modules and files (made absolute), nothing imported yet."""
    from .plugins import normalize

    return tuple(dict.fromkeys(normalize(p) for p in getattr(args, "plugin", None) or []))


def _load_plugins(args: argparse.Namespace) -> tuple[str, ...]:
    """Import ``--plugin``'s modules and files (a failure: one line naming it, exit 2)."""
    from .plugins import load_all

    return load_all(getattr(args, "plugin", None) or [], "--plugin", indexed=False)


def _command_line(args: argparse.Namespace) -> list[str]:
    return list(getattr(args, "command_line", None) or ["turret-stab", *sys.argv[1:]])


def _precheck(scenario: Scenario, force: bool) -> None:
    """Refuse an unstable closed loop (exit 2) unless ``force`` (--allow-unstable); then only warn."""
    from .stability import closed_loop_poles

    report = closed_loop_poles(scenario)
    if report.stable:
        return
    if not force:
        raise PrecheckError(f"{scenario.source}: {report.message()}; use --allow-unstable to run anyway")
    print(
        f"turret-stab: warning: {scenario.name}: {report.message()} (running anyway: --allow-unstable)", file=sys.stderr
    )


def cmd_run(args: argparse.Namespace) -> int:
    from .provenance import plugin_files
    from .shipped import resolve

    path = resolve(args.scenario, "scenario")
    given = [path, *plugin_files(_plugin_specs(args))]
    check_target(args.out, args.force, given)  # the package and its shipped data are always protected
    from .outputs import run_to_dir
    from .provenance import now_utc, write_run
    from .scenario import scenario_inputs

    plugins = _load_plugins(args)
    scenario = _scenario_from_args(args)
    inputs = [*given, *(p for _, p in scenario_inputs(scenario))]  # the scenario, plugins, its MJCF and hull CSV
    check_target(args.out, args.force, inputs)
    _precheck(scenario, args.allow_unstable)
    out = Path(args.out)
    overrides, _ = _overrides_from_args(args)
    if args.duration is not None:  # as load_scenario applied it
        overrides.update(duration=args.duration, metrics_start=scenario.metrics_start)
    options = {"set": parse_set(args.set or []), "seed": args.seed, "duration": args.duration,
               "backend": args.backend, "plugin": list(plugins)}  # fmt: skip
    started, start = now_utc(), time.perf_counter()
    with atomic_dir(out, force=args.force, protect=inputs) as tmp:
        result, written = run_to_dir(
            scenario,
            tmp,
            recording=not args.no_recording,
            figure=not args.no_figures,
            progress=_progress_printer(scenario.name),
            record_every=args.record_every,
        )
        written += write_run(tmp, path, overrides, result, _command_line(args), options, started,
                             time.perf_counter() - start, plugins)  # fmt: skip
    wall = time.perf_counter() - start
    if result.backend_note:
        print(f"turret-stab: note: {result.backend_note}", file=sys.stderr)
    print(format_metrics(result.metrics, scenario))
    if args.duration is not None:
        full = _scenario_from_args(argparse.Namespace(**{**vars(args), "duration": None}))
        kept = "kept" if scenario.metrics_start == full.metrics_start else "scaled with it, the run being shorter"
        print(f"  --duration {args.duration:g} s: metrics_start {kept} ({scenario.metrics_start:g} s)")
    print(f"  wall time {wall:.2f} s; wrote {', '.join(written)} in {out}")
    if RECORDING_FILE in written:
        print(f"  view: rerun {out / RECORDING_FILE}")
    return 0


DEFAULT_RESPONSE_RANGE = (1.0, 100.0, 16)
"""Hz, Hz, points: ``turret-stab response``'s default frequencies, log-spaced (the top at most half the control
period's Nyquist frequency)."""


def _response_frequencies(args: argparse.Namespace, period: float) -> list[float]:
    """The frequencies (Hz) of ``response``: ``--frequencies`` or ``--from``/``--to``/``--points`` (log-spaced)."""
    import math

    ranged = [args.low, args.high, args.points]
    if args.frequencies is not None:
        if any(x is not None for x in ranged):
            raise ScenarioError(["--frequencies: give either the list or --from/--to/--points, not both"])
        try:
            values = [float(x) for x in args.frequencies.split(",")]
        except ValueError:
            raise ScenarioError([f"--frequencies: not a comma-separated list of numbers in Hz (got "
                                 f"{safe_text(args.frequencies)!r}, expected e.g. 1,2,5,10)"]) from None  # fmt: skip
        return values
    low, high, points = DEFAULT_RESPONSE_RANGE
    low = args.low if args.low is not None else low
    high = args.high if args.high is not None else min(high, 0.25 / period)
    points = args.points if args.points is not None else points
    if not 0.0 < low <= high or not math.isfinite(high):
        raise ScenarioError([f"--from/--to: expected 0 < from <= to (got from {low:g} Hz, to {high:g} Hz)"])
    if points == 1 or low == high:
        return [low]
    return [low * (high / low) ** (i / (points - 1)) for i in range(points)]


def cmd_response(args: argparse.Namespace) -> int:
    from .provenance import plugin_files
    from .shipped import resolve

    path = resolve(args.scenario, "scenario")
    given = [path, *plugin_files(_plugin_specs(args))]
    check_target(args.out, args.force, given)
    from .provenance import now_utc, write_response
    from .response import format_table, measure, write_outputs
    from .scenario import scenario_inputs

    plugins = _load_plugins(args)
    scenario = _scenario_from_args(args)
    inputs = [*given, *(p for _, p in scenario_inputs(scenario))]
    check_target(args.out, args.force, inputs)
    frequencies = _response_frequencies(args, scenario.sim.period)
    kinds = (args.only,) if args.only else ("plant", "isolation")
    if "isolation" in kinds:  # the plant's runs open the loop
        _precheck(scenario, args.allow_unstable)
    out = Path(args.out)
    overrides, _ = _overrides_from_args(args)
    options = {"set": parse_set(args.set or []), "seed": args.seed, "backend": args.backend, "axis": args.axis,
               "frequencies": args.frequencies, "from": args.low, "to": args.high, "points": args.points,
               "amplitude": args.amplitude, "base_amplitude": args.base_amplitude, "only": args.only,
               "plugin": list(plugins)}  # fmt: skip
    started, start = now_utc(), time.perf_counter()
    report = _stderr_reporter()
    with atomic_dir(out, force=args.force, protect=inputs) as tmp:
        result = measure(scenario, args.axis, frequencies, kinds=kinds, amplitude=args.amplitude,
                         base_amplitude=args.base_amplitude, jobs=args.jobs or 1, report=report)  # fmt: skip
        written = write_outputs(result, tmp, figures=not args.no_figures, title=scenario.title)
        written += write_response(tmp, path, overrides, scenario, result, _command_line(args), options, started,
                                  time.perf_counter() - start, plugins)  # fmt: skip
    print(format_table(result))
    print(f"  wall time {time.perf_counter() - start:.2f} s; wrote {', '.join(written)} in {out}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from .shipped import catalogue, shipped_dir

    for kind, title, command in (("scenario", "Scenarios", "run"), ("study", "Studies", "compare")):
        entries = catalogue(kind)
        folder = shipped_dir("scenarios") / ("studies" if kind == "study" else "")
        print(f"{title} (turret-stab {command} NAME; files in {folder}):")
        width = max((len(name) for name, _ in entries), default=0)
        for name, description in entries:
            print(f"  {name:<{width}}  {description}")
    return 0


def _stderr_reporter():
    """A progress reporter: one line per call on stderr, with the elapsed wall time."""
    start = time.perf_counter()

    def report(line: str) -> None:
        print(f"turret-stab: {line} ({time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)

    return report


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .provenance import plugin_files

    protect = plugin_files(_plugin_specs(args))
    check_target(args.out, args.force, protect)  # its inputs are the shipped scenarios and MJCF, always protected
    from .reproduce import format_summary, reproduce

    plugins = _load_plugins(args)
    out = Path(args.out)
    report = _stderr_reporter()
    options = {"duration": args.duration, "backend": args.backend, "plugin": list(plugins)}
    with atomic_dir(out, force=args.force, protect=protect) as tmp:
        summary = reproduce(
            tmp, duration=args.duration, recording=not args.no_recording, report=report, backend=args.backend,
            provenance=(_command_line(args), options, plugins),
        )  # fmt: skip
    print(format_summary(summary))
    print(f"wrote fig3.png, fig4.png, fig5.png, comparison.png, summary.json and one folder per run (metrics.json, "
          f"recording.rrd, summary.png, scenario.toml, provenance.json) in {out}")  # fmt: skip
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from .provenance import plugin_files

    given = plugin_files(_plugin_specs(args))
    check_study_target(args.out, args.force, args.resume, [*_study_files(args.study), *given])
    import dataclasses

    from .execution import ProgressLine, local_executor
    from .outputs import STUDY_JOURNAL, study_dir
    from .plugins import merged
    from .provenance import now_utc, write_study
    from .study import failed_runs, format_table, load_study, run_study, write_results

    plugins = _load_plugins(args)
    study = load_study(args.study, allow_large=args.allow_large, seeds=args.seeds)
    changed = dict(study.overrides)
    for key, value in (("duration", args.duration), ("backend", args.backend)):
        if value is not None and value != getattr(study, key):
            changed[key] = value
    study = dataclasses.replace(
        study, plugins=tuple(merged(study.plugins, plugins)), overrides=changed,
        inputs=(*study.inputs, *(("plugin", p) for p in given if ("plugin", p) not in study.inputs)),
        duration=args.duration if args.duration is not None else study.duration,
        backend=args.backend if args.backend is not None else study.backend,
    )  # fmt: skip
    protect = [*given, *(path for _, path in study.inputs)]  # the study, its base, plugins, every MJCF and hull CSV
    check_study_target(args.out, args.force, args.resume, protect)
    out = Path(args.out)
    started, start = now_utc(), time.perf_counter()
    report = _stderr_reporter()
    tls = (args.tls_ca_file, args.tls_cert, args.tls_key)
    if args.cluster:
        from .execution import DaskCluster, cluster_security

        if args.executor == "batch":
            raise ScenarioError(["--executor batch runs in this process: not with --cluster (there each worker runs "
                                 "its runs as batches whenever they can be, --executor local one by one)"])  # fmt: skip
        security = cluster_security(*tls) if any(f is not None for f in tls) else None
        executor = DaskCluster(args.cluster, security=security, warn=report, batch=args.executor == "auto")
    elif any(f is not None for f in tls):
        raise ScenarioError(["--tls-ca-file, --tls-cert and --tls-key are for --cluster tls://HOST:PORT"])
    elif args.executor == "local":
        executor = local_executor(args.jobs, warn=report)
    else:
        from .batch import BatchExecutor

        executor = BatchExecutor(local_executor(args.jobs, warn=report).workers, args.executor, warn=report)
    what = (f"{study.tune.trials} trials of {study.seeds} seed(s)" if study.tune is not None
            else f"{len(study.variants)} variants, {study.seeds} seed(s) each")  # fmt: skip
    report(f"study {study.name}: {what}, {executor.workers} worker(s)")
    progress = ProgressLine()
    with study_dir(out, force=args.force, resume=args.resume, protect=protect) as folder:
        try:
            try:
                with progress.ticking():
                    rows = run_study(study, duration=study.duration, progress=progress, executor=executor,
                                     journal=folder / STUDY_JOURNAL, resume=args.resume,
                                     allow_unstable=args.allow_unstable, backend=study.backend,
                                     run_timeout=args.run_timeout)  # fmt: skip
            finally:
                with interrupts.deferred():  # the workers are stopped whatever arrives meanwhile
                    executor.close()
            options = {"seeds": args.seeds, "duration": args.duration, "backend": args.backend,
                       "plugin": list(plugins), "resume": args.resume}  # fmt: skip
            where = (
                f"dask cluster {args.cluster}"
                if args.cluster
                else getattr(executor, "where", f"{executor.workers} local worker(s)")
            )
            written = write_study(folder, study, rows, _command_line(args), options, started,
                                  time.perf_counter() - start, where, plugins)  # fmt: skip
            written += write_results(study, rows, folder)
        except ClusterError as exc:
            print(f"turret-stab: error: {safe_text(str(exc))}; stopped with {progress.done} of {progress.total} runs "
                  f"saved in {folder / STUDY_JOURNAL}; --resume finishes the study, on this or another cluster",
                  file=sys.stderr)  # fmt: skip
            return EXIT_CLUSTER_LOST
        except BaseException as exc:
            stop = interrupts.stop_code()
            if isinstance(exc, (KeyboardInterrupt, interrupts.Terminated)):
                stop = 128 + interrupts.signal_of(exc)
            if stop is None or (isinstance(exc, SystemExit) and not isinstance(exc, interrupts.Terminated)):
                raise
            print(f"turret-stab: stopped with {progress.done} of {progress.total} runs saved in "
                  f"{folder / STUDY_JOURNAL}; --resume finishes the study", file=sys.stderr)  # fmt: skip
            return stop
        interrupts.finish()  # results.json is in place: the study is done
    print(format_table(study, rows))
    print(f"wall time {time.perf_counter() - start:.1f} s; wrote {', '.join([STUDY_JOURNAL, *written])} in {out}")
    failed = failed_runs(rows)
    if failed:
        for line in failed:
            print(f"turret-stab: failed run: {safe_text(line)}", file=sys.stderr)
        print(f"turret-stab: {len(failed)} run(s) failed; the results leave them out", file=sys.stderr)
        return EXIT_RUNS_FAILED
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (got {text})")
    return value


def _positive_float(text: str, what: str = " of seconds") -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number{what} (got {text})")
    return value


DURATION_HELP = (
    "run every run for S simulated seconds; the metrics window keeps its start (a 10 s run measured from 2 s, "
    "shortened to 5 s, is measured from 2 s), unless the run ends before it: then it starts at the same "
    "fraction (shortened to 1 s: from 0.2 s); metrics.json states the window (window_s)"
)


def _output_options(p: argparse.ArgumentParser, duration: bool = True, unstable: bool = False) -> None:
    """--out, --force, --duration (and --allow-unstable) as the commands have them."""
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.add_argument("--force", action="store_true", help="replace DIR if it exists and is not empty")
    if duration:
        p.add_argument("--duration", type=_positive_float, metavar="S", help=DURATION_HELP)
    if unstable:
        p.add_argument(
            "--allow-unstable",
            action="store_true",
            help="run even if the stability pre-check finds the linear closed loop unstable (with a warning)",
        )


def _backend_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend",
        choices=("auto", "python", "compiled"),
        help='replaces [sim] backend of every run: "compiled" runs the callbacks compiled by numba (the [fast] '
        'extra), "python" in Python, "auto" (the default) compiled when it can; results are identical',
    )


def _plugin_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plugin",
        action="append",
        metavar="MODULE_OR_FILE",
        help="import a module (by name) or a .py file that registers components (friction models, observers, "
        "controllers, hull profiles) before the scenario is read, here and in every worker; repeatable. Installed "
        "packages with an entry point in group turret_stab.components need none",
    )


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="turret-stab",
        description="Gun-turret motion stabilization with friction compensation, simulated in MuJoCo. "
        "Scenarios and studies are TOML files, or the name of a shipped one (turret-stab list).",
        epilog="Exit codes: 0 success, 2 bad input (scenario, study, MJCF, --out, unstable linear loop), "
        "3 the simulation diverged, 4 some runs of a study failed, 5 a study's cluster failed (resumable), 130 "
        "interrupted, 128 + n on signal n. Outputs "
        "appear only when complete; an interrupted study keeps its finished runs for --resume.",
    )
    parser.add_argument("--version", action="version", version=f"turret-stab {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p_run = sub.add_parser(
        "run",
        help="run one scenario headless and write its metrics",
        description="Run one scenario headless; write DIR/metrics.json, DIR/recording.rrd (rerun) and "
        "DIR/summary.png, and print a table. A progress line is drawn on a terminal.",
    )
    p_run.add_argument("scenario", help="scenario TOML file, or the name of a shipped one (turret-stab list)")
    _output_options(p_run, unstable=True)
    p_run.add_argument("--seed", type=_seed, metavar="N", help="noise seed (replaces the scenario's seed)")
    p_run.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a scenario key, dotted as in a study: --set sensors.turret_gyro_noise=0; the value is TOML "
        "(a bare word is a string); a table replaces the whole table: --set 'friction={kind=\"lugre\"}'; "
        "repeatable; validated like the file",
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
    _backend_option(p_run)
    _plugin_option(p_run)
    p_run.set_defaults(func=cmd_run)

    p_rep = sub.add_parser(
        "reproduce",
        help="run the paper's Fig. 3-5 scenarios and redraw the figures",
        description="Run scenarios paper_fig3/4/5 (noisy and noise-free) and write fig3.png, fig4.png, fig5.png, "
        "comparison.png, summary.json and, per run, metrics.json and recording.rrd into DIR.",
    )
    _output_options(p_rep)
    p_rep.add_argument("--no-recording", action="store_true", help="do not write the runs' .rrd files")
    _backend_option(p_rep)
    _plugin_option(p_rep)
    p_rep.set_defaults(func=cmd_reproduce)

    p_cmp = sub.add_parser(
        "compare",
        help="run a study: a base scenario and its variants, over noise seeds",
        description="Run every variant of a study over its noise seeds and write results.csv (mean, std, "
        "95% interval per variant), runs.csv (one row per run), results.json and a chart per headline metric "
        "into DIR; print the table. Each run is saved to DIR/results.jsonl as it finishes: a run that diverges, "
        "raises or is refused by the stability pre-check is recorded with its status and the study goes on "
        "(exit code 4 at the end); an interrupted study is finished with --resume.",
    )
    p_cmp.add_argument("study", help="study TOML file, or the name of a shipped one (turret-stab list)")
    p_cmp.add_argument("--out", required=True, metavar="DIR", help="study folder (created if missing)")
    p_cmp.add_argument("--force", action="store_true", help="delete DIR's contents first if it is not empty")
    p_cmp.add_argument("--resume", action="store_true", help="go on with the partial study in DIR: run only the "
                       "runs its results.jsonl lacks (the study, seeds and --duration must be the same)")  # fmt: skip
    p_cmp.add_argument("--duration", type=_positive_float, metavar="S", help=DURATION_HELP)
    p_cmp.add_argument("--allow-unstable", action="store_true", help="run the variants the stability pre-check "
                       "finds unstable (otherwise their runs are recorded as refused)")  # fmt: skip
    _backend_option(p_cmp)
    _plugin_option(p_cmp)
    p_cmp.add_argument("--jobs", type=_positive_int, metavar="N", help="worker processes, or the batch's "
                       "threads (default: the available cores, and at most that many); 1 runs everything in this "
                       "process")  # fmt: skip
    p_cmp.add_argument("--executor", choices=("auto", "batch", "local"), default="auto", help="auto (default): "
                       "the runs as simulations of one mujoco.batch in this process, on --jobs threads, each prepared "
                       "when a slot comes free; the first run that cannot be one (the Python backend, a component "
                       "without a compiled form) and the runs after it go to local workers, with one line saying "
                       "why; batch: that run is an error instead (the runs before it kept); local: spawned worker "
                       "processes, one run each (a crash costs one run)")  # fmt: skip
    p_cmp.add_argument("--cluster", metavar="ADDRESS", help="run on a dask.distributed cluster instead (each "
                       "worker runs its chunks of runs as batches unless --executor local): tls://HOST:PORT (with "
                       "--tls-ca-file, --tls-cert, --tls-key) or tcp://HOST:PORT (pip install 'turret-stab[cluster]'; "
                       "workers need --nthreads 1; anyone who can reach a scheduler runs code on its workers: see "
                       "docs/studies.md)")  # fmt: skip
    p_cmp.add_argument("--tls-ca-file", metavar="PEM", help="with --cluster tls://: the CA certificate that signed "
                       "the scheduler's and workers' certificates")  # fmt: skip
    p_cmp.add_argument("--tls-cert", metavar="PEM", help="with --cluster tls://: this client's certificate (signed by "
                       "that CA)")  # fmt: skip
    p_cmp.add_argument("--tls-key", metavar="PEM", help="with --cluster tls://: the private key of --tls-cert (not "
                       "needed when that file holds it)")  # fmt: skip
    p_cmp.add_argument("--run-timeout", type=_positive_float, metavar="S", help="wall-clock seconds a run may take "
                       "before it is recorded as timeout (its worker replaced; a batch simulation stopped between "
                       "blocks) (default: 120 s plus 1 ms per MuJoCo step of the run; not enforced by --executor "
                       "local --jobs 1)")  # fmt: skip
    p_cmp.add_argument(
        "--seeds", type=_positive_int, metavar="N", help="noise seeds per noisy variant (default: the study's seeds)"
    )
    p_cmp.add_argument(
        "--allow-large",
        action="store_true",
        help="run a study of more than 1000 variants or 10000 runs (refused otherwise)",
    )
    p_cmp.set_defaults(func=cmd_compare)

    p_rsp = sub.add_parser(
        "response",
        help="measure an axis's plant and isolation frequency responses by stepped sines",
        description="Measure, one run per frequency, the axis's plant (motor torque to measured rate, loop open) "
        "and isolation (stabilized rate over base rate, loop closed, the base driven by a sine), and predict both "
        "with the linear model of the same loop (python-control); write DIR/response.csv, response.json, plant.png "
        "and isolation.png (Bode plots), scenario.toml and provenance.json (what was measured, as it ran), and print "
        "a table.",
    )
    p_rsp.add_argument("scenario", help="scenario TOML file, or the name of a shipped one (turret-stab list)")
    p_rsp.add_argument("--axis", metavar="AXIS", help="azimuth or elevation (default: the scenario's first axis)")
    _output_options(p_rsp, duration=False, unstable=True)
    p_rsp.add_argument("--frequencies", metavar="F,F,...", help="the frequencies in Hz, comma-separated")
    p_rsp.add_argument("--from", dest="low", type=_positive_hz, metavar="HZ", help="lowest frequency of a "
                       f"log-spaced sweep (default {DEFAULT_RESPONSE_RANGE[0]:g} Hz)")  # fmt: skip
    p_rsp.add_argument("--to", dest="high", type=_positive_hz, metavar="HZ", help="highest frequency (default "
                       f"{DEFAULT_RESPONSE_RANGE[1]:g} Hz, at most half the control period's Nyquist "
                       "frequency)")  # fmt: skip
    p_rsp.add_argument("--points", type=_positive_int, metavar="N",
                       help=f"frequencies of the sweep (default {DEFAULT_RESPONSE_RANGE[2]})")  # fmt: skip
    p_rsp.add_argument("--amplitude", type=_positive_hz, metavar="NM", help="torque amplitude of the plant runs, N m "
                       "at the motor (default: per frequency, 100 times the bearing's breakaway friction, or 0.05 J, "
                       "over the share of the torque that accelerates the load; at most 0.9 x the torque "
                       "limit)")  # fmt: skip
    p_rsp.add_argument("--base-amplitude", type=_positive_hz, metavar="RAD_S", default=0.05,
                       help="rate amplitude of the base sine of the isolation runs, rad/s (default 0.05)")  # fmt: skip
    p_rsp.add_argument("--only", choices=("plant", "isolation"), help="measure only this response (the plant alone "
                       "needs no stable loop: its runs open it)")  # fmt: skip
    p_rsp.add_argument("--seed", type=_seed, metavar="N", help="noise seed (replaces the scenario's seed)")
    p_rsp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scenario key, as in run")
    p_rsp.add_argument("--jobs", type=_positive_int, metavar="N", help="local worker processes, one run each "
                       "(default 1: in this process; worth it for long sweeps)")  # fmt: skip
    p_rsp.add_argument("--no-figures", action="store_true", help="do not draw plant.png and isolation.png")
    _backend_option(p_rsp)
    _plugin_option(p_rsp)
    p_rsp.set_defaults(func=cmd_response, duration=None)

    p_list = sub.add_parser("list", help="list the shipped scenarios and studies", description="List the shipped "
                            "scenarios and studies with their descriptions; run them by name.")  # fmt: skip
    p_list.set_defaults(func=cmd_list)
    return parser


def _positive_hz(text: str) -> float:
    return _positive_float(text, "")


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (got {text})")
    return value


def _command(argv: list[str] | None) -> int:
    """The command's exit code; the errors a user sees become one line each on stderr."""
    try:
        from .execution import SINGLE_THREADED  # light: the standard library only

        for name, value in SINGLE_THREADED.items():
            os.environ.setdefault(name, value)  # before numpy loads: one run gains nothing from BLAS threads
        # Nothing is rendered: without this, importing MuJoCo loads glfw, which starts a Python process to
        # ask the library its version (a signal meanwhile left that process's BrokenPipeError traceback).
        os.environ.setdefault("MUJOCO_GL", "disable")
        args = build_parser().parse_args(argv)
        args.command_line = ["turret-stab", *(sys.argv[1:] if argv is None else argv)]
        return args.func(args)
    except Exception as exc:
        if interrupts.stop_code() is not None:  # a signal's exception surfaced wrapped (e.g. in an ImportError)
            return interrupts.report(interrupts.stop_code() - 128)
        if isinstance(exc, (ScenarioError, ModelError, OutputError, PrecheckError)):
            for line in str(exc).splitlines():
                print(f"turret-stab: error: {safe_text(line)}", file=sys.stderr)
            return EXIT_BAD_INPUT
        if isinstance(exc, SimulationError):
            print(f"turret-stab: simulation failed: {safe_text(str(exc))}; no results written", file=sys.stderr)
            return EXIT_DIVERGED
        if isinstance(exc, BrokenPipeError):  # the reader went away (turret-stab list | head): stop as SIGPIPE would
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 128 + 13
        raise


def main(argv: list[str] | None = None) -> int:
    """Run the command ``argv`` (default: the process's arguments); its exit code (see the module's)."""
    with interrupts.handling():  # first: a signal from here on ends the command with 128 + n
        try:
            code = _command(argv)
        except (KeyboardInterrupt, interrupts.Terminated) as exc:
            code = interrupts.report(interrupts.signal_of(exc))
        interrupts.finish()  # the exit code is decided: a signal from here on changes nothing
        stop = interrupts.stop_code()
        if stop is not None and code != stop:  # the signal's exception was lost (raised in a __del__, say)
            code = interrupts.report(stop - 128)
        return code


if __name__ == "__main__":
    sys.exit(main())

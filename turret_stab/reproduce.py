"""Reproduce the paper's Figs. 3-5 from the shipped scenarios, with a summary of the claims."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from . import figures
from .outputs import run_to_dir
from .runner import RunResult
from .scenario import load_scenario
from .shipped import shipped_dir

PAPER_SCENARIOS = {
    "fig3": "paper_fig3",
    "fig3_noisefree": "paper_fig3_noisefree",
    "fig4": "paper_fig4",
    "fig5": "paper_fig5",
    "fig5_noisefree": "paper_fig5_noisefree",
}
"""Runs of ``reproduce``; the noise-free runs show the spikes the noise hides and C4's noise-free gain."""


def paper_scenario(stem: str, duration: float | None = None, backend: str | None = None):
    """A shipped paper scenario; ``duration`` (s) shortens it, scaling ``metrics_start`` alike; ``backend``
    replaces its ``sim.backend``."""
    overrides = {"sim.backend": backend} if backend is not None else None
    return load_scenario(shipped_dir("scenarios") / f"{stem}.toml", overrides, duration=duration)


def summarize(results: dict[str, RunResult]) -> dict[str, Any]:
    """summary.json content: each run's metrics, the Fig. 3 -> Fig. 5 improvement, observer stats."""
    rate = {key: r.metrics["rate_rms"] for key, r in results.items()}
    return {
        "rate_rms": rate,
        "improvement_ratio": rate["fig3"] / rate["fig5"],
        "improvement_ratio_noise_free": rate["fig3_noisefree"] / rate["fig5_noisefree"],
        "coulomb_level": results["fig4"].scenario.friction.coulomb_level,
        "observers_fig4": {
            name: {"estimate_mean": m["estimate_mean"], "estimate_std": m["estimate_std"]}
            for name, m in results["fig4"].metrics["observers"].items()
        },
        "scenarios": {key: r.scenario.name for key, r in results.items()},
        "metrics": {key: r.metrics for key, r in results.items()},
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The printed table of ``reproduce``, in the display units of :mod:`turret_stab.units`."""
    from .units import shown

    lines = [f"  {'run':<16}{'scenario':<24}{'rate_rms (mrad/s)':>18}"]
    for key, name in summary["scenarios"].items():
        lines.append(f"  {key:<16}{name:<24}{shown(summary['rate_rms'][key], 'rate_rms'):>18}")
    lines.append(
        f"  improvement fig3 -> fig5: {summary['improvement_ratio']:.2f}x in rate_rms "
        "(one seed; over seeds: docs/findings.md)"
    )
    lines.append(f"  improvement noise-free: {summary['improvement_ratio_noise_free']:.2f}x in rate_rms")
    lines.append(f"  {'observer (fig4)':<16}{'estimate mean (N m)':>24}{'std (N m)':>18}"
                 f"  (true Coulomb level {summary['coulomb_level']:.3g} N m)")  # fmt: skip
    for name, m in summary["observers_fig4"].items():
        lines.append(f"  {name:<16}{shown(m['estimate_mean'], 'estimate_mean'):>24}"
                     f"{shown(m['estimate_std'], 'estimate_std'):>18}")  # fmt: skip
    return "\n".join(lines)


def reproduce(
    out: Path,
    duration: float | None = None,
    recording: bool = True,
    report: Callable[[str], None] | None = None,
    backend: str | None = None,
    provenance: tuple[Sequence[str], dict[str, Any], Sequence[str]] | None = None,
) -> dict[str, Any]:
    """Run the paper scenarios into ``out``: figures, summary.json, and one run folder each.

    Each run folder (``out/paper_fig3`` ...) is what ``turret-stab run`` writes: metrics.json,
    recording.rrd, summary.png and, with ``provenance`` (the command line, its options, the plugins it
    imported), scenario.toml and provenance.json (:mod:`turret_stab.provenance`).
    """
    from .provenance import now_utc, write_run

    results = {}
    for i, (key, stem) in enumerate(PAPER_SCENARIOS.items(), start=1):
        started, start = now_utc(), time.perf_counter()
        scenario = paper_scenario(stem, duration, backend)
        if report is not None:
            report(f"[{i}/{len(PAPER_SCENARIOS)}] running {scenario.name} ({scenario.duration:g} s simulated)")
        (out / stem).mkdir()
        results[key], _ = run_to_dir(scenario, out / stem, recording=recording)
        if provenance is not None:
            overrides = {"sim.backend": backend} if backend is not None else {}
            if duration is not None:  # as load_scenario applied it
                overrides.update(duration=duration, metrics_start=scenario.metrics_start)
            command, options, plugins = provenance
            write_run(out / stem, shipped_dir("scenarios") / f"{stem}.toml", overrides, results[key], command, options,
                      started, time.perf_counter() - start, plugins)  # fmt: skip
    if report is not None:
        report("drawing figures")
    figures.fig3(results["fig3"], out / "fig3.png", noise_free=results["fig3_noisefree"])
    figures.fig4(results["fig4"], out / "fig4.png")
    figures.fig5(results["fig5"], out / "fig5.png")
    figures.comparison(
        results["fig3"], results["fig5"], out / "comparison.png", results["fig3_noisefree"], results["fig5_noisefree"]
    )
    summary = summarize(results)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return summary

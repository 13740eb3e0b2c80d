"""What the study benchmarks print and write at the end (a helper of the scripts beside it)."""

from __future__ import annotations

import json
from pathlib import Path


def print_phases(phases: dict[str, float], digits: int = 0) -> None:
    """The batch's wall time per run by phase (s per run, shown in ms)."""
    shown = ", ".join(f"{k} {1e3 * v:.{digits}f} ms" for k, v in phases.items())
    print(f"  batch wall per run by phase (last repeat): {shown}")


def write(result: dict, out: Path) -> None:
    """``result`` as JSON at ``out`` (its folder made), and where it went."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=float))
    print(f"  results in {out}")

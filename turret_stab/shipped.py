"""Folders shipped with the package: ``mjcf/`` and ``scenarios/`` (with ``scenarios/studies/``).

In an installed wheel they are package data (``turret_stab/mjcf``); in a source checkout or an
editable install they are the repository's top-level folders. Scenarios and studies can be named
by their file stem from anywhere (``paper_fig5``, ``observers_vs_friction``); a path that exists
always wins.
"""

from __future__ import annotations

import functools
import tomllib
from importlib import resources
from pathlib import Path


@functools.cache
def shipped_dir(name: str) -> Path:
    """Path of the shipped folder ``name`` (``"mjcf"`` or ``"scenarios"``; found once per process: every model
    compilation asks)."""
    packaged = resources.files("turret_stab") / name
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parent.parent / name


def package_folders() -> list[Path]:
    """The installed package's folder and the shipped ``mjcf/`` and ``scenarios/``, resolved through links:
    inputs of every command, so no output folder may be one of them, hold one or lie inside one. In a wheel
    the shipped folders are inside the package (``site-packages/turret_stab``); in a source checkout or an
    editable install they are beside it (the repository's ``turret_stab/``, ``mjcf/``, ``scenarios/``)."""
    own = Path(__file__).resolve().parent
    return list(dict.fromkeys([own, shipped_dir("mjcf").resolve(), shipped_dir("scenarios").resolve()]))


def mjcf_path(model: str) -> Path:
    """Path of MJCF ``model``: a shipped model name (``turret_azimuth``) or a file path."""
    if model.endswith(".xml") or "/" in model:
        return Path(model)
    return shipped_dir("mjcf") / f"{model}.xml"


def _folder(kind: str) -> Path:
    scenarios = shipped_dir("scenarios")
    return scenarios / "studies" if kind == "study" else scenarios


def resolve(name: str | Path, kind: str = "scenario") -> Path:
    """The file ``name`` stands for: itself if it exists, else the shipped ``kind`` ("scenario" or
    "study") of that stem (``paper_fig5``, ``paper_fig5.toml`` and ``scenarios/paper_fig5.toml`` all
    name the shipped Fig. 5 scenario). A name that is neither is returned as given."""
    path = Path(name)
    if path.exists() or str(name) == "":
        return path
    stem = path.name.removesuffix(".toml")
    if set(path.parent.parts) <= {"scenarios", "studies", "turret_stab"}:
        candidate = _folder(kind) / f"{stem}.toml"
        if candidate.is_file():
            return candidate
    return path


def other_kind(name: str | Path, kind: str) -> Path | None:
    """The shipped file of the other kind that ``name`` names, if ``name`` is not a file: so that
    ``turret-stab run paper_seeds`` can say that paper_seeds is a study."""
    if Path(name).exists():
        return None
    other = "study" if kind == "scenario" else "scenario"
    found = resolve(name, other)
    return found if found.is_file() and found != Path(name) else None


def catalogue(kind: str, width: int = 100) -> list[tuple[str, str]]:
    """(name, description cut to ``width`` characters) of every shipped ``kind``, sorted by name."""
    out = []
    for path in sorted(_folder(kind).glob("*.toml")):
        try:
            description = str(tomllib.loads(path.read_text(encoding="utf-8")).get("description", ""))
        except (OSError, ValueError):
            description = ""
        text = " ".join(description.split())
        if len(text) > width:
            text = text[: text.rfind(" ", 0, width - 3)] + "..."
        out.append((path.stem, text))
    return out

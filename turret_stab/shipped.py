"""Folders shipped with the package: ``mjcf/`` and ``scenarios/``.

In an installed wheel they are package data (``turret_stab/mjcf``); in a source checkout or an
editable install they are the repository's top-level folders.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def shipped_dir(name: str) -> Path:
    """Path of the shipped folder ``name`` (``"mjcf"`` or ``"scenarios"``)."""
    packaged = resources.files("turret_stab") / name
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parent.parent / name

"""The README's extension example, run as written: a user friction model registered at run time
plugs into validation and the loop without touching either."""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import scenario

from turret_stab import ScenarioError, run
from turret_stab.friction import FRICTION_MODELS, PaperFriction
from turret_stab.observers import OBSERVERS

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    section = README.read_text(encoding="utf-8").split("## Extending", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture
def coulomb_only(tmp_path, monkeypatch):
    """The example saved as a user's module and imported, as a user would."""
    (tmp_path / "user_friction.py").write_text(_example(), encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        yield importlib.import_module("user_friction").CoulombOnly
    finally:
        FRICTION_MODELS.pop("coulomb_only", None)
        sys.modules.pop("user_friction", None)


def test_the_readme_friction_model_registers_validates_and_runs(coulomb_only):
    assert FRICTION_MODELS["coulomb_only"] is coulomb_only and coulomb_only.kind == "coulomb_only"
    with pytest.raises(ScenarioError) as exc:
        scenario("paper_fig3", friction={"kind": "coulomb_only", "coulomb": -1.0})
    assert exc.value.problems[0].endswith("friction.coulomb: out of range (got -1.0, expected >= 0.0 N m)")
    with pytest.raises(ScenarioError) as exc:
        scenario("paper_fig3", friction={"kind": "coulomb_only", "viscous": 0.01})
    assert "friction.viscous: unknown key (expected one of coulomb, kind)" in exc.value.problems[0]

    tr = run(scenario("paper_fig3", duration=0.3, metrics_start=0.0,
                      friction={"kind": "coulomb_only", "coulomb": 0.03})).trace  # fmt: skip
    moving = tr.relative_rate != 0.0
    assert moving.mean() > 0.99
    np.testing.assert_array_equal(tr.friction[moving], 0.03 * np.sign(tr.relative_rate[moving]))


def test_a_kind_is_registered_once(coulomb_only):
    taken = re.escape("friction kind 'paper' is already registered by turret_stab.friction.PaperFriction")
    with pytest.raises(ValueError, match=taken):
        FRICTION_MODELS.register("paper")(coulomb_only)
    with pytest.raises(ValueError, match="observer kind 'dob' is already registered"):
        OBSERVERS.register("dob")(coulomb_only)
    assert FRICTION_MODELS["paper"] is PaperFriction and PaperFriction.kind == "paper"
    assert coulomb_only.kind == "coulomb_only"

"""The extension example of docs/extending.md, run as written: a user friction model registered at run time
plugs into validation and the loop without touching either."""

from __future__ import annotations

import importlib
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from conftest import scenario

from turret_stab import ScenarioError, run
from turret_stab.friction import FRICTION_MODELS, PaperFriction
from turret_stab.observers import OBSERVERS
from turret_stab.params import param
from turret_stab.scenario import load_model
from turret_stab.stability import axis_poles

EXTENDING = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


def _example(number: int = 0) -> str:
    section = EXTENDING.read_text(encoding="utf-8").split("# Extending", 1)[1]
    return re.findall(r"```python\n(.*?)```", section, re.S)[number]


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


def test_the_manuals_friction_model_registers_validates_and_runs(coulomb_only):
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


def test_the_readmes_python_example_changes_the_friction_with_a_table_or_the_object_alike(coulomb_only):
    """The manual's with_component example (docs/extending.md), run as written (after the model above)."""
    namespace = {"CoulombOnly": coulomb_only}
    exec(_example(1), namespace)
    mine, same, result = namespace["mine"], namespace["same"], namespace["result"]
    assert mine.axes == same.axes and mine.friction == coulomb_only(coulomb=0.03)
    assert mine.axes[0].sensors == namespace["s"].axes[0].sensors  # the rest unchanged
    tr = result.trace
    moving = tr.relative_rate != 0.0
    np.testing.assert_array_equal(tr.friction[moving], 0.03 * np.sign(tr.relative_rate[moving]))


def test_a_kind_is_registered_once(coulomb_only):
    taken = re.escape("friction kind 'paper' is already registered by turret_stab.friction.PaperFriction")
    with pytest.raises(ValueError, match=taken):
        FRICTION_MODELS.register("paper")(coulomb_only)
    with pytest.raises(ValueError, match="observer kind 'dob' is already registered"):
        OBSERVERS.register("dob")(coulomb_only)
    assert FRICTION_MODELS["paper"] is PaperFriction and PaperFriction.kind == "paper"
    assert coulomb_only.kind == "coulomb_only"


@dataclass(frozen=True, slots=True, kw_only=True)
class UnitInertiaObserver:
    """A user's observer 2 written for the paper's unit inertia: ``build(period)`` and
    ``rate_estimator(period)`` only, so the loop and the pre-check give it J = 1."""

    provides_rate: ClassVar[bool] = True
    estimates: ClassVar[str] = "coulomb"
    name: str = param(doc="unique observer name")
    k1: float = param(90.0, unit="1/s", doc="rate gain", gt=0.0)

    def build(self, period: float):
        return OBSERVERS["state"](name=self.name, k1=self.k1, k2=1800.0).build(period)

    def rate_estimator(self, period: float):
        t = period
        return np.array([[1 - t * self.k1]]), np.array([[t]]), np.array([[t * self.k1]]), np.array([1.0])


@pytest.fixture
def unit_inertia_observer():
    OBSERVERS.register("unit_inertia_obs2")(UnitInertiaObserver)
    try:
        yield UnitInertiaObserver
    finally:
        OBSERVERS.pop("unit_inertia_obs2", None)


def test_a_user_rate_estimator_for_unit_inertia_is_checked_as_written(unit_inertia_observer):
    """On the vehicle's azimuth (J = 20,686 kg m^2) the user's v_hat model assumes J_o = 1: the
    pre-check must use it as written, so its poles are those of the mismatched loop, by hand
    (tests/test_strength.py's polynomial with J_o = 1), not the separated ones."""
    from test_strength import _closed_loop_polynomial

    s = scenario(
        "two_axis_terrain_rigid",  # the rigid plant: the hand polynomial's
        azimuth__observer=[{"name": "mine", "kind": "unit_inertia_obs2", "k1": 90.0}],
        azimuth__compensation__observer="",
        azimuth__controller__feedback="observer:mine",
        azimuth__controller__per_unit_inertia=False,
    )
    axis = s.axis("azimuth")
    inertia = load_model(s).axis("azimuth").inertia
    poles = axis_poles(axis, s.sim.period, inertia).poles
    mismatched = np.roots(_closed_loop_polynomial(axis, s.sim.period, inertia, estimator_inertia=1.0))
    separated = np.roots(_closed_loop_polynomial(axis, s.sim.period, inertia))
    np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(mismatched), atol=1e-7)
    assert np.max(np.abs(np.sort_complex(mismatched) - np.sort_complex(separated))) > 1e-3


def test_a_user_friction_model_runs_on_python_under_auto_with_a_note_and_is_refused_by_compiled(coulomb_only):
    """The compiled backend has compiled forms of the built-in components only: a user's model keeps
    working on ``auto`` (the Python backend, with a one-line reason) and ``compiled`` says why not."""
    pytest.importorskip("numba")
    user = {"friction": {"kind": "coulomb_only", "coulomb": 0.03}}
    result = run(scenario("paper_fig3", duration=0.05, metrics_start=0.0, **user))
    assert result.metrics["backend"] == "python"
    assert result.backend_note == "Python backend: the azimuth axis's friction model CoulombOnly has no compiled form"
    with pytest.raises(ScenarioError) as exc:
        run(scenario("paper_fig3", duration=0.05, metrics_start=0.0, sim__backend="compiled", **user))
    assert exc.value.problems == [
        'sim.backend: "compiled" is not possible: the azimuth axis\'s friction model CoulombOnly has no compiled '
        'form (use "auto" or "python")'
    ]
    built_in = run(scenario("paper_fig3", duration=0.05, metrics_start=0.0))
    assert built_in.metrics["backend"] == "compiled" and built_in.backend_note is None


def test_the_cli_prints_the_note_when_auto_falls_back_to_python(coulomb_only, tmp_path, capsys):
    pytest.importorskip("numba")
    from turret_stab.cli import main

    path = tmp_path / "user.toml"
    text = (Path(__file__).resolve().parents[1] / "scenarios" / "paper_fig3.toml").read_text(encoding="utf-8")
    text = re.sub(r"\[friction\][^\[]*", '[friction]\nkind = "coulomb_only"\ncoulomb = 0.03\n\n', text)
    path.write_text(
        text.replace("duration = 10.0", "duration = 0.05").replace("metrics_start = 2.0", "metrics_start = 0.0")
    )
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--no-recording", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert (
        "turret-stab: note: Python backend: the azimuth axis's friction model CoulombOnly has no compiled form\n" in err
    )


class PlainObserver:
    """A user's observer written from the protocol alone: f_hat follows u_prev, no rate estimate."""

    def __init__(self, name: str) -> None:
        self.name, self.f_hat, self.v_hat = name, 0.0, float("nan")

    def update(self, u_prev: float, v_meas: float, sign: float) -> None:
        self.f_hat = 0.5 * u_prev


@dataclass(frozen=True, slots=True, kw_only=True)
class PlainObserverSpec:
    provides_rate: ClassVar[bool] = False
    estimates: ClassVar[str] = "disturbance"
    name: str = param(doc="unique observer name")

    def build(self, period: float, inertia: float = 1.0) -> PlainObserver:
        return PlainObserver(self.name)


def test_a_user_observer_from_the_protocol_alone_is_logged_and_selects_python():
    OBSERVERS.register("plain_half_u")(PlainObserverSpec)
    try:
        result = run(scenario("paper_fig3", duration=0.02, metrics_start=0.0,
                              observer=[{"name": "mine", "kind": "plain_half_u"}]))  # fmt: skip
    finally:
        OBSERVERS.pop("plain_half_u", None)
    u = result.trace.control
    np.testing.assert_array_equal(result.trace.estimate["mine"], 0.5 * np.concatenate([[0.0], u[:-1]]))
    assert result.metrics["backend"] == "python" or not _has_numba()
    if _has_numba():
        assert result.backend_note == "Python backend: observer 'mine' (PlainObserver) has no compiled form"


def _has_numba() -> bool:
    from turret_stab.loop import numba_installed

    return numba_installed()


def test_a_user_build_behind_a_plain_decorator_gets_the_inertia_as_before():
    """A user's ``build(self, period, inertia=1.0)`` under a decorator without functools.wraps is a bound
    ``wrapper(*args, **kwargs)``: its signature keeps ``*args`` (inspect takes the object from it), so it was
    called with the inertia; counting the function's own two parameters less the bound object gave it J = 1."""
    from turret_stab.observers import with_period

    def plain(f):
        def wrapper(*args, **kwargs):
            return f(*args, **kwargs)

        return wrapper

    class Spec:
        @plain
        def build(self, period, inertia=1.0):
            return period, inertia

        def only_period(self, *args):
            return args

        @classmethod
        def of_class(cls, period, inertia=1.0):
            return period, inertia

    assert with_period(Spec().build, 1e-4, 20686.0) == (1e-4, 20686.0)
    assert with_period(Spec().only_period, 1e-4, 20686.0) == (1e-4,)  # (*args alone: one parameter, the period)
    assert with_period(Spec.of_class, 1e-4, 20686.0) == (1e-4, 20686.0)

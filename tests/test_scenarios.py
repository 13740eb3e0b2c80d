"""Scenario loading, validation errors through the CLI, determinism and the metrics file."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from conftest import SCENARIOS, doc, parameter_classes, scenario

from turret_stab import load_scenario, run
from turret_stab.cli import main

METRIC_KEYS = {
    "scenario", "window_s", "rate_rms", "rate_peak", "angle_rms", "angle_peak", "control_rms",
    "hull_tracking_error", "isolation_db", "gyro_noise_rms", "gyro_noise_angle_rms", "observers", "backend",
}  # fmt: skip

BASE = (SCENARIOS / "paper_fig5.toml").read_text()


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("paper_*.toml")), ids=lambda p: p.stem)
def test_shipped_scenarios_load_with_every_value_the_file_gives(path):
    import tomllib

    doc = tomllib.loads(path.read_text())
    s = load_scenario(path)
    assert (s.name, s.duration, s.seed, s.metrics_start) == (
        doc["name"], doc["duration"], doc.get("seed", 0), doc.get("metrics_start", 0.0)
    )  # fmt: skip
    assert s.sim.timestep == doc["sim"]["timestep"]
    for key in ("amplitude", "frequency", "phase"):
        assert getattr(s.hull, key) == tuple(doc["hull"][key])
    for key, value in doc.get("friction", {}).items():
        assert getattr(s.friction, key) == value
    for key, value in doc.get("sensors", {}).items():
        assert getattr(s.sensors, key) == value
    assert s.controller.num == tuple(doc["controller"]["num"]) and s.controller.den == tuple(doc["controller"]["den"])
    assert [o.name for o in s.observers] == [o["name"] for o in doc.get("observer", [])]
    for spec, table in zip(s.observers, doc.get("observer", []), strict=True):
        assert {k: getattr(spec, k) if k != "kind" else spec.kind for k in table} == table
    assert s.compensation.observer == doc.get("compensation", {}).get("observer", "")


def edit(old: str, new: str) -> str:
    assert old in BASE
    return BASE.replace(old, new, 1)


def test_missing_scenario_file_exits_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "out")]) == 2
    assert "cannot read scenario" in capsys.readouterr().err


def test_same_scenario_and_seed_give_identical_metrics():
    s = scenario("paper_fig5", duration=1.0, metrics_start=0.5)
    assert run(s).metrics == run(s).metrics


def test_different_seeds_give_different_noise():
    a = run(scenario("paper_fig5", duration=0.5, metrics_start=0.0)).metrics
    b = run(scenario("paper_fig5", duration=0.5, metrics_start=0.0, seed=2)).metrics
    assert a["gyro_noise_rms"] != b["gyro_noise_rms"]


def test_cli_run_writes_metrics_json_and_prints_a_table(tmp_path, capsys):
    path = tmp_path / "short.toml"
    path.write_text(edit("duration = 10.0", "duration = 3.0"))
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert set(metrics) == METRIC_KEYS
    assert set(metrics["observers"]) == {"obs1", "obs2"}
    assert set(metrics["observers"]["obs2"]) == {"estimate_mean", "estimate_std", "estimate_error_rms"}
    assert metrics["window_s"] == [2.0, 3.0]
    out = capsys.readouterr().out
    assert "rate_rms" in out and "rad/s" in out


def test_scenario_text_and_source_are_kept():
    s = load_scenario(SCENARIOS / "paper_fig3.toml")
    assert Path(s.source).name == "paper_fig3.toml"
    assert 'name = "paper-fig3"' in s.text


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("two_axis_*.toml")), ids=lambda p: p.stem)
def test_shipped_two_axis_scenarios_load_per_axis(path):
    import tomllib

    doc = tomllib.loads(path.read_text())
    s = load_scenario(path)
    assert [a.name for a in s.axes] == ["azimuth", "elevation"] and s.hull.kind == doc["hull"]["kind"]
    for axis in s.axes:
        table = doc[axis.name]
        for key, value in table["friction"].items():
            assert (axis.friction.kind if key == "kind" else getattr(axis.friction, key)) == value
        assert axis.controller.torque_limit == table["controller"]["torque_limit"]
        assert [o.name for o in axis.observers] == [o["name"] for o in table.get("observer", [])]
        assert axis.compensation.observer == table["compensation"]["observer"]


def test_scenario_tables_and_components_are_frozen_keyword_only_values():
    classes = parameter_classes()
    names = {cls.__name__ for cls in classes}  # 4 hull profiles, 3 friction models, 5 observers, 7 tables
    assert {"Terrain", "LuGreFriction", "ExtendedStateObserverSpec", "SimSpec", "GunSpec"} <= names
    assert len(classes) >= 19
    for cls in classes:
        assert cls.__dataclass_params__.frozen, cls  # shared by runs and studies: never changed in place
        assert "__slots__" in cls.__dict__, cls  # a misspelt attribute is an error, not a new field
        assert all(f.kw_only for f in dataclasses.fields(cls)), cls  # built from TOML keys, never by position
    s = scenario("paper_fig5")
    for value in (s, s.axes[0], s.sim, s.friction, s.controller, s.observers[0], s.hull):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(value, dataclasses.fields(value)[0].name, "changed")


def test_the_manual_states_each_friction_models_defaults_as_the_code_has_them():
    """The "More friction kinds" table (``| `kind` | `key` value unit, ... |``), read back; the paper's
    row is Eq. (22)'s values, an independent statement of the defaults."""
    import re

    from turret_stab.friction import FRICTION_MODELS

    rows = dict(re.findall(r"^\| `(\w+)` \| (`.*?) \| ", doc("scenarios.md"), re.M))
    assert set(FRICTION_MODELS) <= set(rows)
    for kind, cls in FRICTION_MODELS.items():
        stated = re.findall(r"`(\w+)` ([0-9.e]+)(/[0-9.]+)?", rows[kind])
        model = cls()
        assert {key for key, _, _ in stated} == {f.name for f in dataclasses.fields(cls)}, kind
        for key, value, per in stated:
            expected = float(value) / (float(per[1:]) if per else 1.0)
            assert getattr(model, key) == pytest.approx(expected, rel=1e-12), f"{kind}.{key}"
    assert (FRICTION_MODELS["paper"]().coulomb, FRICTION_MODELS["paper"]().stribeck_decay) == (0.05, 138.0)


def test_the_manual_schema_states_each_default_it_names_as_the_code_has_it():
    """Lines ``key = ...  # ... (default X)`` of the schema block in docs/scenarios.md, under their ``[section]``."""
    import re
    import tomllib

    from turret_stab.drive import DriveSpec
    from turret_stab.excitation import ExcitationSpec
    from turret_stab.scenario import CompensationSpec, SimSpec, _Top
    from turret_stab.sensors import SensorSpec

    block = doc("scenarios.md").split("Schema (TOML", 1)[1].split("```toml", 1)[1].split("```", 1)[0]
    classes = {"": _Top, "sim": SimSpec, "compensation": CompensationSpec, "sensors": SensorSpec, "drive": DriveSpec,
               "excitation": ExcitationSpec}  # fmt: skip
    section, stated = "", []
    for line in block.splitlines():
        if heading := re.match(r"\[+(\w+)\]+", line):
            section = heading.group(1)
        elif found := re.match(r"(\w+) = .*\(default ([^=)][^)]*)\)", line):
            stated.append((section, found.group(1), tomllib.loads(f"x = {found.group(2)}")["x"]))
    assert {(s, k) for s, k, _ in stated} >= {("", "seed"), ("sim", "timestep"), ("compensation", "sign_width"),
                                              ("sensors", "delay_samples"), ("drive", "backlash")}  # fmt: skip
    for section, key, value in stated:
        field = next(f for f in dataclasses.fields(classes[section]) if f.name == key)
        assert field.default == value, f"{section}.{key}"


def test_documents_nested_to_the_readmes_32_levels_load_and_one_level_more_is_refused():
    """Depth: how many tables and arrays enclose the deepest value (``x = [[1]]``: the root, 2 arrays)."""
    from turret_stab.errors import ScenarioError
    from turret_stab.scenario import nesting_depth, parse_toml

    assert "32 levels of nesting" in doc("running.md")
    assert [nesting_depth(v) for v in (1.0, [], [1], {"a": [1, {"b": 2}]}, [[[]], 1])] == [0, 0, 1, 3, 2]
    arrays = lambda n: "x = " + "[" * n + "1" + "]" * n + "\n"  # noqa: E731  (n arrays in the root table)
    tables = lambda n: "x = " + "{a = " * n + "1" + "}" * n + "\n"  # noqa: E731
    for nested in (arrays, tables):
        assert nesting_depth(parse_toml(nested(31), "ok.toml")) == 32
        with pytest.raises(ScenarioError, match="nested too deeply"):
            parse_toml(nested(32), "deep.toml")

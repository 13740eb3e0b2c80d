"""Scenario validation: every malformed input gives exit code 2 and names the field."""

from __future__ import annotations

import re

import pytest
from conftest import SCENARIOS

from turret_stab import ScenarioError
from turret_stab.cli import main
from turret_stab.scenario import scenario_from_text

BASE = (SCENARIOS / "paper_fig5.toml").read_text()
BROKEN_MJCF = '<mujoco model="x"><worldbody><body name="a"><joint name="hull_yaw"/></worldbody></mujoco>'
INCOMPLETE_MJCF = (
    '<mujoco model="x"><worldbody><body name="a"><joint name="hull_yaw"/><geom size=".1"/></body></worldbody></mujoco>'
)


def edit(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new, 1)


# (case, scenario text, field named in the message, words in the message)
CASES = [
    ("unknown_sim_key", edit("timestep = 1e-4", "timestep = 1e-4\ntimestpe = 1e-4"), "sim.timestpe", "did you mean"),
    ("unknown_top_key", "seeed = 3\n" + BASE, "seeed", "did you mean 'seed'"),
    ("unknown_table", BASE + "\n[plant]\ninertia = 1.0\n", "plant", "unknown key"),
    ("unknown_friction_key", edit("viscous = 0.01", "viscus = 0.01"), "friction.viscus", "did you mean 'viscous'"),
    ("unknown_observer_key", edit("k1 = 90.0", "kl = 90.0"), "observer[1].kl", "did you mean 'k1'"),
    ("wrong_type_duration", edit("duration = 10.0", 'duration = "10"'), "duration", "wrong type"),
    ("wrong_type_seed", edit("seed = 1", "seed = 1.5"), "seed", "expected an integer"),
    ("bool_seed", edit("seed = 1", "seed = true"), "seed", "wrong type"),
    ("wrong_type_amplitude", edit("amplitude = [0.02, 0.01, 0.005]", 'amplitude = ["a"]'), "hull.amplitude",
     "wrong type"),
    ("negative_duration", edit("duration = 10.0", "duration = -1.0"), "duration", "expected > 0"),
    ("zero_duration", edit("duration = 10.0", "duration = 0.0"), "duration", "expected > 0"),
    ("nan_duration", edit("duration = 10.0", "duration = nan"), "duration", "finite"),
    ("inf_timestep", edit("timestep = 1e-4", "timestep = inf"), "sim.timestep", "finite"),
    ("negative_seed", edit("seed = 1", "seed = -1"), "seed", "expected >= 0"),
    ("control_period", edit("timestep = 1e-4", "timestep = 1e-4\ncontrol_period = 1.5e-4"), "sim.control_period",
     "integer multiple"),
    ("control_period_short", edit("timestep = 1e-4", "timestep = 1e-4\ncontrol_period = 5e-5"), "sim.control_period",
     "integer multiple"),
    ("metrics_start_late", edit("metrics_start = 2.0", "metrics_start = 10.0"), "metrics_start", "before the end"),
    ("metrics_start_negative", edit("metrics_start = 2.0", "metrics_start = -1.0"), "metrics_start", ">= 0"),
    ("empty_amplitude", edit("amplitude = [0.02, 0.01, 0.005]", "amplitude = []"), "hull.amplitude", "empty"),
    ("unequal_hull_arrays", edit("frequency = [1.0, 3.3, 7.1]", "frequency = [1.0, 3.3]"), "hull.frequency", "length"),
    ("negative_frequency", edit("frequency = [1.0, 3.3, 7.1]", "frequency = [1.0, -3.3, 7.1]"), "hull.frequency",
     ">= 0"),
    ("missing_hull", edit("[hull]", "[hull_rate]").replace("[hull_rate]\n", "").replace('kind = "harmonics"\n', "")
     .replace("amplitude = [0.02, 0.01, 0.005]   # rad/s\n", "").replace("frequency = [1.0, 3.3, 7.1]       # Hz\n", "")
     .replace("phase = [0.0, 0.5, 1.0]           # rad\n", ""), "hull", "missing required table"),
    ("misspelt_table", edit("[hull]", "[hul]"), "hul", "did you mean 'hull'"),
    ("negative_noise", edit("turret_gyro_noise = 1.62e-3", "turret_gyro_noise = -1e-3"), "sensors.turret_gyro_noise",
     ">= 0"),
    ("negative_coulomb", edit("coulomb = 0.05", "coulomb = -0.05"), "friction.coulomb", ">= 0"),
    ("zero_gain", edit("gain = 20.0", "gain = 0.0"), "observer[0].gain", "expected > 0"),
    ("negative_k2", edit("k2 = 1800.0", "k2 = -1800.0"), "observer[1].k2", "expected > 0"),
    ("missing_gain", edit("gain = 20.0", ""), "observer[0].gain", "missing required"),
    ("unknown_observer_kind", edit('kind = "state"', 'kind = "luenberger"'), "observer[1].kind", "unknown kind"),
    ("missing_observer_kind", edit('kind = "state"', ""), "observer[1].kind", "missing required"),
    ("duplicate_observer", edit('name = "obs2"', 'name = "obs1"'), "observer.name", "duplicate"),
    ("unknown_comp_observer", edit('observer = "obs2"', 'observer = "obs3"'), "compensation.observer", "obs3"),
    ("unknown_feedback", edit('feedback = "observer:obs2"', 'feedback = "observer:nobody"'), "controller.feedback",
     "nobody"),
    ("feedback_kind", edit('feedback = "observer:obs2"', 'feedback = "estimated"'), "controller.feedback",
     "unknown feedback"),
    ("feedback_without_v_hat", edit('feedback = "observer:obs2"', 'feedback = "observer:obs1"'), "controller.feedback",
     "has no rate estimate v_hat"),
    ("improper_controller", edit("num = [1.509e5, 15633240.0]", "num = [1.0, 2.0, 3.0, 4.0]"), "controller.num",
     "improper"),
    ("zero_leading_den", edit("den = [1.0, 603.5, 0.0]", "den = [0.0, 603.5, 0.0]"), "controller.den",
     "leading coefficient"),
    ("unknown_friction_kind", edit('kind = "paper"', 'kind = "dahl"'), "friction.kind", "unknown kind"),
    ("observer_not_array", BASE.split("[[observer]]")[0] + '[observer]\nname = "obs1"\n', "observer",
     "array of tables"),
    ("sim_not_table", edit("[sim]\ntimestep = 1e-4", "sim = 3\n[simx]\ntimestep = 1e-4"), "sim", "must be a table"),
    ("observer_not_table", "observer = 3\n" + BASE.split("[[observer]]")[0], "observer", "got int"),
    ("missing_mjcf", edit("timestep = 1e-4", 'timestep = 1e-4\nmodel = "no_such_model"'), "sim.model", "not found"),
    ("not_toml", BASE + "\nname = ", "not valid TOML", "at end of document"),
    ("lugre_timestep", re.sub(r"\[friction\].*?\n\n", '[friction]\nkind = "lugre"\n\n', BASE, flags=re.S)
     .replace("timestep = 1e-4", "timestep = 4e-3"), "sim.timestep", "expected < 0.00391 s"),
]  # fmt: skip


# Cases whose text holds more than one real problem; every other case must give exactly one line.
SEVERAL_PROBLEMS = {
    "unknown_observer_key",
    "duplicate_observer",
    "sim_not_table",
    "misspelt_table",
    "observer_not_array",
    "observer_not_table",
}


@pytest.mark.parametrize(("case", "text", "field", "words"), CASES, ids=[c[0] for c in CASES])
def test_malformed_scenario_exits_2_naming_the_field(tmp_path, capsys, case, text, field, words):
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    code = main(["run", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert any(field in line and words in line and str(path) in line for line in lines), err
    assert len(lines) == 1 or case in SEVERAL_PROBLEMS, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("mjcf", "words"),
    [(BROKEN_MJCF, "malformed MJCF"), (INCOMPLETE_MJCF, "actuator 'hull_drive'")],
    ids=["malformed", "incomplete"],
)
def test_bad_mjcf_is_an_error_naming_what_is_wrong(tmp_path, capsys, mjcf, words):
    (tmp_path / "model.xml").write_text(mjcf)
    path = tmp_path / "s.toml"
    path.write_text(edit("timestep = 1e-4", 'timestep = 1e-4\nmodel = "model.xml"'))
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "sim.model" in err and words in err
    if words.startswith("actuator"):
        assert "traverse_motor" in err and "sensor 'turret_gyro'" in err and "joint 'turret_yaw'" in err


def test_every_problem_is_reported_not_only_the_first(tmp_path, capsys):
    text = edit("duration = 10.0", "duration = -1.0")
    text = text.replace("gain = 20.0", "gain = 0.0").replace("timestep = 1e-4", "timestep = 1e-4\nfoo = 1")
    path = tmp_path / "many.toml"
    path.write_text(text)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3
    assert {"duration", "observer[0].gain", "sim.foo"} <= {line.split(": ")[3] for line in lines}


def test_messages_say_what_was_got_and_expected():
    with pytest.raises(ScenarioError) as exc:
        scenario_from_text(edit("k1 = 90.0", "k1 = -5.0"), "x.toml")
    assert exc.value.problems == ["x.toml: observer[1].k1: out of range (got -5.0, expected > 0.0 1/s)"]


@pytest.mark.parametrize(
    ("overrides", "field"),
    [({"vehicle.station_x": []}, "vehicle.station_x"), ({"gun.unbalance": 5.0}, "gun.unbalance"),
     ({"gun.nope": 1}, "gun.nope")],
)  # fmt: skip
def test_a_refused_gun_or_vehicle_table_is_the_only_problem_of_a_two_axis_scenario(overrides, field):
    from turret_stab import load_scenario

    with pytest.raises(ScenarioError) as exc:  # not also "[azimuth] not in a one-axis model" and the like
        load_scenario(SCENARIOS / "two_axis_terrain.toml", overrides)
    assert [line.split(": ")[1] for line in exc.value.problems] == [field]

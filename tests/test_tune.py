"""Gain tuning: TPE finds an optimum known independently, refused trials are infeasible (not numbers),
the best trial is a runnable scenario, and every executor gives the same trials."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from conftest import SCENARIOS

from turret_stab import load_scenario, run
from turret_stab.errors import ScenarioError
from turret_stab.execution import InProcess, LocalPool
from turret_stab.study import load_study, run_study, write_results

FIG5 = SCENARIOS / "paper_fig5.toml"
DURATION = 0.5  # s
# A constant Coulomb compensation f0 s(v_r): observer 1 with a negligible gain keeps its initial value.
CONSTANT = {"sensors.turret_gyro_noise": 0.0, "controller.feedback": "measured", "compensation.observer": "obs1",
            "observer.obs1.gain": 1e-9}  # fmt: skip

TUNE = """name = "constant-coulomb"
kind = "tune"
base = "{base}"
metric = "rate_rms"
seeds = 1
trials = {trials}
batch = {batch}
sampler_seed = 3
{extra}
[space."{key}"]
type = "float"
low = {low}
high = {high}
{log}
[start]
"{key}" = {start}
"""


def constant_base(tmp_path):
    """paper_fig5 with CONSTANT applied, as a base scenario file."""
    from turret_stab.scenario import apply_overrides, parse_toml, to_toml

    doc = apply_overrides(parse_toml(FIG5.read_text(), str(FIG5)), CONSTANT)
    path = tmp_path / "constant.toml"
    path.write_text(to_toml(doc))
    return path


def rate_rms(f0: float) -> float:
    return run(load_scenario(FIG5, {**CONSTANT, "observer.obs1.initial": f0}, duration=DURATION)).metrics["rate_rms"]


def test_tpe_finds_the_best_constant_coulomb_compensation_known_from_three_runs(tmp_path):
    """The loop is linear in the compensation level, so rate_rms^2 is a parabola in f0 (checked here to
    1e-3 at a fourth point): its vertex, from three direct runs, is the optimum the tuning must find."""
    xs = np.array([0.0, 0.05, 0.1])
    fit = np.polyfit(xs, [rate_rms(x) ** 2 for x in xs], 2)
    assert rate_rms(0.03) ** 2 == pytest.approx(np.polyval(fit, 0.03), rel=1e-3)
    optimum = -fit[1] / (2 * fit[0])
    assert 0.05 < optimum < 0.065  # the Coulomb level plus the Stribeck and viscous parts at typical rates
    body = TUNE.format(batch=4, base=constant_base(tmp_path), trials=16, extra="", key="observer.obs1.initial", low=0.0,
                       high=0.12, log="", start=0.0)  # fmt: skip
    (tmp_path / "tune.toml").write_text(body)
    study = load_study(tmp_path / "tune.toml")
    doc = run_study(study, duration=DURATION, executor=InProcess())
    best = doc["best"]
    # within 0.004 N m, 3% of the searched range (measured: 0.0034 off with sampler seed 3; 0.0011 and
    # 0.0005 with seeds 1 and 2)
    assert abs(best["params"]["observer.obs1.initial"] - optimum) < 0.004
    assert best["value"] == pytest.approx(np.sqrt(np.polyval(fit, best["params"]["observer.obs1.initial"])), rel=2e-3)
    assert doc["start"]["number"] == 0 and doc["start"]["value"] == pytest.approx(rate_rms(0.0), rel=1e-12)
    assert [t["number"] for t in doc["trials"]] == list(range(16)) and all(
        t["state"] == "complete" for t in doc["trials"]
    )
    out = tmp_path / "out"
    out.mkdir()
    write_results(study, doc, out)
    rerun = run(load_scenario(out / "best.toml", duration=DURATION)).metrics["rate_rms"]
    assert rerun == pytest.approx(best["value"], rel=1e-12)  # best.toml is the best trial, runnable
    trials = (out / "trials.csv").read_text().splitlines()
    assert trials[0] == "number,state,observer.obs1.initial,value,std,message" and len(trials) == 17
    assert json.loads((out / "results.json").read_text())["best"]["number"] == best["number"]


@pytest.mark.processes
def test_a_refused_trial_is_infeasible_and_every_executor_gives_the_same_trials(tmp_path):
    """Observer 2's k1 searched up to 1e5 1/s: above ~2e4 its sampled error dynamics are unstable and the
    pre-check refuses the trial, which gets no value; the search goes on around it."""
    body = TUNE.format(batch=4, base=FIG5, trials=8, extra="", key="observer.obs2.k1", low=10.0, high=1e5,
                       log="log = true", start=5e4)  # fmt: skip
    (tmp_path / "tune.toml").write_text(body)
    study = load_study(tmp_path / "tune.toml")
    here = run_study(study, duration=0.05, executor=InProcess())
    start = here["trials"][0]
    assert start["state"] == "infeasible" and start["value"] is None and "UNSTABLE" in start["failures"][0]["message"]
    feasible = [t for t in here["trials"] if t["state"] == "complete"]
    assert feasible and all(t["params"]["observer.obs2.k1"] < 5e4 for t in feasible)
    assert here["best"]["number"] != 0
    with LocalPool(2) as pool:  # the same two workers for every batch
        pooled = run_study(study, duration=0.05, executor=pool)
    assert json.dumps(pooled) == json.dumps(here)


@pytest.mark.parametrize(
    "fields, problem",
    [
        ({"trials": 0}, "trials: out of range (got 0, expected an integer from 1 to 10000)"),
        ({"batch": 100}, "batch: out of range (got 100, expected an integer from 1 to 64)"),
        ({"extra": "validation_seeds = -1"}, "validation_seeds: out of range (got -1"),
        ({"extra": "factors = { a = { b = { c = 1 } } }"}, "factors: a tuning's trials come from its [space]"),
        ({"start": 200.0}, "start.observer.obs2.k1: outside the space (got 200.0, expected float in [10, 100])"),
    ],
)
def test_every_tuning_problem_is_one_line_naming_its_key(tmp_path, fields, problem):
    values = {"batch": 4, "base": FIG5, "trials": 4, "extra": "", "key": "observer.obs2.k1", "low": 10.0,
              "high": 100.0, "log": "", "start": 20.0, **fields}  # fmt: skip
    (tmp_path / "tune.toml").write_text(TUNE.format(**values))
    with pytest.raises(ScenarioError) as info:
        load_study(tmp_path / "tune.toml")
    assert any(problem in p for p in info.value.problems), info.value.problems


@pytest.mark.parametrize(
    "space, problem",
    [
        ('[space."observer.obs2.k1"]\ntype = "real"\n', "space.observer.obs2.k1.type: unknown (got 'real', expected "
         "one of float, int, choice)"),
        ('[space."observer.obs2.k1"]\ntype = "float"\nlow = 10.0\n', "space.observer.obs2.k1.high: missing or not a "
         "finite number"),
        ('[space."observer.obs2.k1"]\ntype = "float"\nlow = 10.0\nhigh = 5.0\n', "space.observer.obs2.k1.high: not "
         "above low (got low 10, high 5)"),
        ('[space."observer.obs2.k1"]\ntype = "float"\nlow = 0.0\nhigh = 5.0\nlog = true\n',
         "space.observer.obs2.k1.low: a log range needs low > 0 (got 0)"),
        ('[space."observer.obs2.k1"]\ntype = "int"\nlow = 1.5\nhigh = 5\n', "space.observer.obs2.k1.low: missing or "
         "not a finite integer"),
        ('[space."compensation.sign"]\ntype = "choice"\nchoices = ["measured"]\n', "space.compensation.sign.choices: "
         "expected 2 or more distinct values"),
        ('[space."observer.obs2.k1"]\ntype = "float"\nlow = 1.0\nhigh = 5.0\nstep = 1\n', "space.observer.obs2.k1.step:"
         " unknown key (expected type, low, high, log)"),
        ('[space."observer.obs2.k1"]\ntype = "float"\nlow = 1.0\nhigh = 5.0\n[start]\n"observer.obs2.k1" = 9.0\n',
         "start.observer.obs2.k1: outside the space (got 9.0, expected float in [1, 5])"),
        ('[space."observer.obs2.k1"]\ntype = "float"\nlow = 1.0\nhigh = 5.0\n[start]\n"observer.obs2.k2" = 9.0\n',
         "start.observer.obs2.k2: not a key of the space (expected one of observer.obs2.k1)"),
        ('[space."observer.obs9.k1"]\ntype = "float"\nlow = 1.0\nhigh = 5.0\n', "space: override observer.obs9.k1: "
         "no entry named 'obs9'"),
        ('validation_seeds = 2\n[space."observer.obs2.k1"]\ntype = "float"\nlow = 1.0\nhigh = 5.0\n',
         "validation_seeds: compares the best trial with the start: give a [start] trial"),
        ('[space."observer.obs2.k1"]\ntype = "float"\nlow = 1.0\nhigh = 5.0\n', "metric: missing"),
    ],
)  # fmt: skip
def test_every_space_problem_is_one_line_naming_its_field(tmp_path, space, problem):
    metric = "" if problem == "metric: missing" else 'metric = "rate_rms"\n'
    head = f'name = "t"\nkind = "tune"\nbase = "{FIG5}"\n{metric}'
    (tmp_path / "tune.toml").write_text(head + space)
    with pytest.raises(ScenarioError) as info:
        load_study(tmp_path / "tune.toml")
    assert any(problem in p for p in info.value.problems), info.value.problems


def test_best_toml_makes_the_bases_relative_model_and_hull_paths_absolute(tmp_path):
    """best.toml is written elsewhere than its base: a model named by a bare file name (``model.xml``)
    or a relative path, and the recorded hull's CSV, must still be found from there; a model named
    without a path (``turret_azimuth``, under mjcf/) stays as it is."""
    import shutil
    from types import SimpleNamespace

    from turret_stab.tune import best_scenario_text

    (tmp_path / "sub").mkdir()
    for model in ("model.xml", "sub/model.xml"):
        shutil.copy(SCENARIOS.parent / "mjcf" / "turret_azimuth.xml", tmp_path / model)
    shutil.copy(SCENARIOS / "data" / "hull_recorded.csv", tmp_path / "hull.csv")
    for model in ("model.xml", "sub/model.xml"):
        base = tmp_path / "base.toml"
        base.write_text(
            f'name = "b"\nduration = 1.0\n[sim]\nmodel = "{model}"\n[hull]\nkind = "recorded"\n'
            'path = "hull.csv"\n[[observer]]\nname = "obs1"\nkind = "reduced_order"\ngain = 20.0\n'
        )
        study = SimpleNamespace(base=base, seeds=2, name="t", metric="rate_rms")
        best = {"params": {"observer.obs1.initial": 0.05}, "number": 3, "value": 1e-4}
        doc = tomllib.loads(best_scenario_text(study, best))
        assert doc["sim"]["model"] == str((tmp_path / model).resolve()), model
        assert doc["hull"]["path"] == str((tmp_path / "hull.csv").resolve())
        assert doc["observer"][0]["initial"] == 0.05 and doc["name"].endswith("-tuned")
    shipped = SimpleNamespace(base=FIG5, seeds=1, name="t", metric="rate_rms")
    assert tomllib.loads(best_scenario_text(shipped, best))["sim"].get("model", "turret_azimuth") == "turret_azimuth"


def test_importances_need_two_searched_keys_and_four_complete_trials():
    """PED-ANOVA's importances (normalized) from the fourth complete trial on; None below that or for one
    key."""
    import optuna

    from turret_stab.tune import _importance

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for i in range(4):
        trial = sampler.ask({"a": optuna.distributions.FloatDistribution(0, 1),
                             "b": optuna.distributions.FloatDistribution(0, 1)})  # fmt: skip
        sampler.tell(trial, trial.params["a"] + 0.01 * trial.params["b"] + 0.001 * i)
    importance = _importance(sampler, 2, 4)
    assert set(importance) == {"a", "b"} and sum(importance.values()) == pytest.approx(1.0)  # normalized
    assert _importance(sampler, 2, 3) is None and _importance(sampler, 1, 4) is None


def test_the_sampler_seed_is_0_unless_given(tmp_path):
    """The README: ``sampler_seed`` (default 0)."""
    body = TUNE.format(batch=2, base=FIG5, trials=4, extra="", key="observer.obs1.initial", low=0.0, high=0.1,
                       log="", start=0.0).replace("sampler_seed = 3\n", "")  # fmt: skip
    (tmp_path / "tune.toml").write_text(body)
    assert load_study(tmp_path / "tune.toml").tune.sampler_seed == 0

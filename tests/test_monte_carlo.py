"""Monte Carlo studies: parameters drawn per replicate from their own seeded generators, paired across
variants, and intervals that cover a known mean."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
from conftest import SCENARIOS

from turret_stab.errors import ScenarioError
from turret_stab.study import load_study, run_study
from turret_stab.uncertainty import Uncertain, parse_uncertain

FIG5 = SCENARIOS / "paper_fig5.toml"


def write(tmp_path, body: str, seeds: int = 4, kind: str = "monte_carlo"):
    path = tmp_path / "mc.toml"
    path.write_text(f'name = "mc"\nkind = "{kind}"\nbase = "{FIG5}"\nseeds = {seeds}\n{body}')
    return path


def documented(seed: int, key: str) -> np.random.Generator:
    """The generator the uncertainty module documents: seeded from the replicate's seed and the key."""
    return np.random.default_rng([seed, zlib.crc32(key.encode())])


def test_each_distribution_draws_from_its_documented_generator():
    cases = [
        (Uncertain("a.b", "uniform", 0.8, 1.2), lambda g: g.uniform(0.8, 1.2)),
        (Uncertain("a.b", "normal", 3.0, 0.5), lambda g: g.normal(3.0, 0.5)),
        (Uncertain("a.b", "lognormal", 138.0, 0.3), lambda g: math.exp(math.log(138.0) + 0.3 * g.standard_normal())),
    ]
    for u, by_hand in cases:
        for seed in (1, 2, 77):
            assert u.draw(seed) == pytest.approx(by_hand(documented(seed, "a.b")), rel=1e-12)
    doc = {"friction": {"coulomb": 0.05}}
    rel = Uncertain("friction.coulomb", "uniform", 0.8, 1.2, relative=True)
    assert rel.value(5, doc) == pytest.approx(0.05 * documented(5, "friction.coulomb").uniform(0.8, 1.2), rel=1e-15)
    draws = np.array([Uncertain("k", "lognormal", 138.0, 0.3).draw(s) for s in range(4000)])
    assert np.median(draws) == pytest.approx(138.0, rel=0.03) and np.std(np.log(draws)) == pytest.approx(0.3, rel=0.05)


def test_replicates_are_paired_across_variants_and_keys_do_not_disturb_each_other(tmp_path):
    body = """reference = "a"
[uncertain."friction.coulomb"]
distribution = "uniform"
low = 0.8
high = 1.2
relative = true
{extra}
[[variant]]
name = "a"
overrides = {{}}
[[variant]]
name = "b"
overrides = {{ "friction.coulomb" = 0.1 }}
"""
    extra = '[uncertain."friction.viscous"]\ndistribution = "normal"\nmean = 0.01\nstd = 0.001\n'
    one = load_study(write(tmp_path, body.format(extra="")))
    two = load_study(write(tmp_path, body.format(extra=extra)))
    a, b = one.variants
    for seed in (1, 2, 3, 4):
        factor = documented(seed, "friction.coulomb").uniform(0.8, 1.2)
        assert one.replicate_overrides(a, seed)["friction.coulomb"] == pytest.approx(0.05 * factor, rel=1e-15)
        assert one.replicate_overrides(b, seed)["friction.coulomb"] == pytest.approx(0.1 * factor, rel=1e-15)
        both = two.replicate_overrides(two.variants[0], seed)
        assert both["friction.coulomb"] == one.replicate_overrides(a, seed)["friction.coulomb"]
        assert both["friction.viscous"] == pytest.approx(documented(seed, "friction.viscous").normal(0.01, 0.001))
        assert both["seed"] == seed


def test_a_monte_carlo_interval_covers_the_known_mean_of_a_drawn_noise_level(tmp_path):
    """The gyro noise std drawn uniform in [1, 3] mrad/s per replicate: each run's gyro_noise_rms is its
    drawn std (to the sampling error of ~900 samples, 2.4%), and the 95% interval of their mean over 12
    replicates covers the distribution's mean, 2 mrad/s."""
    body = """[uncertain."sensors.turret_gyro_noise"]
distribution = "uniform"
low = 1e-3
high = 3e-3
"""
    study = load_study(write(tmp_path, body, seeds=12))
    (row,) = run_study(study, duration=0.1)
    assert len(row["runs"]) == 12 and not row["deterministic"]
    for r in row["runs"]:
        drawn = documented(r["seed"], "sensors.turret_gyro_noise").uniform(1e-3, 3e-3)
        assert r["parameters"] == {"sensors.turret_gyro_noise": pytest.approx(drawn, rel=1e-15)}
        assert r["metrics"]["gyro_noise_rms"] == pytest.approx(drawn, rel=0.08)
    s = row["summary"]["gyro_noise_rms"]
    assert s["n"] == 12 and s["ci95_low"] < 2e-3 < s["ci95_high"] and s["interval"] in ("log", "bootstrap")  # positive
    assert s["ci95_high"] - s["ci95_low"] < 1.5e-3  # an interval, not the whole range


@pytest.mark.parametrize(
    "body, problem",
    [
        ('[uncertain."friction.coulomb"]\ndistribution = "beta"\n', "uncertain.friction.coulomb.distribution: "
         "unknown (got 'beta', expected one of uniform, normal, lognormal)"),
        ('[uncertain."friction.coulomb"]\ndistribution = "uniform"\nlow = 1.0\n', "uncertain.friction.coulomb.high: "
         "missing or not a finite number (got None)"),
        ('[uncertain."friction.coulomb"]\ndistribution = "uniform"\nlow = 1.0\nhigh = 1.0\n',
         "uncertain.friction.coulomb.high: not above low (got low 1, high 1)"),
        ('[uncertain."friction.coulomb"]\ndistribution = "normal"\nmean = 1.0\nstd = 0.0\n',
         "uncertain.friction.coulomb.std: out of range (got 0, expected > 0)"),
        ('[uncertain."friction.coulomb"]\ndistribution = "lognormal"\nmedian = -1.0\nsigma = 0.1\n',
         "uncertain.friction.coulomb.median: out of range (got -1, expected > 0)"),
        ('[uncertain."friction.coulomb"]\ndistribution = "normal"\nmean = 1.0\nstd = 0.1\nspread = 2\n',
         "uncertain.friction.coulomb.spread: unknown key (expected distribution, mean, std, relative)"),
        ('[uncertain."friction.coulomb"]\ndistribution = "normal"\nmean = 1.0\nstd = 0.1\nrelative = 1\n',
         "uncertain.friction.coulomb.relative: wrong type (got 1, expected true or false)"),
        ('[uncertain."friction.lugre_sigma0"]\ndistribution = "normal"\nmean = 1.0\nstd = 0.1\nrelative = true\n',
         "uncertain.friction.lugre_sigma0.relative: the variant 'base' sets no number there to scale (got None)"),
        ('[uncertain."friction.coulomb"]\ndistribution = "normal"\nmean = "a"\nstd = 0.1\n',
         "uncertain.friction.coulomb.mean: missing or not a finite number (got 'a')"),
        ('uncertain = 3\n', "uncertain: expected a table of dotted keys"),
        ('[uncertain."friction.kind"]\ndistribution = "normal"\nmean = 1.0\nstd = 0.1\n', "friction.kind"),
    ],
)  # fmt: skip
def test_every_uncertainty_problem_is_one_line_naming_its_field(tmp_path, body, problem):
    with pytest.raises(ScenarioError) as info:
        load_study(write(tmp_path, body))
    assert any(problem in p for p in info.value.problems), info.value.problems


def test_kind_and_replicates_are_checked(tmp_path):
    body = '[uncertain."friction.coulomb"]\ndistribution = "normal"\nmean = 0.05\nstd = 0.01\n'
    for kind, seeds, problem in [
        ("grid", 4, 'uncertain: only a kind = "monte_carlo" study draws parameters'),
        ("monte_carlo", 1, "seeds: a Monte Carlo needs at least 2 replicates (got 1)"),
        ("montecarlo", 4, "kind: unknown (got 'montecarlo', expected one of grid, monte_carlo, sweep, tune)"),
    ]:
        with pytest.raises(ScenarioError) as info:
            load_study(write(tmp_path, body, seeds=seeds, kind=kind))
        assert any(problem in p for p in info.value.problems), info.value.problems
    assert parse_uncertain({}, "u") == ([], [])


def test_each_row_is_compared_with_the_reference_level_of_the_first_factor_at_its_own_other_levels(tmp_path):
    """A 2 x 2 grid, noise-free: the ratio of a row is the reference row's rate_rms (the same level of
    the second factor) over its own, by hand: how many times better than the reference."""
    path = tmp_path / "grid.toml"
    path.write_text(f'name = "g"\nbase = "{FIG5}"\nseeds = 1\nreference = "low"\n'
                    '[factors.friction]\nlow = { "friction.coulomb" = 0.02 }\nhigh = { "friction.coulomb" = 0.08 }\n'
                    '[factors.noise]\noff = { "sensors.turret_gyro_noise" = 0.0 }\n'
                    'feedback = { "sensors.turret_gyro_noise" = 0.0, "compensation.observer" = "" }\n')  # fmt: skip
    rows = {tuple(r["levels"].values()): r for r in run_study(load_study(path), duration=0.3)}
    assert set(rows) == {("low", "off"), ("high", "off"), ("low", "feedback"), ("high", "feedback")}
    for (friction, noise), row in rows.items():
        mine = row["runs"][0]["metrics"]["rate_rms"]
        reference = rows[("low", noise)]["runs"][0]["metrics"]["rate_rms"]
        assert row["vs_reference"]["rate_rms"]["mean"] == pytest.approx(reference / mine, rel=1e-12), (friction, noise)
    assert rows[("high", "feedback")]["vs_reference"]["rate_rms"]["mean"] < 0.7  # more friction: worse


@pytest.mark.parametrize(
    ("name", "kinds"),
    [
        ("paper_monte_carlo_friction", {"Uncertain"}),
        ("obs2_gain_vs_noise", {"SweepAxis"}),
        ("obs2_tune_20dB", {"TuneSettings", "Dimension"}),
    ],
)
def test_a_loaded_study_is_a_value_that_runs_cannot_change(name, kinds):
    """A study is shared by every run it plans (and pickled to workers): it, its variants, its
    uncertain keys, sweep axes and search settings refuse assignment."""
    import dataclasses

    study = load_study(SCENARIOS / "studies" / f"{name}.toml")
    tune = [study.tune, *study.tune.space] if study.tune else []
    values = [study, *study.variants, *study.uncertain, *study.sweep, *tune]
    assert {type(v).__name__ for v in values} >= {"Study", "Variant"} | kinds
    for value in values:
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(value, dataclasses.fields(value)[0].name, "changed")

"""Sweep studies: values expanded as documented, each point exactly the run of its override, charts that
show the rows' numbers, and one-line errors for every sweep key."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SCENARIOS

from turret_stab import load_scenario, run
from turret_stab.errors import ScenarioError
from turret_stab.scenario import apply_overrides
from turret_stab.study import load_study, run_study
from turret_stab.sweep import draw_sweep, draw_sweep_map, parse_sweep

FIG5 = SCENARIOS / "paper_fig5.toml"


def write(tmp_path, body: str, seeds: int = 2):
    path = tmp_path / "sweep.toml"
    path.write_text(f'name = "sw"\nkind = "sweep"\nbase = "{FIG5}"\nseeds = {seeds}\n{body}')
    return path


def test_values_linspace_and_geomspace_expand_as_written_and_cross_first_axis_slowest():
    axes, problems = parse_sweep(
        [{"key": "observer.obs2.k1", "geomspace": [10.0, 1000.0, 3]}, {"key": "sensors.turret_gyro_noise",
                                                                       "linspace": [0.0, 1e-3, 3]}],
        "s",
    )  # fmt: skip
    assert problems == []
    assert axes[0].values == pytest.approx((10.0, 100.0, 1000.0), rel=1e-14) and axes[0].log
    assert axes[1].values == pytest.approx((0.0, 5e-4, 1e-3), abs=1e-18) and not axes[1].log
    exponents, _ = parse_sweep([{"key": "a.b", "logspace": [-3.0, -1.0, 3]}], "s")
    assert exponents[0].values == pytest.approx((1e-3, 1e-2, 1e-1), rel=1e-14) and exponents[0].log
    study_axes, _ = parse_sweep([{"key": "compensation.sign", "values": ["measured", "smooth"]}], "s")
    assert study_axes[0].values == ("measured", "smooth")


def test_each_sweep_point_is_the_run_of_its_override_and_the_chart_draws_the_row_means(tmp_path):
    body = (
        '[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [45.0, 180.0]\n\n[[sweep]]\nkey = "sensors.turret_gyro_noise"\n'
    )
    body += "values = [0.0, 1.62e-3]\n"
    study = load_study(write(tmp_path, body))
    names = [f"k1={k1}-turret_gyro_noise={n}" for k1 in (45, 180) for n in ("0", "0.00162")]
    assert [v.name for v in study.variants] == names
    rows = run_study(study, duration=0.1)
    for row, (k1, noise) in zip(rows, [(45.0, 0.0), (45.0, 1.62e-3), (180.0, 0.0), (180.0, 1.62e-3)], strict=True):
        assert row["deterministic"] == (noise == 0.0) and len(row["runs"]) == (1 if noise == 0.0 else 2)
        for r in row["runs"]:
            direct = run(load_scenario(FIG5, {"observer.obs2.k1": k1, "sensors.turret_gyro_noise": noise,
                                              "seed": r["seed"]}, duration=0.1))  # fmt: skip
            assert r["metrics"] == direct.metrics
    fig = draw_sweep(study.sweep, rows, "rate_rms", "mrad/s", 1e3, "sw")
    lines = [line for line in fig.axes[0].get_lines() if line.get_label().startswith("turret_gyro_noise")]
    assert [line.get_label() for line in lines] == ["turret_gyro_noise = 0", "turret_gyro_noise = 0.00162"]
    for j, line in enumerate(lines):
        np.testing.assert_allclose(line.get_xdata(), [45.0, 180.0])
        np.testing.assert_allclose(line.get_ydata(), [rows[i * 2 + j]["summary"]["rate_rms"]["mean"] * 1e3
                                                      for i in range(2)], rtol=1e-12)  # fmt: skip
    image = draw_sweep_map(study.sweep, rows, "rate_rms", "mrad/s", 1e3, "sw").axes[0].images[0]
    expected = [[rows[i * 2 + j]["summary"]["rate_rms"]["mean"] * 1e3 for i in range(2)] for j in range(2)]
    np.testing.assert_allclose(image.get_array(), expected, rtol=1e-12)


def test_a_dotted_key_reaches_a_named_list_entry_and_says_which_names_exist():
    doc = {"observer": [{"name": "obs1", "gain": 20.0}, {"name": "obs2", "k1": 90.0}]}
    out = apply_overrides(doc, {"observer.obs2.k1": 45.0})
    assert out["observer"][1] == {"name": "obs2", "k1": 45.0} and doc["observer"][1]["k1"] == 90.0
    with pytest.raises(ScenarioError, match=r"no entry named 'obs9' \(got obs1, obs2\)"):
        apply_overrides(doc, {"observer.obs9.k1": 1.0})
    with pytest.raises(ScenarioError, match="observer is a list: name one of its entries"):
        apply_overrides(doc, {"observer.k1": 1.0})


@pytest.mark.parametrize(
    "body, problem",
    [
        ("", "sweep: expected one or two [[sweep]] tables"),
        ('[[sweep]]\nkey = "a.b"\nvalues = [1]\n[[sweep]]\nkey = "c.d"\nvalues = [1]\n[[sweep]]\nkey = "e.f"\n'
         "values = [1]\n", "sweep: expected one or two [[sweep]] tables"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\n',
         "sweep[0]: expected exactly one of values, linspace, geomspace, logspace (got none)"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [1.0]\nlinspace = [1.0, 2.0, 2]\n',
         "sweep[0]: expected exactly one of values, linspace, geomspace, logspace (got values, linspace)"),
        ('[[sweep]]\nkey = "observer..k1"\nvalues = [1.0]\n', "sweep[0].key: missing or not a dotted scenario key"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = []\n', "sweep[0].values: expected a non-empty list"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [1.0, 1.0]\n', "sweep[0].values: values repeat"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\ngeomspace = [0.0, 10.0, 3]\n',
         "sweep[0].geomspace: geometric values need start > 0 and stop > 0 (got 0, 10)"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\ngeomspace = [10.0, 0.0, 3]\n',
         "sweep[0].geomspace: geometric values need start > 0 and stop > 0 (got 10, 0)"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nlinspace = [1.0, 10.0, 1]\n',
         "sweep[0].linspace: count out of range (got 1, expected 2 to 1000)"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nlinspace = [1.0, 10.0, 2.5]\n',
         "sweep[0].linspace: expected [start, stop, count] with finite numbers and an integer count"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nlinspace = [3.0, 3.0, 4]\n',
         "sweep[0].linspace: start equals stop (got 3)"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [1.0]\nstep = 2\n',
         "sweep[0].step: unknown key (expected key, values, linspace, geomspace, logspace)"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [1.0]\n[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [2.0]\n',
         "sweep: the two axes sweep the same key 'observer.obs2.k1'"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [1.0]\n[[sweep]]\nkey = "observer.obs1.k1"\nvalues = [2.0]\n',
         "sweep: the two keys end in the same name 'k1'"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [-1.0]\n', "variant 'k1=-1': "),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [90.0]\nmetric = "rate_rsm"\n', "sweep[0].metric: unknown key"),
        ('metric = "rate_rsm"\n[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [90.0]\n',
         "metric: unknown metric 'rate_rsm'; did you mean 'rate_rms'?"),
        ('[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [90.0]\n[[variant]]\nname = "x"\n',
         "variant: a sweep's variants are its [[sweep]] values"),
    ],
)  # fmt: skip
def test_every_sweep_problem_is_one_line_naming_its_field(tmp_path, body, problem):
    with pytest.raises(ScenarioError) as info:
        load_study(write(tmp_path, body))
    assert any(problem in p for p in info.value.problems), info.value.problems


def test_sweep_tables_belong_to_sweep_studies(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text(f'name = "g"\nbase = "{FIG5}"\n[[sweep]]\nkey = "observer.obs2.k1"\nvalues = [90.0]\n')
    with pytest.raises(ScenarioError, match='sweep: only a kind = "sweep" study has'):
        load_study(path)

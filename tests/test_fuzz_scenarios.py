"""Property tests: the scenario loader accepts or raises ScenarioError, never anything else."""

from __future__ import annotations

import contextlib
import copy
import os
import tomllib

import pytest
from conftest import SCENARIOS
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from turret_stab import ScenarioError, SimulationError, run
from turret_stab.scenario import parse_scenario, scenario_from_text

# Dictionary keys drawn from a short list collide often; Hypothesis counts the redraws as filtering.
_CHECKS = [HealthCheck.too_slow, HealthCheck.filter_too_much]
settings.register_profile("ci", derandomize=True, max_examples=300, deadline=None, suppress_health_check=_CHECKS)
settings.register_profile("dev", max_examples=300, deadline=None, suppress_health_check=_CHECKS)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

SHIPPED = {p.stem: tomllib.loads(p.read_text()) for p in sorted(SCENARIOS.glob("*.toml"))}
KEYS = sorted(
    {"name", "duration", "seed", "metrics_start", "sim", "hull", "friction", "sensors", "controller", "observer",
     "compensation", "timestep", "control_period", "model", "kind", "amplitude", "frequency", "phase", "coulomb",
     "viscous", "stribeck", "stribeck_decay", "turret_gyro_noise", "num", "den", "feedback", "gain", "k1", "k2",
     "initial", "obs1", "obs2", "paper", "state", "reduced_order", "harmonics", "measured"}
)  # fmt: skip

scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([*KEYS, "observer:obs2", "observer:obs1", "observer:", ""]),
    st.text(max_size=8),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
documents = st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6), values, max_size=8)


def _paths(doc, prefix=()):
    """Every key path in a nested dict/list document."""
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield (*prefix, key)
            yield from _paths(value, (*prefix, key))
    elif isinstance(doc, list):
        for i, value in enumerate(doc):
            yield (*prefix, i)
            yield from _paths(value, (*prefix, i))


def _mutate(doc: dict, path: tuple, value, delete: bool) -> dict:
    out = copy.deepcopy(doc)
    node = out
    for key in path[:-1]:
        node = node[key]
    if delete and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out


def _accepts_or_rejects(doc) -> None:
    try:
        s = parse_scenario(doc, "fuzz.toml")
    except ScenarioError as exc:
        assert exc.problems and all(line.startswith("fuzz.toml") for line in exc.problems)
        return
    _check_accepted(doc, s)


def _check_accepted(doc: dict, s) -> None:
    """An accepted document is a valid scenario that carries the document's values."""
    assert s.name == doc["name"] and s.duration == doc["duration"] > 0
    assert 0 <= s.metrics_start == doc.get("metrics_start", 0.0) < s.duration
    assert s.seed == doc.get("seed", 0) >= 0
    sim = doc.get("sim", {})
    assert s.sim.timestep == sim.get("timestep", 1e-4) > 0 and s.sim.period <= s.duration
    for axis in s.axes:
        tables = doc if len(s.axes) == 1 else doc.get(axis.name, {})
        names = [o.name for o in axis.observers]
        assert len(set(names)) == len(names) and names == [o["name"] for o in tables.get("observer", [])]
        assert axis.compensation.observer in ("", *names)
        fb = axis.controller.feedback_observer if axis.controller is not None else None
        assert fb is None or type(axis.observer(fb)).provides_rate
    assert s.duration / s.sim.timestep <= 1e9
    assert s == type(s)(**{f: getattr(s, f) for f in s.__dataclass_fields__})  # it validates again


@given(documents)
def test_random_documents_accept_or_raise_scenario_error(doc):
    _accepts_or_rejects(doc)


@given(st.sampled_from(sorted(SHIPPED)), st.data(), values, st.booleans())
def test_mutated_shipped_scenarios_accept_or_raise_scenario_error(name, data, value, delete):
    doc = SHIPPED[name]
    path = data.draw(st.sampled_from(list(_paths(doc))))
    _accepts_or_rejects(_mutate(doc, path, value, delete))


@settings(max_examples=40)
@given(st.sampled_from(sorted(SHIPPED)), st.data(), values, st.booleans())
def test_mutated_shipped_scenarios_that_load_run_alike_on_both_backends(name, data, value, delete):
    """The accepted mutants of the property above, run for at most 20 control periods on each backend:
    the same trace to the last bit, or the same error."""
    pytest.importorskip("numba")
    doc = _mutate(SHIPPED[name], data.draw(st.sampled_from(list(_paths(SHIPPED[name])))), value, delete)
    try:
        s = parse_scenario(doc, "fuzz.toml")
    except ScenarioError:
        return
    event("accepted")
    short = min(s.duration, 20 * s.sim.period)
    outcomes = []
    for backend in ("python", "compiled"):
        trial = copy.deepcopy(doc)
        trial.update(duration=short, metrics_start=0.0)
        trial.setdefault("sim", {})["backend"] = backend
        try:
            r = run(parse_scenario(trial, "fuzz.toml"))
            outcomes.append(("ok", r.trace, {k: v for k, v in r.metrics.items() if k != "backend"}))
        except SimulationError as exc:
            outcomes.append(("diverged", exc.trace, str(exc)))
        except ScenarioError as exc:  # a mutant valid at its own duration, not at 20 periods
            outcomes.append(("invalid", None, exc.problems))
    (kind_a, trace_a, what_a), (kind_b, trace_b, what_b) = outcomes
    assert kind_a == kind_b and repr(what_a) == repr(what_b)
    if trace_a is not None:
        for (column, a), (_, b) in zip(trace_a.columns(), trace_b.columns(), strict=True):
            assert a.tobytes() == b.tobytes(), column


@given(st.text(max_size=200))
def test_random_text_accepts_or_raises_scenario_error(text):
    with contextlib.suppress(ScenarioError):
        s = scenario_from_text(text, "fuzz.toml")
        _check_accepted(tomllib.loads(text), s)


def test_an_absurd_timestep_found_by_the_fuzzer_is_a_scenario_error():
    """Hypothesis found sim.timestep = 1.49e13: scipy's Tustin warned (LinAlgWarning) instead of the
    loader reporting the problem."""
    doc = copy.deepcopy(SHIPPED["paper_fig3"])
    doc["sim"]["timestep"] = 14900246906106.0
    _accepts_or_rejects(doc)

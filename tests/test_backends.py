"""The compiled backend against the Python backend: the same traces to the last bit, the same errors,
the same checks, and callbacks that are restored and guarded."""

from __future__ import annotations

import ctypes
import json

import mujoco
import numpy as np
import pytest
from conftest import SCENARIOS, scenario
from hypothesis import given, settings
from hypothesis import strategies as st

from turret_stab import ScenarioError, SimulationError, jitcache, load_scenario, run
from turret_stab.loop import ClosedLoop
from turret_stab.model import installed_callbacks

numba = pytest.importorskip("numba")  # the [fast] extra; the README's test command installs it
compiled = jitcache.load()[0]  # turret_stab.compiled, its numba cache checked (imported directly, it is not)

SHIPPED = sorted(SCENARIOS.glob("*.toml"))


def assert_same_trace(a, b) -> None:
    """Every column equal to the last bit (NaN where NaN), and the metrics but their backend."""
    columns_a, columns_b = dict(a.trace.columns()), dict(b.trace.columns())
    assert columns_a.keys() == columns_b.keys()
    for name, column in columns_a.items():
        assert column.tobytes() == columns_b[name].tobytes(), name
    strip = [json.dumps({k: v for k, v in r.metrics.items() if k != "backend"}, indent=2) for r in (a, b)]
    assert strip[0] == strip[1]


def run_both(path, overrides=None, duration=None):
    results = [run(load_scenario(path, {**(overrides or {}), "sim.backend": b}, duration=duration))
               for b in ("python", "compiled")]  # fmt: skip
    assert [r.metrics["backend"] for r in results] == ["python", "compiled"]
    return results


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_scenario_gives_the_same_trace_and_metrics_on_both_backends(path):
    """3 s of each (three blocks; the metrics window scaled with it): the full runs are the same code
    for longer, and cost the suite a minute on the Python backend."""
    python, native = run_both(path, duration=3.0)
    assert_same_trace(python, native)
    assert len(python.trace) == round(3.0 / python.scenario.sim.period)


VARIANTS = {
    "friedland_park_mu": {"observer": [{"name": "fp", "kind": "friedland_park", "gain": 20.0, "mu": 1.5}],
                          "compensation.observer": "fp", "controller.feedback": "measured"},
    "dob_order2": {"observer": [{"name": "dob", "kind": "dob", "bandwidth": 200.0, "order": 2}],
                   "compensation.observer": "dob", "controller.feedback": "measured"},
    "dob_order3": {"observer": [{"name": "dob", "kind": "dob", "bandwidth": 300.0, "order": 3}],
                   "compensation.observer": "dob", "controller.feedback": "measured"},
    "eso": {"observer": [{"name": "eso", "kind": "eso", "bandwidth": 200.0}], "compensation.observer": "eso",
            "controller.feedback": "observer:eso"},
    "lugre": {"friction": {"kind": "lugre"}},
    "frictionloss": {"friction": {"kind": "mujoco_frictionloss"}},
    "sign_smooth": {"compensation.sign": "smooth", "sensors.relative_rate_noise": 1e-3,
                    "sensors.hull_gyro_noise": 1e-3},
    "sign_command": {"compensation.sign": "command", "sensors.relative_rate_noise": 1e-3,
                     "sensors.hull_gyro_noise": 1e-3},
    "controller_order3": {"controller.num": [3e5, 4e7, 1e9], "controller.den": [1.0, 900.0, 2e5, 0.0]},
    "controller_order1": {"controller.num": [20.0, 2000.0], "controller.den": [1.0, 0.0]},
    "torque_limited": {"controller.torque_limit": 0.06},
    "control_period_5_steps": {"sim.control_period": 5e-4, "observer.obs2.k1": 60.0},
    "no_control_ideal_bearing": {"controller.num": [0.0], "controller.den": [1.0], "friction.coulomb": 0.0,
                                 "friction.viscous": 0.0, "friction.stribeck": 0.0, "compensation.observer": ""},
}  # fmt: skip


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_built_in_component_gives_the_same_trace_on_both_backends(name):
    python, native = run_both(SCENARIOS / "paper_fig5.toml", VARIANTS[name], duration=1.0)
    assert_same_trace(python, native)


@pytest.mark.parametrize("lift_off", [True, False])
def test_lift_off_and_bridging_give_the_same_trace_on_both_backends(lift_off):
    """Class G at 15 m/s over a 1 m contact: stations leave the road (or, glued, pull) at many steps, so the
    compiled drive's clamp and count are exercised, and equal Python's to the last bit."""
    o = {"hull.road_class": "G", "hull.speed": 15.0, "vehicle.contact_length": 1.0, "vehicle.lift_off": lift_off,
         "metrics_start": 1.0}  # fmt: skip
    python, native = run_both(SCENARIOS / "two_axis_terrain.toml", o, duration=2.0)
    assert_same_trace(python, native)
    assert native.metrics["hull"]["lift_off_fraction"] > 0.1


def _rk4(loop: ClosedLoop) -> ClosedLoop:
    loop.model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    return loop


def test_rk4_calls_the_compiled_control_four_times_per_step_and_it_samples_once_like_python():
    from turret_stab.trace import TraceKeeper

    traces = []
    for backend in ("python", "compiled"):
        loop = _rk4(ClosedLoop(scenario("paper_fig5", duration=0.2, metrics_start=0.0, sim__backend=backend)))
        keeper = TraceKeeper(loop.n_samples, [o.name for o in loop.observers])
        loop.run(sinks=[keeper.add])
        traces.append(keeper.result())
        assert loop.backend == backend
    for (name, a), (_, b) in zip(traces[0].columns(), traces[1].columns(), strict=True):
        assert a.tobytes() == b.tobytes(), name
    assert np.all(np.isfinite(traces[1].rate))


def test_a_divergence_raises_the_same_error_with_the_same_partial_trace_on_both_backends():
    """A 1000x controller gain diverges; the compiled callbacks cannot raise, so they set a status that
    the loop turns into the Python backend's error after the step, with the samples up to it."""
    errors = []
    for backend in ("python", "compiled"):
        s = scenario(
            "paper_fig3_noisefree",
            duration=2.0,
            metrics_start=0.0,
            controller__num=[1.509e8, 15633240000.0],
            sim__backend=backend,
        )
        with pytest.raises(SimulationError) as exc:
            run(s)
        errors.append(exc.value)
    python, native = errors
    assert str(python) == str(native) and "diverged at t = " in str(native)
    assert python.signal == native.signal and python.time == native.time
    assert len(native.trace) == len(python.trace) > 0
    for (name, a), (_, b) in zip(python.trace.columns(), native.trace.columns(), strict=True):
        assert a.tobytes() == b.tobytes(), name


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("paper_fig3", {"sensors__turret_gyro_noise": 2121326473.0}),  # the first sample's torque: 1e10 N m
     ("paper_fig3_noisefree", {"controller__num": [-89514089484315.0, 15633240000.0]})],
)  # fmt: skip
def test_a_divergence_quotes_no_mujoco_warning_that_only_the_steps_after_it_made(name, overrides):
    """The Python backend's exception ends ``mj_step`` at the divergence; the compiled callbacks cannot stop it,
    and MuJoCo steps the rest of the block. Left with the torque that diverged, those steps made MuJoCo warn, and the
    warning was quoted in the compiled backend's message only (found by the fuzzing below): the same error now."""
    errors = []
    for backend in ("python", "compiled"):
        s = scenario(name, duration=0.05, metrics_start=0.0, sim__backend=backend, **overrides)
        with pytest.raises(SimulationError) as exc:
            run(s)
        errors.append(exc.value)
    python, native = errors
    assert str(python) == str(native) and "diverged at t = " in str(native), (str(python), str(native))
    assert python.signal == native.signal and python.time == native.time


def test_a_mujoco_reset_is_the_same_error_on_both_backends(tmp_path, monkeypatch):
    """A stiff hull spring under RK4 makes MuJoCo warn and reset the state (test_reliability.py)."""
    from turret_stab.trace import TraceKeeper

    monkeypatch.chdir(tmp_path)
    errors = []
    for backend in ("python", "compiled"):
        loop = _rk4(ClosedLoop(scenario("paper_fig3", duration=0.5, metrics_start=0.0, sim__backend=backend)))
        loop.model.jnt_stiffness[mujoco.mj_name2id(loop.model, mujoco.mjtObj.mjOBJ_JOINT, "hull_yaw")] = 1e14
        keeper = TraceKeeper(loop.n_samples, [])
        with pytest.raises(SimulationError, match=r"unstable") as exc:
            loop.run(sinks=[keeper.add])
        errors.append((str(exc.value), exc.value.signal, keeper.result()))
    (message_a, signal_a, trace_a), (message_b, signal_b, trace_b) = errors
    assert (message_a, signal_a) == (message_b, signal_b) and "(MuJoCo: " in message_b
    for (name, a), (_, b) in zip(trace_a.columns(), trace_b.columns(), strict=True):
        assert a.tobytes() == b.tobytes(), name


def test_compiled_callbacks_are_restored_and_the_table_cleared_on_every_exit():
    before = (mujoco.get_mjcb_passive(), mujoco.get_mjcb_control())
    run(scenario("paper_fig5", duration=0.05, metrics_start=0.0, sim__backend="compiled"))
    assert (mujoco.get_mjcb_passive(), mujoco.get_mjcb_control()) == before
    assert compiled.TABLE[compiled.T_DATA] == 0
    with pytest.raises(SimulationError):
        run(
            scenario(
                "paper_fig3_noisefree",
                duration=1.0,
                metrics_start=0.0,
                controller__num=[1.509e8, 15633240000.0],
                sim__backend="compiled",
            )
        )
    assert (mujoco.get_mjcb_passive(), mujoco.get_mjcb_control()) == before
    assert compiled.TABLE[compiled.T_DATA] == 0


def test_compiled_callbacks_called_with_another_mjdata_do_nothing_and_the_run_says_so():
    loop = ClosedLoop(scenario("paper_fig5", duration=0.05, metrics_start=0.0, sim__backend="compiled"))
    native = loop.native
    other = mujoco.MjData(loop.model)
    other.qvel[:] = 0.3
    with installed_callbacks(native.passive, native.control), native.active():
        mujoco.mj_step(loop.model, other, nstep=10)
        assert np.all(other.ctrl == 0.0)  # no hull servo, no motor torque written into the other MjData
        assert np.all(loop.data.ctrl == 0.0) and np.isnan(loop.block.axes["azimuth"].rate).all()
        with pytest.raises(SimulationError, match="called 20 times with another MjData"):
            native.check()


def test_the_compiled_callbacks_read_the_time_of_their_mjdata_where_mujoco_keeps_it():
    loop = ClosedLoop(scenario("paper_fig5", duration=0.01, metrics_start=0.0, sim__backend="compiled"))
    d = mujoco.MjData(loop.model)
    offset = compiled.time_offset(d)
    for t in (0.0, 0.125, 3.0e-4, 1e6):
        d.time = t
        assert ctypes.c_double.from_address(d._address + offset).value == t
    mujoco.mj_step(loop.model, d, nstep=3)
    assert ctypes.c_double.from_address(d._address + offset).value == d.time > 0


def test_the_cfuncs_are_compiled_once_per_process():
    first = compiled.callbacks()
    assert compiled.callbacks() is first
    a = ClosedLoop(scenario("paper_fig5", duration=0.01, metrics_start=0.0, sim__backend="compiled")).native
    b = ClosedLoop(scenario("two_axis_terrain", duration=0.01, metrics_start=0.0, sim__backend="compiled")).native

    def address(f):
        return ctypes.cast(f, ctypes.c_void_p).value

    assert address(a.control) == address(b.control) == first[1].address
    assert address(a.passive) == address(b.passive) == first[0].address


def test_an_index_outside_its_array_is_refused_before_anything_is_installed():
    with pytest.raises(RuntimeError, match=r"compiled backend: hull DOF index 7 outside 0\.\.1"):
        compiled._Arrays.index(7, 2, "hull DOF")
    assert compiled._Arrays.index(1, 2, "hull DOF") == 1
    with pytest.raises(RuntimeError, match="unusable array"):
        compiled._Arrays().address(np.zeros(4)[::2])


def test_python_backend_is_exactly_what_it_says():
    loop = ClosedLoop(scenario("paper_fig5", duration=0.01, metrics_start=0.0, sim__backend="python"))
    assert loop.backend == "python" and loop.native is None and loop.backend_note is None
    loop = ClosedLoop(scenario("paper_fig5", duration=0.01, metrics_start=0.0, sim__backend="auto"))
    assert loop.backend == "compiled" and loop.native is not None


# --- fuzzed scenarios: random valid component settings, both backends ----------------------------

observers = st.lists(
    st.one_of(
        st.builds(lambda k: {"kind": "reduced_order", "gain": k}, st.floats(1.0, 200.0)),
        st.builds(lambda k1, k2: {"kind": "state", "k1": k1, "k2": k2}, st.floats(20.0, 300.0), st.floats(100.0, 1e4)),
        st.builds(lambda k, mu: {"kind": "friedland_park", "gain": k, "mu": mu}, st.floats(1.0, 50.0),
                  st.floats(0.5, 2.0)),
        st.builds(lambda w, n: {"kind": "dob", "bandwidth": w, "order": n}, st.floats(50.0, 400.0),
                  st.integers(1, 3)),
        st.builds(lambda w: {"kind": "eso", "bandwidth": w}, st.floats(50.0, 400.0)),
    ),
    min_size=0,
    max_size=3,
)  # fmt: skip
frictions = st.one_of(
    st.just(None),
    st.builds(lambda c, v, s: {"kind": "paper", "coulomb": c, "viscous": v, "stribeck": s},
              st.floats(0.0, 0.2), st.floats(0.0, 0.05), st.floats(0.0, 0.05)),
    st.just({"kind": "lugre"}),
    st.builds(lambda f: {"kind": "mujoco_frictionloss", "frictionloss": f}, st.floats(0.0, 0.1)),
)  # fmt: skip


@settings(max_examples=24, deadline=None, derandomize=True)
@given(observers, frictions, st.data())
def test_fuzzed_one_axis_scenarios_give_the_same_trace_on_both_backends(obs, friction, data):
    named = [{"name": f"o{i}", **o} for i, o in enumerate(obs)]
    comp = data.draw(st.sampled_from(["", *(o["name"] for o in named)]))
    rate_obs = [o["name"] for o in named if o["kind"] in ("state", "eso")]
    feedback = data.draw(st.sampled_from(["measured", *(f"observer:{n}" for n in rate_obs)]))
    overrides = {
        "observer": named, "friction": friction, "compensation.observer": comp, "controller.feedback": feedback,
        "compensation.sign": data.draw(st.sampled_from(["measured", "smooth", "command"])),
        "sensors.turret_gyro_noise": data.draw(st.sampled_from([0.0, 1.6e-3])),
        "sensors.relative_rate_noise": data.draw(st.sampled_from([0.0, 1e-3])),
        "sensors.hull_gyro_noise": data.draw(st.sampled_from([0.0, 1e-3])),
        "seed": data.draw(st.integers(0, 2**31)),
    }  # fmt: skip
    outcomes = []
    for backend in ("python", "compiled"):
        try:
            r = run(load_scenario(SCENARIOS / "paper_fig5.toml", {**overrides, "sim.backend": backend}, duration=0.1))
            outcomes.append(("ok", r.trace, {k: v for k, v in r.metrics.items() if k != "backend"}))
        except SimulationError as exc:
            outcomes.append(("diverged", exc.trace, str(exc)))
        except ScenarioError as exc:
            outcomes.append(("invalid", None, exc.problems))
    (kind_a, trace_a, what_a), (kind_b, trace_b, what_b) = outcomes
    assert kind_a == kind_b and json.dumps(what_a) == json.dumps(what_b)
    if trace_a is not None:
        for (name, a), (_, b) in zip(trace_a.columns(), trace_b.columns(), strict=True):
            assert a.tobytes() == b.tobytes(), name


def _without_backend(doc):
    """A JSON document with every ``"backend"`` key dropped, and the backends it named."""
    seen = set()

    def strip(x):
        if isinstance(x, dict):
            if "backend" in x:
                seen.add(x["backend"])
            return {k: strip(v) for k, v in x.items() if k != "backend"}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return strip(doc), seen


def test_the_cli_backend_option_changes_the_backend_and_nothing_else(tmp_path):
    from turret_stab.cli import main

    metrics, results = {}, {}
    for backend in ("python", "compiled"):
        out = tmp_path / f"run_{backend}"
        args = ["run", "paper_fig5", "--out", str(out), "--duration", "0.3", "--no-recording", "--no-figures"]
        assert main([*args, "--backend", backend]) == 0
        metrics[backend] = _without_backend(json.loads((out / "metrics.json").read_text()))
        study = tmp_path / f"study_{backend}"
        args = ["compare", "paper_seeds", "--out", str(study), "--duration", "0.2", "--seeds", "2", "--jobs", "1"]
        assert main([*args, "--backend", backend]) == 0
        results[backend] = _without_backend(json.loads((study / "results.json").read_text()))
    assert metrics["python"] == (metrics["compiled"][0], {"python"}) and metrics["compiled"][1] == {"compiled"}
    assert results["python"][0] == results["compiled"][0]
    assert results["python"][1] == {"python"} and results["compiled"][1] == {"compiled"}


@pytest.mark.processes
def test_a_study_on_two_compiled_workers_gives_the_results_of_the_python_backend_here(tmp_path):
    """Each spawned worker builds the compiled callbacks once (its first run) and runs the rest with them."""
    from turret_stab.cli import main

    results = {}
    for backend, jobs in (("python", "1"), ("compiled", "2")):
        out = tmp_path / backend
        args = ["compare", "paper_seeds", "--out", str(out), "--duration", "0.2", "--seeds", "4", "--jobs", jobs]
        assert main([*args, "--backend", backend, "--executor", "local"]) == 0
        results[backend] = _without_backend(json.loads((out / "results.json").read_text()))
    assert results["python"][0] == results["compiled"][0] and results["compiled"][1] == {"compiled"}


def test_without_numba_auto_runs_python_silently_and_compiled_says_what_to_install(monkeypatch):
    import turret_stab.loop as loop_module

    monkeypatch.setattr(loop_module, "_numba_found", [False])
    result = run(scenario("paper_fig5", duration=0.02, metrics_start=0.0))
    assert result.metrics["backend"] == "python" and result.backend_note is None
    with pytest.raises(ScenarioError) as exc:
        run(scenario("paper_fig5", duration=0.02, metrics_start=0.0, sim__backend="compiled"))
    assert exc.value.problems == ['sim.backend: "compiled" needs numba (pip install "turret-stab[fast]")']


@pytest.mark.parametrize("command", [["run", "paper_fig5"], ["reproduce"], ["compare", "paper_seeds"]])
def test_every_running_command_takes_backend_and_refuses_an_unknown_one(command, capsys):
    from turret_stab.cli import build_parser

    parser = build_parser()
    assert parser.parse_args([*command, "--out", "x", "--backend", "python"]).backend == "python"
    assert parser.parse_args([*command, "--out", "x"]).backend is None  # the scenario's own
    with pytest.raises(SystemExit):
        parser.parse_args([*command, "--out", "x", "--backend", "fast"])
    assert "argument --backend: invalid choice: 'fast'" in capsys.readouterr().err

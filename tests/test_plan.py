"""The typed run plan (turret_stab.plan): its records name the run's own MjData arrays and the model's ids, the
modules it untangled import no circle, and a user component the compiled form cannot run never reaches a batch."""

from __future__ import annotations

import ast
from pathlib import Path

import mujoco
import pytest
from conftest import SCENARIOS, scenario

from turret_stab.errors import ScenarioError
from turret_stab.execution import RunSpec
from turret_stab.loop import ClosedLoop
from turret_stab.plan import BOUND, RUN, SAMPLED_COLUMNS, VEHICLE_PRESCRIBED, VEHICLE_TERRAIN

PACKAGE = Path(__file__).resolve().parents[1] / "turret_stab"


def _imports() -> dict[str, set[str]]:
    """Each package module's package imports, at module level and inside functions (lazy ones too)."""
    graph = {}
    for path in PACKAGE.glob("*.py"):
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                found |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("turret_stab."):
                found.add(node.module.split(".")[1])
        graph[path.stem] = found
    return graph


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for other in graph.get(todo.pop(), ()):
            if other not in seen:
                seen.add(other)
                todo.append(other)
    return seen


def test_the_compiled_backend_never_imports_the_loop_nor_tune_the_study():
    """No import circle (ISSUE 26): nothing compiled.py or plan.py imports, however indirectly and however lazily,
    imports the loop; tune.py's imports never reach study.py; the plan needs no numba (the loop imports it)."""
    graph = _imports()
    assert "plan" in graph["loop"] and "plan" in graph["compiled"] and "loop" not in graph["compiled"]
    assert "loop" not in _reachable(graph, "compiled") and "loop" not in _reachable(graph, "plan")
    assert "study" in _reachable(graph, "cli") and "study" not in _reachable(graph, "tune")
    assert "studyio" in graph["tune"] and "studyio" in graph["study"]
    tree = ast.parse((PACKAGE / "plan.py").read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, ast.Import) and any("numba" in a.name for a in n.names)]


@pytest.mark.parametrize("name", ["paper_fig5", "two_axis_terrain", "two_axis_prescribed"])
def test_the_plan_names_the_runs_own_mjdata_arrays_and_the_models_ids(name):
    """Checked against MuJoCo itself, not the builder: every BOUND field is the address of the run's MjData
    array of that name (what the batch rebinds per call), the axes' DOFs and the hull's are those of their
    joints by name, the columns are the block's arrays, the recorded vehicle columns read the joints by name."""
    pytest.importorskip("numba")
    loop = ClosedLoop(scenario(name, duration=0.01, metrics_start=0.0, sim__backend="compiled"))
    m, d, plan = loop.model, loop.data, loop.native.plan
    run = plan.run[0]
    assert plan.run.dtype == RUN and plan.address == plan.run.ctypes.data
    for field in BOUND:
        array = getattr(d, field)
        if array.size:
            assert run[field] == array.ctypes.data, field

    def joint(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

    assert run["hull_dof"] == m.jnt_dofadr[joint("hull_yaw")] and run["hull_qpos"] == m.jnt_qposadr[joint("hull_yaw")]
    assert (run["nv"], run["nq"], run["nu"]) == (m.nv, m.nq, m.nu) and run["n_axes"] == len(loop.axes)
    assert run["inv_timestep"] == 1.0 / loop.scenario.sim.timestep and run["last_sample"] == -1
    for record, axis in zip(plan.axes, loop.axes, strict=True):
        one = len(loop.axes) == 1  # the paper's turret: joint turret_yaw, actuator traverse_motor
        assert record["dof"] == m.jnt_dofadr[joint("turret_yaw" if one else axis.spec.name)]
        motor = "traverse_motor" if one else f"{axis.spec.name}_motor"
        assert record["motor"] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, motor)
        fields = [f for f in plan.axes.dtype.names if f.startswith("col_")]
        assert [record[f] for f in fields] == [getattr(axis.block, c).ctypes.data for c in SAMPLED_COLUMNS]
    if loop.vehicle is None:
        assert plan.vehicle is None and run["vehicle_at"] == 0
        return
    assert run["vehicle"] == (VEHICLE_TERRAIN if loop.vehicle.terrain else VEHICLE_PRESCRIBED)
    vehicle = plan.vehicle[0]
    rows = {name: (source, index) for name, source, index in loop.vehicle.recorded}
    assert rows["hull_yaw_rate"] == ("qvel", m.jnt_dofadr[joint("hull_yaw")])
    assert rows["elevation_joint"] == ("qpos", m.jnt_qposadr[joint("elevation")])
    assert rows["hull_pitch"] == ("qpos", m.jnt_qposadr[joint("hull_pitch")])
    assert vehicle["n_recorded"] == len(rows) == 14


@pytest.mark.processes
def test_a_user_controller_is_refused_by_the_batch_in_one_line_and_auto_runs_it_on_local_workers(tmp_path):
    """A controller whose build gives no DiscreteController has no compiled form, so it is no batch simulation:
    --executor batch is a ScenarioError naming the run and the controller (it was an AttributeError in the
    middle of the batch), auto says why in one line and the runs finish on local workers (Python backend)."""
    pytest.importorskip("numba")
    from turret_stab.batch import BatchExecutor
    from turret_stab.plugins import load_all

    plugin = tmp_path / "plan_pi.py"
    plugin.write_text(
        "from dataclasses import dataclass\nfrom turret_stab import controller\nfrom turret_stab.params import param\n"
        "class PI:\n    def __init__(self, k):\n        self.k = k\n"
        "    def update_limited(self, e, low, high):\n        return min(max(self.k * e, low), high)\n"
        '@controller.register("plan_test_p")\n@dataclass(frozen=True, slots=True, kw_only=True)\n'
        "class PSpec(controller.ControllerBase):\n"
        '    kp: float = param(0.3, unit="N m s/rad", doc="gain", gt=0.0)\n'
        "    def build(self, period, inertia=1.0):\n        return PI(self.kp)\n"
    )
    load_all([str(plugin)], "plugin", indexed=False)
    fig3 = str(SCENARIOS / "paper_fig3.toml")
    specs = [RunSpec(f"p{s}", fig3, {"seed": s, "controller": {"kind": "plan_test_p"}}, 0.02, allow_unstable=True,
                     plugins=(str(plugin),)) for s in (1, 2)]  # fmt: skip
    with pytest.raises(ScenarioError, match=r"--executor batch: run p1 cannot be a batch simulation: the azimuth "
                       r"axis's controller PSpec has no compiled form"):  # fmt: skip
        BatchExecutor(1, "batch").execute(specs, lambda o: None)
    said: list[str] = []
    got = {}
    executor = BatchExecutor(1, "auto", warn=said.append)
    try:
        executor.execute(specs, lambda o: got.__setitem__(o.key, o))
    finally:
        executor.close()
    assert said == ["runs not in a batch (the azimuth axis's controller PSpec has no compiled form): on local "
                    "workers instead"]  # fmt: skip
    assert sorted(got) == ["p1", "p2"]
    assert all(o.status == "ok" and o.metrics["backend"] == "python" for o in got.values()), got

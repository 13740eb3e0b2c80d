"""User components from everywhere: a plugin package installed with pip (its entry point in group
turret_stab.components), ``--plugin FILE`` and a ``plugins`` key, used from ``run``, ``compare --jobs 2`` (spawned
workers) and a dask cluster; the workers' metrics must equal a run of the same component in this process, whose
friction and observer are checked against their equations. Plugins that fail are one line naming them."""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import SCENARIOS

from turret_stab import ScenarioError, load_scenario, plugins, run, with_component
from turret_stab.cli import main
from turret_stab.controller import CONTROLLERS
from turret_stab.disturbance import HULL_PROFILES
from turret_stab.friction import FRICTION_MODELS
from turret_stab.observers import OBSERVERS

ROOT = Path(__file__).resolve().parents[1]
HANG_GUARD = 300.0
"""s: the longest a test waits for a command it started (only a hang takes that long)."""

PACKAGE = '''"""A plugin package: its import registers a friction model and a controller (entry point group
turret_stab.components)."""
from dataclasses import dataclass

from turret_stab import controller
from turret_stab.friction import register, sign
from turret_stab.params import param


@register("ep_coulomb")
@dataclass(frozen=True, slots=True, kw_only=True)
class EntryPointCoulomb:
    coulomb: float = param(0.05, unit="N m", doc="Coulomb level", ge=0.0)

    @property
    def coulomb_level(self) -> float:
        return self.coulomb

    def torque(self, relative_rate: float) -> float:
        return self.coulomb * sign(relative_rate)


class PI:
    """u_k = J (kp e_k + x_k), x_k = x_(k-1) + ki T e_k; x held where u is clamped (anti-windup)."""

    def __init__(self, kp, ki_t, inertia):
        self.kp, self.ki_t, self.inertia, self.x = kp, ki_t, inertia, 0.0

    def update_limited(self, e, low, high):
        x = self.x + self.ki_t * e
        u = self.inertia * (self.kp * e + x)
        if low <= u <= high:
            self.x = x
            return u
        return min(max(u, low), high)


@controller.register("ep_pi")
@dataclass(frozen=True, slots=True, kw_only=True)
class PISpec(controller.ControllerBase):
    kp: float = param(400.0, unit="1/s", doc="proportional gain per unit inertia", gt=0.0)
    ki: float = param(4.0e4, unit="1/s^2", doc="integral gain per unit inertia", ge=0.0)

    def build(self, period, inertia=1.0):
        return PI(self.kp, self.ki * period, inertia)

    def discrete(self, period, inertia=1.0):
        return [inertia * (self.kp + self.ki * period), -inertia * self.kp], [1.0, -1.0]
'''
OBSERVER_FILE = '''"""A plugin file: an observer written from the protocol alone, f_hat = 0.4 u_prev."""
from dataclasses import dataclass
from typing import ClassVar

from turret_stab.observers import register
from turret_stab.params import param


class Fraction:
    def __init__(self, name):
        self.name, self.f_hat, self.v_hat = name, 0.0, float("nan")

    def update(self, u_prev, v_meas, sign):
        self.f_hat = 0.4 * u_prev


@register("file_fraction")
@dataclass(frozen=True, slots=True, kw_only=True)
class FractionSpec:
    provides_rate: ClassVar[bool] = False
    estimates: ClassVar[str] = "disturbance"
    name: str = param(doc="unique observer name")

    def build(self, period, inertia=1.0):
        return Fraction(self.name)
'''
DURATION = 0.05
EP_PI = {"kind": "ep_pi", "kp": 300.0}
"""The installed package's controller, as the tests' scenarios and studies name it."""


def _wheel(folder: Path, name: str, version: str, files: dict[str, str], entry_points: str) -> Path:
    """A pure-Python wheel (the zip pip installs) holding ``files`` and a dist-info with ``entry_points``."""
    info = f"{name}-{version}.dist-info"
    files = {**files, f"{info}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
             f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: tests\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
             f"{info}/entry_points.txt": entry_points}  # fmt: skip

    def record(text: str) -> str:
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        return f"sha256={digest},{len(text.encode())}"

    path = folder / f"{name}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as z:
        for file, text in files.items():
            z.writestr(file, text)
        z.writestr(f"{info}/RECORD", "".join(f"{f},{record(t)}\n" for f, t in files.items()) + f"{info}/RECORD,,\n")
    return path


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The plugin package, built as a wheel and installed with pip into a folder of its own (``pip install
    --target``): on PYTHONPATH, Python finds its entry point through the dist-info pip wrote, as for any
    installed package."""
    folder = tmp_path_factory.mktemp("plugin")
    wheel = _wheel(folder, "ts_heldout_plugin", "0.3", {"ts_heldout/__init__.py": PACKAGE},
                   "[turret_stab.components]\nheldout = ts_heldout\n")  # fmt: skip
    target = folder / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-index", "--no-deps",
                    "--disable-pip-version-check", "--target", str(target), str(wheel)], check=True,
                   timeout=HANG_GUARD)  # fmt: skip
    assert (target / "ts_heldout_plugin-0.3.dist-info" / "entry_points.txt").is_file()
    return target


@pytest.fixture
def isolated():
    """The registries, the plugin bookkeeping and sys.modules as they were before the test."""
    registries = [(r, dict(r)) for r in (FRICTION_MODELS, OBSERVERS, HULL_PROFILES, CONTROLLERS)]
    state = (dict(plugins._entry_points), dict(plugins._files), list(plugins._loaded), list(plugins._specs))
    modules = set(sys.modules)
    try:
        yield
    finally:
        for registry, before in registries:
            registry.clear()
            registry.update(before)
        plugins._entry_points.clear(), plugins._entry_points.update(state[0])
        plugins._files.clear(), plugins._files.update(state[1])
        plugins._loaded[:] = state[2]
        plugins._specs[:] = state[3]
        for name in set(sys.modules) - modules:
            if name.startswith(("ts_heldout", "turret_stab_plugin_", "broken_plugin")):
                del sys.modules[name]


@pytest.fixture
def installed(site, monkeypatch, isolated) -> Path:
    """This process with the plugin package installed (its folder on sys.path and PYTHONPATH)."""
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), os.environ.get("PYTHONPATH", str(ROOT))]))
    return site


def environment(site: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}


def turret_stab(*args: str, cwd: Path, site: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "turret_stab", *args], cwd=cwd, env=environment(site),
                          capture_output=True, text=True, timeout=HANG_GUARD)  # fmt: skip


def metrics_here(overrides: dict, duration: float = DURATION) -> dict:
    """The metrics of paper_fig3 with ``overrides``, run in this process, as JSON has them."""
    result = run(load_scenario(SCENARIOS / "paper_fig3.toml", overrides, duration=duration))
    return json.loads(json.dumps(result.metrics))


def journal(folder: Path) -> dict[str, dict]:
    lines = (folder / "results.jsonl").read_text().splitlines()[1:]
    return {r["key"]: r for r in map(json.loads, lines)}


def test_the_installed_packages_component_is_found_through_its_entry_point_and_runs_as_written(installed, tmp_path):
    """In this process: nothing imports the package, the scenario names its kind, and the lookup of the unknown kind
    loads the entry point. The friction applied is exactly c s(v_r), and the file plugin's observer exactly
    0.4 u_prev."""
    assert "ep_coulomb" not in FRICTION_MODELS and "ts_heldout" not in sys.modules
    (tmp_path / "obs.py").write_text(OBSERVER_FILE)
    s = load_scenario(SCENARIOS / "paper_fig3.toml", {"friction": {"kind": "ep_coulomb", "coulomb": 0.03},
                                                     "plugins": [str(tmp_path / "obs.py")],
                                                     "observer": [{"name": "frac", "kind": "file_fraction"}]},
                      duration=0.3)  # fmt: skip
    assert type(s.friction).__module__ == "ts_heldout"
    assert any(line.startswith("entry point heldout = ts_heldout (ts_heldout_plugin 0.3)") for line in plugins.loaded())
    tr = run(s).trace
    moving = tr.relative_rate != 0.0
    assert moving.mean() > 0.99
    np.testing.assert_array_equal(tr.friction[moving], 0.03 * np.sign(tr.relative_rate[moving]))
    np.testing.assert_array_equal(tr.estimate["frac"], 0.4 * np.concatenate([[0.0], tr.control[:-1]]))


def pi_torques(e: np.ndarray, kp: float, ki_t: float, inertia: float, limit: float = np.inf) -> np.ndarray:
    """The plugin's PI, written out again: u_k = J (kp e_k + x_(k-1) + ki T e_k), clamped to +-limit, the
    integral kept only where u is not clamped."""
    out, x = np.empty(len(e)), 0.0
    for k, ek in enumerate(e):
        u = inertia * (kp * ek + x + ki_t * ek)
        if abs(u) <= limit:
            x += ki_t * ek
        out[k] = min(max(u, -limit), limit)
    return out


@pytest.mark.parametrize("limit", [None, 0.05])
def test_the_installed_packages_controller_gives_its_own_equations_torques(installed, limit):
    """The entry point's controller (kind "ep_pi") drives the turret: its torque is J (kp e + ki T sum e) of the
    measured rate (e = -v_m), computed here from the trace; with a torque limit, clamped with the integral held.
    The stability pre-check analyses it from its ``discrete`` form (an integrator: a pole at z = 1 closed)."""
    from turret_stab.scenario import load_model
    from turret_stab.stability import closed_loop_poles

    table = {"kind": "ep_pi", "kp": 300.0, "ki": 2.0e4, **({"torque_limit": limit} if limit else {})}
    s = load_scenario(SCENARIOS / "paper_fig3.toml", {"controller": table}, duration=0.3)
    assert type(s.controller).__module__ == "ts_heldout" and s.controller.kp == 300.0
    tr = run(s).trace
    inertia = load_model(s).axis("azimuth").inertia
    want = pi_torques(-tr.rate_measured, 300.0, 2.0e4 * s.sim.period, inertia, limit or np.inf)
    np.testing.assert_allclose(tr.control_feedback, want, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(tr.control, tr.control_feedback)  # no compensation
    if limit:
        assert np.abs(tr.control).max() == limit  # it saturated, and never beyond
    else:
        assert np.abs(tr.control).max() > 0.05
    report = closed_loop_poles(s)
    assert report.stable and len(report.poles) > 0


def test_a_user_controller_runs_on_python_under_auto_and_is_refused_by_compiled(installed, tmp_path, capsys):
    """The compiled backend runs the built-in transfer function only: ``auto`` falls back to Python with the
    reason in one line, ``compiled`` is refused (exit 2) with that reason."""
    pytest.importorskip("numba")
    args = ["run", "paper_fig3", "--out", str(tmp_path / "a"), "--no-recording", "--no-figures", "--duration", "0.05",
            "--set", 'controller={kind="ep_pi", kp=300.0}']  # fmt: skip
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "turret-stab: note: Python backend: the azimuth axis's controller PISpec has no compiled form\n" in err
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["backend"] == "python"
    args[3] = str(tmp_path / "c")
    assert main([*args, "--backend", "compiled"]) == 2
    assert capsys.readouterr().err == (
        'turret-stab: error: sim.backend: "compiled" is not possible: the azimuth axis\'s controller PISpec has no '
        'compiled form (use "auto" or "python")\n'
    )
    args[-1] = "controller.kind=ep_pi"  # keeps the file's num and den, which the PI does not have
    assert main(args) == 2
    assert capsys.readouterr().err == (
        "turret-stab: error: --set controller.kind=ep_pi: keeps the file's other controller keys (num, den), unknown "
        "to kind 'ep_pi': replace the whole table instead, --set 'controller={kind=\"ep_pi\"}' (its other keys "
        "inside the braces)\n"
    )


def test_a_controller_class_without_the_interface_is_refused_when_registered(isolated):
    from turret_stab.controller import CONTROLLERS, ControllerBase, register

    @dataclasses.dataclass(frozen=True)
    class Loose:
        gain: float = 1.0

        def build(self, period, inertia=1.0):
            return None

    with pytest.raises(
        TypeError,
        match=r"controller kind 'loose': .*Loose must derive from "
        r"turret_stab.controller.ControllerBase and have build\(period, inertia\)",
    ):
        register("loose")(Loose)

    @dataclasses.dataclass(frozen=True)
    class NoBuild(ControllerBase):
        pass

    with pytest.raises(TypeError, match="NoBuild must derive"):
        register("nobuild")(NoBuild)
    with pytest.raises(ValueError, match=re.escape("already registered by turret_stab.controller.ControllerSpec")):
        register("transfer_function")(type("Twice", (ControllerBase,), {"build": lambda self, p, i=1.0: None}))
    assert "loose" not in CONTROLLERS and "nobuild" not in CONTROLLERS


@pytest.mark.processes
def test_run_finds_the_installed_plugin_with_nothing_to_say_and_a_plugins_key_relative_to_the_file(installed, tmp_path):
    """``turret-stab run`` in a process of its own: the entry point's friction and the scenario's ``plugins`` key
    (a file relative to the scenario); metrics.json equals the run here; scenario.toml re-runs it elsewhere."""
    (tmp_path / "components").mkdir()
    (tmp_path / "components" / "obs.py").write_text(OBSERVER_FILE)
    text = re.sub(r"\[friction\][^\[]*", '[friction]\nkind = "ep_coulomb"\ncoulomb = 0.02\n\n',
                  (SCENARIOS / "paper_fig3.toml").read_text())  # fmt: skip
    text = re.sub(r"\[controller\].*", '[controller]\nkind = "ep_pi"\nkp = 300.0\n', text, flags=re.S)  # the last table
    text = f'plugins = ["components/obs.py"]\n{text}\n[[observer]]\nname = "frac"\nkind = "file_fraction"\n'
    (tmp_path / "mine.toml").write_text(text)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    done = turret_stab("run", "../mine.toml", "--out", "out", "--duration", str(DURATION), "--no-recording",
                       "--no-figures", cwd=cwd, site=installed)  # fmt: skip
    assert done.returncode == 0, done.stderr
    got = json.loads((cwd / "out" / "metrics.json").read_text())
    want = metrics_here({"friction": {"kind": "ep_coulomb", "coulomb": 0.02}, "controller": EP_PI,
                         "plugins": [str(tmp_path / "components" / "obs.py")],
                         "observer": [{"name": "frac", "kind": "file_fraction"}]})  # fmt: skip
    assert got == want and got["backend"] == "python"
    assert got["observers"]["frac"]["estimate_error_rms"] > 0.0
    again = tmp_path / "again"
    again.mkdir()
    done = turret_stab("run", str(cwd / "out" / "scenario.toml"), "--out", "out", "--no-recording", "--no-figures",
                       cwd=again, site=installed)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert (again / "out" / "metrics.json").read_bytes() == (cwd / "out" / "metrics.json").read_bytes()


STUDY = """name = "plugins-study"
base = "{base}"
seeds = 2
{plugins}
[factors.friction]
paper = {{}}
ep = {{ friction = {{ kind = "ep_coulomb", coulomb = 0.02 }}, controller = {{ kind = "ep_pi", kp = 300.0 }} }}

[factors.observer]
none = {{}}
frac = {{ observer = [{{ name = "frac", kind = "file_fraction" }}] }}
"""
VARIANTS = {
    "paper-none": {},
    "paper-frac": {"observer": [{"name": "frac", "kind": "file_fraction"}]},
    "ep-none": {"friction": {"kind": "ep_coulomb", "coulomb": 0.02}, "controller": EP_PI},
    "ep-frac": {"friction": {"kind": "ep_coulomb", "coulomb": 0.02}, "controller": EP_PI,
                "observer": [{"name": "frac", "kind": "file_fraction"}]},
}  # fmt: skip


def check_study(folder: Path, obs: Path) -> None:
    """Every run of the study came back ok with the metrics of the same run here."""
    plugins.load(str(obs), "test")
    records = journal(folder)
    assert len(records) == 8
    for variant, overrides in VARIANTS.items():
        for seed in (1, 2):
            record = records[f"{variant}/seed={seed}"]
            assert record["status"] == "ok", record
            assert record["metrics"] == metrics_here({**overrides, "seed": seed}), (variant, seed)


@pytest.mark.processes
def test_compare_on_spawned_workers_gets_the_entry_point_and_the_studys_plugin_file(installed, tmp_path):
    """``compare --jobs 2``: the workers are spawned interpreters; they find the entry point themselves and get
    the study's ``plugins`` file (relative to the study) in each run's spec."""
    from turret_stab.execution import available_cores

    if available_cores() < 2:
        pytest.skip("--jobs 2 runs in one process on a machine of one core")
    (tmp_path / "obs.py").write_text(OBSERVER_FILE)
    study = tmp_path / "study.toml"
    study.write_text(STUDY.format(base=SCENARIOS / "paper_fig3.toml", plugins='plugins = ["obs.py"]'))
    done = turret_stab("compare", str(study), "--out", "out", "--duration", str(DURATION), "--jobs", "2",
                       "--executor", "local", cwd=tmp_path, site=installed)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "2 worker(s)" in done.stderr
    check_study(tmp_path / "out", tmp_path / "obs.py")
    written = tmp_path / "out" / "study.toml"
    assert f'plugins = ["{tmp_path / "obs.py"}"]' in written.read_text()  # absolute: it runs from anywhere


@pytest.mark.processes
def test_a_dask_cluster_gets_the_entry_point_and_a_plugin_file_given_with_the_option(installed, tmp_path, monkeypatch):
    """Worker processes of a LocalCluster find the installed package's entry point; ``--plugin FILE`` reaches
    them in every run's spec, as an absolute path."""
    from test_cluster import local_cluster

    (tmp_path / "obs.py").write_text(OBSERVER_FILE)
    study = tmp_path / "study.toml"
    study.write_text(STUDY.format(base=SCENARIOS / "paper_fig3.toml", plugins=""))
    monkeypatch.chdir(tmp_path)  # --plugin obs.py is relative to here; the workers get /.../obs.py
    with local_cluster(2) as cluster:
        code = main(["compare", str(study), "--out", str(tmp_path / "out"), "--duration", str(DURATION),
                     "--plugin", "obs.py", "--cluster", cluster.scheduler_address])  # fmt: skip
    assert code == 0
    check_study(tmp_path / "out", tmp_path / "obs.py")


def test_with_component_changes_a_component_in_python_with_an_object_or_a_table(installed, tmp_path):
    """The documented way to change a component: the scenario it gives is the one its TOML table gives;
    ``dataclasses.replace(scenario, friction=...)`` is a TypeError (friction is a view of the first axis)."""
    s = load_scenario(SCENARIOS / "paper_fig3.toml", duration=DURATION)
    table = {"kind": "ep_coulomb", "coulomb": 0.02}
    from_file = load_scenario(SCENARIOS / "paper_fig3.toml", {"friction": table}, duration=DURATION)
    by_table = with_component(s, "friction", table)
    by_object = with_component(s, "friction", FRICTION_MODELS["ep_coulomb"](coulomb=0.02))
    assert by_table.axes == by_object.axes == from_file.axes != s.axes
    assert s.replace_axis(friction=FRICTION_MODELS["ep_coulomb"](coulomb=0.02)).axes == from_file.axes
    assert run(by_object).metrics == run(from_file).metrics
    assert (
        by_table.title
        == 'paper-fig3 (duration=0.05, metrics_start=0.01, friction={ kind = "ep_coulomb", coulomb = 0.02 })'
    )
    with pytest.raises(TypeError):
        dataclasses.replace(s, friction=by_table.friction)
    with pytest.raises(ScenarioError) as exc:
        with_component(s, "friction", {"kind": "ep_coulomb", "coulomb": -1.0})
    assert exc.value.problems == ["with_component: friction.coulomb: out of range (got -1.0, expected >= 0.0 N m)"]
    with pytest.raises(ScenarioError) as exc:  # a built object is validated too
        with_component(s, "friction", FRICTION_MODELS["ep_coulomb"](coulomb=-1.0))
    assert exc.value.problems[0].endswith("friction.coulomb: out of range (got -1.0, expected >= 0.0 N m)")
    two = load_scenario(SCENARIOS / "two_axis_terrain.toml", duration=DURATION)
    changed = with_component(two, "friction", table, axis="elevation")
    assert changed.axis("elevation").friction.coulomb == 0.02 and changed.axis("azimuth") == two.axis("azimuth")
    assert with_component(two, "hull", {"kind": "terrain", "road_class": "D"}).hull.road_class == "D"
    assert with_component(s, "observers", [{"name": "x", "kind": "dob", "bandwidth": 50.0}]).observers[0].kind == "dob"
    for args, words in (((s, "frictoin", table), "unknown table 'frictoin'"),
                        ((two, "friction", table, "turret"), "no axis 'turret' (expected one of azimuth, elevation)"),
                        ((two, "hull", {}, "azimuth"), "hull is the scenario's, not an axis's")):  # fmt: skip
        with pytest.raises(ScenarioError, match=re.escape(words)):
            with_component(*args)


def test_a_plugin_that_fails_is_one_line_naming_it(tmp_path, monkeypatch, capsys, isolated):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "raises.py").write_text("import math\n\nraise RuntimeError('no licence server')\n")
    (tmp_path / "syntax.py").write_text("def f(:\n")
    (tmp_path / "twice.py").write_text(PACKAGE.replace("ep_coulomb", "paper"))
    (tmp_path / "mymod.py").write_text("")
    cases = [
        ("raises.py", "--plugin raises.py: cannot import it (RuntimeError: no licence server at raises.py:3)"),
        ("syntax.py", "--plugin syntax.py: cannot import it (SyntaxError: invalid syntax at "
                      "syntax.py:1)"),
        ("twice.py", "--plugin twice.py: cannot import it (ValueError: friction kind 'paper' is already registered "
                     "by turret_stab.friction.PaperFriction; choose another name at twice.py:10)"),
        ("gone.py", f"--plugin gone.py: cannot import it (FileNotFoundError: no such file: {tmp_path / 'gone.py'})"),
        ("no_such_module", "--plugin no_such_module: cannot import it (ModuleNotFoundError: No module named "
                           "'no_such_module')"),
        ("mymod", "--plugin mymod: cannot import it (ModuleNotFoundError: No module named 'mymod'); for the file here "
                  "give its path: ./mymod.py"),
        ("my-mod", "--plugin my-mod: not a module name (got 'my-mod', expected dotted Python identifiers such as "
                   "my_components, or the path of a .py file)"),
    ]  # fmt: skip
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    for spec, line in cases:
        assert main(["run", "paper_fig3", "--out", "o", "--plugin", spec, "--no-recording"]) == 2
        err = capsys.readouterr().err
        assert err == f"turret-stab: error: {line}\n", spec
    assert not (tmp_path / "o").exists()
    (tmp_path / "s.toml").write_text('plugins = ["raises.py", 3]\n' + (SCENARIOS / "paper_fig3.toml").read_text())
    assert main(["run", "s.toml", "--out", "o"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "turret-stab: error: s.toml: plugins[0]: cannot import 'raises.py' (RuntimeError: no licence "
        "server at raises.py:3)",
        "turret-stab: error: s.toml: plugins[1]: expected a module name or the path of a .py file (got 3)",
    ]


def test_an_installed_entry_point_that_fails_is_named_where_its_kind_is_unknown(tmp_path, monkeypatch, isolated):
    """A broken installed plugin does not stop scenarios that do not need it; one that names an unknown kind
    hears that the plugin failed, and which."""
    info = tmp_path / "broken_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[turret_stab.components]\nbroken = broken_plugin_gone\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert load_scenario(SCENARIOS / "paper_fig3.toml").friction.kind == "paper"
    with pytest.raises(ScenarioError) as exc:
        load_scenario(SCENARIOS / "paper_fig3.toml", {"friction.kind": "mine"})
    assert exc.value.problems == [
        f"{SCENARIOS / 'paper_fig3.toml'}: friction.kind: unknown kind (got 'mine', expected one of paper, lugre, "
        "mujoco_frictionloss); a plugin failed to load: entry point broken = broken_plugin_gone of broken-plugin 1.0: "
        "cannot import it (ModuleNotFoundError: No module named 'broken_plugin_gone')"
    ]


def test_an_unknown_kind_says_a_plugins_kind_needs_the_plugin(capsys, tmp_path):
    assert main(["run", "paper_fig3", "--out", str(tmp_path / "o"), "--set", "friction.kind=ep_coulomb"]) == 2
    assert capsys.readouterr().err == (
        "turret-stab: error: --set friction.kind=ep_coulomb: unknown kind (got 'ep_coulomb', expected one of paper, "
        "lugre, mujoco_frictionloss); a plugin's kind needs the plugin: --plugin MODULE_OR_FILE, plugins = [...] or "
        "an entry point\n"
    )


@pytest.mark.processes
def test_response_on_local_workers_gets_a_plugin_file_and_the_installed_controller(installed, tmp_path):
    """``response --jobs 2 --plugin FILE``: the spawned workers import the parent's plugin file before they read a
    task whose scenario holds its friction model, and the installed package's controller closes the loop of the
    isolation runs (its ``discrete`` form gives the settling time and the prediction). Each worker's points equal
    those measured in one process."""
    from turret_stab.execution import available_cores

    if available_cores() < 2:
        pytest.skip("--jobs 2 runs in one process on a machine of one core")
    (tmp_path / "fric.py").write_text(PACKAGE.split("\n\n\nclass PI:")[0].replace("ep_coulomb", "file_coulomb"))
    common = ["--plugin", "fric.py", "--set", 'friction={kind="file_coulomb", coulomb=0.02}', "--set",
              'controller={kind="ep_pi", kp=300.0}', "--frequencies", "10,20", "--no-figures"]  # fmt: skip
    two = turret_stab("response", "paper_fig3", "--out", "two", "--jobs", "2", *common, cwd=tmp_path, site=installed)
    assert two.returncode == 0, two.stderr
    one = turret_stab("response", "paper_fig3", "--out", "one", *common, cwd=tmp_path, site=installed)
    assert one.returncode == 0, one.stderr
    assert (tmp_path / "two" / "response.json").read_bytes() == (tmp_path / "one" / "response.json").read_bytes()
    record = json.loads((tmp_path / "two" / "provenance.json").read_text())
    assert any(p.startswith("file ") and p.endswith("fric.py") for p in record["plugins"])
    assert f'plugins = ["{tmp_path / "fric.py"}"]' in (tmp_path / "two" / "scenario.toml").read_text()

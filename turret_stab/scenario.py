"""Scenario files (TOML): loading and validation into a :class:`Scenario`.

Every problem in a file is collected and reported as one line
``file: field: what is wrong (got X, expected Y)``; :class:`ScenarioError` carries them all.
The schema is documented in the README; each component's parameters live with the component
(``friction.py``, ``disturbance.py``, ``observers.py``, ...).
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .controller import ControllerSpec
from .disturbance import HULL_PROFILES
from .errors import ModelError, ScenarioError
from .friction import FRICTION_MODELS
from .model import TurretModel
from .observers import OBSERVERS
from .params import Problems, build, param
from .sensors import SensorSpec


@dataclass(frozen=True, slots=True, kw_only=True)
class _Top:
    name: str = param(doc="scenario name")
    description: str = param("", doc="free text")
    duration: float = param(unit="s", doc="simulated time", gt=0.0)
    seed: int = param(0, doc="seed of the run's numpy Generator", ge=0)
    metrics_start: float = param(0.0, unit="s", doc="start of the metrics window", ge=0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class SimSpec:
    """Simulation settings."""

    timestep: float = param(1e-4, unit="s", doc="MuJoCo timestep", gt=0.0)
    control_period: float | None = param(
        None, unit="s", doc="controller/observer sample period, an integer multiple of timestep", gt=0.0
    )
    model: str = param("turret_azimuth", doc="MJCF file name under mjcf/ without .xml, or a path")

    @property
    def steps_per_control(self) -> int:
        """Number of MuJoCo steps per control period."""
        return round((self.control_period or self.timestep) / self.timestep)

    @property
    def period(self) -> float:
        """The control period in s (defaults to the timestep)."""
        return self.control_period or self.timestep


@dataclass(frozen=True, slots=True, kw_only=True)
class CompensationSpec:
    """Feedforward friction compensation, Eq. (19): ``u = u_f + f_hat s(v_r)``, and the sign source.

    ``sign`` chooses s(v_r) for the compensation and every observer: ``"measured"`` the sign of the
    measured relative rate (the paper); ``"smooth"`` ``tanh(v_r / sign_width)``; ``"command"`` the
    sign of the relative rate the stabilizer commands, -v_d from the hull gyro (the usual
    industrial workaround for wrong signs at low relative rate).
    """

    observer: str = param("", doc='name of the observer whose f_hat is compensated; "" for none')
    sign: str = param("measured", doc="source of s(v_r)", choices=("measured", "smooth", "command"))
    sign_width: float = param(1e-3, unit="rad/s", doc='width of tanh(v_r / sign_width) for sign = "smooth"', gt=0.0)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``friction`` and ``hull`` are component parameter objects."""

    name: str
    duration: float
    description: str = ""
    seed: int = 0
    metrics_start: float = 0.0
    sim: SimSpec = field(default_factory=SimSpec)
    hull: Any = None
    friction: Any = None
    sensors: SensorSpec = field(default_factory=SensorSpec)
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    observers: tuple = ()
    compensation: CompensationSpec = field(default_factory=CompensationSpec)
    source: str = ""
    text: str = ""

    def observer(self, name: str) -> Any:
        """The observer spec called ``name``."""
        for spec in self.observers:
            if spec.name == name:
                return spec
        raise KeyError(name)


_SECTIONS = ("sim", "hull", "friction", "sensors", "controller", "observer", "compensation")


def _kind_table(table: Any, where: str, registry: dict, default: str | None, problems: Problems) -> Any:
    """Build a component chosen by ``kind`` from ``registry``."""
    if not isinstance(table, dict):
        problems.add(where, f"must be a table (got {type(table).__name__}, expected a table)")
        return None
    kind = table.get("kind", default)
    if kind is None:
        problems.add(f"{where}.kind", f"missing required field (expected one of {', '.join(registry)})")
        return None
    if not isinstance(kind, str) or kind not in registry:
        problems.add(f"{where}.kind", f"unknown kind (got {kind!r}, expected one of {', '.join(registry)})")
        return None
    spec = build(registry[kind], table, where, problems, skip=("kind",))
    if spec is not None and hasattr(spec, "check"):
        spec.check(where, problems)
    return spec


def _resolve_model(sim: SimSpec, source: str, where: str, problems: Problems) -> tuple[SimSpec, TurretModel | None]:
    """Check that the MJCF model compiles and has what the loop needs; resolve a relative path."""
    model = sim.model
    if (model.endswith(".xml") or "/" in model) and not Path(model).is_absolute() and Path(source).parent.is_dir():
        model = str(Path(source).parent / model)
    turret = None
    try:
        turret = TurretModel.load(model, sim.timestep)
    except ModelError as exc:
        problems.add(where, str(exc))
    return dataclasses.replace(sim, model=model), turret


def _check_friction_timestep(friction: Any, sim: SimSpec, turret: TurretModel, where: str, problems: Problems) -> None:
    """A friction model with ``max_timestep(inertia)`` (explicit force coupling) bounds the timestep."""
    if not hasattr(friction, "max_timestep"):
        return
    inertia = turret.turret_inertia()
    limit = friction.max_timestep(inertia)
    if not sim.timestep < limit:
        problems.add(
            where,
            f"too long for {friction.kind} friction (got {sim.timestep:g} s, expected < {limit:.4g} s, the "
            f"stability bound of its explicit force coupling on the {inertia:g} kg m^2 turret)",
        )


def parse_scenario(doc: dict, source: str = "<scenario>", text: str = "") -> Scenario:
    """Validate a parsed TOML document; raises :class:`ScenarioError` listing every problem."""
    problems = Problems()
    pre = source
    top_table = {k: v for k, v in doc.items() if k not in _SECTIONS}
    top = build(_Top, top_table, "", problems, also_known=_SECTIONS)
    problems.messages = [f"{pre}: {m}" for m in problems.messages]

    def at(name: str) -> str:
        return f"{pre}: {name}"

    sim = build(SimSpec, doc.get("sim", {}), at("sim"), problems)
    hull = None
    if "hull" not in doc:
        problems.add(at("hull"), "missing required table (expected [hull] with amplitude and frequency)")
    else:
        hull = _kind_table(doc["hull"], at("hull"), HULL_PROFILES, "harmonics", problems)
    friction = _kind_table(doc.get("friction", {}), at("friction"), FRICTION_MODELS, "paper", problems)
    sensors = build(SensorSpec, doc.get("sensors", {}), at("sensors"), problems)
    controller = build(ControllerSpec, doc.get("controller", {}), at("controller"), problems)
    if controller is not None:
        controller.check(at("controller"), problems)
    compensation = build(CompensationSpec, doc.get("compensation", {}), at("compensation"), problems)

    observers = []
    raw_observers = doc.get("observer", [])
    declared_tables = raw_observers if isinstance(raw_observers, list) else [raw_observers]
    if not isinstance(raw_observers, list):
        got = "a table" if isinstance(raw_observers, dict) else type(raw_observers).__name__
        problems.add(at("observer"), f"must be an array of tables (got {got}, expected [[observer]])")
        raw_observers = []
    for i, table in enumerate(raw_observers):
        spec = _kind_table(table, at(f"observer[{i}]"), OBSERVERS, None, problems)
        if spec is not None:
            observers.append(spec)

    names = [o.name for o in observers]
    # Names of invalid observer tables too, so that one bad table does not cascade into more errors.
    declared = list(
        dict.fromkeys(t["name"] for t in declared_tables if isinstance(t, dict) and isinstance(t.get("name"), str))
    )
    for name in sorted({n for n in names if names.count(n) > 1}):
        problems.add(at("observer.name"), f"duplicate observer name (got {name!r} twice, expected unique names)")

    if top is not None and top.metrics_start >= top.duration:
        problems.add(
            at("metrics_start"),
            f"must be before the end of the run (got {top.metrics_start}, expected < duration = {top.duration})",
        )
    if sim is not None:
        if sim.control_period is not None:
            ratio = sim.control_period / sim.timestep
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
                problems.add(
                    at("sim.control_period"),
                    f"not an integer multiple of the timestep (got {sim.control_period}, "
                    f"expected k * {sim.timestep} for an integer k >= 1)",
                )
        if top is not None and sim.period > top.duration:
            problems.add(
                at("sim.timestep"),
                f"longer than the run (got {sim.period}, expected <= duration = {top.duration})",
            )
    if sim is not None:
        sim, turret = _resolve_model(sim, source, at("sim.model"), problems)
        if turret is not None and friction is not None:
            _check_friction_timestep(friction, sim, turret, at("sim.timestep"), problems)
    known = ", ".join(declared) or "none defined"
    if compensation is not None and compensation.observer and compensation.observer not in declared:
        problems.add(
            at("compensation.observer"), f"unknown observer (got {compensation.observer!r}, expected one of: {known})"
        )
    if controller is not None and controller.feedback_observer is not None:
        fb = controller.feedback_observer
        if fb not in declared:
            problems.add(
                at("controller.feedback"),
                f"unknown observer (got {fb!r}, expected one of: {known})",
            )
        elif fb in names and not type(observers[names.index(fb)]).provides_rate:
            problems.add(
                at("controller.feedback"),
                f"observer {fb!r} has no rate estimate v_hat (expected an observer of kind "
                f"{', '.join(k for k, c in OBSERVERS.items() if c.provides_rate)})",
            )

    if problems:
        raise ScenarioError(problems.messages)
    return Scenario(
        name=top.name,
        description=top.description,
        duration=top.duration,
        seed=top.seed,
        metrics_start=top.metrics_start,
        sim=sim,
        hull=hull,
        friction=friction,
        sensors=sensors,
        controller=controller,
        observers=tuple(observers),
        compensation=compensation,
        source=source,
        text=text,
    )


def apply_overrides(doc: dict, overrides: dict[str, Any]) -> dict:
    """A copy of TOML document ``doc`` with dotted keys set (``{"sensors.turret_gyro_noise": 0.0}``).

    A value of ``None`` removes the key; ``"observer"`` replaces the whole observer list.
    """
    out = copy.deepcopy(doc)
    for dotted, value in overrides.items():
        *tables, key = dotted.split(".")
        node = out
        for name in tables:
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise ScenarioError([f"override {dotted}: {name} is not a table"])
        if value is None:
            node.pop(key, None)
        else:
            node[key] = copy.deepcopy(value)
    return out


def scenario_from_text(text: str, source: str = "<scenario>", overrides: dict[str, Any] | None = None) -> Scenario:
    """Parse and validate scenario TOML ``text``; ``source`` names it in messages."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([f"{source}: not valid TOML ({exc})"]) from None
    if overrides:
        doc = apply_overrides(doc, overrides)
        text += "".join(f"\n# override: {k} = {v!r}" for k, v in overrides.items())
    return parse_scenario(doc, source, text)


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None, duration: float | None = None) -> Scenario:
    """Read and validate a scenario TOML file, with optional dotted-key ``overrides``.

    ``duration`` (s) shortens the run, scaling ``metrics_start`` in proportion. Raises
    :class:`ScenarioError` listing every problem.
    """
    if duration is not None:
        full = load_scenario(path, overrides)
        start = full.metrics_start * duration / full.duration
        return load_scenario(path, {**(overrides or {}), "duration": duration, "metrics_start": start})
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ScenarioError([f"{path}: cannot read scenario ({reason})"]) from None
    return scenario_from_text(text, str(path), overrides)

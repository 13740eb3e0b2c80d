"""Scenario files (TOML): loading and validation into a :class:`Scenario`.

Every problem in a file is collected and reported as one line
``file: field: what is wrong (got X, expected Y)``; :class:`ScenarioError` carries them all.
The schema is documented in the README; each component's parameters live with the component
(``friction.py``, ``disturbance.py``, ``observers.py``, ...).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import re
import tomllib
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .controller import ControllerSpec, tustin
from .disturbance import HULL_PROFILES
from .drive import DriveSpec
from .errors import ModelError, ScenarioError, short_repr
from .excitation import ExcitationSpec
from .friction import FRICTION_MODELS, PaperFriction
from .inputs import MAX_TOML_BYTES, read_text_file, toml_error
from .model import TurretModel, resolve_mjcf
from .observers import OBSERVERS
from .params import Problems, build, check, param
from .sensors import SensorSpec
from .shipped import other_kind, resolve

MAX_STEPS = 1_000_000_000
"""MuJoCo steps a run may take (duration / timestep): 1e5 s at 1e-4 s, about 1.5 h of wall time."""
MAX_FILE_BYTES = MAX_TOML_BYTES
"""Bytes a scenario or study file may have (1 MiB)."""
MAX_NESTING = 32
"""Depth of nested tables and arrays a scenario or study document may have."""
MAX_OBSERVERS = 64
MAX_NAME_CHARS = 200
OBSERVER_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")
"""Observer names: they become recording entity paths and CSV column names."""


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
    backend: str = param(
        "auto",
        doc='"python", "compiled" (numba, the [fast] extra) or "auto": compiled when numba is installed and '
        "every component has a compiled form, else Python",
        choices=("auto", "python", "compiled"),
    )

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
class AxisSpec:
    """One stabilized axis: the bearing's friction, the sensors' noise, the controller, the observers
    and the compensation (exactly the paper's loop, one per axis).

    ``friction`` defaults to Eq. (22), as in a file without ``[friction]``; ``friction = None`` is an
    ideal bearing. ``controller = None`` is a passive axis: no motor torque. ``prefix`` is where the
    axis's tables are in the file ("" for the one-axis schema's top level, "azimuth." for a two-axis
    scenario's [azimuth] table), for messages.
    """

    name: str = "azimuth"
    friction: Any = field(default_factory=PaperFriction)  # Eq. (22), as a file without [friction]
    sensors: SensorSpec = field(default_factory=SensorSpec)
    controller: ControllerSpec | None = field(default_factory=ControllerSpec)
    observers: tuple = ()
    compensation: CompensationSpec = field(default_factory=CompensationSpec)
    prefix: str = ""
    drive: DriveSpec | None = None
    """The compliant drive train (``[axis.drive]``, :mod:`turret_stab.drive`); None: rigid, an ideal torque source."""
    reference: str | None = None
    """Where the axis's rate gyro sits (the two-axis azimuth's ``[azimuth] reference``): ``"gun"``, the
    gun-mounted gyro about the gun's own z (the bore's traverse rate) with the secant ``1 / cos(el)`` on the
    motor torque, or ``"turret"``, the turret's gyro about the azimuth axis; None: the model's default
    (:data:`REFERENCE_DEFAULT`)."""
    excitation: ExcitationSpec | None = None
    """A known torque added at the motor (``[axis.excitation]``, :mod:`turret_stab.excitation`); None: none."""

    def __post_init__(self) -> None:
        if isinstance(self.observers, list):
            object.__setattr__(self, "observers", tuple(self.observers))

    def resolved_reference(self, layout: str) -> str:
        """``reference``, or the default of an axis of that name in a model of ``layout`` ("one_axis",
        "two_axis")."""
        return self.reference or REFERENCE_DEFAULT.get((layout, self.name), "turret")

    @property
    def passive(self) -> bool:
        """No motor torque on this axis."""
        return self.controller is None

    def observer(self, name: str) -> Any:
        """The observer spec called ``name``."""
        for spec in self.observers:
            if spec.name == name:
                return spec
        raise KeyError(name)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: the run's settings, the hull motion, and one :class:`AxisSpec` per axis.

    ``friction``, ``sensors``, ``controller``, ``observers``, ``compensation`` and :meth:`observer`
    are the first axis's (the paper's turret); :meth:`replace_axis` changes one axis.
    """

    name: str
    duration: float
    description: str = ""
    seed: int = 0
    metrics_start: float = 0.0
    sim: SimSpec = field(default_factory=SimSpec)
    hull: Any = None
    axes: tuple = (AxisSpec(),)
    gun: Any = None
    vehicle: Any = None
    source: str = ""
    text: str = ""

    def __post_init__(self) -> None:
        """Validate every field (types, ranges, cross-field rules) however the scenario was made:
        parsed from TOML, constructed in Python, or changed with ``dataclasses.replace``."""
        problems = Problems()
        where = self.source or "<scenario>"
        if isinstance(self.axes, list):
            object.__setattr__(self, "axes", tuple(self.axes))
        top = _Top(
            name=self.name, description=self.description, duration=self.duration, seed=self.seed,
            metrics_start=self.metrics_start,
        )  # fmt: skip
        check(top, "", problems)
        check(self.sim, "sim", problems)
        if self.hull is None:
            problems.add("hull", "missing (expected a hull component)")
        else:
            check(self.hull, "hull", problems)
        for part in ("gun", "vehicle"):
            if getattr(self, part) is not None:
                check(getattr(self, part), part, problems)
        if not self.axes:
            problems.add("axes", "missing (expected at least one axis)")
        for axis in self.axes:
            _check_axis_fields(axis, problems)
        if not problems:
            declared = {a.name: [o.name for o in a.observers] for a in self.axes}
            _cross_check(top, self.sim, self.hull, self.axes, declared, problems, gun=self.gun, vehicle=self.vehicle)
        if problems:
            raise ScenarioError([f"{where}: {m}" for m in problems.messages])

    def axis(self, name: str) -> AxisSpec:
        """The axis called ``name``."""
        for axis in self.axes:
            if axis.name == name:
                return axis
        raise KeyError(name)

    def replace_axis(self, name: str | None = None, **changes: Any) -> Scenario:
        """A copy with axis ``name`` (default: the first) changed, validated like any scenario."""
        name = name or self.axes[0].name
        axes = tuple(dataclasses.replace(a, **changes) if a.name == name else a for a in self.axes)
        return dataclasses.replace(self, axes=axes)

    @property
    def friction(self) -> Any:
        return self.axes[0].friction

    @property
    def sensors(self) -> SensorSpec:
        return self.axes[0].sensors

    @property
    def controller(self) -> ControllerSpec | None:
        return self.axes[0].controller

    @property
    def observers(self) -> tuple:
        return self.axes[0].observers

    @property
    def compensation(self) -> CompensationSpec:
        return self.axes[0].compensation

    def observer(self, name: str) -> Any:
        """The first axis's observer spec called ``name``."""
        return self.axes[0].observer(name)


def _check_axis_fields(axis: AxisSpec, problems: Problems) -> None:
    pre = axis.prefix
    if axis.reference is not None and axis.reference not in REFERENCES:
        problems.add(f"{pre}reference", f"unknown (got {short_repr(axis.reference)}, expected one of "
                     f"{', '.join(repr(r) for r in REFERENCES)})")  # fmt: skip
    check(axis.sensors, f"{pre}sensors", problems)
    check(axis.compensation, f"{pre}compensation", problems)
    if axis.drive is not None:
        check(axis.drive, f"{pre}drive", problems)
    if axis.excitation is not None:
        check(axis.excitation, f"{pre}excitation", problems)
    if axis.controller is not None:
        check(axis.controller, f"{pre}controller", problems)
    if axis.friction is not None:
        check(axis.friction, f"{pre}friction", problems)
    for i, spec in enumerate(axis.observers):
        check(spec, f"{pre}observer[{i}]", problems)


AXIS_TABLES = ("friction", "sensors", "controller", "observer", "compensation", "drive", "excitation")
REFERENCES = ("gun", "turret")
"""Where a two-axis azimuth loop's rate gyro sits (``[azimuth] reference``)."""
REFERENCE_DEFAULT = {("two_axis", "azimuth"): "gun"}
"""The reference of an axis whose scenario names none, by (layout, axis); any other axis: "turret"."""
_SECTIONS = ("sim", "hull", *AXIS_TABLES, "azimuth", "elevation", "gun", "vehicle")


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
        near = difflib.get_close_matches(kind, list(registry), n=1, cutoff=0.5) if isinstance(kind, str) else []
        hint = f"; did you mean {near[0]!r}?" if near else ""
        problems.add(
            f"{where}.kind", f"unknown kind (got {short_repr(kind)}, expected one of {', '.join(registry)}){hint}"
        )
        return None
    spec = build(registry[kind], table, where, problems, skip=("kind",), also_known=("kind",))
    if spec is not None and hasattr(spec, "check"):
        spec.check(where, problems)
    return spec


def _relative_model(model: str, source: str) -> str:
    """An MJCF path relative to the scenario file ``source``, made relative to the working directory."""
    if (model.endswith(".xml") or "/" in model) and not Path(model).is_absolute() and Path(source).parent.is_dir():
        return str(Path(source).parent / model)
    return model


def _resolve_model_path(sim: SimSpec, source: str) -> SimSpec:
    """``sim`` with its MJCF path relative to the scenario file made relative to the working directory."""
    return dataclasses.replace(sim, model=_relative_model(sim.model, source))


def scenario_inputs(scenario: Scenario) -> list[tuple[str, Path]]:
    """(role, path) of every file a run of ``scenario`` reads: its file ("scenario"), the MJCF ("MJCF") and a
    recorded hull's CSV ("hull CSV"). An output folder must hold none of them (:mod:`turret_stab.outputs`)."""
    files = [] if not scenario.source or scenario.source.startswith("<") else [("scenario", Path(scenario.source))]
    files.append(("MJCF", resolve_mjcf(scenario.sim.model)))
    if hasattr(scenario.hull, "file"):
        files.append(("hull CSV", scenario.hull.file()))
    return files


def document_inputs(doc: dict, source: str) -> list[tuple[str, Path]]:
    """(role, path) of the MJCF and hull CSV a scenario document names, resolved as :func:`parse_scenario`
    resolves them, whether or not the document is valid (for paths a study's runs may take, e.g. a tuning's
    choices)."""
    from .disturbance import Recorded

    files = []
    sim = doc.get("sim", {})
    model = sim.get("model", SimSpec().model) if isinstance(sim, dict) else None
    if isinstance(model, str) and model:
        files.append(("MJCF", resolve_mjcf(_relative_model(model, source))))
    hull = doc.get("hull")
    if isinstance(hull, dict) and hull.get("kind") == "recorded" and isinstance(hull.get("path"), str):
        base = hull.get("base", str(Path(source).parent))
        files.append(("hull CSV", Recorded(path=hull["path"], base=base if isinstance(base, str) else "").file()))
    return files


def load_model(scenario: Scenario, userdata: int = 0) -> TurretModel:
    """The scenario's compiled model: its MJCF with the vehicle's suspension, the gun's unbalance and the
    axes' compliant drives (``userdata``: more ``mjData.userdata`` values, :meth:`TurretModel.load`)."""
    return _load_model(scenario.sim, scenario.hull, scenario.vehicle, scenario.gun, _drives(scenario.axes), userdata)


def _drives(axes: Any) -> dict[str, DriveSpec]:
    """The compliant drives of ``axes`` by axis name."""
    return {a.name: a.drive for a in axes if a is not None and a.drive is not None}


_MEMO: list[dict[str, TurretModel]] = []
"""The models compiled inside :func:`model_memo` (innermost last), by what they were compiled from."""
MEMO_SIZE = 64


@contextmanager
def model_memo() -> Iterator[None]:
    """Inside the block, a model compiled for validation or a pre-check from the same inputs (MJCF, timestep,
    vehicle, gun, drives) is compiled once and shared (the batch executor parses many runs of one model). Only
    for readers: a run that writes into its model (MuJoCo's own friction does) gets its own."""
    _MEMO.append({})
    try:
        yield
    finally:
        _MEMO.pop()


def _load_model(sim: SimSpec, hull: Any, vehicle: Any, gun: Any, drives: dict[str, DriveSpec] | None = None,
                userdata: int = 0) -> TurretModel:  # fmt: skip
    from .vehicle import model_edit

    key = None
    if _MEMO:
        suspended = getattr(hull, "kind", "") == "terrain"
        key = repr((str(sim.model), sim.timestep, suspended, vehicle, gun, sorted((drives or {}).items()), userdata))
        if key in _MEMO[-1]:
            return _MEMO[-1][key]
    edit, initial = model_edit(hull, vehicle, gun, drives or {})
    tm = TurretModel.load(sim.model, sim.timestep, edit=edit, initial=initial, userdata=userdata)
    if key is not None:
        if len(_MEMO[-1]) >= MEMO_SIZE:
            _MEMO[-1].clear()
        _MEMO[-1][key] = tm
    return tm


def _check_friction_timestep(friction: Any, sim: SimSpec, inertia: float, where: str, problems: Problems) -> None:
    """A friction model with ``max_timestep(inertia)`` (explicit force coupling) bounds the timestep."""
    if not hasattr(friction, "max_timestep"):
        return
    limit = friction.max_timestep(inertia)
    if not sim.timestep < limit:
        problems.add(
            where,
            f"too long for {friction.kind} friction (got {sim.timestep:g} s, expected < {limit:.4g} s, the "
            f"stability bound of its explicit force coupling on the {inertia:g} kg m^2 axis)",
        )


def _check_axis(axis: AxisSpec, declared: list[str], sim: SimSpec | None, model: TurretModel | None,
                problems: Problems) -> None:  # fmt: skip
    """An axis's own rules: observer names, references between its tables, its friction's step bound,
    its controller's sampling and where its gyro may sit. ``declared``: the observer names its file declares."""
    pre = axis.prefix
    if model is not None and axis.reference is not None:
        allowed = ("gun", "turret") if (model.layout.name, axis.name) == ("two_axis", "azimuth") else ()
        if axis.reference not in allowed:
            where = "only the two-axis azimuth loop chooses its gyro (the elevation gyro is on the gun)"
            if model.layout.name == "one_axis":
                where = "the one-axis turret has no gun: its gyro is the turret's"
            if axis.reference in REFERENCES:
                problems.add(f"{pre}reference", f"not for this axis (got {axis.reference!r}: {where})")
    observers = list(axis.observers)
    if len(observers) > MAX_OBSERVERS:
        problems.add(f"{pre}observer", f"too many observers (got {len(observers)}, expected at most {MAX_OBSERVERS})")
    for i, spec in enumerate(observers):
        if not OBSERVER_NAME.fullmatch(spec.name):
            problems.add(
                f"{pre}observer[{i}].name",
                f"not a usable name (got {short_repr(spec.name)}, expected 1-64 letters, digits, '_', '.' or '-', "
                "not starting with '.' or '-')",
            )
    names = [o.name for o in observers]
    for name in sorted({n for n in names if names.count(n) > 1}):
        problems.add(f"{pre}observer.name", f"duplicate observer name (got {name!r} twice, expected unique names)")
    inertia = None
    if model is not None:
        try:
            inertia = model.axis(axis.name).inertia
        except KeyError:
            inertia = None
    if inertia is not None and axis.friction is not None and sim is not None:
        _check_friction_timestep(axis.friction, sim, inertia, "sim.timestep", problems)
    if model is not None and axis.drive is not None and sim is not None:
        am = model.axis(axis.name) if axis.name in [a.name for a in model.axes] else None
        if am is not None and am.compliant:
            axis.drive.check_timestep(sim.timestep, am.load_inertia, f"{pre}drive", problems)
    controller, compensation = axis.controller, axis.compensation
    proper = controller is not None and len(controller.num) <= len(controller.den) and controller.den[0] != 0.0
    if sim is not None and proper:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy's LinAlgWarning for absurd periods: judged by the result
            try:
                b, a = tustin(controller.num, controller.den, sim.period)
                gain = inertia if controller.per_unit_inertia and inertia is not None else 1.0
                b = b * gain  # the coefficients the loop runs
            except (ValueError, OverflowError, ZeroDivisionError, np.linalg.LinAlgError):  # scipy's own overflow
                b = a = np.array([math.inf])
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(a))):
            problems.add(
                f"{pre}controller.num",
                f"C(s) cannot be sampled at T = {sim.period:g} s (its Tustin coefficients overflow; got num = "
                f"{short_repr(list(controller.num))}, den = {short_repr(list(controller.den))})",
            )
    known = ", ".join(declared) or "none defined"
    if compensation.observer and compensation.observer not in declared:
        problems.add(
            f"{pre}compensation.observer",
            f"unknown observer (got {compensation.observer!r}, expected one of: {known})",
        )
    if compensation.observer and controller is None:
        problems.add(f"{pre}compensation.observer", "a passive axis (no [controller]) applies no compensation")
    if axis.excitation is not None:
        if controller is None:
            problems.add(f"{pre}excitation", "a passive axis (no [controller]) has no motor to excite")
        if sim is not None:
            axis.excitation.check_sampling(sim.period, f"{pre}excitation", problems)
    if controller is not None and controller.feedback_observer is not None:
        fb = controller.feedback_observer
        if fb not in declared:
            problems.add(f"{pre}controller.feedback", f"unknown observer (got {fb!r}, expected one of: {known})")
        elif fb in names and not type(observers[names.index(fb)]).provides_rate:
            problems.add(
                f"{pre}controller.feedback",
                f"observer {fb!r} has no rate estimate v_hat (expected an observer of kind "
                f"{', '.join(k for k, c in OBSERVERS.items() if c.provides_rate)})",
            )


def _cross_check(
    top: _Top | None,
    sim: SimSpec | None,
    hull: Any,
    axes: tuple[AxisSpec, ...] | list[AxisSpec],
    declared: dict[str, list[str]],
    problems: Problems,
    gun: Any = None,
    vehicle: Any = None,
    model: TurretModel | None = None,
    match_axes: bool = True,
    load: bool = True,
) -> None:
    """Rules between fields and against the model; a part may be None (invalid), its rules skipped.

    ``declared`` are the observer names the file declares per axis (valid tables or not); ``model``
    the compiled model if the caller has it.
    """
    if top is not None:
        if top.metrics_start >= top.duration:
            problems.add(
                "metrics_start",
                f"must be before the end of the run (got {top.metrics_start}, expected < duration = {top.duration})",
            )
        if not top.name.isprintable() or len(top.name) > MAX_NAME_CHARS:
            problems.add(
                "name", f"must be printable text of at most {MAX_NAME_CHARS} characters (got {short_repr(top.name)})"
            )
    if sim is not None:
        if sim.control_period is not None:
            ratio = sim.control_period / sim.timestep
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
                problems.add(
                    "sim.control_period",
                    f"not an integer multiple of the timestep (got {sim.control_period}, "
                    f"expected k * {sim.timestep} for an integer k >= 1)",
                )
        if top is not None:
            steps = top.duration / sim.timestep
            if sim.period > top.duration:
                problems.add(
                    "sim.timestep", f"longer than the run (got {sim.period}, expected <= duration = {top.duration})"
                )
            elif not steps <= MAX_STEPS:
                problems.add(
                    "duration",
                    f"too many steps (got duration / timestep = {steps:.3g}, expected at most {MAX_STEPS:.0e}: "
                    f"{MAX_STEPS * sim.timestep:.3g} s at this timestep)",
                )
        if model is None and load:
            try:
                model = _load_model(sim, hull, vehicle, gun, _drives(axes))
            except ModelError as exc:
                problems.add("sim.model", str(exc))
    if model is not None and match_axes:
        wanted = [a.name for a in model.layout.axes]
        got = [a.name for a in axes]
        if got != wanted:
            problems.add("axes", f"do not match the model (got {', '.join(got)}, expected {', '.join(wanted)})")
    if sim is not None and hull is not None and hasattr(hull, "check_sampling"):
        hull.check_sampling(sim.timestep, "hull", problems)
    if model is not None and hull is not None and hasattr(hull, "check_model"):
        hull.check_model(model, "hull", problems)
    if top is not None and hull is not None and hasattr(hull, "check_duration"):
        hull.check_duration(top.duration, "hull", problems)
    if top is not None and hull is not None and hasattr(hull, "covers"):
        try:
            covered = hull.covers(top.duration)
        except (OSError, ValueError):
            covered = True  # unreadable: reported by the hull's own check
        if not covered:
            problems.add(
                "hull.path", f"the recording does not cover the run (expected times from 0 to {top.duration} s)"
            )
    for axis in axes:
        _check_axis(axis, declared.get(axis.name, [o.name for o in axis.observers]), sim, model, problems)


def _parse_axis(doc: dict, name: str, prefix: str, at, problems: Problems) -> tuple[AxisSpec | None, list[str]]:
    """An axis from its tables in ``doc`` (the file's top level, or its [azimuth] table); returns the
    axis (None if a table was invalid) and the observer names declared."""
    friction = _kind_table(doc.get("friction", {}), at(f"{prefix}friction"), FRICTION_MODELS, "paper", problems)
    sensors = build(SensorSpec, doc.get("sensors", {}), at(f"{prefix}sensors"), problems)
    if sensors is not None:
        sensors.check(at(f"{prefix}sensors"), problems)
    controller = build(ControllerSpec, doc.get("controller", {}), at(f"{prefix}controller"), problems)
    if controller is not None:
        controller.check(at(f"{prefix}controller"), problems)
    compensation = build(CompensationSpec, doc.get("compensation", {}), at(f"{prefix}compensation"), problems)
    drive = build(DriveSpec, doc["drive"], at(f"{prefix}drive"), problems) if "drive" in doc else None
    if drive is not None:
        drive.check(at(f"{prefix}drive"), problems)
    excitation = None
    if "excitation" in doc:
        excitation = build(ExcitationSpec, doc["excitation"], at(f"{prefix}excitation"), problems)
        if excitation is not None:
            excitation.check(at(f"{prefix}excitation"), problems)
    drive_ok = (drive is not None or "drive" not in doc) and (excitation is not None or "excitation" not in doc)
    observers = []
    raw_observers = doc.get("observer", [])
    declared_tables = raw_observers if isinstance(raw_observers, list) else [raw_observers]
    if not isinstance(raw_observers, list):
        got = "a table" if isinstance(raw_observers, dict) else type(raw_observers).__name__
        problems.add(at(f"{prefix}observer"), f"must be an array of tables (got {got}, expected [[observer]])")
        raw_observers = []
    ok = True
    for i, table in enumerate(raw_observers):
        spec = _kind_table(table, at(f"{prefix}observer[{i}]"), OBSERVERS, None, problems)
        if spec is not None:
            observers.append(spec)
        else:
            ok = False
    # Names of invalid observer tables too, so that one bad table does not cascade into more errors.
    declared = list(
        dict.fromkeys(t["name"] for t in declared_tables if isinstance(t, dict) and isinstance(t.get("name"), str))
    )
    if friction is None or sensors is None or controller is None or compensation is None or not ok or not drive_ok:
        return None, declared
    axis = AxisSpec(name=name, friction=friction, sensors=sensors, controller=controller,
                    observers=tuple(observers), compensation=compensation, prefix=prefix, drive=drive,
                    excitation=excitation)  # fmt: skip
    return axis, declared


def parse_scenario(doc: dict, source: str = "<scenario>", text: str = "") -> Scenario:
    """Validate a parsed TOML document; raises :class:`ScenarioError` listing every problem."""
    from .vehicle import GunSpec, VehicleSpec

    if "base" in doc and "duration" not in doc:
        raise ScenarioError([f"{source}: this is a study, not a scenario: run it with turret-stab compare {source}"])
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
        hull_table = doc["hull"]
        if isinstance(hull_table, dict) and hull_table.get("kind") == "recorded" and "base" not in hull_table:
            hull_table = {**hull_table, "base": str(Path(source).parent)}  # its CSV is relative to the file
        hull = _kind_table(hull_table, at("hull"), HULL_PROFILES, "harmonics", problems)
    gun = build(GunSpec, doc["gun"], at("gun"), problems) if "gun" in doc else None
    vehicle = build(VehicleSpec, doc["vehicle"], at("vehicle"), problems) if "vehicle" in doc else None
    if sim is not None:
        sim = _resolve_model_path(sim, source)
    model = layout = None
    tables_ok = (gun is not None or "gun" not in doc) and (vehicle is not None or "vehicle" not in doc)
    if sim is not None:
        try:
            if tables_ok:
                model = layout = _load_model(sim, hull, vehicle, gun)
            else:  # a refused [gun] or [vehicle]: the defaults in its place, for the axes' names only
                layout = _load_model(sim, hull, vehicle or VehicleSpec(), gun or GunSpec())
        except ModelError as exc:
            problems.add(at("sim.model"), str(exc))
    names = [a.name for a in layout.layout.axes] if layout is not None else ["azimuth"]
    axes: list[AxisSpec | None] = []
    declared: dict[str, list[str]] = {}
    if names == ["azimuth"]:  # the one-axis schema: the axis's tables at the top level
        for name in ("azimuth", "elevation", "gun", "vehicle"):
            if name in doc:
                problems.add(at(name), f"not in a one-axis model (got [{name}], expected the tables at the top level)")
        axis, declared["azimuth"] = _parse_axis(doc, "azimuth", "", at, problems)
        axes.append(axis)
    else:
        for table in AXIS_TABLES:
            if table in doc:
                problems.add(
                    at(table),
                    f"belongs to an axis in a two-axis model (expected [{names[0]}.{table}] or [{names[1]}.{table}])",
                )
        for name in names:
            raw = doc.get(name)
            if raw is None:  # a passive axis: no motor torque, an ideal bearing
                axes.append(AxisSpec(name=name, friction=None, controller=None, prefix=f"{name}."))
                declared[name] = []
                continue
            if not isinstance(raw, dict):
                problems.add(at(name), f"must be a table (got {type(raw).__name__}, expected [{name}])")
                continue
            for key in raw:
                if key not in (*AXIS_TABLES, "reference"):
                    problems.add(at(f"{name}.{key}"), f"unknown key (expected one of {', '.join(AXIS_TABLES)}, "
                                 "reference)")  # fmt: skip
            reference = raw.get("reference")
            if reference is not None and reference not in REFERENCES:
                problems.add(at(f"{name}.reference"), f"unknown (got {short_repr(reference)}, expected one of "
                             f"{', '.join(repr(r) for r in REFERENCES)})")  # fmt: skip
                reference = None
            axis, declared[name] = _parse_axis(raw, name, f"{name}.", at, problems)
            if axis is not None and reference is not None:
                axis = dataclasses.replace(axis, reference=reference)
            axes.append(axis)
    local = Problems()
    valid_axes = [a for a in axes if a is not None]
    if model is not None and _drives(valid_axes):  # the motor bodies change the model
        try:
            model = _load_model(sim, hull, vehicle, gun, _drives(valid_axes))
        except ModelError as exc:
            problems.add(at("sim.model"), str(exc))
            model = None
    _cross_check(top, sim, hull, valid_axes, declared, local, gun=gun, vehicle=vehicle, model=model,
                 match_axes=len(valid_axes) == len(axes), load=False)  # fmt: skip
    problems.messages += [f"{pre}: {m}" for m in local.messages]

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
        axes=tuple(axes),
        gun=gun,
        vehicle=vehicle,
        source=source,
        text=text,
    )


def nesting_depth(value: Any, limit: int = MAX_NESTING) -> int:
    """Depth of nested dicts and lists in ``value``, counted up to ``limit + 1`` (no recursion)."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > limit:
            return depth
        deepest = max(deepest, depth)
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        stack.extend((child, depth + 1) for child in children)
    return deepest


def parse_toml(text: str, source: str) -> dict:
    """A TOML document from ``text``, or :class:`ScenarioError`: syntax errors with their line and
    column, documents nested deeper than :data:`MAX_NESTING`."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([f"{source}: not valid TOML ({toml_error(str(exc))})"]) from None
    except RecursionError:
        raise ScenarioError([f"{source}: nested too deeply (expected at most {MAX_NESTING} levels)"]) from None
    if nesting_depth(doc) > MAX_NESTING:
        raise ScenarioError([f"{source}: nested too deeply (expected at most {MAX_NESTING} levels)"])
    return doc


def apply_overrides(doc: dict, overrides: dict[str, Any]) -> dict:
    """A copy of TOML document ``doc`` with dotted keys set (``{"sensors.turret_gyro_noise": 0.0}``).

    A value of ``None`` removes the key; ``"observer"`` replaces the whole observer list, and
    ``"observer.obs2.k1"`` sets one key of the entry named ``obs2`` of a list of tables.
    """
    if not isinstance(overrides, dict):
        raise ScenarioError([f"overrides: expected a table of dotted keys (got {short_repr(overrides)})"])
    out = copy.deepcopy(doc)
    for dotted, value in overrides.items():
        if not isinstance(dotted, str) or not dotted or any(not part for part in dotted.split(".")):
            raise ScenarioError([f'override {short_repr(dotted)}: expected a dotted key such as "sim.timestep"'])
        *tables, key = dotted.split(".")
        node = out
        for name in tables:
            if isinstance(node, list):
                named = [x for x in node if isinstance(x, dict) and x.get("name") == name]
                if not named:
                    names = ", ".join(str(x.get("name")) for x in node if isinstance(x, dict))
                    raise ScenarioError([f"override {dotted}: no entry named {name!r} (got {names or 'none'})"])
                node = named[0]
                continue
            node = node.setdefault(name, {})
            if not isinstance(node, (dict, list)):
                raise ScenarioError([f"override {dotted}: {name} is not a table"])
        if isinstance(node, list):
            raise ScenarioError([f"override {dotted}: {tables[-1]} is a list: name one of its entries"])
        if value is None:
            node.pop(key, None)
        else:
            node[key] = copy.deepcopy(value)
    if nesting_depth(out) > MAX_NESTING:
        raise ScenarioError([f"overrides: nested too deeply (expected at most {MAX_NESTING} levels)"])
    return out


def scenario_from_text(text: str, source: str = "<scenario>", overrides: dict[str, Any] | None = None) -> Scenario:
    """Parse and validate scenario TOML ``text``; ``source`` names it in messages."""
    doc = parse_toml(text, source)
    if overrides:
        doc = apply_overrides(doc, overrides)
        text += "".join(f"\n# override: {k} = {v!r}" for k, v in overrides.items())
    return parse_scenario(doc, source, text)


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None, duration: float | None = None) -> Scenario:
    """Read and validate a scenario TOML file, with optional dotted-key ``overrides``.

    ``duration`` (s) replaces the run's duration; the metrics window keeps its start (the transients
    before ``metrics_start``, a road's ramp and the observers' convergence, take as long in a shorter run)
    unless the run now ends before it: then it starts at the same fraction of the run
    (:func:`window_start`). Raises :class:`ScenarioError` listing every problem.
    """
    if duration is not None:
        full = load_scenario(path, overrides)
        start = window_start(full.metrics_start, full.duration, duration)
        return load_scenario(path, {**(overrides or {}), "duration": duration, "metrics_start": start})
    if other_kind(path, "scenario") is not None:
        raise ScenarioError(
            [f"{path}: this is a shipped study, not a scenario: run it with turret-stab compare {path}"]
        )
    path = resolve(path, "scenario")
    return scenario_from_text(read_text_file(path, "scenario"), str(path), overrides)


def window_start(metrics_start: float, duration: float, new_duration: float) -> float:
    """s: the start of the metrics window of a run of ``duration`` measured from ``metrics_start`` when it runs
    ``new_duration`` instead: the same start if the run is still longer than that, else the same fraction."""
    return metrics_start if metrics_start < new_duration else metrics_start * new_duration / duration


def to_toml(doc: dict[str, Any]) -> str:
    """A TOML document (as :func:`parse_toml` reads it) as TOML text: ``tomllib.loads(to_toml(d)) == d``."""
    lines: list[str] = []
    _toml_table(doc, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(x, dict) for x in value)


def _toml_table(table: dict[str, Any], path: list[str], lines: list[str]) -> None:
    nested = {k: v for k, v in table.items() if isinstance(v, dict) or _is_table_array(v)}
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items() if k not in nested]
    for key, value in nested.items():
        if isinstance(value, dict):
            lines += ["", f"[{'.'.join(map(_toml_key, [*path, key]))}]"]
            _toml_table(value, [*path, key], lines)
        else:
            for item in value:
                lines += ["", f"[[{'.'.join(map(_toml_key, [*path, key]))}]]"]
                _toml_table(item, [*path, key], lines)


def _toml_key(key: str) -> str:
    return key if key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key) else _toml_string(key)


_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _toml_string(text: str) -> str:
    """A TOML basic string: printable characters as they are (the file is UTF-8), the rest escaped by code
    point (JSON's surrogate pairs for characters beyond U+FFFF are not valid TOML)."""
    out = []
    for c in text:
        if c in _TOML_ESCAPES:
            out.append(_TOML_ESCAPES[c])
        elif c.isprintable():
            out.append(c)
        else:
            out.append(f"\\u{ord(c):04x}" if ord(c) <= 0xFFFF else f"\\U{ord(c):08x}")
    return '"' + "".join(out) + '"'


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return ("-inf" if value < 0 else "inf") if math.isinf(value) else "nan" if math.isnan(value) else repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ValueError(f"not a TOML value: {short_repr(value)}")

"""The MuJoCo model of a turret on a hull: MJCF lookup, compilation and named access.

Two layouts, told apart by their joint names (the MJCF contract the loop relies on):

* one axis (``turret_azimuth``, the paper): joints ``hull_yaw`` and ``turret_yaw``; torque motors
  ``hull_drive`` and ``traverse_motor``; gyros ``turret_gyro`` and ``hull_gyro`` (z = azimuth rate)
  and ``traverse_rate`` (jointvel of ``turret_yaw``, the relative rate v_r). Axis ``azimuth``.
* two axes (``turret_two_axis``): joints ``hull_yaw``, ``hull_bounce``, ``hull_pitch``, ``hull_roll``,
  ``azimuth`` and ``elevation``; torque motors ``hull_drive``, ``bounce_drive``, ``pitch_drive``,
  ``roll_drive``, ``azimuth_motor`` and ``elevation_motor``; gyros ``hull_gyro``, ``turret_gyro`` and
  ``gun_gyro``; jointvel ``azimuth_rate`` and ``elevation_rate``; accelerometer ``trunnion_accel``.
  Axis ``azimuth`` stabilizes, with the ``"gun"`` reference (the default), the gun's inertial rate
  about its own z (gun gyro z, the bore's traverse rate), or with ``"turret"`` the turret's about its
  own z (turret gyro z); its base rate is the hull gyro's z. Axis ``elevation`` stabilizes the gun's
  rate about the trunnion (the elevation joint turns about the gun's -y, so the rate is minus the gun
  gyro's y; its base is the turret gyro's -y).

Each stabilized joint is an :class:`AxisModel` with its inertia J: the joint-space mass matrix entry
M[dof, dof] at the initial pose, the inertia of the body and everything it carries about the joint
axis (turret + gun about the azimuth axis), the J of ``J dv/dt = u - Fr``. The hull is moved by
torques the loop computes (:meth:`TurretModel.drive_inertia`).
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from .drive import ROTOR_SUFFIX
from .errors import ConcurrentRunError, ModelError
from .inputs import MAX_MJCF_BYTES, InputFileError, read_bounded
from .shipped import mjcf_path, shipped_dir


@dataclass(frozen=True)
class AxisLayout:
    """Names of one stabilized axis in an MJCF layout (see the module docstring)."""

    name: str
    joint: str
    motor: str
    gyro: str
    gyro_component: int
    gyro_sign: float
    base_gyro: str
    base_component: int
    base_sign: float
    rate_sensor: str


@dataclass(frozen=True)
class Layout:
    """An MJCF contract: hull joints and drives, stabilized axes, extra sensors."""

    name: str
    hull_joints: tuple[str, ...]
    hull_drives: tuple[str, ...]
    axes: tuple[AxisLayout, ...]
    sensors: tuple[str, ...] = ()

    @property
    def joints(self) -> tuple[str, ...]:
        return (*self.hull_joints, *(a.joint for a in self.axes))

    @property
    def actuators(self) -> tuple[str, ...]:
        return (*self.hull_drives, *(a.motor for a in self.axes))

    @property
    def all_sensors(self) -> tuple[str, ...]:
        names = [s for a in self.axes for s in (a.gyro, a.base_gyro, a.rate_sensor)]
        return tuple(dict.fromkeys([*names, *self.sensors]))


ONE_AXIS = Layout(
    name="one_axis",
    hull_joints=("hull_yaw",),
    hull_drives=("hull_drive",),
    axes=(AxisLayout("azimuth", "turret_yaw", "traverse_motor", "turret_gyro", 2, 1.0, "hull_gyro", 2, 1.0,
                     "traverse_rate"),),
)  # fmt: skip
TWO_AXIS = Layout(
    name="two_axis",
    hull_joints=("hull_yaw", "hull_bounce", "hull_pitch", "hull_roll"),
    hull_drives=("hull_drive", "bounce_drive", "pitch_drive", "roll_drive"),
    axes=(
        AxisLayout("azimuth", "azimuth", "azimuth_motor", "turret_gyro", 2, 1.0, "hull_gyro", 2, 1.0, "azimuth_rate"),
        AxisLayout("elevation", "elevation", "elevation_motor", "gun_gyro", 1, -1.0, "turret_gyro", 1, -1.0,
                   "elevation_rate"),
    ),
    sensors=("trunnion_accel",),
)  # fmt: skip
VEHICLE_JOINTS = ("hull_bounce", "hull_pitch", "hull_roll")

# The one-axis contract by name, as before (tests and user code import these).
JOINTS = ONE_AXIS.joints
ACTUATORS = ONE_AXIS.actuators
SENSORS = ONE_AXIS.all_sensors


MUJOCO_LOCK_TIMEOUT = 2.0
"""s a run or a model compilation waits for another thread's use of MuJoCo before refusing."""

_mujoco_lock = threading.Lock()
_holder: list[str] = []  # name of the thread holding the lock, for the message
_inert_elsewhere: list[int] = []  # the holder's thread ident while its callbacks ignore every other MjData


@contextmanager
def installed_callbacks(
    passive: Callable | None,
    control: Callable | None,
    warnings: Callable[[str], None] | list[str] | None = None,
    inert_elsewhere: bool = False,
) -> Iterator[None]:
    """Install MuJoCo's process-global passive and control callbacks; restore the previous ones.

    ``None`` lifts a callback for the block (model compilation fails with Python callbacks installed).
    MuJoCo's warnings go to ``warnings`` (a list that collects their text, or a function given each)
    instead of MuJoCo's default handler, which writes ``MUJOCO_LOG.TXT`` into the working directory.

    The callbacks are one per process, so the block holds a process-wide lock: a second thread that
    wants MuJoCo's callbacks (a run, or a model compilation) while one holds them waits
    :data:`MUJOCO_LOCK_TIMEOUT` s, then gets a :class:`~turret_stab.errors.ConcurrentRunError`.

    ``inert_elsewhere``: the callbacks do nothing when MuJoCo calls them with an MjData that is not theirs (the
    batch executor's, :func:`turret_stab.batch.batch_callbacks`). Inside the block, this thread's own
    ``installed_callbacks(None, None)`` (a model compilation, an ``mj_forward`` of another MjData) then leaves
    them installed instead of waiting for the lock it holds, and its warnings go to the block's handler.
    """
    if _inert_elsewhere and _inert_elsewhere[0] == threading.get_ident():
        if passive is not None or control is not None:
            raise RuntimeError("callbacks cannot be installed inside a batch's callbacks (one set per process)")
        yield
        return
    if not _mujoco_lock.acquire(timeout=MUJOCO_LOCK_TIMEOUT):
        holder = _holder[0] if _holder else "another thread"
        raise ConcurrentRunError(
            f"MuJoCo's callbacks are in use by {holder} of this process: MuJoCo allows one set per process, so "
            "runs cannot share a process; run them in separate processes (turret-stab compare --jobs N, or a "
            "ProcessPoolExecutor with the 'spawn' context)"
        )
    _holder[:] = [f"thread {threading.current_thread().name!r}"]
    previous = (mujoco.get_mjcb_passive(), mujoco.get_mjcb_control(), mujoco.get_mju_user_warning())
    handler = warnings.append if isinstance(warnings, list) else warnings
    try:
        mujoco.set_mjcb_passive(passive)
        mujoco.set_mjcb_control(control)
        mujoco.set_mju_user_warning(handler if handler is not None else previous[2])
        if inert_elsewhere:
            _inert_elsewhere[:] = [threading.get_ident()]
        yield
    finally:
        _inert_elsewhere.clear()
        mujoco.set_mjcb_passive(previous[0])
        mujoco.set_mjcb_control(previous[1])
        mujoco.set_mju_user_warning(previous[2])
        _holder.clear()
        _mujoco_lock.release()


def mjcf_error(text: str) -> str:
    """MuJoCo's compile error ``text`` without what it quotes from the file (names, values, elements, XML):
    its first line's own words and the line of the file it points at."""
    lines = text.strip().splitlines()
    plain = re.sub(r"\s*'[^']*(?:'|$)", "", lines[0] if lines else "").rstrip(" :") or "compile error"
    where = re.findall(r"[Ll]ine(?: number)?[ =](\d+)", text)
    return plain + (f", at line {where[-1]}" if where else "")


def mjcf_dir() -> Path:
    """Folder of the shipped MJCF models."""
    return shipped_dir("mjcf")


def resolve_mjcf(model: str) -> Path:
    """Path of MJCF ``model``: a shipped model name (``turret_azimuth``) or a file path."""
    return mjcf_path(model)


@dataclass(frozen=True)
class AxisModel:
    """One stabilized joint: its ids and sensor addresses, looked up once, and its inertia J."""

    name: str
    joint: int
    dof: int
    qpos: int
    motor: int
    gyro: int
    """sensordata address of the gyro component about the joint axis"""
    gyro_sign: float
    base: int
    """sensordata address of the base's gyro component about the joint axis (v_d)"""
    base_sign: float
    rate: int
    """sensordata address of the jointvel sensor (v_r)"""
    inertia: float
    """J in kg m^2 (see the module docstring): with a compliant drive, the load's and the rotor's"""
    sensor_ids: tuple[int, int, int]
    rotor_dof: int = -1
    """dof of the drive's rotor hinge (:mod:`turret_stab.drive`), -1 for a rigid drive"""
    rotor_qpos: int = -1
    load_inertia: float = 0.0
    """M[dof, dof]: the load's own inertia about the joint, kg m^2"""

    @property
    def compliant(self) -> bool:
        return self.rotor_dof >= 0


@dataclass
class TurretModel:
    """A compiled model with the ids and sensor addresses the loop uses, looked up once.

    ``edit`` (optional) changes the model before compilation: ``edit(spec)`` on its ``mujoco.MjSpec``
    (the two-axis vehicle adds its suspension there, see :mod:`turret_stab.vehicle`).
    """

    model: mujoco.MjModel
    path: Path
    layout: Layout
    hull_dof: int
    hull_qpos: int
    hull_actuator: int
    axes: tuple[AxisModel, ...]
    initial_qpos: dict[int, float] = field(default_factory=dict)
    """qpos address -> initial value (the gun's elevation0), applied by the loop and used for J"""
    vehicle_dofs: tuple[int, ...] = ()
    """dofs of hull_bounce, hull_pitch, hull_roll (two-axis layout)"""
    vehicle_qpos: tuple[int, ...] = ()
    vehicle_drives: tuple[int, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)
    """layout-specific addresses: ``trunnion_accel`` (sensordata address), ``gun_body``, ..."""

    @classmethod
    def load(
        cls, model: str, timestep: float, edit: Callable[[mujoco.MjSpec], None] | None = None,
        initial: dict[str, float] | None = None, userdata: int = 0,
    ) -> TurretModel:  # fmt: skip
        """Compile MJCF ``model`` (after ``edit``) and set its timestep in s; ``initial`` gives initial
        joint positions by joint name (rad or m). ``userdata`` more ``mjData.userdata`` values (the engine
        never reads them; the batch executor keeps a simulation's identity in the last one)."""
        path = resolve_mjcf(model)
        try:  # stat first, never open a FIFO or device, bounded (MuJoCo then reads the file by its path)
            read_bounded(path, MAX_MJCF_BYTES, "an MJCF .xml file")
        except FileNotFoundError:
            raise ModelError(f"MJCF model not found: {path}") from None
        except InputFileError as exc:
            raise ModelError(f"{path}: cannot read MJCF: {exc}") from None
        try:
            with installed_callbacks(None, None, warnings=[]):
                if edit is None and not userdata:
                    m = mujoco.MjModel.from_xml_path(str(path))
                else:
                    spec = mujoco.MjSpec.from_file(str(path))
                    if edit is not None:
                        edit(spec)
                    spec.nuserdata += userdata
                    m = spec.compile()
        except ValueError as exc:
            raise ModelError(f"{path}: malformed MJCF ({mjcf_error(str(exc))})") from None
        m.opt.timestep = timestep
        layout = TWO_AXIS if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "azimuth") >= 0 else ONE_AXIS
        ids = _check_contract(m, path, layout)
        problems = _geometry_problems(m, ids, layout)
        if problems:
            raise ModelError(f"{path}: " + "; ".join(problems))
        initial_qpos = {}
        for joint, value in (initial or {}).items():
            if joint not in ids:
                raise ModelError(f"{path}: has no joint '{joint}' to start at {value} (a two-axis setting)")
            initial_qpos[int(m.jnt_qposadr[ids[joint]])] = float(value)
            rotor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{joint}{ROTOR_SUFFIX}")
            if rotor >= 0:  # a compliant drive starts untwisted
                initial_qpos[int(m.jnt_qposadr[rotor])] = float(value)
        tm = cls(
            model=m,
            path=path,
            layout=layout,
            hull_dof=int(m.jnt_dofadr[ids["hull_yaw"]]),
            hull_qpos=int(m.jnt_qposadr[ids["hull_yaw"]]),
            hull_actuator=ids["hull_drive"],
            axes=(),
            initial_qpos=initial_qpos,
            vehicle_dofs=tuple(int(m.jnt_dofadr[ids[j]]) for j in layout.hull_joints[1:]),
            vehicle_qpos=tuple(int(m.jnt_qposadr[ids[j]]) for j in layout.hull_joints[1:]),
            vehicle_drives=tuple(ids[a] for a in layout.hull_drives[1:]),
        )
        if layout is TWO_AXIS:
            tm.extra["trunnion_accel"] = int(m.sensor_adr[ids["trunnion_accel"]])
            tm.extra["gun_body"] = int(m.jnt_bodyid[ids["elevation"]])
            tm.extra["gun_gyro"] = ids["gun_gyro"]
            tm.extra["gun_gyro_z"] = int(m.sensor_adr[ids["gun_gyro"]]) + 2  # the bore's traverse rate
        mass = tm.mass_matrix()
        rotors = {
            a.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{a.joint}{ROTOR_SUFFIX}") for a in layout.axes
        }
        tm.axes = tuple(
            AxisModel(
                name=a.name,
                joint=ids[a.joint],
                dof=int(m.jnt_dofadr[ids[a.joint]]),
                qpos=int(m.jnt_qposadr[ids[a.joint]]),
                motor=ids[a.motor],
                gyro=int(m.sensor_adr[ids[a.gyro]]) + a.gyro_component,
                gyro_sign=a.gyro_sign,
                base=int(m.sensor_adr[ids[a.base_gyro]]) + a.base_component,
                base_sign=a.base_sign,
                rate=int(m.sensor_adr[ids[a.rate_sensor]]),
                inertia=_axis_inertia(m, mass, int(m.jnt_dofadr[ids[a.joint]]), rotors[a.name]),
                sensor_ids=(ids[a.gyro], ids[a.base_gyro], ids[a.rate_sensor]),
                rotor_dof=int(m.jnt_dofadr[rotors[a.name]]) if rotors[a.name] >= 0 else -1,
                rotor_qpos=int(m.jnt_qposadr[rotors[a.name]]) if rotors[a.name] >= 0 else -1,
                load_inertia=float(mass[m.jnt_dofadr[ids[a.joint]], m.jnt_dofadr[ids[a.joint]]]),
            )
            for a in layout.axes
        )
        return tm

    def axis(self, name: str) -> AxisModel:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(name)

    # The first axis under the one-axis names (the paper's turret).
    @property
    def turret_dof(self) -> int:
        return self.axes[0].dof

    @property
    def turret_qpos(self) -> int:
        return self.axes[0].qpos

    @property
    def motor_actuator(self) -> int:
        return self.axes[0].motor

    @property
    def turret_gyro_z(self) -> int:
        return self.axes[0].gyro

    @property
    def hull_gyro_z(self) -> int:
        return self.axes[0].base

    @property
    def relative_rate(self) -> int:
        return self.axes[0].rate

    def sensor_noise(self, axis: int = 0, reference: str = "turret") -> dict[str, float]:
        """The MJCF ``noise`` attributes (std) of an axis's three rate sensors, by channel (its own gyro is the
        gun gyro with the ``"gun"`` reference)."""
        m = self.model
        gyro, base, rate = self.axes[axis].sensor_ids
        if reference == "gun":
            gyro = self.extra["gun_gyro"]
        return {
            "turret_gyro": float(m.sensor_noise[gyro]),
            "hull_gyro": float(m.sensor_noise[base]),
            "relative_rate": float(m.sensor_noise[rate]),
        }

    def rest_data(self) -> mujoco.MjData:
        """MjData at the initial pose (``initial_qpos``), positions and velocities computed."""
        d = mujoco.MjData(self.model)
        for adr, value in self.initial_qpos.items():
            d.qpos[adr] = value
        with installed_callbacks(None, None, warnings=[]):  # mj_forward would call another run's callbacks
            mujoco.mj_forward(self.model, d)
        return d

    def mass_matrix(self) -> np.ndarray:
        """Joint-space mass matrix M (nv x nv; kg m^2 for hinges, kg for slides) at the initial pose (computed
        once per model and its bodies' masses, inertias and poses: a copy each call)."""
        return self._rest()[0].copy()

    def rest_bias(self) -> np.ndarray:
        """``qfrc_bias`` at the initial pose at rest (nv; N m, N): gravity's generalized forces (computed with
        :meth:`mass_matrix`, a copy each call)."""
        return self._rest()[1].copy()

    def _rest(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        # everything of the model the rest pose's M and gravity forces depend on (a user may edit any between calls)
        fields = (m.body_mass, m.body_inertia, m.body_ipos, m.body_iquat, m.dof_armature, m.opt.gravity, m.body_pos,
                  m.body_quat, m.jnt_pos, m.jnt_axis, m.qpos0)  # fmt: skip
        key = (*(a.tobytes() for a in fields), int(m.opt.disableflags), tuple(sorted(self.initial_qpos.items())))
        cached = self.extra.get("_rest")
        if cached is None or cached[0] != key:
            full, d = np.zeros((m.nv, m.nv)), self.rest_data()
            mujoco.mj_fullM(m, d, full)
            cached = self.extra["_rest"] = (key, full, d.qfrc_bias.copy())
        return cached[1], cached[2]

    def turret_inertia(self) -> float:
        """The first axis's inertia about its hinge axis in kg m^2: the joint-space mass matrix entry."""
        return float(self.mass_matrix()[self.turret_dof, self.turret_dof])

    def drive_inertia(self, dof: int) -> float:
        """Inertia (kg m^2, or kg for a slide) that a torque on ``dof`` alone accelerates:
        ``1 / (M^-1)[dof, dof]`` at the initial pose, so that a deadbeat rate servo is
        ``tau = drive_inertia * (v_d(t + h) - v) / h``. On the paper's hull it is the hull body's Izz
        (the turret, on its own bearing, is not dragged along)."""
        inverse = np.linalg.inv(self.mass_matrix())
        return float(1.0 / inverse[dof, dof])

    def hull_inertia(self) -> float:
        """:meth:`drive_inertia` of ``hull_yaw``."""
        return self.drive_inertia(self.hull_dof)

    def visual_geoms(self) -> list[VisualGeom]:
        """Every box, cylinder and plane geom: for drawing the model outside MuJoCo (rerun)."""
        m = self.model
        kinds = {
            mujoco.mjtGeom.mjGEOM_BOX: "box",
            mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
            mujoco.mjtGeom.mjGEOM_PLANE: "plane",
        }
        out = []
        for g in range(m.ngeom):
            kind = kinds.get(mujoco.mjtGeom(m.geom_type[g]))
            if kind is None:
                continue
            mat = m.geom_matid[g]
            rgba = m.mat_rgba[mat] if mat >= 0 else m.geom_rgba[g]
            out.append(
                VisualGeom(
                    name=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}",
                    body=mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) or "world",
                    kind=kind,
                    size=tuple(float(x) for x in m.geom_size[g]),
                    pos=tuple(float(x) for x in m.geom_pos[g]),
                    quat_xyzw=_xyzw(m.geom_quat[g]),
                    rgba=tuple(float(x) for x in rgba),
                )
            )
        return out

    def body_frame(self, body: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(position, quaternion x y z w) of ``body`` relative to its parent, at zero joint angle."""
        b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)
        return tuple(float(x) for x in self.model.body_pos[b]), _xyzw(self.model.body_quat[b])


@dataclass(frozen=True)
class VisualGeom:
    """A geom as drawn: MuJoCo size convention (half sizes; cylinder: radius, half length)."""

    name: str
    body: str
    kind: str
    size: tuple[float, ...]
    pos: tuple[float, ...]
    quat_xyzw: tuple[float, ...]
    rgba: tuple[float, ...]


def _axis_inertia(m: mujoco.MjModel, mass: np.ndarray, dof: int, rotor_joint: int) -> float:
    """J of an axis: M[dof, dof], plus the rotor's M[r, r] on a compliant drive."""
    inertia = float(mass[dof, dof])
    if rotor_joint >= 0:
        rotor = int(m.jnt_dofadr[rotor_joint])
        inertia += float(mass[rotor, rotor])
    return inertia


def _check_contract(m: mujoco.MjModel, path: Path, layout: Layout) -> dict[str, int]:
    """Ids of every name of ``layout``, or ModelError naming what is missing or of the wrong kind."""
    obj = mujoco.mjtObj
    kinds = {
        **{n: ("joint", obj.mjOBJ_JOINT) for n in layout.joints},
        **{n: ("actuator", obj.mjOBJ_ACTUATOR) for n in layout.actuators},
        **{n: ("sensor", obj.mjOBJ_SENSOR) for n in layout.all_sensors},
    }
    ids = {n: mujoco.mj_name2id(m, kind, n) for n, (_, kind) in kinds.items()}
    missing = [f"{kinds[n][0]} '{n}'" for n, i in ids.items() if i < 0]
    if missing:
        raise ModelError(f"{path}: the loop needs {', '.join(missing)}, which the MJCF does not define")
    problems = []
    slides = {"hull_bounce"}
    for n in layout.joints:
        want = mujoco.mjtJoint.mjJNT_SLIDE if n in slides else mujoco.mjtJoint.mjJNT_HINGE
        if m.jnt_type[ids[n]] != want:
            problems.append(f"joint '{n}' must be a {'slide' if n in slides else 'hinge'}")
    pairs = [*zip(layout.hull_drives, layout.hull_joints, strict=True), *((a.motor, a.joint) for a in layout.axes)]
    for act, joint in pairs:
        a = ids[act]
        rotor = mujoco.mj_name2id(m, obj.mjOBJ_JOINT, f"{joint}{ROTOR_SUFFIX}")  # a compliant drive's motor
        target = rotor if rotor >= 0 else ids[joint]
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or m.actuator_trnid[a, 0] != target:
            problems.append(f"actuator '{act}' must drive joint '{joint}{ROTOR_SUFFIX if rotor >= 0 else ''}'")
        elif not _is_unit_torque_motor(m, a, lagged=rotor >= 0):
            problems.append(f"actuator '{act}' must be a torque motor (<motor gear=\"1\">: ctrl in N m)")
    gyro, jointvel = mujoco.mjtSensor.mjSENS_GYRO, mujoco.mjtSensor.mjSENS_JOINTVEL
    for a in layout.axes:
        for n, t in ((a.gyro, gyro), (a.base_gyro, gyro), (a.rate_sensor, jointvel)):
            if m.sensor_type[ids[n]] != t:
                problems.append(f"sensor '{n}' must be of type {t.name.removeprefix('mjSENS_').lower()}")
        if m.sensor_type[ids[a.rate_sensor]] == jointvel and m.sensor_objid[ids[a.rate_sensor]] != ids[a.joint]:
            problems.append(f"sensor '{a.rate_sensor}' must measure joint '{a.joint}'")
    if problems:
        raise ModelError(f"{path}: " + "; ".join(dict.fromkeys(problems)))
    return ids


def _geometry_problems(m: mujoco.MjModel, ids: dict[str, int], layout: Layout) -> list[str]:
    """Each axis's joint turns about its gyro's measured axis (so the gyro component is the axis rate),
    the one-axis turret and hull are coaxial and vertical, and every stabilized body has inertia."""
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # positions only: calls no callback
    problems = []
    if layout is ONE_AXIS:
        up = np.array([0.0, 0.0, 1.0])
        for joint in layout.joints:
            axis = d.xaxis[ids[joint]]
            if not np.allclose(axis, up, atol=1e-9):
                problems.append(
                    f"joint '{joint}' must turn about the vertical (got axis {np.round(axis, 6).tolist()} at rest)"
                )
    for a in layout.axes:
        axis = d.xaxis[ids[a.joint]]
        for gyro, component, sign in ((a.gyro, a.gyro_component, a.gyro_sign), (a.base_gyro, a.base_component,
                                                                               a.base_sign)):  # fmt: skip
            measured = sign * d.site_xmat[m.sensor_objid[ids[gyro]]].reshape(3, 3)[:, component]
            if not np.allclose(measured, axis, atol=1e-9):
                what = "z axis vertical" if layout is ONE_AXIS else f"axis {component} along joint '{a.joint}'"
                problems.append(f"sensor '{gyro}' must have its {what} (got {np.round(measured, 6).tolist()} at rest)")
        body = m.jnt_bodyid[ids[a.joint]]
        if not m.body_subtreemass[body] > 0.0 or not np.any(m.body_inertia[body] > 0.0):
            problems.append(f"the body turned by '{a.joint}' must have mass and inertia")
    return list(dict.fromkeys(problems))


def _is_unit_torque_motor(m: mujoco.MjModel, actuator: int, lagged: bool = False) -> bool:
    """True if ``actuator`` applies exactly ctrl N m: fixed gain 1, gear 1, no bias, no dynamics (``lagged``:
    or a compliant drive's first-order torque lag, ``filterexact``)."""
    dynamics = (mujoco.mjtDyn.mjDYN_NONE, mujoco.mjtDyn.mjDYN_FILTEREXACT) if lagged else (mujoco.mjtDyn.mjDYN_NONE,)
    return (
        m.actuator_gaintype[actuator] == mujoco.mjtGain.mjGAIN_FIXED
        and m.actuator_biastype[actuator] == mujoco.mjtBias.mjBIAS_NONE
        and int(m.actuator_dyntype[actuator]) in {int(x) for x in dynamics}
        and m.actuator_gainprm[actuator, 0] * m.actuator_gear[actuator, 0] == 1.0
    )


def _xyzw(wxyz) -> tuple[float, ...]:
    """MuJoCo quaternion (w, x, y, z) as (x, y, z, w)."""
    return (float(wxyz[1]), float(wxyz[2]), float(wxyz[3]), float(wxyz[0]))

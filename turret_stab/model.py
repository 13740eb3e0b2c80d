"""The MuJoCo model of a turret on a hull: MJCF lookup, compilation and named access.

Names the loop relies on (the MJCF contract): joints ``hull_yaw`` and ``turret_yaw``;
actuators ``hull_drive`` and ``traverse_motor``, both torque motors (ctrl = torque in N m; the loop
computes the hull torque as a rate servo, see :meth:`TurretModel.hull_inertia`); sensors
``turret_gyro`` and ``hull_gyro`` (gyros, z = azimuth rate) and ``traverse_rate`` (jointvel of
``turret_yaw``, the relative rate v_r).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from .errors import ConcurrentRunError, ModelError
from .shipped import shipped_dir

JOINTS = ("hull_yaw", "turret_yaw")
ACTUATORS = ("hull_drive", "traverse_motor")
SENSORS = ("turret_gyro", "hull_gyro", "traverse_rate")


MUJOCO_LOCK_TIMEOUT = 2.0
"""s a run or a model compilation waits for another thread's use of MuJoCo before refusing."""

_mujoco_lock = threading.Lock()
_holder: list[str] = []  # name of the thread holding the lock, for the message


@contextmanager
def installed_callbacks(
    passive: Callable | None, control: Callable | None, warnings: list[str] | None = None
) -> Iterator[None]:
    """Install MuJoCo's process-global passive and control callbacks; restore the previous ones.

    ``None`` lifts a callback for the block (model compilation fails with Python callbacks installed).
    MuJoCo's warnings go to ``warnings`` (a list that collects their text) instead of MuJoCo's default
    handler, which writes ``MUJOCO_LOG.TXT`` into the working directory.

    The callbacks are one per process, so the block holds a process-wide lock: a second thread that
    wants MuJoCo's callbacks (a run, or a model compilation) while one holds them waits
    :data:`MUJOCO_LOCK_TIMEOUT` s, then gets a :class:`~turret_stab.errors.ConcurrentRunError`.
    """
    if not _mujoco_lock.acquire(timeout=MUJOCO_LOCK_TIMEOUT):
        holder = _holder[0] if _holder else "another thread"
        raise ConcurrentRunError(
            f"MuJoCo's callbacks are in use by {holder} of this process: MuJoCo allows one set per process, so "
            "runs cannot share a process; run them in separate processes (turret-stab compare --jobs N, or a "
            "ProcessPoolExecutor with the 'spawn' context)"
        )
    _holder[:] = [f"thread {threading.current_thread().name!r}"]
    previous = (mujoco.get_mjcb_passive(), mujoco.get_mjcb_control(), mujoco.get_mju_user_warning())
    try:
        mujoco.set_mjcb_passive(passive)
        mujoco.set_mjcb_control(control)
        mujoco.set_mju_user_warning(warnings.append if warnings is not None else previous[2])
        yield
    finally:
        mujoco.set_mjcb_passive(previous[0])
        mujoco.set_mjcb_control(previous[1])
        mujoco.set_mju_user_warning(previous[2])
        _holder.clear()
        _mujoco_lock.release()


def mjcf_dir() -> Path:
    """Folder of the shipped MJCF models."""
    return shipped_dir("mjcf")


def resolve_mjcf(model: str) -> Path:
    """Path of MJCF ``model``: a shipped model name (``turret_azimuth``) or a file path."""
    if model.endswith(".xml") or "/" in model:
        return Path(model)
    return mjcf_dir() / f"{model}.xml"


@dataclass
class TurretModel:
    """A compiled model with the ids and sensor addresses the loop uses, looked up once."""

    model: mujoco.MjModel
    path: Path
    hull_dof: int
    turret_dof: int
    hull_qpos: int
    turret_qpos: int
    hull_actuator: int
    motor_actuator: int
    turret_gyro_z: int
    hull_gyro_z: int
    relative_rate: int

    @classmethod
    def load(cls, model: str, timestep: float) -> TurretModel:
        """Compile MJCF ``model`` and set its timestep in s."""
        path = resolve_mjcf(model)
        if not path.is_file():
            raise ModelError(f"MJCF model not found: {path}")
        try:
            with installed_callbacks(None, None, warnings=[]):
                m = mujoco.MjModel.from_xml_path(str(path))
        except ValueError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else "compile error"
            raise ModelError(f"{path}: malformed MJCF ({first})") from None
        m.opt.timestep = timestep

        obj = mujoco.mjtObj
        ids = {
            **{n: mujoco.mj_name2id(m, obj.mjOBJ_JOINT, n) for n in JOINTS},
            **{n: mujoco.mj_name2id(m, obj.mjOBJ_ACTUATOR, n) for n in ACTUATORS},
            **{n: mujoco.mj_name2id(m, obj.mjOBJ_SENSOR, n) for n in SENSORS},
        }
        kinds = {
            **dict.fromkeys(JOINTS, "joint"),
            **dict.fromkeys(ACTUATORS, "actuator"),
            **dict.fromkeys(SENSORS, "sensor"),
        }
        missing = [f"{kinds[n]} '{n}'" for n, i in ids.items() if i < 0]
        if missing:
            raise ModelError(f"{path}: the loop needs {', '.join(missing)}, which the MJCF does not define")
        problems = []
        for n in JOINTS:
            if m.jnt_type[ids[n]] != mujoco.mjtJoint.mjJNT_HINGE:
                problems.append(f"joint '{n}' must be a hinge")
        for act, joint in zip(ACTUATORS, JOINTS, strict=True):
            a = ids[act]
            if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or m.actuator_trnid[a, 0] != ids[joint]:
                problems.append(f"actuator '{act}' must drive joint '{joint}'")
            elif not _is_unit_torque_motor(m, a):
                problems.append(f"actuator '{act}' must be a torque motor (<motor gear=\"1\">: ctrl in N m)")
        expected = (mujoco.mjtSensor.mjSENS_GYRO, mujoco.mjtSensor.mjSENS_GYRO, mujoco.mjtSensor.mjSENS_JOINTVEL)
        for n, t in zip(SENSORS, expected, strict=True):
            if m.sensor_type[ids[n]] != t:
                problems.append(f"sensor '{n}' must be of type {t.name.removeprefix('mjSENS_').lower()}")
        if (
            m.sensor_type[ids["traverse_rate"]] == expected[2]
            and m.sensor_objid[ids["traverse_rate"]] != ids["turret_yaw"]
        ):
            problems.append("sensor 'traverse_rate' must measure joint 'turret_yaw'")
        if not problems:
            problems += _geometry_problems(m, ids)
        if problems:
            raise ModelError(f"{path}: " + "; ".join(problems))
        joints = [ids[n] for n in JOINTS]
        acts = [ids[n] for n in ACTUATORS]
        sens = [ids[n] for n in SENSORS]
        return cls(
            model=m,
            path=path,
            hull_dof=int(m.jnt_dofadr[joints[0]]),
            turret_dof=int(m.jnt_dofadr[joints[1]]),
            hull_qpos=int(m.jnt_qposadr[joints[0]]),
            turret_qpos=int(m.jnt_qposadr[joints[1]]),
            hull_actuator=acts[0],
            motor_actuator=acts[1],
            turret_gyro_z=int(m.sensor_adr[sens[0]]) + 2,
            hull_gyro_z=int(m.sensor_adr[sens[1]]) + 2,
            relative_rate=int(m.sensor_adr[sens[2]]),
        )

    def sensor_noise(self) -> dict[str, float]:
        """The MJCF ``noise`` attributes (std, rad/s) of the three rate sensors, by channel."""
        m = self.model
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n) for n in SENSORS]
        return {
            "turret_gyro": float(m.sensor_noise[ids[0]]),
            "hull_gyro": float(m.sensor_noise[ids[1]]),
            "relative_rate": float(m.sensor_noise[ids[2]]),
        }

    def mass_matrix(self) -> np.ndarray:
        """Joint-space mass matrix M (nv x nv, kg m^2 for hinges) at the model's rest pose."""
        d = mujoco.MjData(self.model)
        with installed_callbacks(None, None, warnings=[]):  # mj_forward would call another run's callbacks
            mujoco.mj_forward(self.model, d)
        full = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, d, full)
        return full

    def turret_inertia(self) -> float:
        """Turret inertia about its hinge axis in kg m^2: the joint-space mass matrix entry."""
        return float(self.mass_matrix()[self.turret_dof, self.turret_dof])

    def hull_inertia(self) -> float:
        """Inertia in kg m^2 that the hull drive accelerates: ``1 / (M^-1)[hull, hull]`` at the rest pose.

        A torque tau on ``hull_yaw`` gives the hull ``tau / hull_inertia`` of angular acceleration
        (the turret, on its own bearing, is not dragged along), so the loop's deadbeat rate servo is
        ``tau = hull_inertia * (v_d(t + h) - v_hull) / h``.
        """
        inverse = np.linalg.inv(self.mass_matrix())
        return float(1.0 / inverse[self.hull_dof, self.hull_dof])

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


def _geometry_problems(m: mujoco.MjModel, ids: dict[str, int]) -> list[str]:
    """The one-axis loop's geometry: both hinges and both gyros' z axes vertical at rest (coaxial turret,
    z = azimuth rate), and a turret with inertia about its axis."""
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # positions only: calls no callback
    problems = []
    up = np.array([0.0, 0.0, 1.0])
    for joint in JOINTS:
        axis = d.xaxis[ids[joint]]
        if not np.allclose(axis, up, atol=1e-9):
            problems.append(
                f"joint '{joint}' must turn about the vertical (got axis {np.round(axis, 6).tolist()} at rest)"
            )
    for gyro in ("turret_gyro", "hull_gyro"):
        site = m.sensor_objid[ids[gyro]]
        z = d.site_xmat[site].reshape(3, 3)[:, 2]
        if not np.allclose(z, up, atol=1e-9):
            problems.append(f"sensor '{gyro}' must have its z axis vertical (got {np.round(z, 6).tolist()} at rest)")
    body = m.jnt_bodyid[ids["turret_yaw"]]
    if not m.body_subtreemass[body] > 0.0 or not np.any(m.body_inertia[body] > 0.0):
        problems.append("the turret body must have mass and inertia")
    return problems


def _is_unit_torque_motor(m: mujoco.MjModel, actuator: int) -> bool:
    """True if ``actuator`` applies exactly ctrl N m: fixed gain 1, gear 1, no bias, no dynamics."""
    return (
        m.actuator_gaintype[actuator] == mujoco.mjtGain.mjGAIN_FIXED
        and m.actuator_biastype[actuator] == mujoco.mjtBias.mjBIAS_NONE
        and m.actuator_dyntype[actuator] == mujoco.mjtDyn.mjDYN_NONE
        and m.actuator_gainprm[actuator, 0] * m.actuator_gear[actuator, 0] == 1.0
    )


def _xyzw(wxyz) -> tuple[float, ...]:
    """MuJoCo quaternion (w, x, y, z) as (x, y, z, w)."""
    return (float(wxyz[1]), float(wxyz[2]), float(wxyz[3]), float(wxyz[0]))

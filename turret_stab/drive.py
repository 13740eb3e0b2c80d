"""A compliant drive per axis (``[azimuth.drive]``, ``[elevation.drive]``, or ``[drive]`` on the paper's turret).

Without the table the motor drives the load's joint directly (a rigid drive and an ideal torque source,
as the paper assumes). With it, the drive train is a two-inertia system:

* the motor is a body of its own, ``<joint>_rotor``, on a hinge coaxial with the load's joint, carried
  by the same base body (the hull for azimuth, the turret for elevation), with ``motor_inertia``
  (kg m^2: the rotor's inertia times the gear ratio squared, reflected to the axis) as the hinge's
  armature: a geared motor's inertia acts on its motion relative to the base (the rotor turns N times
  faster than the load relative to the base, and only at the base's own rate with it), so a base
  that turns drags it, as it drags a real drive train;
* the motor actuator acts on the rotor's hinge; with ``torque_bandwidth`` > 0 Hz its torque follows
  the command through a first-order lag ``tau du/dt = u_cmd - u``, ``tau = 1 / (2 pi f)`` (MuJoCo's
  ``filterexact`` actuator dynamics, integrated exactly per step);
* the shaft between rotor and load (gearbox and shafts, reflected to the axis) is a spring of
  ``stiffness`` N m/rad and a damper of ``damping`` N m s/rad on the twist ``q_rotor - q_load``,
  with an optional dead band of total width ``backlash`` rad (the spring and damper act only once
  the play is taken up), applied in ``mjcb_passive`` as equal and opposite joint torques;
* the bearing friction stays between base and load, and the axis's gyro stays on the load.

The loop's J (per-unit-inertia control, the observers, the stability pre-check) is then the load's
plus the motor's: the rigid-body inertia the drive moves at low frequency. The shaft's resonance
(rotor against load) is ``sqrt(k (1/Jm + 1/Jl))`` rad/s; seen from the motor the antiresonance is
``sqrt(k / Jl)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .params import Problems, param

ROTOR_SUFFIX = "_rotor"
"""The rotor's body and joint are named after the load's joint: ``azimuth_rotor``, ``turret_yaw_rotor``."""
MAX_STEP_PHASE = 0.5
"""rad: the shaft's fastest mode may turn at most this far per timestep (omega h), so that the explicit
coupling through the passive callback stays accurate (symplectic Euler is stable up to 2)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class DriveSpec:
    """The drive train of one axis: the motor a body of its own, coupled to the load by a spring and a damper
    with optional backlash, behind an optional torque lag (the module docstring has the model)."""

    motor_inertia: float = param(unit="kg m^2", doc="rotor inertia reflected to the axis (times the gear ratio^2)",
                                 gt=0.0)  # fmt: skip
    stiffness: float = param(unit="N m/rad", doc="drive train stiffness between rotor and load", gt=0.0)
    damping: float = param(0.0, unit="N m s/rad", doc="drive train damping between rotor and load", ge=0.0)
    backlash: float = param(0.0, unit="rad", doc="total free play of the drive train (0: none)", ge=0.0)
    torque_bandwidth: float = param(0.0, unit="Hz", doc="first-order lag of the motor torque (0: ideal)", ge=0.0)

    def check(self, where: str, problems: Problems) -> None:
        if not self.backlash <= 0.1:
            problems.add(f"{where}.backlash", f"out of range (got {self.backlash}, expected at most 0.1 rad)")

    def resonance(self, load_inertia: float) -> float:
        """rad/s: the shaft's mode, rotor against load, ``sqrt(k (1/Jm + 1/Jl))``."""
        return math.sqrt(self.stiffness * (1.0 / self.motor_inertia + 1.0 / load_inertia))

    def check_timestep(self, timestep: float, load_inertia: float, where: str, problems: Problems) -> None:
        """The shaft's mode must be resolved by the timestep (:data:`MAX_STEP_PHASE`)."""
        omega = self.resonance(load_inertia)
        damping_rate = self.damping * (1.0 / self.motor_inertia + 1.0 / load_inertia)
        if not omega * timestep <= MAX_STEP_PHASE or not damping_rate * timestep <= MAX_STEP_PHASE:
            problems.add(
                f"{where}.stiffness",
                f"the shaft's mode ({omega / (2 * math.pi):.4g} Hz, damping rate {damping_rate:.4g} 1/s) is too fast "
                f"for the timestep (got {timestep:g} s, expected omega h and the damping rate times h at most "
                f"{MAX_STEP_PHASE}: a timestep of at most {MAX_STEP_PHASE / max(omega, damping_rate):.3g} s)",
            )


def add_drive(spec, joint: str, motor: str, drive: DriveSpec) -> None:
    """Edit an ``mujoco.MjSpec``: a rotor on a hinge coaxial with ``joint`` (same parent, pose and axis),
    the actuator ``motor`` moved onto it, with the torque lag if any."""
    import mujoco

    load_joint = spec.joint(joint)
    load = load_joint.parent
    base = load.parent
    rotor = base.add_body()
    rotor.name = f"{joint}{ROTOR_SUFFIX}"
    rotor.pos = load.pos.copy()
    rotor.quat = load.quat.copy()
    axis = [float(x) for x in load_joint.axis]
    norm = math.sqrt(sum(x * x for x in axis))
    axis = [x / norm for x in axis]
    # The motor's inertia behind its reduction acts on its angle relative to the base (a rotor of J_r turning
    # N times faster than the load has J_r N^2 on the relative rate, and only J_r on the base's): the hinge's
    # armature, MuJoCo's reflected rotor inertia. The body itself is a token disc (1e-6 of it).
    jm = drive.motor_inertia * 1e-6
    inertia = [jm / 2 * (1.0 + a * a) for a in axis]  # Jm / 2 (E + a a^T): Jm about a, Jm / 2 across it
    off = [jm / 2 * axis[i] * axis[j] for i, j in ((0, 1), (0, 2), (1, 2))]
    rotor.mass = 1e-3
    rotor.ipos = load_joint.pos.copy()
    rotor.fullinertia = [*inertia, *off]
    rotor.explicitinertial = True
    hinge = rotor.add_joint()
    hinge.name = f"{joint}{ROTOR_SUFFIX}"
    hinge.type = mujoco.mjtJoint.mjJNT_HINGE
    hinge.pos = load_joint.pos.copy()
    hinge.axis = load_joint.axis.copy()
    hinge.armature = drive.motor_inertia * (1.0 - 1e-6)  # with the disc, exactly motor_inertia about the axis
    actuator = spec.actuator(motor)
    actuator.target = hinge.name
    if drive.torque_bandwidth > 0.0:
        actuator.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT
        actuator.dynprm = [1.0 / (2.0 * math.pi * drive.torque_bandwidth)] + [0.0] * (len(actuator.dynprm) - 1)
        actuator.actdim = 1

"""MuJoCo's own constraint friction (``mujoco_frictionloss``) under the driven hull.

The constraint solver decides the direction of dry friction from the accelerations it is shown, so
these tests check what the solver sees (the hull's real acceleration), the sign it applies while
the bearing slides, momentum and energy with a free hull, and the creep of its soft "stick".
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import scenario

from turret_stab import run
from turret_stab.loop import ClosedLoop
from turret_stab.model import installed_callbacks

FRICTIONLOSS = {"kind": "mujoco_frictionloss"}
NO_CONTROL = {"controller__num": [0.0], "controller__den": [1.0]}
STILL_HULL = {"hull__amplitude": [0.0], "hull__frequency": [0.0], "hull__phase": [0.0]}


def sliding_run(hull: dict, v0: float, steps: int = 20000, friction: dict | None = None):
    """Turret at absolute rate ``v0`` with a motor torque equal to the friction level, hull driven by
    ``hull`` (so v_r = v0 - v_d stays away from zero). Returns v_r before each step and the
    constraint torque MuJoCo applied in it."""
    s = scenario(
        "paper_fig3_noisefree", duration=2.0, metrics_start=0.0, friction=friction or FRICTIONLOSS, **NO_CONTROL, **hull
    )
    loop = ClosedLoop(s)
    m, d, tm = loop.model, loop.data, loop.turret
    d.qvel[tm.turret_dof] = v0 - d.qvel[tm.hull_dof]

    def control(m_, d_):
        loop.control(m_, d_)  # the hull drive
        d_.ctrl[tm.motor_actuator] = 0.05  # balances the Coulomb level while sliding

    relative, applied = np.empty(steps), np.empty(steps)
    with installed_callbacks(loop.passive, control):
        for k in range(steps):
            relative[k] = d.qvel[tm.turret_dof]
            mujoco.mj_step(m, d)
            applied[k] = d.qfrc_constraint[tm.turret_dof]
    return relative, applied


@pytest.mark.parametrize(
    ("hull", "v0"),
    [
        ({}, 0.055),  # the paper's hull profile: v_r from 0.026 to 0.088 rad/s
        ({"hull__amplitude": [0.2], "hull__frequency": [2.0], "hull__phase": [0.0]}, 0.3),
        ({"hull__amplitude": [0.25], "hull__frequency": [5.0], "hull__phase": [0.0]}, 0.3),
    ],
)
def test_sliding_bearing_friction_opposes_the_relative_rate(hull, v0):
    """With the stiff implicit hull servo used before, the last case had the wrong sign in 37% of
    steps (the solver saw 11x the hull's acceleration); the bound asked for is 99.5% right."""
    relative, applied = sliding_run(hull, v0)
    assert np.min(np.abs(relative)) > 0.02  # really sliding throughout
    right = np.mean(np.sign(applied) == -np.sign(relative))
    assert right > 0.995
    assert right == 1.0  # measured: no wrong sign at all
    assert np.all(np.abs(applied[np.sign(applied) == -np.sign(relative)]) == pytest.approx(0.05, rel=1e-9))


def test_the_constraint_solver_sees_the_hull_acceleration_that_happens():
    """qacc (solved, what the friction constraint was decided on) equals the realized change of
    qvel over the step, for the hull and the turret, at every step of a driven run."""
    s = scenario("paper_fig5_noisefree", duration=0.3, metrics_start=0.0, friction=FRICTIONLOSS)
    loop = ClosedLoop(s)
    m, d, tm = loop.model, loop.data, loop.turret
    h = m.opt.timestep
    worst = 0.0
    with installed_callbacks(loop.passive, loop.control):
        for _ in range(3000):
            before = d.qvel.copy()
            mujoco.mj_step(m, d)
            realized = (d.qvel - before) / h
            scale = max(1e-3, float(np.max(np.abs(realized))))
            worst = max(worst, float(np.max(np.abs(d.qacc - realized))) / scale)
    # Only the implicit turret damping (h * 0.01 / 1 = 1e-6 relative) separates the two.
    assert worst < 1e-5
    del tm


def test_closed_loop_friction_has_the_sign_of_the_relative_rate():
    """In the Fig. 5 loop (noise-free and noisy), the friction column (one step late) has the sign of
    the previous sample's v_r wherever |v_r| > 1e-3 rad/s; before the fix 29% did not."""
    for name in ("paper_fig5_noisefree", "paper_fig5"):
        tr = run(scenario(name, duration=3.0, metrics_start=0.0, friction=FRICTIONLOSS)).trace
        previous = tr.relative_rate[:-1]
        moving = np.abs(previous) > 1e-3
        assert moving.sum() > 0.9 * len(previous)
        assert np.mean(np.sign(tr.friction[1:][moving]) == np.sign(previous[moving])) > 0.995


def test_free_hull_momentum_is_conserved_energy_only_falls_and_sliding_follows_its_closed_form():
    """Hull drive off, turret spinning on the bearing at 0.05 rad/s: the constraint torque is internal,
    so L_z is conserved; kinetic energy never rises; while sliding the relative rate obeys
    dv_r/dt = -(f + c v_r) A (A = (M^-1)[turret, turret]), which stops it at
    t* = ln(1 + c v0 / f) / (c A); then hull and turret turn together at L / (I_hull + I_turret)."""
    s = scenario("paper_fig3_noisefree", duration=2.0, metrics_start=0.0, friction=FRICTIONLOSS, **NO_CONTROL)
    loop = ClosedLoop(s)
    m, d, tm = loop.model, loop.data, loop.turret
    m.actuator_gainprm[tm.hull_actuator, 0] = 0.0  # free hull
    mass = tm.mass_matrix()
    inverse = np.linalg.inv(mass)
    hull, turret = tm.hull_dof, tm.turret_dof
    d.qvel[:] = 0.0
    d.qvel[turret] = v0 = 0.05
    f, c, a = 0.05, 0.01, inverse[turret, turret]
    h = m.opt.timestep

    def momentum() -> float:
        return float(mass[hull] @ d.qvel)

    def energy() -> float:
        return 0.5 * float(d.qvel @ mass @ d.qvel)

    before = momentum()
    energies, relative = [energy()], [v0]
    with installed_callbacks(loop.passive, lambda m_, d_: None):
        for _ in range(15000):
            mujoco.mj_step(m, d)
            energies.append(energy())
            relative.append(float(d.qvel[turret]))
    energies, relative = np.array(energies), np.array(relative)
    assert momentum() == pytest.approx(before, rel=1e-9)
    t = np.arange(len(relative)) * h
    stop = math.log(1 + c * v0 / f) / (c * a)
    sliding = t < 0.95 * stop
    assert np.all(np.diff(energies)[sliding[1:]] < 0.0)  # sliding dissipates at every step
    # stuck, the energy only wanders at the solver's tolerance (measured 7e-8 of it)
    assert np.all(np.diff(energies) <= 1e-6 * energies[1:])
    closed = (v0 + f / c) * np.exp(-c * a * t[sliding]) - f / c
    np.testing.assert_allclose(relative[sliding], closed, atol=1e-5 * v0)
    assert abs(relative[-1]) < 1e-8  # stuck (measured 2.2e-9 rad/s: the soft stick at the solver tolerance)
    common = before / (mass[hull, hull])  # L / (I_hull + I_turret): the turret rides along
    assert d.qvel[hull] == pytest.approx(common, rel=1e-6)


@pytest.mark.parametrize("torque", [0.03, 0.049])
def test_stick_creeps_at_the_soft_constraint_rate(torque):
    """Below the friction level the bearing sticks, but MuJoCo's friction constraint is soft: it creeps
    at v = (1 - d) / d * a0 * d_max * tc / 2 (d = 0.9, d_max = 0.95, tc = 2 h, a0 the unconstrained
    relative acceleration). The bound stated in the README: under 6e-7 rad/s (0.6 urad per second)
    at 0.049 of 0.05 N m. Measured 3.17e-7 and 5.18e-7 rad/s."""
    s = scenario(
        "paper_fig3_noisefree",
        duration=1.0,
        metrics_start=0.0,
        friction={**FRICTIONLOSS, "damping": 0.0},
        **NO_CONTROL,
        **STILL_HULL,
    )
    loop = ClosedLoop(s)
    m, d, tm = loop.model, loop.data, loop.turret

    def control(m_, d_):
        loop.control(m_, d_)
        d_.ctrl[tm.motor_actuator] = torque

    with installed_callbacks(loop.passive, control):
        mujoco.mj_step(m, d, nstep=2000)
        start = float(d.qpos[tm.turret_qpos])
        mujoco.mj_step(m, d, nstep=10000)
        creep = float(d.qpos[tm.turret_qpos]) - start  # rad over 1 s
    a0 = torque * np.linalg.inv(tm.mass_matrix())[tm.turret_dof, tm.turret_dof]
    predicted = (1 - 0.9) / 0.9 * a0 * 0.95 * (2 * m.opt.timestep) / 2
    assert creep == pytest.approx(predicted, rel=0.01)
    assert 0 < creep < 6e-7


@pytest.mark.parametrize(("torque", "sticks"), [(0.03, True), (0.045, True), (0.06, False), (0.1, False)])
def test_frictionloss_sticks_below_its_level_and_slides_above(torque, sticks):
    """Hull still, constant motor torque: below 0.05 N m the turret stays (creep only); above it
    accelerates at (torque - 0.05) - 0.01 v (frictionloss and damping)."""
    s = scenario("paper_fig3_noisefree", duration=0.5, metrics_start=0.0, friction=FRICTIONLOSS, **STILL_HULL)
    loop = ClosedLoop(s)
    tm = loop.turret
    loop.data.qvel[:] = 0.0

    def constant_torque(m, d):
        loop.control(m, d)
        d.ctrl[tm.motor_actuator] = torque

    with installed_callbacks(loop.passive, constant_torque):
        mujoco.mj_step(loop.model, loop.data, nstep=3000)
    rate = float(loop.data.qvel[tm.turret_dof])
    t = 3000 * loop.model.opt.timestep
    if sticks:
        assert abs(rate) < 1e-6
    else:  # v(t) = (torque - 0.05) / 0.01 (1 - exp(-0.01 t)), the turret inertia being 1
        assert rate == pytest.approx((torque - 0.05) / 0.01 * (1 - math.exp(-0.01 * t)), rel=2e-3)


def test_the_friction_column_includes_the_damping_torque_with_the_sign_of_the_relative_rate():
    """With ``frictionloss = 0`` the only bearing torque is MuJoCo's damper, ``-damping * v_r`` on the
    turret, computed from the same qvel the sample reads: the column is ``damping * v_r`` exactly."""
    damped = {"kind": "mujoco_frictionloss", "frictionloss": 0.0, "damping": 0.3}
    tr = run(scenario("paper_fig5_noisefree", duration=0.5, metrics_start=0.0, friction=damped)).trace
    assert np.max(np.abs(tr.relative_rate)) > 0.02  # the hull drags the bearing (measured 0.028 rad/s)
    np.testing.assert_allclose(tr.friction, 0.3 * tr.relative_rate, rtol=1e-9, atol=1e-12)

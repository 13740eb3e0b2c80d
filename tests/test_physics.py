"""Physics of the MJCF model and the friction callback."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import scenario

from turret_stab import run
from turret_stab.friction import PaperFriction
from turret_stab.loop import ClosedLoop, installed_callbacks
from turret_stab.model import TurretModel

FRICTIONLESS = {"friction__coulomb": 0.0, "friction__viscous": 0.0, "friction__stribeck": 0.0}
NO_CONTROL = {"controller__num": [0.0], "controller__den": [1.0]}


def test_turret_inertia_is_exactly_one():
    tm = TurretModel.load("turret_azimuth", 1e-4)
    assert tm.turret_inertia() == pytest.approx(1.0, abs=1e-12)


def test_frictionless_uncontrolled_turret_stays_still_while_hull_swings():
    s = scenario(
        "paper_fig3_noisefree",
        duration=2.0,
        metrics_start=0.0,
        hull__amplitude=[0.3],
        hull__frequency=[1.0],
        hull__phase=[0.0],
        **FRICTIONLESS,
        **NO_CONTROL,
    )
    result = run(s)
    hull = result.trace.hull_rate
    assert np.max(np.abs(hull)) > 0.29  # the hull really swings
    assert np.max(np.abs(result.trace.rate)) < 1e-9
    assert np.max(np.abs(result.trace.relative_rate + hull)) < 1e-9
    assert not np.any(result.trace.friction) and not np.any(result.trace.control)  # nothing applied, from sample 0


@pytest.mark.parametrize("relative_rate", [-0.3, -0.01, -1e-4, 0.0, 2e-5, 0.004, 0.05, 1.0])
def test_friction_torque_in_qfrc_passive_is_eq22(relative_rate):
    loop = ClosedLoop(scenario("paper_fig3_noisefree"))
    m, d = loop.model, loop.data
    dof = loop.turret.turret_dof
    d.qvel[:] = 0.0
    d.qvel[dof] = relative_rate
    with installed_callbacks(loop.passive, loop.control):
        mujoco.mj_forward(m, d)
    expected = (0.05 + 0.01 * abs(relative_rate) + 0.01 * math.exp(-138 * abs(relative_rate))) * np.sign(relative_rate)
    assert d.qfrc_passive[dof] == pytest.approx(-expected, abs=1e-15)
    assert d.qfrc_passive[loop.turret.hull_dof] == 0.0  # a joint torque: no direct hull term
    assert PaperFriction().torque(relative_rate) == pytest.approx(expected, abs=1e-15)


def test_friction_reaction_reaches_the_hull_and_conserves_angular_momentum():
    """Free hull (drive off), spinning turret: friction is internal, so total L_z is conserved."""
    loop = ClosedLoop(scenario("paper_fig3_noisefree", **NO_CONTROL))
    m, d = loop.model, loop.data
    m.actuator_gainprm[loop.turret.hull_actuator, 0] = 0.0  # the hull drive applies no torque
    hull, turret = loop.turret.hull_dof, loop.turret.turret_dof
    d.qvel[:] = [0.0, 0.5]

    def momentum() -> float:
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        return float(full[hull] @ d.qvel)  # generalized momentum of the absolute hull angle

    with installed_callbacks(loop.passive, loop.control):
        before = momentum()
        mujoco.mj_step(m, d, nstep=5000)
        after = momentum()
    assert before == pytest.approx(0.5, rel=1e-12)  # I_turret * 0.5
    assert after == pytest.approx(before, rel=1e-9)
    assert d.qvel[turret] < 0.5 - 0.02  # friction slowed the relative motion ...
    assert d.qvel[hull] > 1e-7  # ... and dragged the hull along


@pytest.mark.parametrize("name", ["paper_fig3", "paper_fig4", "paper_fig5"])
def test_hull_follows_its_command_up_to_the_turret_reaction(name):
    """Deadbeat hull servo: at each sample the hull rate is v_d minus what the turret's reaction
    u - Fr did over the step, -h (u - Fr) / I_hull (closed form, about 1e-10 rad/s)."""
    from conftest import paper_run

    result = paper_run(name)
    tr = result.trace
    h = result.scenario.sim.timestep
    inertia = TurretModel.load("turret_azimuth", h).hull_inertia()
    assert inertia == pytest.approx(1e5, rel=1e-12)  # the hull body's Izz; the turret rides on its bearing
    error = tr.hull_rate - tr.hull_rate_command
    predicted = -h * (tr.control - tr.friction) / inertia
    np.testing.assert_allclose(error[1:], predicted[:-1], rtol=1e-4, atol=1e-16)
    # measured 8e-11 rad/s (paper_fig3); the stiff velocity servo used before gave 2.35e-6
    assert result.metrics["hull_tracking_error"] < 3e-10


class _FailingFriction:
    """Raises inside the passive callback after a number of calls."""

    coulomb_level = 0.05

    def __init__(self, calls: int) -> None:
        self.calls = calls

    def torque(self, relative_rate: float) -> float:
        self.calls -= 1
        if self.calls < 0:
            raise ZeroDivisionError("injected failure")
        return 0.0


def test_callbacks_are_removed_after_a_run_and_after_an_exception_inside_it():

    assert mujoco.get_mjcb_passive() is None and mujoco.get_mjcb_control() is None
    s = scenario("paper_fig3_noisefree", duration=0.2, metrics_start=0.0)
    run(s)
    assert mujoco.get_mjcb_passive() is None and mujoco.get_mjcb_control() is None
    with pytest.raises(ZeroDivisionError, match="injected failure"):
        run(s.replace_axis(friction=_FailingFriction(100)))
    assert mujoco.get_mjcb_passive() is None and mujoco.get_mjcb_control() is None


def test_the_mass_matrix_is_kept_per_model_and_follows_its_bodies():
    """mass_matrix() is computed once per model (a copy each call, which a caller may change) and again when a
    body's mass or inertia changes: doubling the turret body's Izz adds it to M[az, az] (the paper's model:
    J = 1 kg m^2 from the body's Izz alone)."""
    tm = TurretModel.load("turret_azimuth", 1e-4)
    first = tm.mass_matrix()
    first[0, 0] = 1e9
    assert tm.mass_matrix()[tm.turret_dof, tm.turret_dof] == pytest.approx(1.0, rel=1e-12)
    body = tm.model.jnt_bodyid[tm.axes[0].joint]
    izz = float(tm.model.body_inertia[body][2])
    tm.model.body_inertia[body][2] = 2 * izz
    assert tm.mass_matrix()[tm.turret_dof, tm.turret_dof] == pytest.approx(1.0 + izz, rel=1e-9)

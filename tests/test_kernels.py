"""The kernels as pure functions, at the boundaries a loop run rarely hits exactly (zero rates, the
torque limits), against values written out by hand."""

from __future__ import annotations

import math

import pytest

from turret_stab import kernels
from turret_stab.kernels import SIGN_COMMAND, SIGN_MEASURED, SIGN_SMOOTH, compensation_sign, compensation_torque


@pytest.mark.parametrize(
    ("mode", "v_rm", "v_dm", "expected"),
    [
        (SIGN_MEASURED, 0.0, 5.0, 0.0), (SIGN_MEASURED, 1e-300, 0.0, 1.0), (SIGN_MEASURED, -1e-300, 0.0, -1.0),
        (SIGN_COMMAND, 5.0, 0.0, 0.0), (SIGN_COMMAND, 0.0, 1e-300, -1.0), (SIGN_COMMAND, 0.0, -1e-300, 1.0),
        (SIGN_SMOOTH, 0.0, 1.0, 0.0), (SIGN_SMOOTH, 1e-3, 0.0, math.tanh(0.5)),
        (SIGN_SMOOTH, -4e-3, 0.0, math.tanh(-2.0)),
    ],
)  # fmt: skip
def test_the_sign_sources_at_zero_and_either_side(mode, v_rm, v_dm, expected):
    """s(0) = 0 for the measured and the commanded sign (the commanded relative rate is -v_d)."""
    assert compensation_sign(mode, v_rm, 2e-3, v_dm) == expected


def test_the_compensation_is_signed_only_for_a_coulomb_level():
    assert compensation_torque(0.05, -1.0, True) == -0.05
    assert compensation_torque(0.05, 0.0, True) == 0.0
    assert compensation_torque(-0.03, 1.0, False) == -0.03 == compensation_torque(-0.03, -1.0, False)


def test_paper_friction_is_zero_at_rest_and_eq22_either_side():
    assert kernels.paper_friction(0.05, 0.01, 0.01, 138.0, 0.0) == 0.0
    v = 2e-3
    eq22 = 0.05 + 0.01 * v + 0.01 * math.exp(-138.0 * v)
    assert kernels.paper_friction(0.05, 0.01, 0.01, 138.0, v) == eq22
    assert kernels.paper_friction(0.05, 0.01, 0.01, 138.0, -v) == -eq22


def test_the_difference_equation_clamps_at_the_limits_and_updates_with_the_applied_output():
    """Order 1, b = [2, 1], a = [1, -0.5], w = [1, -0.2]: y = 2 e + z; z' = 1 e + 0.5 y inside the limits,
    z' = 1 e + 0.5 y_a - 0.2 (y_a - y) while clamped."""
    c, z = [2.0, 1.0, 1.0, -0.5, 1.0, -0.2], [0.25]
    assert kernels.tdf2_update(c, 0, 2, z, 0, 1, 1.0, -1.0, 1.0) == 1.0  # 2.25 clamped to the high limit
    assert z == [pytest.approx(1.0 + 0.5 * 1.0 - 0.2 * (1.0 - 2.25), rel=1e-15)]
    assert kernels.tdf2_update(c, 0, 2, z, 0, 1, -2.0, -1.0, 1.0) == -1.0  # -2.25 clamped to the low limit
    assert z == [pytest.approx(-2.0 + 0.5 * -1.0 - 0.2 * (-1.0 + 2.25), rel=1e-15)]
    assert kernels.tdf2_update(c, 0, 2, z, 0, 1, 1.5, -1.0, 1.0) == 0.25  # inside: not clamped
    assert z == [pytest.approx(1.5 + 0.5 * 0.25, rel=1e-15)]
    assert kernels.tdf2_update([3.0], 0, 1, [], 0, 0, 2.0, -math.inf, math.inf) == 6.0  # order 0: a gain


def test_observer_update_dispatches_each_kind_to_its_own_update():
    """The compiled backend's dispatch (the Python backend calls OBSERVER_UPDATES directly)."""
    p = {0: [20.0, 1e-3, 2.0], 1: [90.0, 1800.0, 1e-3, 2.0], 2: [20.0, 1.5, 1e-3, 2.0],
         3: [1e-3, 2.0, 1.0, 0.1, 0.1, 1.0, -0.8], 4: [400.0, 4e4, 1e-3, 2.0]}  # fmt: skip
    x0 = {0: [0.01, math.nan, 0.2, 1.0, 1.0], 1: [0.01, 0.1, 0.2, 1.0], 2: [0.01, math.nan, 0.3, 0.2, 1.0],
          3: [0.0, math.nan, 0.2, 1.0, 0.05], 4: [0.0, 0.1, 0.02, 0.2]}  # fmt: skip
    for kind, update in enumerate(kernels.OBSERVER_UPDATES):
        direct, dispatched = list(x0[kind]), list(x0[kind])
        update(p[kind], direct, 0.3, 0.25, -1.0)
        kernels.observer_update(kind, p[kind], dispatched, 0.3, 0.25, -1.0)
        assert repr(dispatched) == repr(direct) != repr(x0[kind]), kind

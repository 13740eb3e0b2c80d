"""The MuJoCo loop against the independent plain integration (turret_stab.reference); timestep convergence."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario

from turret_stab import reference, run
from turret_stab.scenario import Scenario


def window_rms(x: np.ndarray, s: Scenario) -> float:
    t = np.arange(len(x)) * s.sim.period
    return float(np.sqrt(np.mean(x[t >= s.metrics_start] ** 2)))


@pytest.mark.parametrize(
    ("name", "feedback", "compensated"),
    [
        ("paper_fig3_noisefree", "measured", ""),
        ("paper_fig5_noisefree", "measured", "obs2"),
        ("paper_fig5_noisefree", "observer:obs2", "obs2"),
        ("paper_fig5_noisefree", "measured", "obs1"),
        ("paper_fig3", "measured", ""),
        ("paper_fig5", "observer:obs2", "obs2"),
    ],
)
def test_mujoco_loop_agrees_with_plain_integration(name, feedback, compensated):
    """Required: noise-free within 2%. Seen: 2e-5 relative; 0.5% is asserted so wiring slips show.

    With noise both see the same noise sequence, so they agree as closely. Each observer reaches the
    rate through the compensation (observer 1, then observer 2).
    """
    s = scenario(name, duration=4.0, metrics_start=1.0, controller__feedback=feedback,
                 compensation__observer=compensated)  # fmt: skip
    mujoco_rms = run(s).metrics["rate_rms"]
    reference_rms = window_rms(reference.integrate(s), s)
    assert mujoco_rms == pytest.approx(reference_rms, rel=0.005)


def test_a_hull_starting_at_rest_agrees_with_plain_integration_from_a_zero_sign():
    """Zero phases: v_r = 0 exactly at t = 0, so both observers start from s(v_r) = 0."""
    for observer in ("obs1", "obs2"):
        s = scenario("paper_fig5_noisefree", duration=1.0, metrics_start=0.2, hull__phase=[0.0, 0.0, 0.0],
                     compensation__observer=observer)  # fmt: skip
        result, plain = run(s), reference.integrate(s)
        assert result.trace.relative_rate[0] == 0.0
        early = np.abs(result.trace.rate[:100] - plain[:100])  # the first 10 ms, sample by sample
        assert np.max(early) < 1e-12  # measured 1.6e-13; no friction at v_r = 0 (6e-6 rad/s per step if there were)
        assert result.metrics["rate_rms"] == pytest.approx(window_rms(plain, s), rel=0.005)


@pytest.mark.parametrize("name", ["paper_fig3_noisefree", "paper_fig5_noisefree"])
def test_halving_the_timestep_changes_rate_rms_by_less_than_5_percent(name):
    coarse = run(scenario(name, duration=4.0, metrics_start=1.0)).metrics["rate_rms"]
    fine = run(scenario(name, duration=4.0, metrics_start=1.0, sim__timestep=5e-5)).metrics["rate_rms"]
    assert fine == pytest.approx(coarse, rel=0.05)

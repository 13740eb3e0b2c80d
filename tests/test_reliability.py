"""Reliability: divergence, interrupts, atomic outputs, restored global state, determinism."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import SCENARIOS, doc, scenario

from turret_stab import run
from turret_stab.cli import main
from turret_stab.loop import ClosedLoop, SimulationError
from turret_stab.stability import closed_loop_poles
from turret_stab.trace import TraceKeeper

UNSTABLE = {"controller__num": [1.509e8, 1.509e8 * 103.6]}  # 1000x the paper's gain


def short_toml(tmp_path: Path, name: str = "paper_fig5", **replace: str) -> Path:
    text = (SCENARIOS / f"{name}.toml").read_text()
    text = text.replace("duration = 10.0", replace.pop("duration", "duration = 0.5"))
    text = text.replace("metrics_start = 2.0", "metrics_start = 0.1")
    for old, new in replace.items():
        text = text.replace(old, new)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_stability_precheck_poles_match_the_characteristic_polynomial():
    """Measured feedback: poles are the roots of A(z)(z - 1) + T B(z) (plant T / (z - 1))."""
    from turret_stab.controller import tustin

    for overrides in ({}, UNSTABLE, {"sim__control_period": 1e-3}):
        s = scenario("paper_fig3", **overrides)
        b, a = tustin(s.controller.num, s.controller.den, s.sim.period)
        char = np.polyadd(np.polymul(a, [1.0, -1.0]), s.sim.period * b)
        expected = np.sort_complex(np.roots(char))
        assert np.sort_complex(closed_loop_poles(s).poles) == pytest.approx(expected, abs=1e-9)
    assert closed_loop_poles(scenario("paper_fig3")).stable
    assert not closed_loop_poles(scenario("paper_fig3", **UNSTABLE)).stable


def test_without_control_the_plants_integrator_on_the_unit_circle_counts_as_stable():
    """C(s) = 0: the closed loop is the plant T / (z - 1) alone, one pole at exactly z = 1; a gain of
    1e-3 moves it just inside; a negative gain just outside (UNSTABLE)."""
    s = scenario("paper_fig3_noisefree", controller__num=[0.0], controller__den=[1.0])
    report = closed_loop_poles(s)
    assert report.max_magnitude == pytest.approx(1.0, abs=1e-12) and report.stable
    assert closed_loop_poles(scenario("paper_fig3_noisefree", controller__num=[1e-3], controller__den=[1.0])).stable
    negative = closed_loop_poles(scenario("paper_fig3_noisefree", controller__num=[-1e-3], controller__den=[1.0]))
    assert negative.max_magnitude == pytest.approx(1.0 + 1e-7, rel=1e-9) and not negative.stable


def test_unstable_gain_is_refused_with_the_pole_magnitude(tmp_path, capsys):
    path = short_toml(tmp_path, "paper_fig3", **{"num = [1.509e5, 15633240.0]": "num = [1.509e8, 15633240000.0]"})
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "UNSTABLE" in err and "|z| = 1.299" in err and "--allow-unstable" in err
    assert not (tmp_path / "out").exists()
    # --force only replaces the output folder: the unstable loop is still refused
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--force"]) == 2
    assert "UNSTABLE" in capsys.readouterr().err


def test_an_allowed_unstable_run_diverges_with_exit_3_and_writes_nothing(tmp_path, capsys):
    path = short_toml(tmp_path, "paper_fig3", **{"num = [1.509e5, 15633240.0]": "num = [1.509e8, 15633240000.0]"})
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--allow-unstable"]) == 3
    err = capsys.readouterr().err
    assert "running anyway: --allow-unstable" in err
    assert "diverged at t = " in err and "no results written" in err
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out*"))


def test_diverged_run_keeps_the_partial_trace_for_the_api_caller():
    with pytest.raises(SimulationError) as exc:
        run(scenario("paper_fig3", duration=2.0, metrics_start=0.0, **UNSTABLE))
    err = exc.value
    assert 0 < err.time < 0.1 and err.signal in ("rate/v", "control/u")
    assert err.trace is not None and 0 < len(err.trace) < 1000
    assert err.trace.time[-1] == pytest.approx(err.time, abs=1e-4)
    assert np.all(np.isfinite(err.trace.rate[:-1]))  # every sample up to the failure is there ...
    last = err.trace.rate[-1] if err.signal == "rate/v" else err.trace.control[-1]
    limit = 1e3 if err.signal == "rate/v" else 1e6
    assert not abs(last) <= limit  # ... and the last one is the sample that broke the limit


def test_a_saturated_unstable_loop_trips_the_rate_limit_at_the_time_of_its_last_sample():
    """The 1000x gain of the wrong sign (positive feedback) with the motor saturated at 5e5 N m (below the 1e6 N m
    control limit): at the limit v grows by T L / J = 50 rad/s per sample, passes 1e3 rad/s first, and the error
    names the time of the sample that broke it. (With the right sign the saturated loop is a bounded chatter
    at the limits: the anti-windup keeps the controller's own poles stable while it is clamped.)"""
    wrong = {"controller__num": [-1.509e8, -1.509e8 * 103.6]}
    s = scenario("paper_fig3_noisefree", duration=2.0, metrics_start=0.0, controller__torque_limit=5e5, **wrong)
    with pytest.raises(SimulationError) as exc:
        run(s)
    err = exc.value
    assert err.signal == "rate/v" and abs(err.trace.rate[-1]) > 1e3 >= np.max(np.abs(err.trace.rate[:-1]))
    assert err.trace.rate[-1] - err.trace.rate[-2] == pytest.approx(1e-4 * 5e5, rel=1e-4)
    assert err.time == pytest.approx((len(err.trace) - 1) * 1e-4, abs=1e-12)
    assert f"diverged at t = {err.time:.6g} s: rate/v = " in str(err) and str(err).endswith("rad/s (limit 1000)")
    assert "(|v| > 1e3 rad/s)" in doc("running.md")  # the limit, as documented
    chatter = run(scenario("paper_fig3_noisefree", duration=0.5, metrics_start=0.0, controller__torque_limit=5e5,
                           **UNSTABLE)).trace.rate  # fmt: skip
    assert np.max(np.abs(chatter)) < 1e3


def test_mujoco_instability_is_caught_not_silently_reset(tmp_path, monkeypatch):
    """A stiff spring on the hull hinge under explicit RK4 (h w = 3, beyond RK4's 2.8) makes MuJoCo
    warn and reset the state; the hull rate is not a sampled signal, so only the warning tells. The
    warning's text goes into the error, not into MUJOCO_LOG.TXT in the working directory."""
    monkeypatch.chdir(tmp_path)
    loop = ClosedLoop(scenario("paper_fig3", duration=0.5, metrics_start=0.0))
    loop.model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    loop.model.jnt_stiffness[mujoco.mj_name2id(loop.model, mujoco.mjtObj.mjOBJ_JOINT, "hull_yaw")] = 1e14
    keeper = TraceKeeper(loop.n_samples, [])
    with pytest.raises(SimulationError, match=r"unstable") as exc:
        loop.run(sinks=[keeper.add])
    assert exc.value.signal in ("mujoco reset", "mjWARN_BADQACC", "mjWARN_BADQVEL")
    assert "(MuJoCo: Nan, Inf or huge value" in str(exc.value)
    assert mujoco.get_mjcb_control() is None and mujoco.get_mju_user_warning() is None
    assert list(tmp_path.iterdir()) == []


@pytest.mark.processes
def test_sigint_part_way_leaves_no_output_folder(tmp_path):
    _interrupt(tmp_path, signal.SIGINT, 130)


@pytest.mark.processes
def test_sigterm_part_way_leaves_no_output_folder(tmp_path):
    _interrupt(tmp_path, signal.SIGTERM, 128 + signal.SIGTERM)


def default_signals() -> None:
    """A child's preexec_fn: the four signals at their defaults, whatever this process inherited (a background
    job of a shell without job control ignores SIGINT and SIGQUIT, ``nohup`` SIGHUP)."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(sig, signal.SIG_DFL)


def wait_for(condition, what: str, timeout: float = 120.0) -> None:
    """Poll ``condition()`` until it holds (a hang guard, not a speed bound)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what} never happened"
        time.sleep(0.02)


def assert_stopped(proc: subprocess.Popen, err: str, code: int) -> None:
    """Exit code ``code`` with one line on stderr saying so, and no traceback."""
    assert proc.returncode == code, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    what = "interrupted" if code == 130 else f"stopped by {signal.Signals(code - 128).name}"
    assert [line for line in err.splitlines() if line.startswith("turret-stab:")] == [
        f"turret-stab: {what}; no results written"
    ], err


def _interrupt(tmp_path: Path, sig: int, code: int) -> None:
    """``sig`` while the run is writing its recording, block by block (observed, not guessed from a delay)."""
    path = short_toml(tmp_path, duration="duration = 600.0")  # minutes on either backend
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "turret_stab", "run", str(path), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )

    def recording() -> bool:
        assert proc.poll() is None, proc.communicate()
        return any(p.stat().st_size > 0 for p in tmp_path.glob(".out.partial-*/recording.rrd"))

    wait_for(recording, "the run's first block")
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert_stopped(proc, err, code)
    assert not out.exists()
    assert not list(tmp_path.glob(".out*")), list(tmp_path.iterdir())


def test_non_empty_out_is_refused_unless_forced(tmp_path, capsys):
    path = short_toml(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    assert main(["run", str(path), "--out", str(out), "--no-recording", "--no-figures"]) == 2
    assert "not empty" in capsys.readouterr().err and (out / "keep.txt").exists()
    assert main(["run", str(path), "--out", str(out), "--no-recording", "--no-figures", "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "provenance.json", "scenario.toml"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["run", str(path), "--out", str(empty), "--no-recording", "--no-figures"]) == 0


class _Interrupting:
    coulomb_level = 0.05

    def __init__(self) -> None:
        self.calls = 0

    def torque(self, relative_rate: float) -> float:
        self.calls += 1
        if self.calls > 500:
            raise KeyboardInterrupt
        return 0.0


def test_callbacks_are_restored_after_keyboard_interrupt_to_what_they_were():
    def outer_passive(m, d):
        pass

    mujoco.set_mjcb_passive(outer_passive)
    try:
        s = scenario("paper_fig3", duration=0.5, metrics_start=0.0).replace_axis(friction=_Interrupting())
        with pytest.raises(KeyboardInterrupt):
            run(s)
        assert mujoco.get_mjcb_passive() is outer_passive
        assert mujoco.get_mjcb_control() is None
    finally:
        mujoco.set_mjcb_passive(None)


@pytest.mark.processes
def test_metrics_are_byte_identical_across_processes_and_in_process(tmp_path):
    path = short_toml(tmp_path)
    for out in ("a", "b"):
        subprocess.run(
            [sys.executable, "-m", "turret_stab", "run", str(path), "--out", str(tmp_path / out), "--no-figures"],
            check=True,
            capture_output=True,
        )
    a = (tmp_path / "a" / "metrics.json").read_bytes()
    assert a == (tmp_path / "b" / "metrics.json").read_bytes()
    first, second = run(path), run(path)  # two runs in one process
    assert json.loads(a) == first.metrics == second.metrics


def test_two_threads_cannot_run_at_once_and_the_callbacks_are_restored(monkeypatch):
    """MuJoCo's callbacks are one per process: the second of two simultaneous runs in one process is
    refused with a ConcurrentRunError that says to use processes; the first is unharmed."""
    import threading

    from turret_stab import ConcurrentRunError, model

    monkeypatch.setattr(model, "MUJOCO_LOCK_TIMEOUT", 0.05)
    # long enough (0.3 s compiled) that the second run asks for the callbacks while the first holds them
    s = scenario("paper_fig3", duration=10.0, metrics_start=0.0)
    alone = run(s).metrics
    for _ in range(3):
        results, errors = [], []

        def go(results=results, errors=errors):
            try:
                results.append(run(s))
            except Exception as exc:
                errors.append(exc)

        threads = [threading.Thread(target=go) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert len(results) == 1 and len(errors) == 1, errors
        assert isinstance(errors[0], ConcurrentRunError) and "separate processes" in str(errors[0])
        assert results[0].metrics == alone
        assert mujoco.get_mjcb_passive() is None and mujoco.get_mjcb_control() is None


def test_an_observer_estimate_at_the_documented_1e6_limit_is_kept_and_beyond_it_diverges():
    """docs/running.md: an estimate "> 1e6" is a divergence. Observer 1 starts at its ``initial`` (sample 0)."""
    assert "observer estimate (> 1e6)" in doc("running.md")
    watching = {"name": "o", "kind": "reduced_order", "gain": 20.0}
    at_limit = scenario(
        "paper_fig3_noisefree", duration=0.01, metrics_start=0.0, observer=[{**watching, "initial": 1e6}]
    )
    assert run(at_limit).trace.first.estimate["o"][0] == 1e6
    beyond = scenario("paper_fig3_noisefree", duration=0.01, metrics_start=0.0,
                      observer=[{**watching, "initial": 1.000001e6}])  # fmt: skip
    with pytest.raises(SimulationError, match=re.escape("diverged at t = 0 s: friction/estimate/o = 1e+06 N m")):
        run(beyond)

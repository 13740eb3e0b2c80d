"""Output folders under attack: unusable paths, concurrent writers, symlinks, modes, write errors.

Every refusal is exit 2 with one line naming the problem, and leaves nothing on disk.
"""

from __future__ import annotations

import errno
import json
import multiprocessing
import os
import stat
from pathlib import Path

import pytest
from conftest import SCENARIOS

from turret_stab import outputs
from turret_stab.cli import main

FAST = ["--no-recording", "--no-figures"]


def short_scenario(folder: Path, name: str = "short", seed: int = 1) -> Path:
    text = (SCENARIOS / "paper_fig5.toml").read_text()
    text = text.replace("duration = 10.0", "duration = 0.05").replace("metrics_start = 2.0", "metrics_start = 0.0")
    text = text.replace('name = "paper-fig5"', f'name = "{name}"').replace("seed = 1", f"seed = {seed}")
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A working directory of its own, holding the scenario in inputs/."""
    (tmp_path / "inputs").mkdir()
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _file_parent(w: Path) -> str:
    (w / "plain_file").write_text("x")
    return str(w / "plain_file" / "out")


def _dangling(w: Path) -> str:
    (w / "link").symlink_to(w / "nowhere")
    return str(w / "link")


def _fail_mkdtemp(code: int):
    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code), kwargs.get("dir", ""))

    return fail


def _fail_write(code: int):
    def fail(metrics, path):
        path.write_text("{")  # something was written before the disk filled up
        raise OSError(code, os.strerror(code), str(path))

    return fail


# (case, --out given the working dir, patch (module attribute, replacement) or None, words in the message)
UNUSABLE = [
    ("empty", lambda w: "", None, "--out is empty"),
    ("dot", lambda w: ".", None, "is the working directory"),
    ("dotdot", lambda w: "..", None, "is the working directory or contains it"),
    ("parent_is_a_file", _file_parent, None, "is a file, not a folder"),
    ("proc", lambda w: "/proc/turret_stab_out", None, "cannot write --out"),
    ("name_too_long", lambda w: "x" * 250, None, "name too long (got 250 bytes, expected at most 237"),
    ("dangling_symlink", _dangling, None, "is a symbolic link to"),
    ("mount_point", lambda w: "/proc", None, "is a mount point"),
    ("read_only_fs", lambda w: "new/out", ("tempfile.mkdtemp", _fail_mkdtemp(errno.EROFS)), "Read-only file system"),
    ("disk_full", lambda w: "new/out", ("write_metrics", _fail_write(errno.ENOSPC)), "No space left on device"),
    ("contains_the_scenario", lambda w: "inputs", None, "an input of this command"),
    ("shipped_folder", lambda w: str(SCENARIOS), None, "an input of every command"),
]


@pytest.mark.parametrize(("case", "out", "patch", "words"), UNUSABLE, ids=[c[0] for c in UNUSABLE])
def test_unusable_out_is_exit_2_one_line_nothing_left(workdir, monkeypatch, capsys, case, out, patch, words):
    scenario = short_scenario(workdir / "inputs")
    target = out(workdir)
    if patch is not None:
        name, replacement = patch
        module, attr = (outputs.tempfile, "mkdtemp") if name == "tempfile.mkdtemp" else (outputs, name)
        monkeypatch.setattr(module, attr, replacement)
    before = listing(workdir)
    code = main(["run", str(scenario), "--out", target, "--force", *FAST])
    err = capsys.readouterr().err
    assert code == 2, err
    assert words in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert listing(workdir) == before  # no partial folder, lock, created parent or stray file


@pytest.mark.processes
def test_two_commands_on_one_out_never_both_succeed():
    """20 times, two processes write the same --out at the same moment: one succeeds and --out holds
    its result; the other exits 2 (lock held, or the winner's folder is already there)."""
    import tempfile

    ctx = multiprocessing.get_context("fork")  # the test process holds no MuJoCo callbacks here
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        scenarios = [short_scenario(root, name=f"writer_{i}", seed=i + 1) for i in range(2)]
        for rep in range(20):
            out = root / f"out{rep}"
            barrier = ctx.Barrier(2)
            codes = ctx.Array("i", [-1, -1])
            procs = [ctx.Process(target=_write, args=(barrier, codes, i, scenarios[i], out)) for i in range(2)]
            for p in procs:
                p.start()
            for p in procs:
                p.join(60)
            assert sorted(codes) == [0, 2], (rep, list(codes))
            winner = list(codes).index(0)
            assert json.loads((out / "metrics.json").read_text())["scenario"] == f"writer_{winner}"
            assert sorted(p.name for p in root.iterdir() if p.name.startswith(f".out{rep}")) == []


def _write(barrier, codes, i: int, scenario: Path, out: Path) -> None:
    import contextlib
    import io

    barrier.wait()
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        codes[i] = main(["run", str(scenario), "--out", str(out), *FAST])


def test_a_symlinked_out_is_written_through(workdir):
    scenario = short_scenario(workdir / "inputs")
    (workdir / "real").mkdir()
    (workdir / "real" / "old.txt").write_text("old")
    (workdir / "link").symlink_to(workdir / "real")
    assert main(["run", str(scenario), "--out", "link", "--force", *FAST]) == 0
    assert (workdir / "link").is_symlink() and os.readlink(workdir / "link") == str(workdir / "real")
    assert sorted(p.name for p in (workdir / "real").iterdir()) == ["metrics.json", "provenance.json", "scenario.toml"]
    assert sorted(p.name for p in workdir.iterdir()) == ["inputs", "link", "real"]


def test_new_folders_follow_the_umask_and_a_replaced_folder_keeps_its_mode(workdir):
    scenario = short_scenario(workdir / "inputs")
    old = os.umask(0o027)
    try:
        assert main(["run", str(scenario), "--out", "fresh", *FAST]) == 0
        assert stat.S_IMODE((workdir / "fresh").stat().st_mode) == 0o750
        kept = workdir / "shared"
        kept.mkdir()
        os.chmod(kept, 0o2775)
        (kept / "x").write_text("x")
        assert main(["run", str(scenario), "--out", "shared", "--force", *FAST]) == 0
        assert stat.S_IMODE(kept.stat().st_mode) == 0o2775
    finally:
        os.umask(old)


def test_a_replaced_folder_that_cannot_be_deleted_leaves_the_new_results_in_place(workdir, monkeypatch):
    """``--force`` over a folder holding a file that cannot be unlinked: the run still succeeds; the old
    folder is left beside it as ``.out.replaced-PID`` (its removal comes after the new one is in place)."""
    scenario = short_scenario(workdir / "inputs")
    (workdir / "out").mkdir()
    (workdir / "out" / "undeletable").write_text("x")
    unlink = os.unlink

    def refuse(path, *args, **kwargs):
        if os.fsdecode(path) == "undeletable":  # shutil.rmtree unlinks by name, relative to its folder
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), path)
        return unlink(path, *args, **kwargs)

    monkeypatch.setattr(os, "unlink", refuse)
    assert main(["run", str(scenario), "--out", "out", "--force", *FAST]) == 0
    assert listing(workdir / "out") == ["metrics.json", "provenance.json", "scenario.toml"]
    assert [p.name for p in workdir.glob(".out.replaced-*")] == [f".out.replaced-{os.getpid()}"]


def test_a_diverged_run_writes_nothing_anywhere(workdir, capsys):
    """Exit 3 leaves no output folder, no created parents and no MUJOCO_LOG.TXT in the working dir."""
    text = short_scenario(workdir / "inputs").read_text().replace("num = [1.509e5, 15633240.0]", "num = [1.509e8]")
    (workdir / "inputs" / "unstable.toml").write_text(text.replace("duration = 0.05", "duration = 0.5"))
    before = listing(workdir)
    code = main(["run", "inputs/unstable.toml", "--out", "a/b/out", "--allow-unstable", *FAST])
    assert code == 3, capsys.readouterr().err
    assert listing(workdir) == before


def test_run_to_dir_and_reproduce_from_python_write_what_the_cli_writes_by_default(tmp_path, monkeypatch):
    """The run folder of ``turret-stab run`` without options: metrics, recording and summary figure;
    ``reproduce()`` (its docstring: "metrics.json, recording.rrd and summary.png") passes the same."""
    from turret_stab import load_scenario
    from turret_stab import reproduce as reproduce_module

    result, written = outputs.run_to_dir(load_scenario(short_scenario(tmp_path)), tmp_path)
    assert written == ["metrics.json", "recording.rrd", "summary.png"]
    assert listing(tmp_path) == ["metrics.json", "recording.rrd", "short.toml", "summary.png"]
    assert (tmp_path / "recording.rrd").stat().st_size > 1000
    assert json.loads((tmp_path / "metrics.json").read_text())["rate_rms"] == result.metrics["rate_rms"]

    calls = []

    class StopError(Exception):
        pass

    def first_run_only(scenario, out, **kwargs):
        calls.append(kwargs)
        raise StopError

    monkeypatch.setattr(reproduce_module, "run_to_dir", first_run_only)
    (tmp_path / "paper").mkdir()
    with pytest.raises(StopError):
        reproduce_module.reproduce(tmp_path / "paper", duration=0.1)
    assert calls == [{"recording": True}]

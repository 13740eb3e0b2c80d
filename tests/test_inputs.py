"""Inputs under attack: every file a command reads survives --force, a resumed study refuses inputs that
changed, a FIFO or device never blocks, a journal that was tampered with is one line, and no message
shows what a file holds.

Each data-loss case gives a command an --out that holds one of its inputs (directly or through a link),
or that is, holds or lies inside the package and its shipped data, and checks that the command exits 2
and every file is still there byte for byte.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, SCENARIOS

import turret_stab
from turret_stab.cli import main

FIG5 = SCENARIOS / "paper_fig5.toml"
RECORDED = SCENARIOS / "two_axis_recorded.toml"
MJCF = ROOT / "mjcf" / "turret_azimuth.xml"
MJCF_TWO_AXIS = ROOT / "mjcf" / "turret_two_axis.xml"
CSV = SCENARIOS / "data" / "hull_recorded.csv"
QUICK = ["--jobs", "1", "--backend", "python"]


def short(text: str) -> str:
    """A scenario's text with a 0.05 s run measured from 0."""
    assert "duration = 10.0" in text and "metrics_start = 2.0" in text
    return text.replace("duration = 10.0", "duration = 0.05").replace("metrics_start = 2.0", "metrics_start = 0.0")


def fig5(folder: Path, name: str = "base.toml", model: str | None = None) -> Path:
    """A short paper_fig5 in ``folder``, with ``model`` as its sim.model."""
    text = short(FIG5.read_text())
    if model is not None:
        text = text.replace("timestep = 1e-4", f'timestep = 1e-4\nmodel = "{model}"', 1)
    path = folder / name
    path.write_text(text)
    return path


def recorded(folder: Path, csv: str, name: str = "rec.toml", model: str | None = None) -> Path:
    """A short two_axis_recorded in ``folder`` replaying the hull CSV ``csv``, with ``model`` as its sim.model."""
    text = short(RECORDED.read_text()).replace('path = "data/hull_recorded.csv"', f'path = "{csv}"')
    if model is not None:
        text = text.replace('model = "turret_two_axis"', f'model = "{model}"')
    path = folder / name
    path.write_text(text)
    return path


def study(folder: Path, base: str, body: str = "", name: str = "study.toml") -> Path:
    path = folder / name
    path.write_text(f'name = "s"\nbase = "{base}"\n{body}')
    return path


def snapshot(folder: Path) -> dict[str, object]:
    """Every entry under ``folder``: a file's bytes, a link's target, a folder (caches left out)."""
    out: dict[str, object] = {}
    for p in sorted(folder.rglob("*")):
        if "__pycache__" in p.parts or ".pytest_cache" in p.parts:
            continue
        key = str(p.relative_to(folder))
        out[key] = ("link", os.readlink(p)) if p.is_symlink() else "folder" if p.is_dir() else p.read_bytes()
    return out


def _copy(src: Path, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst


def _link(link: Path, target: Path) -> None:
    link.symlink_to(target)


# Each case sets up files in the working folder w and returns the command's arguments (--force added).
def run_csv_in_out(w):
    _copy(CSV, w / "data" / "h.csv")
    return ["run", str(recorded(w, "data/h.csv")), "--out", "data"]


def run_csv_linked_from_out(w):
    _copy(CSV, w / "out" / "h.csv")
    _link(w / "h.csv", w / "out" / "h.csv")
    return ["run", str(recorded(w, "h.csv")), "--out", "out"]


def run_mjcf_in_out(w):
    _copy(MJCF, w / "m" / "model.xml")
    return ["run", str(fig5(w, model="m/model.xml")), "--out", "m"]


def run_mjcf_linked_from_out(w):
    _copy(MJCF, w / "out" / "model.xml")
    _link(w / "model.xml", w / "out" / "model.xml")
    return ["run", str(fig5(w, model="model.xml")), "--out", "out"]


def run_mjcf_set_on_the_command_line(w):
    _copy(MJCF, w / "m" / "model.xml")
    return ["run", str(fig5(w)), "--set", "sim.model=m/model.xml", "--out", "m"]


def run_scenario_linked_from_out(w):
    (w / "out").mkdir()
    _link(w / "s.toml", fig5(w / "out"))
    return ["run", "s.toml", "--out", "out"]


def run_out_is_a_link_to_the_csvs_folder(w):
    _copy(CSV, w / "data" / "h.csv")
    _link(w / "o", w / "data")
    return ["run", str(recorded(w, "data/h.csv")), "--out", "o"]


def compare_base_mjcf_in_out(w):
    _copy(MJCF, w / "d" / "model.xml")
    fig5(w, model="d/model.xml")
    return ["compare", str(study(w, "base.toml")), "--out", "d"]


def compare_base_in_out(w):
    (w / "d").mkdir()
    fig5(w / "d")
    return ["compare", str(study(w, "d/base.toml")), "--out", "d"]


def compare_study_in_out(w):
    (w / "d").mkdir()
    fig5(w)
    return ["compare", str(study(w / "d", "../base.toml")), "--out", "d"]


def compare_base_linked_from_out(w):
    (w / "d").mkdir()
    _link(w / "base.toml", fig5(w / "d"))
    return ["compare", str(study(w, "base.toml")), "--out", "d"]


def compare_variant_mjcf_in_out(w):
    _copy(MJCF, w / "d" / "model.xml")
    fig5(w)
    body = '[[variant]]\nname = "own-model"\noverrides = { "sim.model" = "d/model.xml" }\n'
    return ["compare", str(study(w, "base.toml", body)), "--out", "d"]


def compare_variant_csv_in_out(w):
    _copy(CSV, w / "h.csv")
    _copy(CSV, w / "d" / "h2.csv")
    recorded(w, "h.csv", name="base.toml")
    body = '[[variant]]\nname = "other-hull"\noverrides = { "hull.path" = "d/h2.csv" }\n'
    return ["compare", str(study(w, "base.toml", body)), "--out", "d"]


def compare_sweep_mjcf_in_out(w):
    _copy(MJCF, w / "d" / "model.xml")
    fig5(w)
    body = 'kind = "sweep"\n[[sweep]]\nkey = "sim.model"\nvalues = ["turret_azimuth", "d/model.xml"]\n'
    return ["compare", str(study(w, "base.toml", body)), "--out", "d"]


def compare_tune_choice_mjcf_in_out(w):
    _copy(MJCF, w / "d" / "model.xml")
    fig5(w)
    body = ('kind = "tune"\nmetric = "rate_rms"\ntrials = 2\n[space."sim.model"]\ntype = "choice"\n'
            'choices = ["turret_azimuth", "d/model.xml"]\n')  # fmt: skip
    return ["compare", str(study(w, "base.toml", body)), "--out", "d"]


DATA_LOSS = [run_csv_in_out, run_csv_linked_from_out, run_mjcf_in_out, run_mjcf_linked_from_out,
             run_mjcf_set_on_the_command_line, run_scenario_linked_from_out, run_out_is_a_link_to_the_csvs_folder,
             compare_base_mjcf_in_out, compare_base_in_out, compare_study_in_out, compare_base_linked_from_out,
             compare_variant_mjcf_in_out, compare_variant_csv_in_out, compare_sweep_mjcf_in_out,
             compare_tune_choice_mjcf_in_out]  # fmt: skip


MODES = [(c, "--force") for c in DATA_LOSS] + [(c, "--resume") for c in DATA_LOSS if c.__name__.startswith("compare")]


@pytest.mark.parametrize(("case", "mode"), MODES, ids=[f"{c.__name__}{m}" for c, m in MODES])
def test_an_out_holding_an_input_is_refused_and_every_file_stays_byte_for_byte(
    tmp_path, monkeypatch, capsys, case, mode
):
    """With --force (the folder would be replaced) and with --resume (written into). (Before: ``compare S
    --out DIR --force`` with the base's MJCF in DIR emptied DIR and then failed; ``run rec.toml --out data
    --force`` with the hull CSV in data/ exited 0 and the CSV was gone.)"""
    monkeypatch.chdir(tmp_path)
    args = case(tmp_path)
    if mode == "--resume":
        out = tmp_path / args[args.index("--out") + 1]
        (out / "results.jsonl").write_text('{"fingerprint": "x"}\n')  # a partial study, as --resume wants
    before = snapshot(tmp_path)
    code = main([*args, mode, *(QUICK if args[0] == "compare" else ["--no-recording"])])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "an input of this command (expected another folder)" in err and "Traceback" not in err
    assert snapshot(tmp_path) == before


SHIPPED_DRIVER = """
import json, sys
from turret_stab.cli import main
print(json.dumps([main(args) for args in json.loads(sys.argv[1])]))
"""


def _package_copy(root: Path, wheel: bool) -> tuple[Path, Path, Path]:
    """turret_stab with its mjcf/ and scenarios/ copied under ``root``: beside the package as in a source
    checkout or an editable install, or inside it as a wheel installs them. (package, mjcf, scenarios)."""
    package = root / "turret_stab"
    shutil.copytree(ROOT / "turret_stab", package, ignore=shutil.ignore_patterns("__pycache__"))
    data = package if wheel else root
    shutil.copytree(ROOT / "mjcf", data / "mjcf")
    shutil.copytree(SCENARIOS, data / "scenarios", ignore=shutil.ignore_patterns("__pycache__"))
    return package, data / "mjcf", data / "scenarios"


@pytest.mark.processes
@pytest.mark.parametrize("layout", ["source", "wheel"])
def test_an_out_that_is_holds_or_lies_inside_the_package_or_its_shipped_data_is_refused(tmp_path, layout):
    """In a copy of the package (both layouts), --out at, inside and around the package folder, the shipped
    scenarios/ and mjcf/, and links to them, for run, compare and reproduce with --force: exit 2 and every
    file of the copy untouched. (Before: a folder inside scenarios/ was replaced, every shipped study lost.)"""
    root = tmp_path / "install"
    package, mjcf, scenarios = _package_copy(root, wheel=layout == "wheel")
    work = tmp_path / "work"
    work.mkdir()
    scenario = fig5(work)
    study_file = study(work, "base.toml")
    for name, target in (("to_studies", scenarios / "studies"), ("to_package", package), ("to_mjcf", mjcf)):
        (work / name).symlink_to(target)
    outs = [scenarios, scenarios / "studies", scenarios / "studies" / "new", scenarios / "data", mjcf, mjcf / "new",
            package, package / "sub", root, "to_studies", "to_package", "to_mjcf"]  # fmt: skip
    calls = []
    for out in outs:
        calls += [["run", str(scenario), "--out", str(out), "--force", "--no-recording"],
                  ["compare", str(study_file), "--out", str(out), "--force", *QUICK],
                  ["reproduce", "--out", str(out), "--force", "--duration", "0.05", "--no-recording"]]  # fmt: skip
    before = snapshot(root)
    env = {**os.environ, "PYTHONPATH": str(root)}
    done = subprocess.run([sys.executable, "-c", SHIPPED_DRIVER, json.dumps(calls)], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout.splitlines()[-1]) == [2] * len(calls), done.stderr[-3000:]
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == len(calls) and "Traceback" not in done.stderr
    assert all("the installed turret-stab or its shipped data" in line for line in errors), errors
    assert snapshot(root) == before


def _journal_study(folder: Path, seeds: int = 6) -> Path:
    """A one-variant noisy study of ``seeds`` short runs (noise: every seed is a run of its own)."""
    fig5(folder)
    return study(folder, "base.toml", f"seeds = {seeds}\n")


def _cli(*args: str, cwd: Path, limit: int | None = None) -> subprocess.CompletedProcess:
    """``turret-stab ARGS`` in a new process, its files limited to ``limit`` bytes (RLIMIT_FSIZE: a write
    beyond it fails with EFBIG, as on a full disk)."""

    def limited() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails instead of killing the process
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return subprocess.run([sys.executable, "-m", "turret_stab", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, preexec_fn=limited if limit is not None else None)  # fmt: skip


@pytest.mark.processes
def test_a_write_error_while_resuming_leaves_the_journal_as_it_was_and_a_later_resume_finishes(tmp_path):
    """A journal cut by a kill is resumed under a file-size limit: first below the size of its copy (the
    copy without the cut line fails), then just above it (the first new record fails half written). The
    journal keeps every finished run line for line each time, and a resume without the limit ends with
    the results of an uninterrupted study. (Before: the cut journal was rewritten in place, and a write
    error then lost finished runs, 60 lines to 40.)"""
    study_file = _journal_study(tmp_path)
    whole = _cli("compare", str(study_file), "--out", "whole", *QUICK, cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    lines = (tmp_path / "whole" / "results.jsonl").read_bytes().splitlines(keepends=True)
    assert len(lines) == 1 + 6
    part = tmp_path / "part"
    part.mkdir()
    journal = part / "results.jsonl"
    cut = b"".join(lines[:4]) + lines[4][: len(lines[4]) // 2]  # header, 3 runs, half of the 4th
    journal.write_bytes(cut)
    resume = ["compare", str(study_file), "--out", "part", "--resume", *QUICK]

    failed = _cli(*resume, cwd=tmp_path, limit=len(cut) // 2)
    assert failed.returncode == 2, failed.stderr
    errors = [line for line in failed.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "File too large" in errors[0] and "Traceback" not in failed.stderr
    assert journal.read_bytes() == cut  # untouched, not even the cut line dropped
    assert sorted(p.name for p in part.iterdir()) == ["results.jsonl"]  # no copy left beside it

    failed = _cli(*resume, cwd=tmp_path, limit=len(b"".join(lines[:4])) + 40)
    assert failed.returncode == 2 and "File too large" in failed.stderr, failed.stderr
    kept = journal.read_bytes()
    assert kept.startswith(b"".join(lines[:4])) and len(kept) == len(b"".join(lines[:4])) + 40  # a cut line
    assert sorted(p.name for p in part.iterdir()) == ["results.jsonl"]

    done = _cli(*resume, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    final = journal.read_bytes().splitlines(keepends=True)
    assert final[:4] == lines[:4] and len(final) == 1 + 6
    assert len({json.loads(x)["key"] for x in final[1:]}) == 6
    assert (part / "results.json").read_bytes() == (tmp_path / "whole" / "results.json").read_bytes()


def _edited(path: Path) -> str:
    """A harmless edit of ``path`` (a comment), in its own syntax; returns the original text."""
    text = path.read_text()
    path.write_text(text + ("<!-- edited -->\n" if path.suffix == ".xml" else "# edited\n"))
    return text


def test_resume_after_an_input_changed_is_refused_naming_it(tmp_path, monkeypatch, capsys):
    """A finished study made partial again; then, one at a time, the study file, its base, the MJCF, the
    hull CSV and the package versions change before --resume: each is refused, naming what changed.
    (Before: the journal's fingerprint covered the base's path, not its content, and a resume merged runs
    of the old and the new physics.) With everything as it was, the resume gives the same results."""
    monkeypatch.chdir(tmp_path)
    _copy(CSV, tmp_path / "h.csv")
    _copy(MJCF_TWO_AXIS, tmp_path / "model.xml")
    base = recorded(tmp_path, "h.csv", name="base.toml", model="model.xml")
    study_file = study(tmp_path, "base.toml", '[[variant]]\nname = "a"\noverrides = {}\n[[variant]]\nname = "b"\n'
                       'overrides = { seed = 2 }\n')  # fmt: skip
    args = ["compare", str(study_file), "--out", "st", *QUICK]
    assert main(args) == 0, capsys.readouterr().err
    results = (tmp_path / "st" / "results.json").read_bytes()
    capsys.readouterr()
    for role, path in (("study", study_file), ("base scenario", base), ("MJCF", tmp_path / "model.xml"),
                       ("hull CSV", tmp_path / "h.csv")):  # fmt: skip
        (tmp_path / "st" / "results.json").unlink(missing_ok=True)
        original = _edited(path)
        assert main([*args, "--resume"]) == 2
        err = capsys.readouterr().err
        assert f"the study's inputs changed since the journal was written ({role} {path}): --force starts" in err
        path.write_text(original)
    import mujoco

    for module, name in ((turret_stab, "turret-stab"), (mujoco, "mujoco")):
        monkeypatch.setattr(module, "__version__", "99.0")
        assert main([*args, "--resume"]) == 2
        assert f"inputs changed since the journal was written ({name} (now 99.0))" in capsys.readouterr().err
        monkeypatch.undo()
        monkeypatch.chdir(tmp_path)
    assert main([*args, "--resume"]) == 0, capsys.readouterr().err
    assert (tmp_path / "st" / "results.json").read_bytes() == results


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


# (case, make(folder) -> command arguments, words): /dev/zero and a FIFO as each path a scenario names
def hull_dev_zero(w):
    return ["run", str(recorded(w, "/dev/zero"))]


def hull_fifo(w):
    _fifo(w / "h.csv")
    return ["run", str(recorded(w, "h.csv"))]


def model_dev_zero(w):
    return ["run", str(fig5(w, model="/dev/zero"))]


def model_fifo(w):
    _fifo(w / "model.xml")
    return ["run", str(fig5(w, model="model.xml"))]


def base_dev_zero(w):
    return ["compare", str(study(w, "/dev/zero"))]


def base_fifo(w):
    _fifo(w / "base.toml")
    return ["compare", str(study(w, "base.toml"))]


HANGS = [(hull_dev_zero, "hull.path: cannot use '/dev/zero' (not a regular file (a device; expected a CSV file))"),
         (hull_fifo, "hull.path: cannot use 'h.csv' (not a regular file (a FIFO; expected a CSV file))"),
         (model_dev_zero, "/dev/zero: cannot read MJCF: not a regular file (a device; expected an MJCF .xml file)"),
         (model_fifo, "model.xml: cannot read MJCF: not a regular file (a FIFO; expected an MJCF .xml file)"),
         (base_dev_zero, "base: /dev/zero: cannot read scenario: not a regular file (a device; expected a TOML file)"),
         (base_fifo, "base.toml: cannot read scenario: not a regular file (a FIFO; expected a TOML file)")]  # fmt: skip


@pytest.mark.processes
@pytest.mark.parametrize(("case", "words"), HANGS, ids=[c.__name__ for c, _ in HANGS])
def test_a_device_or_fifo_named_by_a_scenario_is_refused_unopened_in_one_line(tmp_path, case, words):
    """(Before: a hull path of /dev/zero grew the memory without bound; a FIFO blocked the validation
    forever.) The subprocess's timeout is only the hang guard."""
    args = case(tmp_path)
    done = subprocess.run([sys.executable, "-m", "turret_stab", *args, "--out", "out"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert words in done.stderr and "Traceback" not in done.stderr
    assert all(line.startswith("turret-stab: ") for line in done.stderr.splitlines())
    assert not (tmp_path / "out").exists()


def test_a_fifo_swapped_in_after_the_stat_is_refused_without_blocking(tmp_path, monkeypatch):
    """The path is a regular file when stat looks and a FIFO when it is opened: O_NONBLOCK opens it at
    once (no writer needed) and the open descriptor's fstat refuses it. SIGALRM is the hang guard."""
    from turret_stab.inputs import InputFileError, read_bounded

    path = tmp_path / "model.xml"
    path.write_text("<mujoco/>")
    real_open = os.open

    def swap(name, flags, *args):
        if os.fspath(name) == str(path):
            path.unlink()
            os.mkfifo(path)
        return real_open(name, flags, *args)

    def hang(*_):
        raise TimeoutError("blocked")

    monkeypatch.setattr(os, "open", swap)
    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(20)
    try:
        with pytest.raises(InputFileError, match=r"not a regular file \(a FIFO; expected an MJCF file\)"):
            read_bounded(path, 1 << 20, "an MJCF file")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def test_a_file_over_its_limit_is_refused_and_one_at_the_limit_read(tmp_path):
    from turret_stab.inputs import InputFileError, read_bounded

    path = tmp_path / "big.csv"
    path.write_bytes(b"x" * 100)
    assert read_bounded(path, 100, "a CSV file") == b"x" * 100  # at the limit
    with pytest.raises(InputFileError, match=r"too large \(got 101 bytes, expected at most 100 bytes\)"):
        path.write_bytes(b"x" * 101)
        read_bounded(path, 100, "a CSV file")


SECRET = "s3cr3t-word"


# (case, make(folder) -> command arguments, words that must be there): files whose content must not show
def base_is_text(w):
    (w / "notes").write_text(f"{SECRET}:x:0:0:{SECRET}:/root:/bin/bash\n")
    return ["compare", str(study(w, "notes"))]


def base_declares_a_table_twice(w):
    (w / "base.toml").write_text(f"[{SECRET}]\n[{SECRET}]\n")
    return ["compare", str(study(w, "base.toml"))]


def scenario_repeats_an_inline_key(w):
    (w / "s.toml").write_text(f"x = {{ {SECRET} = 1, {SECRET} = 2 }}\n")
    return ["run", "s.toml"]


def hull_is_text(w):
    (w / "notes").write_text(f"{SECRET}\n{SECRET}\n")
    return ["run", str(recorded(w, "notes"))]


def hull_has_an_odd_column(w):
    (w / "h.csv").write_text(f"time,yaw_rate,pitch_rate,roll_rate,{SECRET}\n0,0,0,0,0\n1,0,0,0,0\n")
    return ["run", str(recorded(w, "h.csv"))]


def mjcf_is_text(w):
    (w / "model.xml").write_text(f"{SECRET} {SECRET}\n")
    return ["run", str(fig5(w, model="model.xml"))]


def mjcf_has_an_unknown_element(w):
    (w / "model.xml").write_text(f"<mujoco>\n<{SECRET}/>\n</mujoco>\n")
    return ["run", str(fig5(w, model="model.xml"))]


def mjcf_has_an_unknown_attribute(w):
    (w / "model.xml").write_text(f'<mujoco>\n<worldbody>\n<body {SECRET}="{SECRET}"/></worldbody></mujoco>\n')
    return ["run", str(fig5(w, model="model.xml"))]


def mjcf_has_a_bad_keyword(w):
    (w / "model.xml").write_text(f'<mujoco><worldbody>\n\n<geom type="{SECRET}" size="1"/></worldbody></mujoco>\n')
    return ["run", str(fig5(w, model="model.xml"))]


CONTENT = [(base_is_text, "not valid TOML (Expected '=' after a key in a key/value pair (at line 1, column"),
           (base_declares_a_table_twice, "not valid TOML (Cannot declare a table or key twice (at line 2, column"),
           (scenario_repeats_an_inline_key, "not valid TOML (Duplicate inline table key (at line 1, column"),
           (hull_is_text, "(missing columns time, yaw_rate, pitch_rate, roll_rate in line 1, the header (expected"),
           (hull_has_an_odd_column, "(line 1, the header, has an unknown or repeated column (expected a header"),
           (mjcf_is_text, "malformed MJCF (XML parse error 8, at line 1)"),
           (mjcf_has_an_unknown_element, "malformed MJCF (XML Error: Schema violation: unrecognized element, at "
            "line 2)"),
           (mjcf_has_an_unknown_attribute, "malformed MJCF (XML Error: Schema violation: unrecognized attribute, "
            "at line 3)"),
           (mjcf_has_a_bad_keyword, "malformed MJCF (XML Error: invalid keyword, at line 3)")]  # fmt: skip


@pytest.mark.parametrize(("case", "words"), CONTENT, ids=[c.__name__ for c, _ in CONTENT])
def test_an_error_says_the_line_and_what_was_expected_never_the_files_content(
    tmp_path, monkeypatch, capsys, case, words
):
    """(Before: a study whose base or hull path named another file, /etc/passwd say, showed its first line,
    read on the workers over a cluster; MuJoCo's and tomllib's messages quoted the file's names.)"""
    monkeypatch.chdir(tmp_path)
    code = main([*case(tmp_path), "--out", "out"])
    err = capsys.readouterr().err
    assert code == 2 and words in err, err
    assert SECRET not in err and "Traceback" not in err


ESC = "\\u001b[31m"  # in TOML: the escape sequence that turns a terminal red
NAMES = [
    ("study_name", f'name = "{ESC}red"\nbase = "{FIG5}"\n', "name: not a usable name"),
    ("variant_name", f'name = "s"\nbase = "{FIG5}"\n[[variant]]\nname = "a{ESC}"\noverrides = {{}}\n',
     "variant[0].name: not a usable name"),
    ("variant_name_newline", f'name = "s"\nbase = "{FIG5}"\n[[variant]]\nname = "a\\nb"\noverrides = {{}}\n',
     "variant[0].name: not a usable name"),
    ("factor_name", f'name = "s"\nbase = "{FIG5}"\n[factors."{ESC}"]\nx = {{ seed = 2 }}\n', "not a usable name"),
    ("level_name", f'name = "s"\nbase = "{FIG5}"\n[factors.f]\n"{ESC}" = {{ seed = 2 }}\n', "not a usable name"),
    ("sweep_value", f'name = "s"\nkind = "sweep"\nbase = "{FIG5}"\n[[sweep]]\nkey = "compensation.sign"\n'
     f'values = ["measured", "{ESC}"]\n', "sweep: variant 'sign=\\x1b[31m': not a usable name"),
    ("tune_key", f'name = "s"\nkind = "tune"\nbase = "{FIG5}"\nmetric = "rate_rms"\n[space."{ESC}"]\n'
     'type = "float"\nlow = 1.0\nhigh = 2.0\n', "not a usable name"),
    ("tune_choice", f'name = "s"\nkind = "tune"\nbase = "{FIG5}"\nmetric = "rate_rms"\n'
     f'[space."compensation.sign"]\ntype = "choice"\nchoices = ["measured", "{ESC}"]\n',
     "space.compensation.sign.choices: not a usable name"),
    ("uncertain_key", f'name = "s"\nkind = "monte_carlo"\nseeds = 2\nbase = "{FIG5}"\n[uncertain."{ESC}"]\n'
     'distribution = "uniform"\nlow = 0.0\nhigh = 1.0\n', "not a usable name"),
    ("scenario_name", f'name = "s"\nbase = "{FIG5}"\n[[variant]]\nname = "a"\noverrides = {{ name = "{ESC}" }}\n',
     "name: must be printable text"),
]  # fmt: skip


@pytest.mark.parametrize(("case", "text", "words"), NAMES, ids=[c[0] for c in NAMES])
def test_a_name_with_control_characters_is_refused_in_one_line_and_reaches_no_terminal_raw(
    tmp_path, capsys, case, text, words
):
    path = tmp_path / "study.toml"
    path.write_text(text)
    code = main(["compare", str(path), "--out", str(tmp_path / "out"), *QUICK])
    out, err = capsys.readouterr()
    assert code == 2 and words in err, err
    assert "\x1b" not in out + err and "Traceback" not in err
    assert all(line.startswith("turret-stab: error: ") for line in err.splitlines())
    assert not (tmp_path / "out").exists()


def test_a_failed_runs_message_reaches_the_progress_line_escaped():
    import io

    from turret_stab.execution import Outcome, ProgressLine

    stream = io.StringIO()
    line = ProgressLine(stream)
    line.begin(2)
    line.update(Outcome("v/seed=1", "error", message="boom \x1b[2J\x07 and\nmore"))
    assert "\x1b" not in stream.getvalue() and "\x07" not in stream.getvalue()
    assert "boom \\x1b[2J\\x07 and\\nmore" in stream.getvalue()


@pytest.fixture(scope="module")
def journaled(tmp_path_factory) -> Path:
    """A finished two-run study: its folder (the study file beside it)."""
    folder = tmp_path_factory.mktemp("journaled")
    study_file = _journal_study(folder, seeds=2)
    assert main(["compare", str(study_file), "--out", str(folder / "st"), *QUICK]) == 0
    return folder


def _record(journal: Path, line: int, **changes) -> bytes:
    record = json.loads(journal.read_text().splitlines()[line - 1])
    for key, value in changes.items():
        if value is None:
            record.pop(key)
        else:
            record[key] = value
    return json.dumps(record).encode()


# (case, line number, the line's new bytes given the journal, words after "line N is not a run record (")
TAMPERED = [
    ("status_a_number", 2, lambda j: _record(j, 2, status=5), "status: expected one of ok, refused"),
    ("status_unknown", 2, lambda j: _record(j, 2, status="done"), "status: expected one of ok, refused"),
    ("metrics_a_string", 2, lambda j: _record(j, 2, metrics="x"), "metrics: expected an object"),
    ("metrics_empty", 3, lambda j: _record(j, 3, metrics={}), "its metrics lack the metrics of a run"),
    ("metric_a_string", 2, lambda j: _record(j, 2, metrics={**json.loads(j.read_text().splitlines()[1])["metrics"],
                                                            "rate_rms": "x"}), "1 of its metrics are not finite"),
    ("metric_nan", 2, lambda j: j.read_text().splitlines()[1].replace('"rate_rms": ', '"rate_rms": NaN, "x": ')
     .encode(), "NaN is not a number a journal holds"),
    ("no_attempts", 2, lambda j: _record(j, 2, attempts=None), "it lacks a field (expected exactly key, status"),
    ("extra_field", 2, lambda j: _record(j, 2, extra=1), "it has a field of another name (expected exactly key"),
    ("attempts_true", 2, lambda j: _record(j, 2, attempts=True), "attempts: expected 1 or 2"),
    ("key_a_number", 2, lambda j: _record(j, 2, key=5), "key: expected the run's name"),
    ("failure_with_metrics", 2, lambda j: _record(j, 2, status="error"), "metrics: expected null"),
    ("not_an_object", 2, lambda j: b"[1, 2]", "expected a JSON object"),
    ("not_utf8", 2, lambda j: b'{"key": "\xff\xfe"}', "not UTF-8 text: byte 0xff at offset 9"),
    ("not_json", 3, lambda j: b"{'key': 1}", "not JSON: Expecting property name enclosed in double quotes at column"),
    ("nested", 2, lambda j: b"[" * 100_000 + b"]" * 100_000, "nested deeper than 32 levels"),
    ("repeated_run", 3, lambda j: _record(j, 2), "it repeats the run of line 2"),
]  # fmt: skip


@pytest.mark.parametrize(("case", "number", "make", "words"), TAMPERED, ids=[c[0] for c in TAMPERED])
def test_a_journal_line_of_wrong_types_or_bytes_is_a_one_line_error_naming_it(
    journaled, tmp_path, capsys, case, number, make, words
):
    """(Before: a wrong type or invalid UTF-8 was a traceback, or a silently wrong results.json.)"""
    folder = tmp_path / "st"
    shutil.copytree(journaled / "st", folder)
    (folder / "results.json").unlink()
    journal = folder / "results.jsonl"
    lines = journal.read_bytes().splitlines(keepends=True)
    lines[number - 1] = make(journal) + b"\n"
    journal.write_bytes(b"".join(lines))
    before = snapshot(folder)
    code = main(["compare", str(journaled / "study.toml"), "--out", str(folder), "--resume", *QUICK])
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert code == 2 and len(errors) == 1, err
    assert f"{journal}: line {number} is not a run record ({words}" in errors[0] and "Traceback" not in err
    assert snapshot(folder) == before  # nothing written: no results.json, the journal as it was


@pytest.mark.parametrize(
    ("header", "words"),
    [
        (b'{"fingerprint": "\xff"}', "belongs to a different study or settings"),
        (None, "records no checksums of the study's inputs (an older turret-stab wrote it)"),
    ],
)
def test_a_journal_header_of_another_study_or_an_older_version_is_refused(journaled, tmp_path, capsys, header, words):
    folder = tmp_path / "st"
    shutil.copytree(journaled / "st", folder)
    (folder / "results.json").unlink()
    journal = folder / "results.jsonl"
    lines = journal.read_bytes().splitlines(keepends=True)
    old = json.loads(lines[0])
    lines[0] = (header if header is not None else json.dumps({"fingerprint": old["fingerprint"]}).encode()) + b"\n"
    journal.write_bytes(b"".join(lines))
    assert main(["compare", str(journaled / "study.toml"), "--out", str(folder), "--resume", *QUICK]) == 2
    assert words in capsys.readouterr().err


def test_a_last_line_cut_inside_a_character_is_dropped_and_the_run_done_again(journaled, tmp_path, capsys):
    folder = tmp_path / "st"
    shutil.copytree(journaled / "st", folder)
    (folder / "results.json").unlink()
    journal = folder / "results.jsonl"
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(b"".join(lines[:-1]) + lines[-1][:20] + b"\xc3")  # killed mid-write
    assert main(["compare", str(journaled / "study.toml"), "--out", str(folder), "--resume", *QUICK]) == 0
    assert journal.read_bytes() == b"".join(lines)  # the run again, exactly as it was
    assert (folder / "results.json").read_bytes() == (journaled / "st" / "results.json").read_bytes()


@pytest.mark.parametrize("name", ["paper_fig5", "two_axis_recorded", "two_axis_terrain"])
def test_the_files_a_document_names_are_those_its_scenario_reads(tmp_path, name):
    """document_inputs (for a tuning's choices, from the TOML alone) resolves the MJCF and hull CSV as the
    loader does, shipped names and paths relative to the scenario file alike."""
    from turret_stab import load_scenario
    from turret_stab.scenario import document_inputs, parse_toml, scenario_inputs

    for source in (SCENARIOS / f"{name}.toml", tmp_path / "copy.toml"):
        if source.parent == tmp_path:  # the same scenario elsewhere, naming its MJCF by a relative path
            _copy(MJCF_TWO_AXIS if "two_axis" in name else MJCF, tmp_path / "m" / "model.xml")
            _copy(CSV, tmp_path / "data" / "hull_recorded.csv")
            text = (SCENARIOS / f"{name}.toml").read_text()
            text = text.replace('model = "turret_two_axis"', 'model = "m/model.xml"') if "two_axis" in name else \
                text.replace("timestep = 1e-4", 'timestep = 1e-4\nmodel = "m/model.xml"', 1)  # fmt: skip
            source.write_text(text)
        doc = parse_toml(source.read_text(), str(source))
        loaded = scenario_inputs(load_scenario(source))
        assert loaded[0] == ("scenario", source)
        assert document_inputs(doc, str(source)) == loaded[1:]
        assert all(path.is_file() for _, path in loaded)

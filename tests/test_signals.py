"""Signals wherever they land, and a damaged numba cache: the faults injected at a known point, the promise checked.

The promise (docs/running.md, "Reliability"): Ctrl-C, SIGTERM, SIGHUP and SIGQUIT end a command with 128 + n (130
for Ctrl-C) and one line on stderr, no traceback, no "Exception ignored", and nothing left: no output
folder, no partial folder, no lock; a study keeps its journal. A damaged or unusable numba cache costs a
compilation, never the run. Each process test places its fault at an observed point (a harness hook in
the command's own process, or a file the command writes), never after a guessed delay.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_reliability import assert_stopped, default_signals, short_toml, wait_for

pytest.importorskip("numba")  # the compiled backend's tests; the README's test command installs it

SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT]

HARNESS = r"""
import os, signal, sys, threading

hook, sig, args = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
fired = []


def fire(how="os.kill"):
    fired.append(1)
    print(f"harness: fired {signal.Signals(sig).name} ({hook})", file=sys.stderr, flush=True)
    os.kill(os.getpid(), sig)
    for _ in range(1000):  # bytecodes for the handler to run in, here if it raises at once
        pass


if hook in ("import", "pyrun"):  # while MuJoCo is imported (the CLI's heavy modules)
    import importlib.abc

    class Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "mujoco" or fired:
                return None
            if hook == "import":
                fire()
                return None
            # As scipy's or rerun's import does: Python run by an extension through PyRun_String; the
            # signal's KeyboardInterrupt escapes it (CPython 3.11 then notes an unhandled Ctrl-C).
            import ctypes

            run = ctypes.pythonapi.PyRun_String
            run.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.py_object, ctypes.py_object]
            run.restype = ctypes.py_object
            fired.append(1)
            print("harness: fired SIGINT (pyrun)", file=sys.stderr, flush=True)
            code = b"import os, signal\nos.kill(os.getpid(), signal.SIGINT)\nfor _ in range(1000): pass\n"
            namespace = {"__builtins__": __builtins__}
            run(code, 257, namespace, namespace)  # 257: Py_file_input
            return None

    sys.meta_path.insert(0, Finder())
elif hook == "no-signal":  # none; report every process the command starts
    import subprocess

    original_init = subprocess.Popen.__init__

    def init(self, args, *a, **k):
        print(f"harness: started {list(args)[:2]}", file=sys.stderr, flush=True)
        original_init(self, args, *a, **k)

    subprocess.Popen.__init__ = init
    fired.append(1)
elif hook == "compile":  # inside llvmlite's ctypes callback, while numba compiles (an empty cache)
    from llvmlite.binding.executionengine import ExecutionEngine

    original_find = ExecutionEngine._find_module_ptr  # called by both ctypes hooks of the object cache

    def find(self, ptr):
        if not fired:
            fire()
        return original_find(self, ptr)

    ExecutionEngine._find_module_ptr = find
elif hook == "cache-write":  # after numba wrote its third cache file
    from numba.core.caching import IndexDataCacheFile

    original_save = IndexDataCacheFile._save_data
    saved = []

    def save(self, name, data):
        original_save(self, name, data)
        saved.append(name)
        if len(saved) == 3:
            fire()

    IndexDataCacheFile._save_data = save
elif hook == "callback":  # inside a Python callback of the Python backend, mid-run
    import turret_stab.loop as loop

    original_sign = loop.compensation_sign
    calls = []

    def sign(*a):
        calls.append(1)
        try:
            if len(calls) == 3000:
                fire()
            return original_sign(*a)
        except BaseException as exc:
            print(f"harness: the callback saw {type(exc).__name__}", file=sys.stderr, flush=True)
            raise

    loop.compensation_sign = sign
elif hook == "step":  # from another thread while mj_step runs the compiled callbacks (GIL released)
    import mujoco

    original_step = mujoco.mj_step
    blocks = []

    def step(m, d, nstep=1):
        blocks.append(1)
        if len(blocks) == 3:
            threading.Thread(target=fire).start()
        return original_step(m, d, nstep=nstep)

    mujoco.mj_step = step

from turret_stab.__main__ import entry

sys.argv = ["turret-stab", *args]
code = entry()
if not fired:
    print("harness: never fired", file=sys.stderr)
sys.exit(code)
"""


def harness(hook: str, sig: int, args: list[str], cwd: Path, cache: Path | None = None) -> subprocess.CompletedProcess:
    """``turret-stab *args`` in a process whose hook ``hook`` sends it ``sig`` (``cache``: its NUMBA_CACHE_DIR).
    Run as ``python -m`` (as ``python -m turret_stab``): CPython ends such a run by SIGINT if it noted an
    unhandled Ctrl-C, which ``-c`` does not."""
    (cwd / "harness_main.py").write_text(HARNESS)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(cwd), os.environ.get("PYTHONPATH")]))}
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = str(cache)
    try:
        return subprocess.run([sys.executable, "-m", "harness_main", hook, str(int(sig)), *args], cwd=cwd, env=env,
                              capture_output=True, text=True, timeout=600, preexec_fn=default_signals)  # fmt: skip
    finally:
        (cwd / "harness_main.py").unlink()


def assert_nothing_left(folder: Path) -> None:
    """No output, partial or lock file in ``folder`` (the numba cache, if any, lives in ``folder / "nc"``)."""
    assert sorted(p.name for p in folder.iterdir() if p.name != "nc") == [], list(folder.iterdir())


def assert_harness_stopped(done: subprocess.CompletedProcess, sig: int, hook: str) -> None:
    assert f"harness: fired {signal.Signals(sig).name} ({hook})" in done.stderr, done.stderr  # the fault was injected
    err = "\n".join(line for line in done.stderr.splitlines() if not line.startswith("harness: fired"))
    assert "harness: the callback saw" not in err, err
    assert_stopped(done, err, 128 + sig)


RUN = ["run", "paper_fig3", "--duration", "0.2", "--out", "out", "--no-recording", "--no-figures"]


@pytest.mark.processes
@pytest.mark.parametrize("sig", SIGNALS)
def test_a_signal_while_mujoco_is_imported_exits_128_plus_n(tmp_path, sig):
    done = harness("import", sig, RUN, tmp_path)
    assert_harness_stopped(done, sig, "import")
    assert_nothing_left(tmp_path)


@pytest.mark.processes
def test_a_run_starts_no_other_process_whose_output_a_signal_could_leave_behind(tmp_path):
    """MuJoCo's import loaded glfw, which started a Python process to ask the library its version; a signal
    meanwhile left that process's BrokenPipeError traceback on the command's stderr. Nothing is rendered."""
    done = harness("no-signal", signal.SIGINT, [*RUN, "--backend", "python"], tmp_path)
    assert done.returncode == 0 and done.stderr == "", done.stderr


@pytest.mark.processes
def test_ctrl_c_escaping_python_run_by_an_extension_import_still_exits_130_not_minus_2(tmp_path):
    """CPython 3.11 records a KeyboardInterrupt that escapes ``PyRun_String`` and, at exit, kills itself
    with SIGINT (exit -2) even though the CLI handled it: scipy's and rerun's imports run code that way."""
    done = harness("pyrun", signal.SIGINT, RUN, tmp_path)
    assert "harness: fired SIGINT (pyrun)" in done.stderr, done.stderr
    assert_stopped(done, done.stderr.replace("harness: fired SIGINT (pyrun)\n", ""), 130)
    assert_nothing_left(tmp_path)


@pytest.mark.processes
def test_a_compilation_killed_half_way_then_ctrl_c_inside_numbas_ctypes_callback_and_the_next_run_works(tmp_path):
    """Three runs on one numba cache. (1) SIGKILL once numba has written three cache files: a half-written
    cache. (2) Ctrl-C inside llvmlite's object-cache callback (Python called from C through ctypes) while
    the next run compiles again: it was "Exception ignored on calling ctypes callback" and numba's
    "RuntimeError: no compiled object yet" (exit 1); now the signal waits for the compilation to end, then
    stops the command. (3) The cache that compilation left serves a run that says nothing about it."""
    cache = tmp_path / "nc"
    args = [*RUN, "--backend", "compiled"]
    (tmp_path / "killed").mkdir()  # its partial output folder stays: nothing survives SIGKILL to remove it
    killed = harness("cache-write", signal.SIGKILL, args, tmp_path / "killed", cache)
    assert killed.returncode == -signal.SIGKILL and "harness: fired SIGKILL (cache-write)" in killed.stderr
    shutil.rmtree(tmp_path / "killed")
    assert len(list(cache.rglob("*.nb?"))) >= 3  # a part of the cache
    done = harness("compile", signal.SIGINT, args, tmp_path, cache)
    assert_harness_stopped(done, signal.SIGINT, "compile")
    assert_nothing_left(tmp_path)
    again = run_with_cache(tmp_path, cache, "compiled")
    assert again.returncode == 0 and again.stderr == "", again.stderr
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["backend"] == "compiled"


@pytest.mark.processes
@pytest.mark.parametrize(("hook", "backend"), [("callback", "python"), ("step", "compiled")])
def test_a_signal_mid_run_inside_the_callbacks_exits_130_and_the_callbacks_never_see_it(tmp_path, hook, backend):
    """Python backend: the signal lands inside ``mjcb_control`` (the harness's wrapper reports any exception
    that passes through it). Compiled backend: it arrives from another thread while ``mj_step`` runs."""
    path = short_toml(tmp_path, duration="duration = 600.0")
    done = harness(hook, signal.SIGINT, ["run", str(path), "--out", "out", "--backend", backend], tmp_path)
    assert_harness_stopped(done, signal.SIGINT, hook)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


@pytest.mark.processes
@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT])
def test_a_signal_during_a_study_on_workers_keeps_the_journal_and_leaves_no_process_or_lock(tmp_path, sig):
    from test_execution import _session_processes

    out = tmp_path / "out"
    journal = out / "results.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "turret_stab", "compare", "paper_seeds", "--duration", "0.2",
                             "--out", str(out), "--jobs", "2", "--backend", "python", "--executor", "local"],
                            cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=default_signals)  # fmt: skip
    wait_for(lambda: proc.poll() is None and journal.exists() and len(journal.read_text().splitlines()) >= 2,
             "the study's first finished run")  # fmt: skip
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert "; --resume finishes the study" in err.splitlines()[-1], err
    assert sorted(p.name for p in out.iterdir()) == ["results.jsonl"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no lock beside it
    assert _session_processes(proc.pid) == []  # no worker outlives the study


# --- the numba cache ----------------------------------------------------------------------------------


@pytest.fixture
def warm_cache(tmp_path) -> Path:
    """``tmp_path / "nc"``: a NUMBA_CACHE_DIR holding a copy of the filled, checked cache of the package the CLI
    runs from (a subprocess started as the tests start the CLI: in CI that is the installed package, while this
    process may import the checkout, whose cache folder is its own)."""
    code = "from turret_stab import jitcache; jitcache.load(); print(jitcache.cache_dir())"
    found = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert found.returncode == 0, found.stderr
    folder = Path(found.stdout.strip().splitlines()[-1])
    cache = tmp_path / "nc"
    shutil.copytree(folder, cache / "turret_stab" / folder.name)
    return cache


def cache_files(cache: Path, suffix: str) -> list[Path]:
    found = sorted(cache.rglob(f"*{suffix}"))
    assert found, f"no {suffix} file in {cache}"
    return found


def flip_middle(path: Path) -> None:
    """Invert 64 bytes a third of the way in: the pickle stays readable, the machine code inside does not."""
    data = bytearray(path.read_bytes())
    third = len(data) // 3
    data[third : third + 64] = bytes(b ^ 0xFF for b in data[third : third + 64])
    path.write_bytes(bytes(data))


def reforge_manifest(cache: Path) -> None:
    """Rewrite the cache's manifest to match the files as they are now (an attacker who knows the format)."""
    for manifest in cache.rglob("manifest.json"):
        folder = manifest.parent
        files = [p for p in folder.rglob("*") if p.is_file() and p != manifest]
        doc = {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}
        manifest.write_text(json.dumps(doc))


def run_with_cache(cwd: Path, cache: Path, backend: str) -> subprocess.CompletedProcess:
    shutil.rmtree(cwd / "out", ignore_errors=True)
    return subprocess.run([sys.executable, "-m", "turret_stab", *RUN, "--backend", backend], cwd=cwd,
                          env={**os.environ, "NUMBA_CACHE_DIR": str(cache)}, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


@pytest.fixture(scope="module")
def reference_metrics(tmp_path_factory) -> dict:
    """The metrics of the same run on the Python backend (the backends agree to the last bit)."""
    cwd = tmp_path_factory.mktemp("python")
    done = subprocess.run([sys.executable, "-m", "turret_stab", *RUN, "--backend", "python"], cwd=cwd,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    metrics = json.loads((cwd / "out" / "metrics.json").read_text())
    return {k: v for k, v in metrics.items() if k != "backend"}


@pytest.mark.processes
def test_machine_code_damaged_in_the_cache_is_found_and_compiled_again_with_the_same_results(
    tmp_path, warm_cache, reference_metrics
):
    """Bytes flipped inside every ``.nbc`` file: numba still unpickles them, and LLVM aborted the process on
    the machine code (exit -6). The manifest check finds them; the run compiles again, into the cache."""
    for path in cache_files(warm_cache, ".nbc"):
        flip_middle(path)
    done = run_with_cache(tmp_path, warm_cache, "compiled")
    assert done.returncode == 0, done.stderr
    assert done.stderr.startswith("turret-stab: note: the numba cache ") and "compiled again" in done.stderr
    assert len(done.stderr.splitlines()) == 1, done.stderr
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics.pop("backend") == "compiled" and metrics == reference_metrics
    again = run_with_cache(tmp_path, warm_cache, "compiled")  # the cache is whole again: nothing to say
    assert again.returncode == 0 and again.stderr == "", again.stderr


@pytest.mark.processes
def test_a_cache_numba_cannot_read_is_emptied_and_the_run_compiles_without_it(tmp_path, warm_cache, reference_metrics):
    """Garbage index files, and a manifest forged to match them: numba's unpickling fails (a traceback
    before); the default backend compiles again without the cache, and empties it for the next run."""
    for path in cache_files(warm_cache, ".nbi"):
        path.write_bytes(b"garbage" * 10)
    reforge_manifest(warm_cache)
    done = run_with_cache(tmp_path, warm_cache, "auto")
    assert done.returncode == 0, done.stderr
    assert done.stderr.startswith("turret-stab: note: the numba cache ") and "could not be read" in done.stderr
    assert len(done.stderr.splitlines()) == 1, done.stderr
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics.pop("backend") == "compiled" and metrics == reference_metrics
    assert list(warm_cache.rglob("*.nb?")) == []


@pytest.mark.processes
def test_an_unusable_cache_location_compiles_in_memory_and_leaves_no_cache_beside_the_source(tmp_path):
    """NUMBA_CACHE_DIR under a regular file (as a read-only one to numba): not even numba's fallback, the
    ``__pycache__`` beside the package, is written (it would be keyed by compiled.py alone)."""
    import turret_stab

    pycache = Path(turret_stab.__file__).parent / "__pycache__"
    before = sorted(pycache.glob("*.nb?")) if pycache.is_dir() else []
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    done = run_with_cache(tmp_path, blocker / "cache", "auto")
    assert done.returncode == 0, done.stderr
    assert done.stderr.startswith("turret-stab: note: the numba cache ") and "compiled in memory" in done.stderr
    assert len(done.stderr.splitlines()) == 1
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["backend"] == "compiled"
    assert (sorted(pycache.glob("*.nb?")) if pycache.is_dir() else []) == before


@pytest.mark.processes
def test_a_process_of_two_axis_runs_leaves_the_cache_whole_for_the_next_one(tmp_path, warm_cache):
    """Every function the compiled backend runs is compiled (or loaded) before the manifest is written, so the
    runs add no file to the cache: a process of two two-axis runs (the second computes the road's station forces
    compiled) leaves the cache whole, and the next process loads it without a note (no compilation again)."""
    from turret_stab.jitcache import _intact

    code = (
        "import turret_stab as t\n"
        "s = t.load_scenario('two_axis_terrain', {'sim.backend': 'compiled'}, duration=0.2)\n"
        "t.run(s); t.run(s)\n"
        "from turret_stab import jitcache; print(jitcache.load()[1])\n"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(warm_cache)}
    for attempt in range(2):
        done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=600)  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == "None", (attempt, done.stdout)  # no note: the cache was whole
        folders = [m.parent for m in warm_cache.rglob("manifest.json")]
        assert len(folders) == 1 and _intact(folders[0]), attempt


def _flip_first_byte(path) -> None:
    data = path.read_bytes()
    path.write_bytes(bytes([data[0] ^ 0xFF]) + data[1:])


def test_the_cache_check_finds_every_change_to_a_file_the_manifest_lists(tmp_path):
    """In-process: a changed byte, a missing, an extra or a half-written file, or a broken manifest."""
    from turret_stab.jitcache import _intact, _write_manifest

    folder = tmp_path / "cache"
    (folder / "sub").mkdir(parents=True)
    for name in ("a.nbi", "a.1.nbc", "sub/b.nbc"):
        (folder / name).write_bytes(os.urandom(1000))
    assert _intact(folder) is False  # files, no manifest: a compilation that never finished
    _write_manifest(folder)
    assert _intact(folder)
    edits = {
        "a byte changed": lambda: _flip_first_byte(folder / "a.1.nbc"),  # (b"x" in its place was 1 in 256 no change)
        "a file removed": lambda: (folder / "sub" / "b.nbc").unlink(),
        "a file added": lambda: (folder / "c.nbi").write_bytes(b""),
        "a temporary file left": lambda: (folder / "a.nbi.tmp.0123").write_bytes(b"half"),
        "the manifest broken": lambda: (folder / "manifest.json").write_text("{"),
        "the manifest a list": lambda: (folder / "manifest.json").write_text("[]"),
    }
    saved = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    for what, edit in edits.items():
        edit()
        assert _intact(folder) is False, what
        for p in folder.rglob("*"):
            if p.is_file() and p not in saved:
                p.unlink()
        for p, data in saved.items():
            p.write_bytes(data)
        assert _intact(folder), what


def test_a_deferred_signal_is_raised_when_the_section_ends_and_replaces_an_error_raised_in_it():
    """In-process, without the CLI's handlers: Ctrl-C inside a deferred section (as in a block or a
    compilation) is a KeyboardInterrupt as the section ends, not where it landed."""
    import time

    from turret_stab import interrupts

    reached = []
    with pytest.raises(KeyboardInterrupt), interrupts.deferred():
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 60  # until Python has run the handler (later on a busy machine), not a count
        while not interrupts.pending() and time.monotonic() < deadline:
            pass
        reached.append("after the signal")
    assert reached == ["after the signal"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the section gave SIGINT back
    with pytest.raises(KeyboardInterrupt) as exc, interrupts.deferred():
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 60
        while not interrupts.pending() and time.monotonic() < deadline:
            pass
        raise ValueError("a failure of the block")
    assert isinstance(exc.value.__context__, ValueError)


def test_a_signal_that_lands_in_a_finalizer_is_delivered_again_after_it_not_dropped(monkeypatch):
    """In-process, under the CLI's handlers: SIGTERM inside a ``__del__`` (Python runs finalizers wherever
    an object dies); raised there it would be printed as "Exception ignored" and lost."""
    import time

    from turret_stab import interrupts

    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    finalized = []
    before = signal.getsignal(signal.SIGTERM)

    class Dying:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):
                pass
            finalized.append("returned")

    with pytest.raises(interrupts.Terminated) as exc, interrupts.handling():
        Dying()  # no reference kept: finalized at once
        assert finalized == ["returned"]
        deadline = time.monotonic() + 60  # a hang guard; it comes back within milliseconds
        while time.monotonic() < deadline:
            time.sleep(0.001)
    assert exc.value.code == 128 + signal.SIGTERM and unraisable == []
    assert signal.getsignal(signal.SIGTERM) == before  # the handlers were given back


def test_two_installations_of_the_same_sources_have_caches_of_their_own(tmp_path):
    """numba's index names a function by its file's path: a second copy of the package (a venv beside a checkout)
    sharing the first's folder found its entries unlisted and compiled again, each in turn (seen in CI beside a
    checkout's runs). The copy's folder differs from this one's; the same copy's is the same from two processes."""
    import turret_stab
    from turret_stab import jitcache

    copy = tmp_path / "site"
    shutil.copytree(Path(turret_stab.__file__).parent, copy / "turret_stab")
    code = "from turret_stab.jitcache import cache_dir; print(cache_dir())"
    env = {**os.environ, "PYTHONPATH": str(copy)}
    theirs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                             cwd=tmp_path).stdout.strip() for _ in range(2)]  # fmt: skip
    assert theirs[0] == theirs[1] and Path(theirs[0]).parent == jitcache.cache_dir().parent
    assert Path(theirs[0]) != jitcache.cache_dir()

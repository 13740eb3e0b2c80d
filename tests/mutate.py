"""Mutation run for developers (slow, not in CI; see docs/testing.md, "Mutation testing").

Single-point AST mutations of ``turret_stab/`` (``+ - * / **`` swapped, comparisons flipped, ``is``
and ``in`` negated, ``and``/``or`` swapped, ``not`` and unary minus dropped, numbers + 1, booleans
flipped), each written into a copy of the repository and run against the tests that execute its line,
fastest first, stopping at the first failure. Which tests execute which line comes from one coverage
run of the suite (``-m "not processes"``), kept in ``.mutation/`` until the sources or tests change.
A line that only runs at import is run against the whole suite. Everything runs on the Python
backend but the mutants of ``compiled.py``, ``batch.py`` and ``plan.py``, which run with numba against the
backend tests, the batch tests and the plan tests (they skip without numba; no map is made for these alone).
``--confirm`` re-runs each survivor against the whole suite (tests that reuse a cached run are not
credited by coverage), then with numba against the tests that start processes (they see the mutant:
the copy is first on their ``PYTHONPATH``) and the backend tests (what only the compiled backend
reads, such as the vehicle's recorded indices); those two must pass on the unmutated code first,
and a process test that fails must fail again alone (their timing is sensitive to load).
Figures and the text formatting of the CLI and the tables are left out.

One JSON line per mutant, then a summary line::

    python tests/mutate.py --sample 300 --seed 1 --jobs 2 --confirm > mutants.jsonl
    python tests/mutate.py turret_stab/kernels.py > kernels.jsonl      # every mutant of one module
    python tests/mutate.py --show turret_stab/loop.py:2010             # one mutant, as a run names it
"""

from __future__ import annotations

import argparse
import ast
import copy
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / ".mutation"
EXCLUDED_MODULES = {"figures.py", "__main__.py"}
EXCLUDED_FUNCTIONS = ("format", "draw_", "_progress_printer", "_stderr_reporter")  # text and figures: name prefixes
COMPILED, COMPILED_TESTS = "turret_stab/compiled.py", ["tests/test_backends.py", "tests/test_kernels.py"]
NUMBA = {COMPILED: COMPILED_TESTS, "turret_stab/batch.py": ["tests/test_batch.py"],
         "turret_stab/plan.py": ["tests/test_plan.py", *COMPILED_TESTS]}  # modules run only with numba  # fmt: skip
HYPOTHESIS_FILES = ["tests/test_backends.py", "tests/test_fuzz_scenarios.py"]  # coverage credits hypothesis
PYTEST = ["-m", "pytest", "-x", "-q", "-p", "no:cacheprovider"]
IN_PROCESS, PROCESSES = ["-m", "not processes"], ["-m", "processes"]  # the second: tests that start processes
PROCESSES_TIMEOUT = 900.0  # s, for the tests that start processes (about 1 minute on 2 cores)
BINARY = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.Pow: ast.Mult,
          ast.FloorDiv: ast.Div, ast.Mod: ast.FloorDiv}  # fmt: skip
COMPARE = {ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Eq: ast.NotEq, ast.NotEq: ast.Eq,
           ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}  # fmt: skip


def _replace(tree: ast.AST, node: ast.AST, new: ast.AST) -> None:
    for parent in ast.walk(tree):
        for field, value in ast.iter_fields(parent):
            if value is node:
                setattr(parent, field, new)
                return
            if isinstance(value, list) and node in value:
                value[value.index(node)] = new
                return


def mutation(node: ast.AST) -> str | None:
    """The name of ``node``'s mutation, or None if it has none."""
    if isinstance(node, (ast.BinOp, ast.AugAssign)) and type(node.op) in BINARY:
        return f"{type(node.op).__name__}->{BINARY[type(node.op)].__name__}"
    if isinstance(node, ast.Compare) and type(node.ops[0]) in COMPARE:
        return f"{type(node.ops[0]).__name__}->{COMPARE[type(node.ops[0])].__name__}"
    if isinstance(node, ast.BoolOp):
        return "and<->or"
    if isinstance(node, ast.Constant) and type(node.value) is bool:
        return "not constant"
    if isinstance(node, ast.Constant) and type(node.value) in (int, float):
        return "+1"
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.Not)):
        return f"drop {type(node.op).__name__}"
    return None


def mutate(tree: ast.Module, index: int) -> ast.Module:
    """A copy of ``tree`` with node ``index`` (in ``ast.walk`` order, one with a ``mutation``) mutated."""
    tree = copy.deepcopy(tree)
    node = list(ast.walk(tree))[index]
    if isinstance(node, (ast.BinOp, ast.AugAssign)):
        node.op = BINARY[type(node.op)]()
    elif isinstance(node, ast.Compare):
        node.ops[0] = COMPARE[type(node.ops[0])]()
    elif isinstance(node, ast.BoolOp):
        node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
    elif isinstance(node, ast.Constant) and type(node.value) is bool:
        node.value = not node.value
    elif isinstance(node, ast.Constant):
        node.value = node.value + 1
    else:
        _replace(tree, node, node.operand)
    return tree


def _excluded_lines(tree: ast.Module) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith(EXCLUDED_FUNCTIONS):
            lines.update(range(node.lineno, (node.end_lineno or node.lineno) + 1))
    return lines


def _digest() -> str:
    tests = [p for p in ROOT.glob("tests/*.py") if p.name != "mutate.py"]
    files = sorted([*ROOT.glob("turret_stab/*.py"), *tests, ROOT / "pyproject.toml"])
    return hashlib.sha256(b"".join(f.read_bytes() for f in files)).hexdigest()[:16]


def _copy(work: Path) -> Path:
    ignore = shutil.ignore_patterns(".venv", "mutants", ".mutation", ".git", "runs", "__pycache__", ".hypothesis")
    shutil.copytree(ROOT, work, ignore=ignore)
    return work


def coverage_map(work: Path, env: dict[str, str]) -> dict:
    """{"lines": {module: {line: [test ids]}}, "durations": {test id: s}} from one coverage run (kept)."""
    cached = CACHE / f"map-{_digest()}.json"
    if cached.exists():
        return json.loads(cached.read_text())
    rc = work / ".coveragerc"
    rc.write_text(f"[run]\nsource = turret_stab\ndynamic_context = test_function\ndata_file = {work}/.coverage\n")
    print("mapping lines to tests (one coverage run of the suite) ...", file=sys.stderr, flush=True)
    subprocess.run([sys.executable, "-m", "coverage", "run", f"--rcfile={rc}", *PYTEST, *IN_PROCESS,
                    "--junitxml=times.xml"], cwd=work, env=env, check=True, stdout=subprocess.DEVNULL)  # fmt: skip
    import coverage

    data = coverage.CoverageData(basename=str(work / ".coverage"))
    data.read()
    lines: dict[str, dict[str, list[str]]] = {}
    for file in data.measured_files():
        by_line = data.contexts_by_lineno(file)
        module = str(Path(file).relative_to(work))
        lines[module] = {str(k): sorted({_node_id(c) for c in v if c}) for k, v in by_line.items()}
    durations: dict[str, float] = {}
    for case in ET.parse(work / "times.xml").iter("testcase"):
        parts = case.get("classname", "").split(".")
        test = case.get("name", "").split("[")[0]
        key = _node_id(".".join([*parts, test]))
        durations[key] = durations.get(key, 0.0) + float(case.get("time", 0))
    CACHE.mkdir(exist_ok=True)
    cached.write_text(json.dumps({"lines": lines, "durations": durations}))
    return {"lines": lines, "durations": durations}


def _node_id(context: str) -> str:
    """pytest node id of coverage's ``tests.test_x.Class.test_f`` context."""
    parts = context.split(".")
    parts = parts[1:] if parts[0] == "tests" else parts
    return f"tests/{parts[0]}.py::" + "::".join(parts[1:])


def mutants(modules: list[str], lines: dict) -> list[dict]:
    found = []
    for module in modules:
        tree = ast.parse((ROOT / module).read_text())
        excluded = _excluded_lines(tree)
        for index, node in enumerate(ast.walk(tree)):
            line = getattr(node, "lineno", 0)
            if line in excluded or mutation(node) is None:
                continue
            if module not in NUMBA and str(line) not in lines.get(module, {}):  # never run: skipped, as mutmut does
                continue
            found.append({"module": module, "index": index, "line": line, "col": node.col_offset,
                          "mutation": mutation(node)})  # fmt: skip
    return found


def show(spec: str) -> str:
    """``MODULE:INDEX`` (as a run prints them) as its source line, a caret under the node, and the change."""
    module, index = spec.rsplit(":", 1)
    source = (ROOT / module).read_text()
    tree = ast.parse(source)
    node = list(ast.walk(tree))[int(index)]
    if mutation(node) is None:
        raise SystemExit(f"{spec}: no mutation at that index")
    changed = mutate(tree, int(index))
    if isinstance(node, ast.UnaryOp):
        after = ast.unparse(node.operand)
    else:
        after = ast.unparse(list(ast.walk(changed))[int(index)])
    line = source.splitlines()[node.lineno - 1]
    caret = " " * node.col_offset + "^"
    return f"{module}:{node.lineno}: {mutation(node)}: {ast.unparse(node)}  ->  {after}\n{line}\n{caret}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("modules", nargs="*", help="modules to mutate (default: turret_stab/ but figures)")
    parser.add_argument("--sample", type=int, help="a random sample of this many mutants")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--recheck", help="a previous run's output: run only its survivors")
    parser.add_argument("--resume", help="a previous run's output: its mutants are skipped")
    parser.add_argument("--confirm", action="store_true", help="re-run survivors against the whole suite")
    parser.add_argument("--show", nargs="+", metavar="MODULE:INDEX", help="print these mutants and stop")
    args = parser.parse_args()
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:  # started in the background (`&`): the process
        signal.signal(signal.SIGINT, signal.default_int_handler)  # tests' Ctrl-C needs the default back
    if args.show:
        print("\n".join(show(spec) for spec in args.show))
        return 0
    modules = args.modules or sorted(
        f"turret_stab/{p.name}" for p in (ROOT / "turret_stab").glob("*.py") if p.name not in EXCLUDED_MODULES
    )
    base = Path(tempfile.mkdtemp(prefix="mutate_"))
    env = {**os.environ, "NUMBA_CACHE_DIR": str(base / "numba"), "PYTHONDONTWRITEBYTECODE": "1",
           "MUTANT_UNDER_TEST": "1"}  # conftest: the Python backend  # fmt: skip
    copies = [_copy(base / f"repo{j}") for j in range(args.jobs)]
    if all(m in NUMBA for m in modules):  # their tests are fixed: no map (and no durations) needed
        mapping: dict = {"lines": {}, "durations": {}}
    else:
        mapping = coverage_map(copies[0], {**env, "PYTHONPATH": str(copies[0])})
    every = mutants(modules, mapping["lines"])
    chosen = random.Random(args.seed).sample(every, args.sample) if args.sample else every
    if args.recheck:  # only the survivors of a previous run, on the same sources, against today's tests
        old = [json.loads(line) for line in Path(args.recheck).read_text().splitlines()]
        chosen = [
            {k: r[k] for k in ("module", "index", "line", "mutation")} for r in old if r.get("status") == "survived"
        ]
    if args.resume:  # skip the mutants a previous run of the same sample wrote
        done = {(r["module"], r["index"]) for r in map(json.loads, Path(args.resume).read_text().splitlines())
                if "module" in r}  # fmt: skip
        chosen = [m for m in chosen if (m["module"], m["index"]) not in done]
    print(f"{len(chosen)} of {len(every)} mutants", file=sys.stderr, flush=True)
    free = list(copies)
    lock = threading.Lock()
    durations = {k: v for k, v in mapping["durations"].items() if k.startswith("tests/test_")}
    for file in HYPOTHESIS_FILES:
        durations[file] = sum(v for k, v in durations.items() if k.startswith(file + "::"))
    whole = sorted(durations, key=durations.get)
    whole = [t for t in whole if t not in HYPOTHESIS_FILES]

    numba_env = {k: v for k, v in env.items() if k != "MUTANT_UNDER_TEST"}

    def beyond_the_python_suite(work: Path) -> tuple[str, int]:
        """The tests that start processes (they import the copy: it is first on their PYTHONPATH), then the
        backend tests (code that only the compiled backend reads); both with numba, as CI runs them."""
        status, ran = _run(work, numba_env, ["tests"], durations, PROCESSES, PROCESSES_TIMEOUT)
        if status.startswith("killed: FAILED "):  # timing-sensitive under load: it must fail again alone
            failed = status.removeprefix("killed: FAILED ").split(" - ")[0]
            if _run(work, numba_env, [failed], durations, PROCESSES, PROCESSES_TIMEOUT)[0] == "survived":
                status = "survived"
        if status == "survived":
            status, more = _run(work, numba_env, sorted({t for v in NUMBA.values() for t in v}), durations,
                                timeout=PROCESSES_TIMEOUT)  # fmt: skip
            ran += more
        return status, ran

    if args.confirm:  # they must pass on the unmutated code, or every survivor would count as killed
        status, _ = beyond_the_python_suite(copies[0])
        if status != "survived":
            raise SystemExit(f"the process and backend tests fail without a mutant ({status}): fix them first")

    def check(mutant: dict) -> dict:
        with lock:
            work = free.pop()
        path = work / mutant["module"]
        original = path.read_text()
        try:
            path.write_text(ast.unparse(mutate(ast.parse(original), mutant["index"])))
            compiled = mutant["module"] in NUMBA  # under the map's Python backend their tests skip
            run_env = numba_env if compiled else env
            covering = NUMBA[mutant["module"]] if compiled else mapping["lines"][mutant["module"]][str(mutant["line"])]
            covering = sorted({t for c in covering for t in ([c] if c.startswith("tests/test_") else HYPOTHESIS_FILES)})
            tests = sorted(covering or whole, key=lambda t: durations.get(t, 1.0))
            status, ran = _run(work, run_env, tests, durations)
            if status == "survived" and args.confirm:
                if covering:
                    status, ran = _run(work, run_env, whole, durations)
                if status == "survived":
                    status, more = beyond_the_python_suite(work)
                    ran += more
                status = status.replace("killed", "killed by the whole suite", 1) if status != "survived" else status
        finally:
            path.write_text(original)
            with lock:
                free.append(work)
        source = original.splitlines()[mutant["line"] - 1].strip()
        return {**mutant, "status": status, "tests": ran, "source": source}

    start, results = time.time(), []
    with ThreadPoolExecutor(args.jobs) as pool:
        for result in pool.map(check, chosen):
            results.append(result)
            print(json.dumps({**result, "s": round(time.time() - start)}), flush=True)
    survived = [r for r in results if r["status"] == "survived"]
    errors = [r for r in results if r["status"].startswith("error")]
    print(json.dumps({"mutants": len(results), "population": len(every), "survived": len(survived),
                      "errors": len(errors), "seed": args.seed, "s": round(time.time() - start)}))  # fmt: skip
    shutil.rmtree(base, ignore_errors=True)
    return 0


def _run(
    work: Path,
    env: dict[str, str],
    tests: list[str],
    durations: dict[str, float],
    marker: list[str] = IN_PROCESS,
    timeout: float | None = None,
) -> tuple[str, int]:
    timeout = timeout or 60 + 3 * sum(durations.get(t, 1.0) for t in tests)
    try:
        done = subprocess.run([sys.executable, *PYTEST, *marker, *tests], cwd=work,
                              env={**env, "PYTHONPATH": str(work)}, capture_output=True, text=True,
                              timeout=timeout)  # fmt: skip
    except subprocess.TimeoutExpired:
        return "timeout", len(tests)
    if done.returncode == 0:
        return "survived", len(tests)
    if done.returncode in (1, 2, 4) or done.returncode < 0:  # failed, broke collection (4), or crashed
        first = next((line for line in done.stdout.splitlines() if line.startswith(("FAILED ", "ERROR "))), "")
        return f"killed{': ' + first if first else ''}", len(tests)
    return f"error: pytest exited {done.returncode}: {done.stdout[-300:]}", len(tests)


if __name__ == "__main__":
    sys.exit(main())

"""Mutation run of ``turret_stab/kernels.py`` for developers (slow, not in CI; see the README, "Mutation
testing"): every single-point AST mutation (``+ - * / **`` swapped, comparisons flipped, numeric
constants + 1, unary minus dropped), each run against the physics and observer tests on the Python
backend, in a copy of the repository. One JSON line per mutant, then a total::

    python tests/mutate_kernels.py > kernels_mutants.jsonl
"""

from __future__ import annotations

import ast
import copy
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = ["tests/test_kernels.py", "tests/test_lean_loop.py", "tests/test_observers.py", "tests/test_controller.py",
         "tests/test_beyond.py", "tests/test_strength.py", "tests/test_reference.py", "tests/test_physics.py",
         "tests/test_paper_claims.py"]  # fmt: skip
BINARY = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.Pow: ast.Mult}
COMPARE = {ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Eq: ast.NotEq, ast.NotEq: ast.Eq}


def mutate(tree: ast.Module, index: int) -> ast.Module | None:
    """A copy of ``tree`` with node ``index`` (in ``ast.walk`` order) mutated, or None if it has no mutation."""
    tree = copy.deepcopy(tree)
    node = list(ast.walk(tree))[index]
    if isinstance(node, (ast.BinOp, ast.AugAssign)) and type(node.op) in BINARY:
        node.op = BINARY[type(node.op)]()
    elif isinstance(node, ast.Compare) and type(node.ops[0]) in COMPARE:
        node.ops[0] = COMPARE[type(node.ops[0])]()
    elif isinstance(node, ast.Constant) and type(node.value) in (int, float):
        node.value = node.value + 1
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        for parent in ast.walk(tree):
            for field, value in ast.iter_fields(parent):
                if value is node:
                    setattr(parent, field, node.operand)
                    return tree
                if isinstance(value, list) and node in value:
                    value[value.index(node)] = node.operand
                    return tree
        return None
    else:
        return None
    return tree


def main() -> int:
    work = Path(tempfile.mkdtemp(prefix="mutate_kernels_")) / "repo"
    shutil.copytree(ROOT, work, ignore=shutil.ignore_patterns(".venv", "mutants", ".git", "runs", "__pycache__"))
    path = work / "turret_stab" / "kernels.py"
    original = path.read_text()
    tree = ast.parse(original)
    env = {**os.environ, "MUTANT_UNDER_TEST": "kernels", "PYTHONPATH": str(work)}  # conftest: Python backend
    lines, start, killed, total = original.splitlines(), time.time(), 0, 0
    for index, node in enumerate(ast.walk(tree)):
        mutant = mutate(tree, index)
        if mutant is None:
            continue
        path.write_text(ast.unparse(mutant))
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-m", "not processes", *TESTS]
        done = subprocess.run(command, cwd=work, env=env, capture_output=True, text=True, timeout=900)
        line = getattr(node, "lineno", 0)
        status = "killed" if done.returncode != 0 else "survived"
        killed, total = killed + (status == "killed"), total + 1
        print(json.dumps({"line": line, "node": type(node).__name__, "status": status,
                          "source": lines[line - 1].strip() if line else "", "s": round(time.time() - start)}),
              flush=True)  # fmt: skip
    path.write_text(original)
    print(json.dumps({"mutants": total, "killed": killed}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

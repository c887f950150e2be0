"""The house's size rules: no module of lio, network or filter over 800 lines, no function over 80 lines of
code (its docstring aside)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lio", "network", "filter")
MAX_MODULE_LINES = 800
MAX_FUNCTION_LINES = 80


def _sources() -> list[Path]:
    return sorted(f for pkg in PACKAGES for f in (ROOT / pkg).rglob("*.py"))


def _code_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines of a function without its docstring."""
    first = node.body[0]
    has_doc = (
        isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str)
    )
    doc = first.end_lineno - first.lineno + 1 if has_doc and first.end_lineno is not None else 0
    start = min([d.lineno for d in node.decorator_list] + [node.lineno])
    return (node.end_lineno or node.lineno) - start + 1 - doc


def test_no_module_over_800_lines():
    long = {
        str(f.relative_to(ROOT)): n for f in _sources() if (n := len(f.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert _sources() and not long, long


def test_no_function_over_80_lines():
    long = {}
    for f in _sources():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and _code_lines(node) > MAX_FUNCTION_LINES:
                long[f"{f.relative_to(ROOT)}:{node.lineno} {node.name}"] = _code_lines(node)
    assert not long, long


def test_the_counter_sees_a_long_function():
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    node = ast.parse(f'def f():\n    """doc\n    more"""\n{body}\n').body[0]
    assert isinstance(node, ast.FunctionDef) and _code_lines(node) == MAX_FUNCTION_LINES + 1

"""No unit too long to read at once: no function over 60 lines and no class over 300 in the shipped code (the
service package and the client library), outside compiled numba kernels.

A kernel is a function decorated ``@njit`` / ``@jit`` / ``@vectorize`` / ``@guvectorize`` / ``@cfunc`` (bare, called
or as ``numba.<name>``), or anything inside one: numba compiles one function whole, and splitting a hot kernel costs
calls the tick cannot pay; a pure-Python reference of the same formula sits beside it. A module that is a kernel as
a whole (compiled some other way than by decorator) goes in :data:`KERNEL_MODULES` with its reason.

Lines are counted from the ``def`` / ``class`` line (decorators excluded) to the last line of the body, docstring
and comments included: what a reader has to hold at once.

There is no list of exceptions: a unit over the limit is split, not listed.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ROOTS = (REPO / "service" / "stringpose", REPO / "clients" / "stringpose_client")
MAX_FUNCTION_LINES = 60
MAX_CLASS_LINES = 300
KERNEL_DECORATORS = {"njit", "jit", "vectorize", "guvectorize", "cfunc"}

# module (from the repository root) -> why it is a compiled kernel as a whole. Empty: every kernel of the tree is
# a decorated function.
KERNEL_MODULES: dict[str, str] = {}


def _is_kernel_decorator(node: ast.expr) -> bool:
    target = node.func if isinstance(node, ast.Call) else node
    if isinstance(target, ast.Attribute):
        return target.attr in KERNEL_DECORATORS
    return isinstance(target, ast.Name) and target.id in KERNEL_DECORATORS


def _units(tree: ast.AST, prefix: str = "") -> list[tuple[str, str, int, int]]:
    """(qualified name, "function" | "class", first line, lines) of every function and class not in a kernel."""
    out = []
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            if any(_is_kernel_decorator(d) for d in node.decorator_list):
                continue  # a compiled kernel, and everything inside it
            name = f"{prefix}{node.name}"
            kind = "class" if isinstance(node, ast.ClassDef) else "function"
            out.append((name, kind, node.lineno, node.end_lineno - node.lineno + 1))
            out.extend(_units(node, name + "."))
        else:
            out.extend(_units(node, prefix))
    return out


def _sizes() -> dict[tuple[str, str], tuple[str, int, int]]:
    """(module, qualified name) -> (kind, first line, lines), for every Python module of the shipped code."""
    sizes = {}
    for root in ROOTS:
        for path in sorted(root.rglob("*.py")):
            module = path.relative_to(REPO).as_posix()
            if module in KERNEL_MODULES:
                continue
            for name, kind, line, n in _units(ast.parse(path.read_text(), filename=str(path))):
                sizes[(module, name)] = (kind, line, n)
    return sizes


def _limit(kind: str) -> int:
    return MAX_CLASS_LINES if kind == "class" else MAX_FUNCTION_LINES


def test_no_function_over_60_lines_and_no_class_over_300():
    over = [
        f"{module}:{line} {name} ({kind}, {n} lines > {_limit(kind)})"
        for (module, name), (kind, line, n) in sorted(_sizes().items())
        if n > _limit(kind)
    ]
    assert not over, "split these:\n" + "\n".join(over)


def test_kernel_modules_exist_and_say_why():
    for module, reason in KERNEL_MODULES.items():
        assert (REPO / module).is_file(), module
        assert reason.strip(), f"{module}: say why the whole module is a compiled kernel"


def test_the_rule_sees_a_long_function_a_long_class_and_spares_a_kernel():
    body = "\n".join(f"    x{i} = {i}" for i in range(60))
    src = (
        f"def long():\n{body}\n\n"
        f"def short():\n    return 1\n\n"
        f"@njit(cache=True)\ndef kernel():\n{body}\n\n"
        f"@numba.njit\ndef kernel2():\n{body}\n\n"
        "class Big:\n" + "\n".join(f"    def m{i}(self):\n        return {i}\n" for i in range(101))
    )
    units = {name: (kind, n) for name, kind, _, n in _units(ast.parse(src))}
    assert units["long"] == ("function", 61) and units["short"] == ("function", 2)
    assert "kernel" not in units and "kernel2" not in units
    assert units["Big"][0] == "class" and units["Big"][1] > MAX_CLASS_LINES and units["Big.m0"] == ("function", 2)

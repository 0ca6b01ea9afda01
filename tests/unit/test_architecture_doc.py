"""docs/architecture.md matches the code: every file its "To change X, open Y" table, its data path and its prose name
exists, and every name it gives a file (``path::name``, ``path`` (``name``, ...), ``messages.NAME``,
``pkg.module.NAME``) is defined there. A row that outlives a move or a rename fails here, not in a reader's hands."""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "architecture.md"
SERVICE = REPO / "service" / "stringpose"
CLIENT = REPO / "clients" / "stringpose_client"
ROOTS = ("clients/", "service/", "tests/", "bench/", "docs/", "scripts/", "docker/", "config/", "examples/", "fuzz/",
         "pyproject.toml")  # fmt: skip
TICKED = re.compile(r"`([^`]+)`")
PATHLIKE = re.compile(r"^[\w.\-/]+\.(py|md|json|yaml|toml|sh|html|js)$|^[\w\-]+(/[\w\-]+)*/$")
IDENT = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)?$")


def _resolve(token: str, here: Path | None) -> Path:
    """A path as the page writes it: from the repository root (tests/, docs/, ...), else from the package
    (service/stringpose), else, for a bare file name, beside the cell's previous path."""
    if token.startswith(ROOTS):
        return REPO / token
    if "/" not in token.rstrip("/") and here is not None and (here / token).exists():
        return here / token
    return SERVICE / token


@cache
def _defined(path: Path) -> dict[str, set[str]]:
    """Module-level names of a Python file -> the names defined in each class body (or an empty set)."""
    tree = ast.parse(path.read_text())
    out: dict[str, set[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            members: set[str] = set()
            for b in node.body:
                if isinstance(b, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                    members.add(b.name)
                elif isinstance(b, ast.AnnAssign) and isinstance(b.target, ast.Name):
                    members.add(b.target.id)
                elif isinstance(b, ast.Assign):
                    members.update(t.id for t in b.targets if isinstance(t, ast.Name))
            out[node.name] = members
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            out[node.name] = set()
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                for n in ast.walk(t):
                    if isinstance(n, ast.Name):
                        out[n.id] = set()
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            out[node.target.id] = set()
        elif isinstance(node, ast.ImportFrom | ast.Import):
            for a in node.names:
                out[(a.asname or a.name).split(".")[0]] = set()
    return out


def _has(path: Path, name: str) -> bool:
    top, _, member = name.partition(".")
    names = _defined(path)
    return top in names and (not member or member in names[top])


DOTTED = re.compile(r"^(kinematics|fpga|core|api|calibration|sync|export|emulator|interop)\.(\w+)\.(\w+)$")


def _named(token: str) -> tuple[Path, str] | None:
    """``messages.NAME`` (the wire contract) or ``pkg.module.NAME`` -> (file, name)."""
    if token.startswith("messages."):
        return CLIENT / "messages.py", token.removeprefix("messages.")
    dotted = DOTTED.match(token)
    return (SERVICE / dotted[1] / f"{dotted[2]}.py", dotted[3]) if dotted else None


def _chunks(text: str) -> list[tuple[int, str]]:
    """(first line, text): each table row's cells, and each paragraph of prose joined into one line."""
    out: list[tuple[int, str]] = []
    para: list[str] = []
    start = 0
    for lineno, line in enumerate(text.splitlines() + [""], 1):
        if line.startswith("|"):
            out += [(lineno, cell) for cell in line.split(" | ")]
        elif line.strip():
            start = start or lineno
            para.append(line)
            continue
        if para:
            out.append((start, " ".join(para)))
        para, start = [], 0
    return out


def _checks() -> list[tuple[str, str, Path, str | None]]:
    """(where, token, file, name or None) for every path and named definition the page gives."""
    text = DOC.read_text()
    out: list[tuple[str, str, Path, str | None]] = []
    for lineno, cell in _chunks(text):
        where = f"docs/architecture.md:{lineno}"
        here: Path | None = None
        # a path, and the names (or files) in the parentheses right after it
        for m in re.finditer(r"`([^`]+)`(?:\s*\(([^()]*)\))?", cell):
            token, paren = m.group(1), m.group(2)
            file_token, _, name = token.partition("::")
            if (named := _named(token)) is not None:
                out.append((where, token, *named))
                continue
            if not PATHLIKE.match(file_token):
                continue
            path = _resolve(file_token, here)
            out.append((where, token, path, name or None))
            # a name right after a path, as in `core/kernel.py` `CAL_SCALE`
            adjacent = re.match(r"\s*`([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)?)`", cell[m.end(1) + 1 :])
            if adjacent and path.suffix == ".py" and not m.group(2):
                out.append((where, adjacent[1], path, adjacent[1]))
            here = path if file_token.endswith("/") else path.parent
            for inner in TICKED.findall(paren or ""):
                if (named := _named(inner)) is not None:
                    out.append((where, inner, *named))
                elif PATHLIKE.match(inner):
                    out.append((where, inner, _resolve(inner, here), None))
                elif IDENT.match(inner) and path.suffix == ".py":
                    out.append((where, inner, path, inner))
    # the data path's block: the files it names, bare
    block = text[text.index("## The data path of one tick") : text.index("## The layers")]
    for token in re.findall(r"\b((?:core|fpga|kinematics)/\w+\.py)\b", block):
        out.append(("docs/architecture.md (data path)", token, SERVICE / token, None))
    return out


CHECKS = _checks()


def test_the_page_names_files_at_all():
    assert len(CHECKS) > 100  # the parser found the table: a page rewritten past its format fails here


@pytest.mark.parametrize(("where", "token", "path", "name"), CHECKS, ids=[f"{c[0]}:{c[1]}" for c in CHECKS])
def test_every_file_and_name_the_page_gives_exists(where, token, path, name):
    assert path.exists(), f"{where}: `{token}`: {path.relative_to(REPO)} does not exist"
    if name is not None:
        assert path.suffix == ".py", f"{where}: `{token}`: a name given for a file that is not Python"
        assert _has(path, name), f"{where}: `{token}`: {path.relative_to(REPO)} defines no {name!r}"

"""The shipped code says why, not which ticket: no comment, docstring or string in the service package or the client
library names an issue by its number ("issue 17"), which nothing in the repository explains. Say the reason.

:data:`TO_BE_REWORDED` names the files another engineer owns that still do, each with its count when listed and its
owner; an entry fails here once its file is clean (remove the entry) or names more than listed."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ROOTS = (REPO / "service" / "stringpose", REPO / "clients" / "stringpose_client")
ISSUE_NUMBER = re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE)

# module (from the repository root) -> (mentions when listed, the owner who rewords them). Shrink it; never grow it.
TO_BE_REWORDED: dict[str, tuple[int, str]] = {
    "service/stringpose/core/acquisition.py": (1, "issue-29"),  # the gap hold's docstring
}


def _mentions() -> dict[str, int]:
    found = {}
    for root in ROOTS:
        for path in sorted(root.rglob("*.py")):
            n = len(ISSUE_NUMBER.findall(path.read_text()))
            if n:
                found[path.relative_to(REPO).as_posix()] = n
    return found


def test_no_issue_numbers_in_the_shipped_code():
    extra = {m: n for m, n in _mentions().items() if m not in TO_BE_REWORDED}
    assert not extra, f"say the reason instead of the issue number in: {extra}"


@pytest.mark.parametrize("module", sorted(TO_BE_REWORDED))
def test_a_file_to_be_reworded_still_needs_it_and_has_not_grown(module):
    listed, owner = TO_BE_REWORDED[module]
    n = _mentions().get(module, 0)
    assert n > 0, f"{module} names no issue number now: remove its TO_BE_REWORDED entry"
    assert n <= listed, f"{module} names {n} issue numbers, {listed} when listed: reword them ({owner})"


def test_the_pattern_sees_the_forms_in_use():
    hits = ["issue 17", "Issue 25: x", "(issues 15/17)", "issue #4", "issue17"]
    misses = ["an issue with the board", "issued 17 reads", "tissue 3"]
    assert all(ISSUE_NUMBER.search(h) for h in hits)
    assert not any(ISSUE_NUMBER.search(m) for m in misses)

"""The shipped code says why, not which ticket: no comment, docstring or string in the service package or the client
library names an issue by its number ("issue 17"), which nothing in the repository explains. Say the reason."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ROOTS = (REPO / "service" / "stringpose", REPO / "clients" / "stringpose_client")
ISSUE_NUMBER = re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE)


def _mentions() -> dict[str, int]:
    found = {}
    for root in ROOTS:
        for path in sorted(root.rglob("*.py")):
            n = len(ISSUE_NUMBER.findall(path.read_text()))
            if n:
                found[path.relative_to(REPO).as_posix()] = n
    return found


def test_no_issue_numbers_in_the_shipped_code():
    extra = _mentions()
    assert not extra, f"say the reason instead of the issue number in: {extra}"


def test_the_pattern_sees_the_forms_in_use():
    hits = ["issue 17", "Issue 25: x", "(issues 15/17)", "issue #4", "issue17"]
    misses = ["an issue with the board", "issued 17 reads", "tissue 3"]
    assert all(ISSUE_NUMBER.search(h) for h in hits)
    assert not any(ISSUE_NUMBER.search(m) for m in misses)

"""Every test module that starts a browser, a server or another process is marked so: the unit
tier (`make test-fast`) must stay fast and self-contained."""

from __future__ import annotations

import re
from pathlib import Path

TESTS = Path(__file__).resolve().parent
# what gives a module away (its source), and the marks that may carry it
NEEDS = {
    "browser": (re.compile(r"\bplaywright\b"), ("browser",)),
    "e2e": (
        re.compile(r"\b(uvicorn|start_bridge|Popen|start_ui|hr\.Rig|_start_api)\b"),
        ("e2e", "browser"),
    ),
}


def _marked(source: str, marks: tuple[str, ...]) -> bool:
    return any(f"pytest.mark.{m}" in source for m in marks)


def test_modules_that_start_browsers_servers_or_processes_say_so():
    missing = []
    for path in sorted(TESTS.rglob("test_*.py")):
        if path == Path(__file__):
            continue
        source = path.read_text()
        for tier, (pattern, marks) in NEEDS.items():
            if pattern.search(source) and not _marked(source, marks):
                missing.append(f"{path.relative_to(TESTS)}: uses {pattern.pattern}, not {tier}")
    assert not missing, "\n".join(missing)

"""Helpers that single-file agents repeat on purpose are marked `# Copied from dsac.<module>.<name>`.

Each marked copy must stay identical to its origin, so a fix to the origin is a fix everywhere.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

DSAC = Path(__file__).resolve().parents[1] / "dsac"
MARK = re.compile(r"^# Copied from dsac\.(\w+)\.(\w+)\s*$")


def top_level_source(path: Path, name: str) -> str:
    source = path.read_text()
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)) and node.name == name:
            return ast.get_source_segment(source, node)
    raise LookupError(f"{name} not found in {path.name}")


def marked_copies():
    for path in sorted(DSAC.glob("*.py")):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            m = MARK.match(line)
            if m:
                yield path, i + 1, m.group(1), m.group(2)


COPIES = list(marked_copies())


def test_marked_copies_exist_once_agents_do():
    agent_files = [p for p in DSAC.glob("*.py") if p.name not in ("__init__.py", "buffer.py", "dqn.py")]
    if agent_files:
        assert COPIES, "agent files exist but none marks its copied helpers"


@pytest.mark.parametrize("path,line,module,name", COPIES, ids=[f"{p.name}:{n}" for p, _, _, n in COPIES])
def test_copy_is_identical(path, line, module, name):
    origin = top_level_source(DSAC / f"{module}.py", name)
    copy = top_level_source(path, name)
    # the marker must sit directly above the copied definition
    following = path.read_text().splitlines()[line]
    assert following.split("(")[0].split(":")[0].split()[-1] == name, f"{path.name}:{line} marks {name}"
    assert copy == origin, f"{path.name}: {name} differs from dsac.{module}.{name}"

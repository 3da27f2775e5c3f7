"""The reading order of the agent files (issue 53): each agent's part opens with its algorithm, the update
comes early in it, and what sits between the agent classes and the harness banner is only marked copies.

The numbers, per agent class (its "part": from the top of the file, or from the preceding class's end in a
two-class file, to the end of the class):
- the update (`train`, one hop from `learn`) starts within 500 lines of the part's start;
- a part is at most 700 lines (docstring, config and presets, networks, losses, the class);
- in the two-class files (qrsac.py, iqnsac.py), after the last agent class and down to the banner, the
  "Building blocks" section: every function and class there is a marked copy (`# Copied from
  dsac.<module>.<name>`, compared with its origin by tests/test_copies.py), or a speed-section twin of a
  literal form in the one speed section (its own test checks that both agree), or `main`; besides them,
  only one-line assignments.
"""

from __future__ import annotations

import ast
import re

import pytest
from test_copies import AGENT_FILES, BANNER

UPDATE_WITHIN = 500
PART_AT_MOST = 700


def layout(path):
    """(banner line, [(class name, part start, train line, class end)], top-level nodes after the last class
    and above the banner)."""
    source = path.read_text()
    banner = source[:source.find(BANNER)].count("\n") + 1
    tree = ast.parse(source)
    agents, start = [], 1
    for node in tree.body:
        if not isinstance(node, ast.ClassDef) or node.lineno > banner:
            continue
        train = [f for f in node.body if isinstance(f, ast.FunctionDef) and f.name == "train"]
        names = {t.id for a in node.body if isinstance(a, ast.Assign) for t in a.targets
                 if isinstance(t, ast.Name)}
        if train and {"NAME", "CONFIG"} <= names:
            agents.append((node.name, start, train[0].lineno, node.end_lineno))
            start = node.end_lineno + 1
    tail = [n for n in tree.body if agents[-1][3] < n.lineno < banner]
    return banner, agents, tail


@pytest.mark.parametrize("path", AGENT_FILES, ids=lambda p: p.name)
def test_each_agents_part_opens_with_its_algorithm_and_reaches_the_update_early(path):
    _, agents, _ = layout(path)
    assert len(agents) == (2 if path.name in ("qrsac.py", "iqnsac.py") else 1), agents
    for name, start, train, end in agents:
        assert train - start < UPDATE_WITHIN, f"{path.name}: {name}.train starts {train - start} lines in"
        assert end - start + 1 <= PART_AT_MOST, f"{path.name}: {name}'s part is {end - start + 1} lines"


@pytest.mark.parametrize("name", ["qrsac.py", "iqnsac.py"])
def test_the_two_class_files_end_their_algorithm_part_with_marked_copies_only(name):
    path = next(p for p in AGENT_FILES if p.name == name)
    banner, agents, tail = layout(path)
    lines = path.read_text().splitlines()
    assert len(tail) > 5, f"{name}: no building-blocks section after the agent classes"
    # the one speed section (its test checks values and gradients against the literal forms) and `main`
    speed = [i + 1 for i in range(agents[-1][3], banner - 1) if re.match(r"# (-- )?Speed\b", lines[i])]
    assert len(speed) <= 1, f"{name}: speed sections at lines {speed}"
    for node in tail:
        if isinstance(node, ast.Assign):
            assert node.end_lineno == node.lineno, f"{name}:{node.lineno}: a multi-line assignment"
            continue
        assert isinstance(node, (ast.FunctionDef, ast.ClassDef)), \
            f"{name}:{node.lineno}: a {type(node).__name__} after the agent classes, above the banner"
        first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
        marked = lines[first - 2].strip().startswith("# Copied from dsac.")
        in_speed = bool(speed) and first > speed[0]
        assert marked or in_speed or node.name == "main", \
            f"{name}:{first}: {node.name} sits in the building-blocks section without a '# Copied from' mark"

"""The shape of the code, checked against what CONTRIBUTING.md says (parsed with ast, nothing
imported): the family import graph, imports at module top, no function over 80 lines."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 80
# Functions known to be longer, to split next (the check covers everything else).
LONG_FOR_NOW = set()


def _modules(folder):
    return sorted(p for p in (ROOT / folder).rglob("*.py"))


def _family(path):
    """``aam`` for nodes/aam/x.py, ``common`` for nodes/common.py, ``runtime`` for runtime/."""
    rel = path.relative_to(ROOT).parts
    if rel[0] == "runtime":
        return "runtime"
    return rel[1] if len(rel) > 2 else rel[1][:-3]


def _imported(path, node):
    """Dotted module names a (relative or absolute) import statement refers to."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        pkg = ["facegraph", *path.relative_to(ROOT).parts[:-1]]
        pkg = pkg[:len(pkg) - node.level + 1]
        return [".".join(pkg + ([node.module] if node.module else []))]
    return [node.module]


def _family_of_module(name):
    parts = name.split(".")
    if parts[:2] == ["facegraph", "runtime"]:
        return "runtime"
    if parts[:2] == ["facegraph", "nodes"] and len(parts) > 2:
        return parts[2]
    return None


def code_graph():
    g = nx.DiGraph()
    for path in _modules("nodes") + _modules("runtime"):
        if path == ROOT / "nodes" / "__init__.py":
            continue
        fam = _family(path)
        g.add_node(fam)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for name in _imported(path, node):
                    dep = _family_of_module(name)
                    # every family may use the runtime (the table lists what else)
                    if dep and dep != fam and (dep != "runtime" or fam == "runtime"):
                        g.add_edge(fam, dep, where=f"{path.relative_to(ROOT)}:{node.lineno}")
    return g


def documented_graph():
    """The block under "Which family imports which" in CONTRIBUTING.md: one line per family,
    ``name  dep, dep`` (``nodes/x.py`` names the module ``x``; words in brackets are notes)."""
    text = (ROOT / "CONTRIBUTING.md").read_text()
    section = text.split("## Which family imports which", 1)[1]
    block = section.split("```", 2)[1]
    g = nx.DiGraph()
    for line in block.strip().splitlines():
        name, _, deps = line.strip().partition(" ")
        name = re.sub(r"^nodes/|\.py$", "", name)
        g.add_node(name)
        for dep in re.sub(r"\(.*?\)", "", deps).split(","):
            if dep.strip() and dep.strip() != "runtime":
                g.add_edge(name, dep.strip())
    return g


def test_the_family_graph_is_the_documented_one_and_has_no_cycle():
    code, doc = code_graph(), documented_graph()
    assert nx.is_directed_acyclic_graph(code), nx.find_cycle(code)
    assert set(code) == set(doc), ("families in the code but not in CONTRIBUTING.md: "
                                   f"{sorted(set(code) - set(doc))}; documented but absent: "
                                   f"{sorted(set(doc) - set(code))}")
    undocumented = [f"{a} -> {b} ({code.edges[a, b]['where']})" for a, b in code.edges
                    if not doc.has_edge(a, b)]
    assert not undocumented, ("imports CONTRIBUTING.md does not list (add them there if the "
                              "direction is right): " + "; ".join(undocumented))
    unused = [f"{a} -> {b}" for a, b in doc.edges if not code.has_edge(a, b)]
    assert not unused, "CONTRIBUTING.md lists imports the code does not make: " + ", ".join(unused)
    assert not any(code.has_edge("runtime", f) for f in code if f != "runtime")


def _functions(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def test_no_function_is_longer_than_80_lines():
    """Counted from ``def`` to the last line, docstring included (nodes/ and runtime/)."""
    long = []
    for path in _modules("nodes") + _modules("runtime"):
        for fn in _functions(ast.parse(path.read_text())):
            n = fn.end_lineno - fn.lineno + 1
            if n > MAX_LINES and f"{path.relative_to(ROOT)}:{fn.name}" not in LONG_FOR_NOW:
                long.append(f"{path.relative_to(ROOT)}:{fn.lineno} {fn.name} ({n} lines)")
    assert not long, "split into named steps: " + "; ".join(long)


def _deferred_modules():
    """The modules CONTRIBUTING.md's "Imports" section allows inside functions (backticked
    names in its table's first column)."""
    text = (ROOT / "CONTRIBUTING.md").read_text()
    section = text.split("### Imports", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^\| `([\w.]+)`", section, re.M))


def test_imports_sit_at_module_top_unless_deferred_the_one_way():
    """An import inside a function is of a module CONTRIBUTING.md lists as heavy or optional,
    and says so on its line (``# deferred: ...``)."""
    allowed = _deferred_modules()
    assert {"av", "librosa", "matplotlib"} <= allowed
    bad = []
    for path in _modules("nodes"):
        source = path.read_text()
        lines = source.splitlines()
        for fn in _functions(ast.parse(source)):
            for node in ast.walk(fn):
                if not isinstance(node, (ast.Import, ast.ImportFrom)):
                    continue
                names = [node.module] if isinstance(node, ast.ImportFrom) else [
                    a.name for a in node.names]
                ok = all(any(n == m or n.startswith(m + ".") for m in allowed) for n in names)
                if not ok or "# deferred:" not in lines[node.end_lineno - 1]:
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {', '.join(names)}")
    assert not bad, "move to the module top (or document why not): " + "; ".join(sorted(set(bad)))

"""The contributor docs are the project's own and the plugin author's guide is true: its code is
the example plugin's code, and that example builds, installs, passes its own tests and runs in a
graph through the command line."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "plugins.md"
EXAMPLE = ROOT / "examples" / "facegraph-example-plugin"


def _blocks(text, lang):
    """Code blocks of a language, without those marked ``<!-- snippet ... -->`` above them."""
    out = []
    for m in re.finditer(rf"(<!-- snippet[^>]*-->\n)?```{lang}\n(.*?)```", text, re.S):
        if not m.group(1):
            out.append(m.group(2))
    return out


def test_guide_code_is_the_example_code():
    guide = GUIDE.read_text()
    sources = "\n".join(p.read_text() for p in EXAMPLE.rglob("*.py"))
    blocks = _blocks(guide, "python")
    assert len(blocks) >= 4
    for block in blocks:
        assert block.strip() in sources, f"docs/plugins.md code not in the example:\n{block}"
    for block in _blocks(guide, "toml"):
        assert block.strip() in (EXAMPLE / "pyproject.toml").read_text()


def test_contributor_docs_are_about_the_project():
    assert not (ROOT / "docs" / "TEAM.md").exists()
    text = (ROOT / "CONTRIBUTING.md").read_text() + GUIDE.read_text()
    for phrase in ("issues show", "the brief", "helper", "seven other", "your issue"):
        assert phrase not in text.lower(), phrase
    readme = (ROOT / "README.md").read_text()
    assert "CONTRIBUTING.md" in readme and "docs/plugins.md" in readme
    # every runtime module CONTRIBUTING's layout names exists, and every one is named
    named = set(re.findall(r"^  (\w+)\.py", (ROOT / "CONTRIBUTING.md").read_text(), re.M))
    present = {p.stem for p in (ROOT / "runtime").glob("*.py") if p.stem != "__init__"}
    present |= {p.stem for p in (ROOT / "nodes").glob("*.py") if p.stem != "__init__"}
    assert named == present, (sorted(present - named), sorted(named - present))


@pytest.mark.slow
def test_example_plugin_builds_passes_its_tests_and_runs_in_a_graph(plugin_site, tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(plugin_site), str(ROOT / "tests")]))
    env.pop("FACEGRAPH_STRICT_PLUGINS", None)
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        str(EXAMPLE / "tests")], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "4 passed" in r.stdout
    graph = {"facegraph": 1, "name": "example", "nodes": {
        "src": {"type": "test.counter", "params": {"n": 8}},
        "gain": {"type": "example.gain", "in": {"x": "src.x"}, "params": {"factor": 2.0}},
        "smooth": {"type": "example.smooth", "in": {"x": "gain.y"}, "params": {"radius": 1}},
        "stats": {"type": "example.stats", "in": {"x": "smooth.y"}},
        "write": {"type": "test.write", "in": {"value": "stats.stats"},
                  "params": {"path": "out/stats.json"}}}}
    (tmp_path / "g.json").write_text(json.dumps(graph))
    env.update(FACEGRAPH_PLUGINS="testnodes=runtime_testnodes",
               FACEGRAPH_DISABLE_PLUGINS="facegraph", FACEGRAPH_CACHE=str(tmp_path / "cache"))
    for mode in ("batch", "stream"):
        r = subprocess.run([sys.executable, "-m", "facegraph", "run", "g.json", "--quiet",
                            "--set", f"write.path=out/{mode}.json", "--mode", mode],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
        assert r.returncode == 0, r.stderr[-3000:]
        stats = json.loads((tmp_path / "out" / f"{mode}.json").read_text())
        # 2 * (0..7) smoothed over 3 packets with the ends repeated: mean 7, 8 packets
        assert stats["count"] == 8 and abs(stats["mean"][0] - 7.0) < 1e-9

"""CLI conventions a newcomer expects: ``--version``, ``run GRAPH --help``, literal ``--set``
values, every run's output paths printed (mapped runs too)."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from test_runtime_cli import cli, env  # noqa: F401  (the in-process CLI with the test nodes)

from facegraph.runtime.graphfile import load_graph_doc, parse_cli_value
from facegraph.runtime.validate import build_graph, check_graph

ROOT = Path(__file__).resolve().parents[1]

GRAPH = {"facegraph": 1, "name": "note", "doc": "writes a note",
         "params": {"text": "hello", "alias": "$text", "out": "out/${name}.json", "name": "n"},
         "nodes": {"src": {"type": "test.const", "params": {"value": "$alias"}},
                   "w": {"type": "test.write", "in": {"value": "src.value"},
                         "params": {"path": "$out"}}}}


def graph_file(tmp_path, doc=GRAPH):
    p = tmp_path / "g.json"
    p.write_text(json.dumps(doc))
    return p


def test_version_and_graph_help_through_a_real_process():
    r = subprocess.run([sys.executable, "-m", "facegraph", "--version"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"facegraph {version('facegraph')}"
    r = subprocess.run([sys.executable, "-m", "facegraph", "run", "graphs/lipsync.json",
                        "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("lipsync: ")
    # every graph parameter with its default, and the node parameter it sets with that doc
    doc = json.loads((ROOT / "graphs" / "lipsync.json").read_text())
    for name, default in doc["params"].items():
        assert f"  {name}" in r.stdout and f"default {json.dumps(default)}" in r.stdout
    i = next(i for i, line in enumerate(lines) if line.strip().startswith("min_score "))
    assert "sets phones.min_score (number" in lines[i + 1]
    # without a graph: the run options
    r = subprocess.run([sys.executable, "-m", "facegraph", "run", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "--max-in-flight" in r.stdout


# What the quick commands must not load (CONTRIBUTING.md, "Imports": each costs 0.15-3.5 s)
HEAVY = ("scipy", "librosa", "av", "matplotlib", "pyvista", "vtkmodules", "sklearn", "numba")
_LOADED = f"""import sys
from facegraph.runtime.cli import main
try:
    code = main(sys.argv[1:])
finally:
    print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})), file=sys.stderr)
sys.exit(code)"""


@pytest.mark.parametrize("args", [["nodes"], ["validate", "graphs/text_to_face.json"],
                                  ["--help"]])
def test_quick_commands_load_none_of_the_heavy_modules(args):
    """CLI start-up stays well under a second because validate, nodes and --help import no
    scipy, librosa, PyAV, matplotlib or VTK (the node modules defer them to the functions that
    use them); checked in a fresh process, so no timing is involved."""
    r = subprocess.run([sys.executable, "-c", _LOADED, *args], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip(), "the command printed nothing"
    assert r.stderr.strip().splitlines()[-1] == "[]", r.stderr


def test_graph_help_in_process(cli, tmp_path, capsys):
    p = graph_file(tmp_path)
    with pytest.raises(SystemExit) as stop:   # argparse's help exits
        cli("run", p, "--help")
    out = capsys.readouterr().out
    assert stop.value.code == 0
    assert out.splitlines()[0] == "note: writes a note"
    assert "sets src.value" in out and "sets w.path (outpath): output file" in out
    assert "(used inside other graph parameters)" in out  # text and name feed other params
    with pytest.raises(SystemExit) as stop:
        cli("run", tmp_path / "missing.json", "--help")
    assert stop.value.code == 2 and "graph file not found" in capsys.readouterr().err


def test_set_values_are_literal_unless_exactly_a_reference(env, tmp_path):
    p = graph_file(tmp_path)
    g = build_graph(load_graph_doc(p, sets=["text=it costs $3.50 ($x, $$, $)"]), env)
    assert g.nodes["src"].params["value"] == "it costs $3.50 ($x, $$, $)"
    g = build_graph(load_graph_doc(p, sets=["alias=${name}-2 costs $3"]), env)  # ${} interpolates
    assert g.nodes["src"].params["value"] == "n-2 costs $3"
    g = build_graph(load_graph_doc(p, sets=["alias=$name"]), env)
    assert g.nodes["src"].params["value"] == "n"
    g = build_graph(load_graph_doc(p, sets=["src.value=$5"]), env)
    assert g.nodes["src"].params["value"] == "$5"
    assert parse_cli_value('["a$", {"k": "$b"}, "${c}$"]') == ["a$$", {"k": "$b"}, "${c}$$"]
    assert parse_cli_value("3") == 3 and parse_cli_value("null") is None


def test_set_problems_do_not_repeat_their_prefix(env, tmp_path):
    _, problems = check_graph(load_graph_doc(graph_file(tmp_path),
                                             sets=["nope=1", "nosuch.x=1"]), env)
    assert [p.code for p in problems] == ["unknown_set", "unknown_set"]
    for pr in problems:
        assert pr.path.startswith("--set ") and not pr.message.startswith("--set")


def test_every_run_prints_its_output_paths(cli, tmp_path):
    p = graph_file(tmp_path)
    rc, out, _ = cli("run", p)
    assert rc == 0 and f"  w.path = {tmp_path / 'out' / 'n.json'}" in out
    rc, out, _ = cli("run", p, "--map", "name=a,b")
    assert rc == 0, out
    assert f"w.path = {tmp_path / 'out' / 'a.json'}" in out and "b.json" in out
    assert json.loads((tmp_path / "out" / "b.json").read_text()) == "hello"


@pytest.mark.parametrize("chosen, other", [("network", "linear"), ("linear", "network")])
def test_voice_to_face_trains_only_the_map_it_uses(chosen, other, tmp_path):
    """speech.map_voice reads only the chosen map's input (Node.inputs_used), so the batch plan
    skips the other map's training."""
    from facegraph.runtime import load_environment
    from facegraph.runtime.batch import BatchScheduler
    from facegraph.runtime.cache import signatures
    env = load_environment()
    g = build_graph(load_graph_doc(ROOT / "graphs" / "voice_to_face.json",
                                   sets=[f"map={chosen}"]), env)
    sched = BatchScheduler(env, use_cache=False, cache_dir=tmp_path)
    state, _ = sched.plan(g, signatures(g), g.sinks())
    assert state[chosen] == "run" and state[other] == "skip"
    assert state["sample"] == "run" and state["map"] == "run"


def test_sinks_that_write_several_files_print_each(cli, tmp_path):
    doc = {"facegraph": 1, "name": "lists",
           "nodes": {"src": {"type": "test.const", "params": {"value": ["a.json", "b.json"]}}}}
    rc, out, _ = cli("run", graph_file(tmp_path, doc))
    assert rc == 0 and "  src.value[0] = a.json" in out and "  src.value[1] = b.json" in out
    doc["nodes"]["src"]["params"]["value"] = [1, 2]     # not a list of paths: not printed
    rc, out, _ = cli("run", graph_file(tmp_path, doc))
    assert rc == 0 and "src.value" not in out


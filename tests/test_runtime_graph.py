"""Graph files and validation: format, migrations, references, overrides, paths, problems."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import runtime_testnodes
from facegraph.runtime import GraphError, InputError, load_environment
from facegraph.runtime.graphfile import FORMAT_VERSION, load_graph_doc, parse_cli_value
from facegraph.runtime.validate import build_graph, check_graph


@pytest.fixture(scope="module")
def env():
    return load_environment(extra_plugins=[("testnodes", runtime_testnodes)],
                            use_entry_points=False)


def write(tmp_path, doc, name="g.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc, indent=1))
    return p


def chain(**extra):
    doc = {"facegraph": 1, "name": "chain", "params": {"n": 4, "k": 3.0},
           "nodes": {"src": {"type": "test.counter", "params": {"n": "$n"}},
                     "scale": {"type": "test.scale", "in": {"x": "src.x"},
                               "params": {"factor": "$k"}},
                     "sum": {"type": "test.sum", "in": {"x": "scale.y"}}}}
    doc.update(extra)
    return doc


def codes(problems):
    return sorted(p.code for p in problems)


def test_malformed_json_reports_line_and_column(tmp_path):
    p = write(tmp_path, '{"facegraph": 1,\n  "nodes": {\n    "a": {"type": "x",}\n  }\n}\n')
    with pytest.raises(InputError) as e:
        load_graph_doc(p)
    msg = str(e.value)
    assert f"{p}:3:23" in msg and "malformed JSON" in msg


def test_newer_format_is_a_clear_error(tmp_path):
    p = write(tmp_path, {"facegraph": FORMAT_VERSION + 1, "nodes": {}})
    with pytest.raises(InputError, match="newer than this facegraph supports"):
        load_graph_doc(p)


def test_missing_graph_file(tmp_path):
    with pytest.raises(InputError, match="graph file not found"):
        load_graph_doc(tmp_path / "nope.json")


def test_missing_format_key(tmp_path):
    with pytest.raises(InputError, match="format version"):
        load_graph_doc(write(tmp_path, {"nodes": {}}))


def test_version0_file_migrates_and_validates(tmp_path, env):
    v0 = {"facegraph": 0, "params": {"n": 3},
          "nodes": [{"id": "src", "type": "test.counter", "params": {"n": "$n"}},
                    {"id": "sum", "type": "test.sum", "inputs": {"x": "src.x"}}]}
    gdoc = load_graph_doc(write(tmp_path, v0))
    assert gdoc.doc["facegraph"] == 1
    assert set(gdoc.doc["nodes"]) == {"src", "sum"}
    assert gdoc.doc["nodes"]["sum"]["in"] == {"x": "src.x"}
    g = build_graph(gdoc, env)
    assert g.nodes["sum"].inputs == {"x": ("src", "x")}
    assert g.nodes["src"].params["n"] == 3


def test_references_keep_type_and_interpolate(tmp_path, env):
    doc = chain()
    doc["params"].update({"name": "run1", "out": "out/${name}_n${n}.json", "price": "$$5"})
    doc["nodes"]["w"] = {"type": "test.write", "in": {"value": "sum.total"},
                         "params": {"path": "$out"}}
    doc["nodes"]["c"] = {"type": "test.const", "params": {"value": "$price"}}
    g = build_graph(load_graph_doc(write(tmp_path, doc)), env)
    assert g.nodes["src"].params["n"] == 4 and isinstance(g.nodes["src"].params["n"], int)
    assert g.nodes["scale"].params["factor"] == 3.0
    assert g.nodes["w"].params["path"] == str(Path.cwd() / "out" / "run1_n4.json")
    assert g.nodes["c"].params["value"] == "$5"


def test_set_overrides_graph_and_node_params(tmp_path, env):
    p = write(tmp_path, chain())
    g = build_graph(load_graph_doc(p, sets=["n=7", "scale.factor=0.5"]), env)
    assert g.nodes["src"].params["n"] == 7
    assert g.nodes["scale"].params["factor"] == 0.5
    assert parse_cli_value("[1, 2]") == [1, 2] and parse_cli_value("true") is True
    assert parse_cli_value("hello world") == "hello world"
    _, problems = check_graph(load_graph_doc(p, sets=["nn=1", "nosuch.x=1", "src.m=2"]), env)
    assert codes(problems) == ["unknown_param", "unknown_set", "unknown_set"]


def test_path_resolution(tmp_path, env, data_root, monkeypatch):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "note.txt").write_text("hi")
    doc = {"facegraph": 1, "params": {"f": "note.txt"},
           "nodes": {"a": {"type": "test.read", "params": {"path": "$f"}},
                     "b": {"type": "test.read",
                           "params": {"path": "data:grid_s1/align/bbaf2n.align"}}}}
    p = write(tmp_path / "sub", doc)
    g = build_graph(load_graph_doc(p), env)
    assert g.nodes["a"].params["path"] == str(tmp_path / "sub" / "note.txt")
    assert g.nodes["b"].params["path"] == str(data_root / "grid_s1" / "align" / "bbaf2n.align")
    # a value from the command line resolves against the working directory
    (tmp_path / "cwd").mkdir()
    (tmp_path / "cwd" / "other.txt").write_text("x")
    monkeypatch.chdir(tmp_path / "cwd")
    g = build_graph(load_graph_doc(p, sets=["f=other.txt"]), env)
    assert g.nodes["a"].params["path"] == str(tmp_path / "cwd" / "other.txt")
    # the same relative name is a missing file when it is not in the cwd
    _, problems = check_graph(load_graph_doc(p, sets=["f=note.txt"]), env)
    assert codes(problems) == ["missing_file"] and problems[0].node == "a"
    # --data moves data: paths
    _, problems = check_graph(load_graph_doc(p, data=str(tmp_path)), env)
    assert codes(problems) == ["missing_file"] and problems[0].node == "b"


def test_every_problem_at_once_without_cascades(tmp_path, env):
    text = """{
  "facegraph": 1,
  "params": {"k": 2.0, "bad": "${nope}"},
  "nodes": {
    "src":   {"type": "test.counter", "params": {"n": 0, "paced": "yes", "colour": 1}},
    "img":   {"type": "test.images"},
    "ghost": {"type": "test.scal", "in": {"x": "src.x"}},
    "after": {"type": "test.scale", "in": {"x": "ghost.y"}},
    "mis":   {"type": "test.scale", "in": {"x": "img.img"}},
    "kind":  {"type": "test.offset", "in": {"x": "src.x", "offset": "src.x"}},
    "two":   {"type": "test.add", "in": {"a": "src.x", "a": "after.y", "b": "src.x"}},
    "noin":  {"type": "test.sum"},
    "port":  {"type": "test.sum", "in": {"x": "src.nope", "y": "src.x"}},
    "ref":   {"type": "test.scale", "in": {"x": "src"}, "params": {"factor": "$kk"}},
    "cyc1":  {"type": "test.scale", "in": {"x": "cyc2.y"}, "params": {"factor": 1000}},
    "cyc2":  {"type": "test.scale", "in": {"x": "cyc1.y"}, "params": {"factor": "$bad"}},
    "file":  {"type": "test.read", "params": {"path": "no/such/file.txt"}},
    "stray": {"type": "test.scale", "in": {"x": "nowhere.y"}, "params": {"factor": "a$"}}
  }
}"""
    graph, problems = check_graph(load_graph_doc(write(tmp_path, text)), env)
    assert graph is None
    by = {(p.code, p.node) for p in problems}
    expected = {
        ("unknown_reference", None),  # params.bad -> ${nope}, reported once
        ("bad_param", "src"),  # n=0 out of range, paced not a bool
        ("unknown_param", "src"),
        ("unknown_type", "ghost"),
        ("type_mismatch", "mis"),
        ("kind_mismatch", "kind"),
        ("two_producers", "two"),
        ("missing_input", "noin"),
        ("unknown_port", "port"),
        ("malformed_reference", "ref"),
        ("unknown_reference", "ref"),
        ("bad_param", "cyc1"),
        ("cycle", "cyc1"),
        ("missing_file", "file"),
        ("unknown_node", "stray"),
        ("malformed_reference", "stray"),
    }
    assert by == expected, sorted(by ^ expected)
    p = {(x.code, x.node, x.where): x for x in problems}
    ghost = p[("unknown_type", "ghost", "type")]
    assert "test.scale" in ghost.hint and ghost.path == "nodes.ghost.type"
    mis = p[("type_mismatch", "mis", "x")]
    assert "Image" in mis.message and "Array" in mis.message and mis.path == "nodes.mis.in.x"
    cyc = p[("cycle", "cyc1", None)]
    assert "cyc1" in cyc.message and "cyc2" in cyc.message
    assert p[("bad_param", "cyc1", "factor")].message.endswith("out of range [-100, 100]")
    assert p[("bad_param", "src", "n")].path == "nodes.src.params.n"
    assert p[("unknown_reference", "ref", "factor")].hint == "did you mean $k?"
    assert p[("unknown_port", "port", "x")].hint.startswith("its outputs")
    # no cascade: the node after the unknown type is not reported, and 'port' only once per port
    assert not any(x.node == "after" for x in problems)
    assert sum(1 for x in problems if x.node == "port") == 2  # src.nope and unknown input y
    assert "two producers" in p[("two_producers", "two", "a")].message or \
        "2 producers" in p[("two_producers", "two", "a")].message
    with pytest.raises(GraphError) as e:
        build_graph(load_graph_doc(write(tmp_path, text)), env)
    assert len(e.value.problems) == len(problems)


def test_list_of_producers_and_unknown_keys(tmp_path, env):
    doc = chain(extra=1)
    doc["nodes"]["sum"]["in"] = {"x": ["scale.y", "src.x"]}
    doc["nodes"]["sum"]["inputs"] = {}
    _, problems = check_graph(load_graph_doc(write(tmp_path, doc)), env)
    assert codes(problems) == ["two_producers", "unknown_key", "unknown_key"]


def test_unknown_type_names_broken_plugin(env):
    broken = load_environment(extra_plugins=[("testnodes", runtime_testnodes),
                                             ("test", "runtime_broken_plugin")],
                              use_entry_points=False)
    assert broken.problems and "broken on purpose" in broken.problems[0].error
    doc = {"facegraph": 1, "nodes": {"a": {"type": "test.something"}}}
    _, problems = check_graph(load_graph_doc(doc), broken)
    assert problems[0].code == "unknown_type"
    assert "failed to load" in problems[0].hint and "broken on purpose" in problems[0].hint


def test_dot_output(tmp_path, env):
    g = build_graph(load_graph_doc(write(tmp_path, chain())), env)
    dot = g.to_dot()
    assert dot.startswith('digraph "chain"') and '"src" -> "scale" [label="x -> x"]' in dot
    assert "factor=3.0" in dot


def test_hook_facegraph_migrations_renames_an_old_node_type(tmp_path):
    from facegraph.runtime import hookimpl

    class Renamer:
        @hookimpl
        def facegraph_migrations(self, migrations):
            def rename(doc):  # runs after the runtime's own 0 -> 1 step
                for node in doc["nodes"].values():
                    if node.get("type") == "test.multiply":
                        node["type"] = "test.scale"
                return doc
            migrations[(0, "renamer")] = rename

    env = load_environment(extra_plugins=[("testnodes", runtime_testnodes),
                                          ("renamer", Renamer())], use_entry_points=False)
    assert (0, "renamer") in env.migrations
    v0 = {"facegraph": 0, "nodes": [{"id": "src", "type": "test.counter"},
                                    {"id": "m", "type": "test.multiply", "inputs": {"x": "src.x"}}]}
    g = build_graph(load_graph_doc(write(tmp_path, v0), migrations=env.migrations), env)
    assert g.nodes["m"].type == "test.scale"

"""Inputs contained and bounded: data: paths stay in the data root, graph files have a size and a
nesting limit, one problem per mistake (issue 12, item 5)."""

from __future__ import annotations

import json

import pytest

import runtime_testnodes
from facegraph.runtime import InputError, load_environment
from facegraph.runtime.graphfile import MAX_DEPTH, load_graph_doc
from facegraph.runtime.paths import resolve_input_path
from facegraph.runtime.validate import check_graph


@pytest.fixture(scope="module")
def env():
    return load_environment(extra_plugins=[("testnodes", runtime_testnodes)],
                            use_entry_points=False)


def reader(path):
    return {"facegraph": 1, "nodes": {"r": {"type": "test.read", "params": {"path": path}}}}


def test_data_paths_stay_inside_the_data_root(tmp_path, env):
    root = tmp_path / "data"
    (root / "grid").mkdir(parents=True)
    (root / "grid" / "a.txt").write_text("a")
    (tmp_path / "secret.txt").write_text("s")
    assert resolve_input_path("data:grid/../grid/a.txt", data=str(root)) == root / "grid" / "a.txt"
    for bad in ("data:../secret.txt", "data:grid/../../secret.txt", "data:/../secret.txt"):
        with pytest.raises(InputError, match=f"leaves the data root {root}"):
            resolve_input_path(bad, data=str(root))
        graph, problems = check_graph(load_graph_doc(reader(bad), data=str(root)), env)
        assert graph is None and [p.code for p in problems] == ["bad_path"]
        assert str(root) in problems[0].message and problems[0].path == "nodes.r.params.path"


def test_data_path_escape_is_refused_by_the_cli(cli, tmp_path, capsys, monkeypatch):
    (tmp_path / "data").mkdir()
    # --data sets FACEGRAPH_DATA for the process (node code, Dask workers): restore it after
    monkeypatch.setenv("FACEGRAPH_DATA", str(tmp_path / "data"))
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"facegraph": 1, "nodes": {"a": {
        "type": "io.read_audio", "params": {"path": "data:../../../../../../../../etc/hostname"}}}}))
    assert cli("run", g, "--data", tmp_path / "data") == 1
    err = capsys.readouterr().err
    assert "[bad_path]" in err and f"leaves the data root {tmp_path / 'data'}" in err


def test_graph_file_read_up_to_a_limit(tmp_path):
    with pytest.raises(InputError, match="not a graph file: larger than 4 MiB"):
        load_graph_doc("/dev/zero")
    big = tmp_path / "big.json"
    big.write_text('{"facegraph": 1, "doc": "' + "x" * (5 << 20) + '"}')
    with pytest.raises(InputError, match="larger than"):
        load_graph_doc(big)
    with pytest.raises(InputError, match="is a folder"):
        load_graph_doc(tmp_path)


@pytest.mark.parametrize("depth", [100_000, 500])
def test_deep_nesting_is_one_clean_error(tmp_path, depth):
    p = tmp_path / "deep.json"
    inner = "[" * depth + "]" * depth
    p.write_text('{"facegraph": 1, "nodes": {"r": {"type": "test.read", "params": '
                 '{"path": ' + inner + '}}}}')
    with pytest.raises(InputError, match=f"nested (too deeply|deeper than {MAX_DEPTH})"):
        load_graph_doc(p)
    with pytest.raises(InputError, match="nested"):
        load_graph_doc({"facegraph": 1, "nodes": {}}, sets=[f"x={inner}"])


def test_deep_nesting_through_the_cli_exits_2(cli, tmp_path, capsys):
    p = tmp_path / "deep.json"
    p.write_text('{"facegraph": 1, "nodes": ' + "[" * 100_000 + "]" * 100_000 + "}")
    assert cli("run", p) == 2
    err = capsys.readouterr().err
    assert "nested too deeply" in err and "Traceback" not in err


def test_wrong_json_types_are_one_problem_each(env):
    doc = {"facegraph": 1, "nodes": {
        "src": {"type": "test.counter", "params": {"n": 3}},
        "r": {"type": "test.read", "params": ["x.txt"]},  # path required; params: wrong type
        "sc": {"type": "test.scale", "in": ["src.x"]},  # 'in' of the wrong type
        "ok": {"type": "test.sum", "in": {"x": "sc.y"}}}}
    graph, problems = check_graph(load_graph_doc(doc), env)
    assert [(p.code, p.node, p.where) for p in problems] == [
        ("bad_graph", "r", "params"), ("bad_graph", "sc", "in")]


def test_missing_input_hint_never_suggests_itself_or_a_cycle(env):
    doc = {"facegraph": 1, "nodes": {
        "src": {"type": "test.counter", "params": {"n": 3}},
        "a": {"type": "test.scale"},  # x unconnected
        "b": {"type": "test.scale", "in": {"x": "a.y"}},
        "s": {"type": "test.sum", "in": {"x": "b.y"}}}}
    _, problems = check_graph(load_graph_doc(doc), env)
    (p,) = problems
    assert p.code == "missing_input" and p.node == "a"
    assert "src.x" in p.hint and "a.y" not in p.hint and "b.y" not in p.hint

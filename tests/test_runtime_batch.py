"""Batch scheduler: results, disk cache by signature, parallel branches, errors, mapping, Dask."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

import runtime_testnodes
from runtime_testnodes import CALLS
from facegraph.runtime import NodeError, load_environment, run_node
from facegraph.runtime.batch import BatchScheduler
from facegraph.runtime.cache import load_builtin, save_builtin, signatures
from facegraph.runtime.events import NullEvents
from facegraph.runtime.graphfile import load_graph_doc
from facegraph.runtime.mapping import map_request, run_mapped
from facegraph.runtime.validate import build_graph


@pytest.fixture(scope="module")
def env():
    return load_environment(extra_plugins=[("testnodes", runtime_testnodes)],
                            use_entry_points=False)


def graph_doc(out, n=6, factor=3.0):
    return {"facegraph": 1, "name": "sumgraph", "params": {"n": n, "out": str(out)},
            "nodes": {"src": {"type": "test.counter", "params": {"n": "$n"}},
                      "scale": {"type": "test.scale", "in": {"x": "src.x"},
                                "params": {"factor": factor}},
                      "sm": {"type": "test.smooth", "in": {"x": "scale.y"}},
                      "sum": {"type": "test.sum", "in": {"x": "sm.y"}},
                      "c": {"type": "test.const", "params": {"value": 1.5}},
                      "w": {"type": "test.write", "in": {"value": "sum.total"},
                            "params": {"path": "$out"}},
                      "w2": {"type": "test.write", "in": {"value": "c.value"},
                             "params": {"path": str(out) + ".c"}}}}


def run(env, doc, cache, sets=(), **kw):
    events = NullEvents()
    g = build_graph(load_graph_doc(doc, sets=sets), env)
    res = BatchScheduler(env, events=events, cache_dir=cache, **kw).run(g)
    return res, events


def test_batch_results_match_run_node(env, tmp_path):
    res, events = run(env, graph_doc(tmp_path / "o.json"), tmp_path / "cache", use_cache=False)
    # the same chain by hand with run_node
    x = run_node(runtime_testnodes.Counter_, {"n": 6})["x"]
    y = run_node(runtime_testnodes.Scale, {"factor": 3.0}, {"x": x})["y"]
    z = run_node(runtime_testnodes.Smooth, {}, {"x": y})["y"]
    total = float(np.sum(z.data))
    assert res.values[("sum", "total")] == pytest.approx(total)
    assert json.loads((tmp_path / "o.json").read_text()) == pytest.approx(total)
    assert res.summary()["outputs"]["w"]["path"] == str(tmp_path / "o.json")
    assert events.count("node_done", cached=False) == 7


def test_second_run_executes_nothing_and_one_param_reruns_dependents(env, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "o.json"
    first, _ = run(env, graph_doc(out), cache)
    assert len(first.executed) == 7
    CALLS.clear()
    second, ev = run(env, graph_doc(out), cache)
    assert second.executed == [] and sorted(second.cached) == ["w", "w2"]
    assert sum(CALLS.values()) == 0
    assert ev.count("node_done", cached=True) == 2 and ev.count("node_start") == 0
    assert second.values[("w", "path")] == str(out)
    # change the smoothing input's factor: src (a stream, not cached) and everything after
    # scale run again; the const branch stays cached
    third, _ = run(env, graph_doc(out, factor=4.0), cache)
    assert third.executed == ["src", "scale", "sm", "sum", "w"] and third.cached == ["w2"]
    # a sink whose output file is gone runs again, alone (its input value is cached)
    os.remove(str(out) + ".c")
    fourth, _ = run(env, graph_doc(out, factor=4.0), cache)
    assert fourth.executed == ["w2"] and sorted(fourth.cached) == ["c", "w"]
    assert Path(str(out) + ".c").exists()
    # --no-cache runs everything
    fifth, _ = run(env, graph_doc(out, factor=4.0), cache, use_cache=False)
    assert len(fifth.executed) == 7


def test_an_unreadable_cache_entry_is_computed_again(env, tmp_path):
    """A complete-looking entry whose stored value cannot be read (damaged on disk, or left
    by another codec version) is removed and computed again, with one warning naming it."""
    cache, out = tmp_path / "cache", tmp_path / "o.json"
    run(env, graph_doc(out), cache)
    g = build_graph(load_graph_doc(graph_doc(out)), env)
    entry = cache / signatures(g)["c"][:2] / signatures(g)["c"]
    stored = [p for p in (entry / "value").rglob("*") if p.is_file()]
    assert stored
    for p in stored:
        p.write_bytes(b"\x00 not what was stored")
    os.remove(str(out) + ".c")  # w2 runs again and needs c's cached value
    CALLS.clear()
    res, ev = run(env, graph_doc(out), cache)
    assert CALLS.get("test.const") == 1  # c computed again, once
    assert json.loads(Path(str(out) + ".c").read_text()) == 1.5
    assert ev.count("warning") == 1 and ev.count("error") == 0
    again, _ = run(env, graph_doc(out), cache)  # and stored again
    assert again.executed == []


def test_signatures_follow_input_file_contents(env, tmp_path):
    f = tmp_path / "in.txt"
    f.write_text("one")
    doc = {"facegraph": 1, "nodes": {"r": {"type": "test.read", "params": {"path": str(f)}}}}
    g = build_graph(load_graph_doc(doc), env)
    s1 = signatures(g)["r"]
    assert signatures(g)["r"] == s1
    time.sleep(0.01)
    f.write_text("two")
    assert signatures(g)["r"] != s1
    res, _ = run(env, doc, tmp_path / "cache")
    assert res.values[("r", "text")] == "two"
    again, _ = run(env, doc, tmp_path / "cache")
    assert again.executed == [] and again.values[("r", "text")] == "two"


def test_real_video_file_in_signature(env, tmp_path, grid_s1):
    doc = {"facegraph": 1, "nodes": {"r": {"type": "test.read",
                                           "params": {"path": "data:grid_s1/align/bbaf2n.align"}}}}
    res, _ = run(env, doc, tmp_path / "cache")
    assert res.values[("r", "text")] == (grid_s1 / "align" / "bbaf2n.align").read_text()
    doc["nodes"]["r"]["params"]["path"] = "data:grid_s1/align/bbaf5a.align"
    res2, _ = run(env, doc, tmp_path / "cache")
    assert res2.executed == ["r"] and res2.signatures["r"] != res.signatures["r"]


def test_builtin_codec_round_trip(tmp_path):
    obj = {"a": np.arange(6.0).reshape(2, 3), "b": [1, "x", {"c": np.int64(3)}],
           "d": None, "e": np.zeros(3, np.uint8)}
    save_builtin(obj, tmp_path / "v")
    back = load_builtin(tmp_path / "v")
    assert np.array_equal(back["a"], obj["a"]) and back["b"] == [1, "x", {"c": 3}]
    assert back["e"].dtype == np.uint8 and back["d"] is None


def test_type_codec_is_used_and_uncacheable_values_warn(env, tmp_path):
    saved = []

    def save(obj, folder):
        saved.append(folder)
        Path(folder).mkdir(parents=True)
        (Path(folder) / "n.txt").write_text(repr(obj))

    def load(folder):
        return float((Path(folder) / "n.txt").read_text())

    env2 = load_environment(extra_plugins=[("testnodes", runtime_testnodes)],
                            use_entry_points=False)
    env2.types.add("Number", parent="Any", save=save, load=load)
    doc = {"facegraph": 1, "nodes": {"src": {"type": "test.counter", "params": {"n": 3}},
                                     "sum": {"type": "test.sum", "in": {"x": "src.x"}},
                                     "o": {"type": "test.opaque"}}}
    res, ev = run(env2, doc, tmp_path / "cache")
    assert len(saved) == 1 and res.values[("sum", "total")] == 3.0
    assert ev.count("warning", node="o") == 1
    again, _ = run(env2, doc, tmp_path / "cache")
    assert again.executed == ["o"] and again.values[("sum", "total")] == 3.0


def test_independent_branches_run_in_parallel(env, tmp_path):
    doc = {"facegraph": 1, "nodes": {}}
    for i in range(2):
        doc["nodes"][f"s{i}"] = {"type": "test.counter", "params": {"n": 1, "start": i}}
        doc["nodes"][f"slow{i}"] = {"type": "test.slow", "in": {"x": f"s{i}.x"},
                                    "params": {"ms": 300}}
        doc["nodes"][f"sum{i}"] = {"type": "test.sum", "in": {"x": f"slow{i}.y"}}
    t0 = time.perf_counter()
    run(env, doc, tmp_path / "cache", use_cache=False, workers=2)
    assert time.perf_counter() - t0 < 0.55  # two 0.3 s branches side by side, not 0.6 s


def test_node_error_names_the_node(env, tmp_path):
    doc = {"facegraph": 1, "nodes": {"src": {"type": "test.counter", "params": {"n": 5}},
                                     "f": {"type": "test.fail", "in": {"x": "src.x"}},
                                     "sum": {"type": "test.sum", "in": {"x": "f.y"}}}}
    with pytest.raises(NodeError) as e:
        run(env, doc, tmp_path / "cache")
    assert e.value.node_id == "f" and "node 'f' (test.fail)" in str(e.value)
    assert "bad packet at 80000" in str(e.value)


def map_doc(tmp_path):
    return {"facegraph": 1, "name": "mapped",
            "params": {"clip": "bbaf2n", "out": str(tmp_path / "out" / "${clip}.json")},
            "map": {"clip": ["bbaf2n", "nosuchclip", "bbaf5a"]},
            "nodes": {"r": {"type": "test.read",
                            "params": {"path": "data:grid_s1/align/${clip}.align"}},
                      "c": {"type": "test.const", "params": {"value": 2}},
                      "w": {"type": "test.write", "in": {"value": "r.text"},
                            "params": {"path": "$out"}}}}


def test_map_locally_failing_item_is_reported(env, tmp_path, grid_s1):
    gdoc = load_graph_doc(map_doc(tmp_path))
    name, items, from_cli = map_request(gdoc)
    assert name == "clip" and items == ["bbaf2n", "nosuchclip", "bbaf5a"] and not from_cli
    ev = NullEvents()
    results = run_mapped(gdoc, env, name, items, from_cli, events=ev,
                         cache_dir=tmp_path / "cache")
    assert [r["ok"] for r in results] == [True, False, True]
    assert "nosuchclip.align" in results[1]["message"]
    for clip in ("bbaf2n", "bbaf5a"):
        text = json.loads((tmp_path / "out" / f"{clip}.json").read_text())
        assert text == (grid_s1 / "align" / f"{clip}.align").read_text()
    assert ev.count("item_done") == 3
    # --map from the command line, with stems of a glob
    name, items, from_cli = map_request(gdoc, "clip=stem:data:grid_s1/align/bbaf*.align")
    assert from_cli and items[:2] == ["bbaf2n", "bbaf5a"]


@pytest.fixture(scope="session")
def dask_cluster():
    from facegraph.runtime.mapping import local_cluster
    cluster = local_cluster(n_workers=2)
    yield cluster
    cluster.close()


def test_map_on_dask_local_cluster(env, tmp_path, dask_cluster, grid_s1):
    assert dask_cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    gdoc = load_graph_doc(map_doc(tmp_path))
    name, items, from_cli = map_request(gdoc)
    ev = NullEvents()
    results = run_mapped(gdoc, env, name, items, from_cli, executor="dask",
                         scheduler=dask_cluster.scheduler_address, events=ev,
                         cache_dir=tmp_path / "cache")
    assert [r["ok"] for r in results] == [True, False, True]
    assert all(r["worker_pid"] != os.getpid() for r in results)
    for clip in ("bbaf2n", "bbaf5a"):
        text = json.loads((tmp_path / "out" / f"{clip}.json").read_text())
        assert text == (grid_s1 / "align" / f"{clip}.align").read_text()
    # worker events come back to the client, tagged with their item
    assert ev.count("node_done", item="bbaf2n") >= 2 and ev.count("item_done") == 3
    # the shared cache: a second mapped run executes nothing
    again = run_mapped(gdoc, env, name, ["bbaf2n", "bbaf5a"], from_cli, executor="dask",
                       scheduler=dask_cluster.scheduler_address, cache_dir=tmp_path / "cache")
    assert all(r["ok"] and r["executed"] == [] for r in again)


def test_events_progress_and_terminal_display(env, tmp_path):
    import io as _io
    from facegraph.runtime.events import Events
    term = _io.StringIO()
    ev = Events(path=tmp_path / "ev.jsonl", stream=term, tty=True)
    doc = {"facegraph": 1, "nodes": {"src": {"type": "test.counter", "params": {"n": 3}},
                                     "sum": {"type": "test.sum", "in": {"x": "src.x"}},
                                     "o": {"type": "test.opaque"}}}
    g = build_graph(load_graph_doc(doc), env)
    BatchScheduler(env, events=ev, cache_dir=tmp_path / "cache").run(g)
    ev.close()
    lines = [json.loads(x) for x in (tmp_path / "ev.jsonl").read_text().splitlines()]
    prog = [x for x in lines if x["event"] == "progress"]
    assert prog and prog[0]["node"] == "sum" and prog[0]["done"] == 3
    assert {x["event"] for x in lines} >= {"node_start", "node_done", "progress", "warning"}
    shown = term.getvalue()
    assert "sum" in shown and "test.sum" in shown and "warning: o: not cached" in shown


def test_cli_map_joins_a_running_scheduler(env, tmp_path, dask_cluster, monkeypatch, capsys):
    from facegraph.runtime import plugins
    from facegraph.runtime.cli import main
    monkeypatch.setattr(plugins, "_default_env", env)
    monkeypatch.chdir(tmp_path)
    doc = map_doc(tmp_path)
    doc["params"]["out"] = "out/${clip}.json"  # relative: the workers write under our cwd
    (tmp_path / "m.json").write_text(json.dumps(doc))
    rc = main(["run", "m.json", "--map", "clip=bbaf2n,bbaf5a", "--scheduler",
               dask_cluster.scheduler_address, "--cache", str(tmp_path / "cache"), "--json"])
    results = json.loads(capsys.readouterr().out)
    assert rc == 0 and [r["item"] for r in results] == ["bbaf2n", "bbaf5a"]
    assert (tmp_path / "out" / "bbaf5a.json").exists()
    rc = main(["run", "m.json", "--scheduler", "tcp://127.0.0.1:9", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot reach the Dask scheduler" in err


def test_bad_node_outputs_are_named(env, tmp_path):
    def doc(mode):
        return {"facegraph": 1, "nodes": {
            "src": {"type": "test.counter", "params": {"n": 3}},
            "bad": {"type": "test.badout", "in": {"x": "src.x"}, "params": {"mode": mode}},
            "sum": {"type": "test.sum", "in": {"x": "bad.y"}},
            "w": {"type": "test.write", "in": {"value": "bad.total"},
                  "params": {"path": str(tmp_path / "t.json")}}}}
    with pytest.raises(NodeError, match="node 'bad' .*stream output 'y' is a list, expected a Chunk"):
        run(env, doc("list"), tmp_path / "cache")
    with pytest.raises(NodeError, match="did not return its value output 'total'"):
        run(env, doc("missing"), tmp_path / "cache")
    res, ev = run(env, doc("extra"), tmp_path / "cache")
    assert res.values[("sum", "total")] == 3.0
    assert any("does not declare" in r["message"] for r in ev.log if r["event"] == "warning")

"""The ``facegraph`` command, the JSON Schema, and plugins from a really installed package."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import runtime_testnodes
from facegraph.runtime import load_environment, plugins
from facegraph.runtime.cli import main

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def env():
    return load_environment(extra_plugins=[("testnodes", runtime_testnodes)],
                            use_entry_points=False)


@pytest.fixture
def cli(env, monkeypatch, tmp_path, capsys):
    """Run ``facegraph ARGS`` in-process with the test plugins; returns (rc, stdout, stderr)."""
    monkeypatch.setattr(plugins, "_default_env", env)
    monkeypatch.setenv("FACEGRAPH_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)

    def call(*args):
        rc = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return rc, out, err
    return call


def subprocess_env(site=None, **extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site) if site else "", str(TESTS)]))
    env["FACEGRAPH_PLUGINS"] = "testnodes=runtime_testnodes"
    env["FACEGRAPH_DISABLE_PLUGINS"] = "facegraph"  # the face families: not needed here, slower
    env.pop("FACEGRAPH_STRICT_PLUGINS", None)
    env.update(extra)
    return env


def facegraph(*args, cwd, **env):
    return subprocess.run([sys.executable, "-m", "facegraph", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env=subprocess_env(**env), timeout=120)


GAIN_GRAPH = {"facegraph": 1, "name": "gain", "params": {"out": "out/gain.json"},
              "nodes": {"src": {"type": "test.counter", "params": {"n": 5}},
                        "gain": {"type": "example.gain", "in": {"x": "src.x"},
                                 "params": {"factor": 10, "offset": 1}},
                        "sum": {"type": "test.sum", "in": {"x": "gain.y"}},
                        "w": {"type": "test.write", "in": {"value": "sum.total"},
                              "params": {"path": "$out"}}}}


def test_installed_example_plugin_runs_in_a_graph(plugin_site, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the graph's relative out path lands here, not in the checkout
    sys.path.insert(0, str(plugin_site))
    try:
        env = load_environment(extra_plugins=[("testnodes", runtime_testnodes)])
        assert "example" in env.plugins and env.nodes.provider["example.gain"] == "example"
        assert not [p for p in env.problems if p.plugin == "example"]
        from facegraph.runtime.batch import BatchScheduler
        from facegraph.runtime.graphfile import load_graph_doc
        from facegraph.runtime.validate import build_graph
        g = build_graph(load_graph_doc(GAIN_GRAPH), env)
        res = BatchScheduler(env, cache_dir=tmp_path / "cache", use_cache=False).run(g)
        assert res.values[("sum", "total")] == pytest.approx(10 * (0 + 1 + 2 + 3 + 4) + 5)
    finally:
        sys.path.remove(str(plugin_site))
    # and through the command line, in a fresh process that discovers the entry point
    p = tmp_path / "gain.json"
    p.write_text(json.dumps(GAIN_GRAPH))
    r = facegraph("run", p, "--events", "ev.jsonl", cwd=tmp_path, site=plugin_site,
                  FACEGRAPH_CACHE=str(tmp_path / "c2"))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "out" / "gain.json").read_text()) == 105.0
    events = [json.loads(line) for line in (tmp_path / "ev.jsonl").read_text().splitlines()]
    assert events[0]["event"] == "run_start" and events[-1]["event"] == "run_done"
    done = [e for e in events if e["event"] == "node_done"]
    assert {e["node"] for e in done} == {"src", "gain", "sum", "w"}
    assert all(e["cached"] is False and e["seconds"] >= 0 for e in done)
    # disabled by name: the type is unknown and validation says so (exit 1)
    r = facegraph("validate", p, "--json", cwd=tmp_path, site=plugin_site,
                  FACEGRAPH_DISABLE_PLUGINS="facegraph,example")
    assert r.returncode == 1
    problems = json.loads(r.stdout)
    assert [x["code"] for x in problems] == ["unknown_type"] and problems[0]["node"] == "gain"


def test_broken_plugin_is_reported_and_skipped_or_fatal_when_strict(tmp_path):
    p = tmp_path / "g.json"
    p.write_text(json.dumps({"facegraph": 1, "nodes": {
        "src": {"type": "test.counter"}, "s": {"type": "test.sum", "in": {"x": "src.x"}}}}))
    plugs = "testnodes=runtime_testnodes,broken=runtime_broken_plugin"
    r = facegraph("plugins", cwd=tmp_path, FACEGRAPH_PLUGINS=plugs)
    assert r.returncode == 0 and "testnodes" in r.stdout
    assert "PROBLEM: plugin 'broken'" in r.stdout and "broken on purpose" in r.stdout
    r = facegraph("run", p, cwd=tmp_path, FACEGRAPH_PLUGINS=plugs,
                  FACEGRAPH_CACHE=str(tmp_path / "c"))
    assert r.returncode == 0, r.stderr
    r = facegraph("run", p, cwd=tmp_path, FACEGRAPH_PLUGINS=plugs, FACEGRAPH_STRICT_PLUGINS="1")
    assert r.returncode == 1 and "FACEGRAPH_STRICT_PLUGINS" in r.stderr
    assert "Traceback" not in r.stderr


def test_run_validate_and_cache_through_the_cli(cli, tmp_path):
    p = tmp_path / "g.json"
    doc = {"facegraph": 1, "name": "g", "params": {"n": 4, "out": "out/${n}.json"},
           "nodes": {"src": {"type": "test.counter", "params": {"n": "$n"}},
                     "sum": {"type": "test.sum", "in": {"x": "src.x"}},
                     "w": {"type": "test.write", "in": {"value": "sum.total"},
                           "params": {"path": "$out"}}}}
    p.write_text(json.dumps(doc))
    assert cli("validate", p)[0] == 0
    rc, out, _ = cli("run", p, "--set", "n=5", "--events", tmp_path / "ev.jsonl")
    assert rc == 0 and "3 node(s) ran" in out
    assert json.loads((tmp_path / "out" / "5.json").read_text()) == 10.0
    rc, out, _ = cli("run", p, "--set", "n=5", "--events", tmp_path / "ev.jsonl", "--json")
    summary = json.loads(out)
    assert rc == 0 and summary["executed"] == [] and summary["cached"] == ["w"]
    events = [json.loads(x) for x in (tmp_path / "ev.jsonl").read_text().splitlines()]
    assert [e["cached"] for e in events if e["event"] == "node_done"][-1] is True
    rc, out, _ = cli("run", p, "--set", "n=5", "--no-cache", "--json")
    assert json.loads(out)["executed"] == ["src", "sum", "w"]
    rc, out, _ = cli("dot", p)
    assert rc == 0 and '"sum" -> "w"' in out
    rc, out, _ = cli("cache")
    assert rc == 0 and "2 entries" in out  # sum and w (n=5); a stream-only node stores nothing
    rc, out, _ = cli("cache", "--clear")
    assert rc == 0 and not (tmp_path / "cache").exists()


def test_cli_bad_input_exit_codes_and_no_tracebacks(cli, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"facegraph": 1, "nodes": {\n  "a": }\n}')
    rc, out, err = cli("run", bad)
    assert rc == 2 and "bad.json:2:8: malformed JSON" in err and "Traceback" not in err
    rc, out, _ = cli("validate", bad, "--json")
    assert rc == 1 and json.loads(out)[0]["code"] == "bad_file"
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps({"facegraph": 1, "nodes": {"c": {"type": "test.const"}}}))
    rc, _, err = cli("run", ok, "--events", tmp_path / "no" / "dir" / "ev.jsonl")
    assert rc == 2 and "cannot write the events file" in err
    rc, _, err = cli("run", tmp_path / "missing.json")
    assert rc == 2 and "graph file not found" in err
    newer = tmp_path / "newer.json"
    newer.write_text('{"facegraph": 99, "nodes": {}}')
    rc, _, err = cli("run", newer)
    assert rc == 2 and "newer than this facegraph supports" in err
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"facegraph": 1, "nodes": {
        "src": {"type": "test.countr"}, "s": {"type": "test.sum", "in": {"x": "src.x"}}}}))
    rc, out, _ = cli("validate", wrong, "--json")
    problems = json.loads(out)
    assert rc == 1 and len(problems) == 1
    assert {"code", "node", "path", "message", "hint"} <= set(problems[0])
    assert problems[0]["path"] == "nodes.src.type" and "test.counter" in problems[0]["hint"]
    rc, _, err = cli("run", wrong)
    assert rc == 1 and "unknown_type" in err
    failing = tmp_path / "failing.json"
    failing.write_text(json.dumps({"facegraph": 1, "nodes": {
        "src": {"type": "test.counter"}, "f": {"type": "test.fail", "in": {"x": "src.x"}},
        "s": {"type": "test.sum", "in": {"x": "f.y"}}}}))
    rc, _, err = cli("run", failing)
    assert rc == 1 and "node 'f' (test.fail)" in err and "Traceback" not in err
    rc, _, err = cli("run", failing, "--mode", "stream")
    assert rc == 1 and "at packet t=80000 us" in err


def test_stream_mode_from_the_graph_and_map_from_the_cli(cli, tmp_path):
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"facegraph": 1, "mode": "stream", "params": {"k": 1.0},
                             "nodes": {"src": {"type": "test.counter", "params": {"n": 5}},
                                       "sc": {"type": "test.scale", "in": {"x": "src.x"},
                                              "params": {"factor": "$k"}},
                                       "sum": {"type": "test.sum", "in": {"x": "sc.y"}}}}))
    rc, out, _ = cli("run", p, "--json")
    summary = json.loads(out)
    assert rc == 0 and summary["stats"]["sc"]["packets"] == 5
    rc, out, _ = cli("run", p, "--map", "k=1,2,500")
    assert rc == 1 and "2 of 3 items ok" in out and "500: FAILED" in out


def test_nodes_and_schema(cli, tmp_path):
    rc, out, _ = cli("nodes")
    assert rc == 0 and "test.smooth" in out
    rc, out, _ = cli("nodes", "test.scale", "--json")
    d = json.loads(out)
    assert d["params"]["factor"] == {"type": "number", "doc": "multiplier", "required": False,
                                     "default": 2.0, "range": [-100, 100]}
    rc, _, err = cli("nodes", "test.scal")
    assert rc == 2 and "did you mean test.scale" in err
    rc, out, _ = cli("schema")
    schema = json.loads(out)
    jsonschema = pytest.importorskip("jsonschema")
    good = {"$schema": "graph.schema.json", "facegraph": 1, "params": {"k": 2},
            "nodes": {"src": {"type": "test.counter", "params": {"n": 3}},
                      "sc": {"type": "test.scale", "in": {"x": "src.x"},
                             "params": {"factor": "$k"}}}}
    jsonschema.validate(good, schema)
    (tmp_path / "good.json").write_text(json.dumps(good))
    assert cli("validate", tmp_path / "good.json")[0] == 0  # "$schema" is allowed
    for bad in ({"facegraph": 1, "nodes": {"a": {"type": "test.nope"}}},
                {"facegraph": 1, "nodes": {"a": {"type": "test.counter", "params": {"n": 0}}}},
                {"facegraph": 1, "nodes": {"a": {"type": "test.scale"}}}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)


def test_sigint_stops_a_live_run_cleanly(tmp_path):
    import signal
    import time
    p = tmp_path / "live.json"
    p.write_text(json.dumps({"facegraph": 1, "mode": "stream", "nodes": {
        "src": {"type": "test.counter", "params": {"n": 100000, "paced": True}},
        "col": {"type": "test.collect", "in": {"x": "src.x"}},
        "w": {"type": "test.write", "in": {"value": "col.data"},
              "params": {"path": "out/live.json"}}}}))
    proc = subprocess.Popen([sys.executable, "-m", "facegraph", "run", str(p), "--events",
                             "ev.jsonl"], cwd=tmp_path, env=subprocess_env(
                                 FACEGRAPH_CACHE=str(tmp_path / "c")),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ev = tmp_path / "ev.jsonl"
    deadline = time.time() + 60
    while time.time() < deadline and not (ev.exists() and '"node_start"' in ev.read_text()):
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    data = json.loads((tmp_path / "out" / "live.json").read_text())
    assert len(data["t_us"]) >= 5 and data["t_us"][:3] == [0, 40000, 80000]
    assert json.loads(ev.read_text().splitlines()[-1])["event"] == "run_done"


@pytest.mark.parametrize("preset", [None, "2"])
def test_run_uses_one_blas_thread_unless_the_user_chose(preset):
    """`facegraph run` puts BLAS on one thread (OpenBLAS's spare thread spun between the
    per-frame products and stalled a paced stream), but keeps a thread count the user set."""
    code = ("import numpy, threadpoolctl\n"
            "from facegraph.runtime import cli\n"
            "cli._one_blas_thread()\n"
            "import os\n"
            "blas = [i['num_threads'] for i in threadpoolctl.threadpool_info()"
            " if i['user_api'] == 'blas']\n"
            "print(os.environ.get('OPENBLAS_NUM_THREADS'), min(blas), max(blas))\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if preset:
        env["OPENBLAS_NUM_THREADS"] = preset
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    if preset:
        assert out[0] == preset and out[2] == "2"
    else:
        assert out == ["1", "1", "1"]

"""Streaming scheduler: same numbers as batch, paced sources and drops, errors, stopping."""

from __future__ import annotations

import math
import _thread
import threading
import time

import numpy as np
import pytest

import runtime_testnodes
from runtime_testnodes import CALLS
from facegraph.runtime import NodeError, load_environment
from facegraph.runtime.batch import BatchScheduler
from facegraph.runtime.events import NullEvents
from facegraph.runtime.graphfile import load_graph_doc
from facegraph.runtime.stream import StreamScheduler
from facegraph.runtime.validate import build_graph


@pytest.fixture(scope="module")
def env():
    return load_environment(extra_plugins=[("testnodes", runtime_testnodes)],
                            use_entry_points=False)


@pytest.fixture(autouse=True)
def no_threads_left():
    yield
    deadline = time.time() + 2
    while time.time() < deadline:
        left = [t.name for t in threading.enumerate() if t.name.startswith("facegraph:")]
        if not left:
            return
        time.sleep(0.05)
    pytest.fail(f"threads left running: {left}")


def graph(env, nodes, **top):
    return build_graph(load_graph_doc({"facegraph": 1, "nodes": nodes, **top}), env)


def stream(env, g, tmp_path, **kw):
    ev = NullEvents()
    sched = StreamScheduler(env, events=ev, cache_dir=tmp_path / "cache", **kw)
    return sched.run(g), ev


JOIN = {
    "src": {"type": "test.counter", "params": {"n": 9}},
    "src2": {"type": "test.counter", "params": {"n": 9, "start": 10}},
    "c": {"type": "test.const", "params": {"value": 0.5}},
    "off": {"type": "test.offset", "in": {"x": "src.x", "offset": "c.value"}},
    "add": {"type": "test.add", "in": {"a": "off.y", "b": "src2.x"}},
    "sm": {"type": "test.smooth", "in": {"x": "add.y"}},
    "sm2": {"type": "test.smooth", "in": {"x": "sm.y"}},
    "col": {"type": "test.collect", "in": {"x": "sm2.y"}},
}


@pytest.mark.parametrize("n", [1, 2, 9])
def test_stream_equals_batch_with_context_and_joins(env, tmp_path, n):
    nodes = {k: dict(v) for k, v in JOIN.items()}
    nodes["src"] = {"type": "test.counter", "params": {"n": n}}
    nodes["src2"] = {"type": "test.counter", "params": {"n": n, "start": 10}}
    g = graph(env, nodes)
    b = BatchScheduler(env, use_cache=False).run(g)
    s, ev = stream(env, g, tmp_path, use_cache=False)
    xb, xs = b.values[("col", "data")], s.values[("col", "data")]
    assert xs["x"].shape == (n, 1)
    np.testing.assert_array_equal(xb["x"], xs["x"])
    np.testing.assert_array_equal(xb["t_us"], xs["t_us"])
    assert s.stats["add"]["packets"] == n and s.stats["col"]["packets"] == n
    assert ev.count("node_done") == len(nodes)


def test_paced_source_drops_about_half_with_bounded_latency(env, tmp_path):
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 40, "paced": True}},
                    "slow": {"type": "test.slow", "in": {"x": "src.x"}, "params": {"ms": 60}},
                    "col": {"type": "test.collect", "in": {"x": "slow.y"}}})
    t0 = time.perf_counter()
    res, ev = stream(env, g, tmp_path)
    wall = time.perf_counter() - t0
    st = res.stats
    assert 1.5 < wall < 5.0  # 40 packets at 25 fps: real time, not as fast as possible
    frac = st["src"]["drops"] / 40
    # One packet in flight at a time, each taking at least 60 ms (> the 40 ms period): at
    # least every other packet comes due while one is in flight. A packet that took d ms
    # keeps out at most ceil(d / 40) - 1 of the next: on a loaded machine d grows past 60 ms
    # (the sleep wakes late), and so may the fraction, up to what the slowest packet allows.
    worst = 1 - 1 / math.ceil(st["col"]["latency_max_ms"] / 40.0)
    assert 0.35 <= frac <= max(0.6, worst + 0.05), (frac, st["col"])
    assert ev.count("drop", node="src") == st["src"]["drops"]
    assert st["src"]["packets"] + st["src"]["drops"] == 40
    assert st["col"]["packets"] == st["src"]["packets"]
    # about one 60 ms packet in flight, never a backlog: without the flow limiter the 40
    # packets (2.4 s of work in 1.6 s) queue up to 0.8 s (p95 over 0.7 s); the margin is for
    # a loaded machine, where a 60 ms sleep can wake 100 ms or more late
    assert st["col"]["latency_p95_ms"] < 400, st["col"]
    t = res.values[("col", "data")]["t_us"]
    assert np.all(np.diff(t) > 0)


def test_free_running_source_has_no_drops(env, tmp_path):
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 200}},
                    "slow": {"type": "test.slow", "in": {"x": "src.x"}, "params": {"ms": 1}},
                    "col": {"type": "test.collect", "in": {"x": "slow.y"}}})
    res, _ = stream(env, g, tmp_path, queue_size=2)  # back-pressure, not drops
    assert res.stats["src"]["drops"] == 0 and res.values[("col", "data")]["x"].shape == (200, 1)


def failing(on_error):
    return {"src": {"type": "test.counter", "params": {"n": 6}},
            "f": {"type": "test.fail", "in": {"x": "src.x"}, "params": {"at_us": 80000},
                  "on_error": on_error},
            "col": {"type": "test.collect", "in": {"x": "f.y"}}}


def test_node_raising_mid_stream_fails_the_run(env, tmp_path):
    with pytest.raises(NodeError) as e:
        stream(env, graph(env, failing("fail")), tmp_path)
    assert e.value.node_id == "f" and e.value.t_us == 80000
    assert "node 'f' (test.fail) at packet t=80000 us" in str(e.value)


def test_node_raising_mid_stream_skips_the_packet(env, tmp_path):
    res, ev = stream(env, graph(env, failing("skip")), tmp_path)
    t = res.values[("col", "data")]["t_us"]
    assert list(t) == [0, 40000, 120000, 160000, 200000]
    assert res.stats["f"]["errors"] == 1
    errs = [r for r in ev.log if r["event"] == "error"]
    assert len(errs) == 1 and errs[0]["skipped"] and errs[0]["t_us"] == 80000


def test_full_queue_whose_consumer_finished_does_not_hang(env, tmp_path):
    # 'add' can produce nothing after its short input ends; the long source then faces a full
    # inbox whose consumer has finished: it must discard instead of blocking forever
    g = graph(env, {"short": {"type": "test.counter", "params": {"n": 3}},
                    "long": {"type": "test.counter", "params": {"n": 5000}},
                    "add": {"type": "test.add", "in": {"a": "short.x", "b": "long.x"}},
                    "col": {"type": "test.collect", "in": {"x": "add.y"}}})
    t0 = time.perf_counter()
    res, _ = stream(env, g, tmp_path, queue_size=1)
    assert time.perf_counter() - t0 < 5
    assert res.values[("col", "data")]["x"].ravel().tolist() == [10.0 * 0 + 0, 2.0, 4.0]


def test_stop_request_drains_cleanly(env, tmp_path):
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 10000, "paced": True}},
                    "col": {"type": "test.collect", "in": {"x": "src.x"}}})
    sched = StreamScheduler(env, events=NullEvents(), cache_dir=tmp_path / "cache")
    threading.Timer(0.3, sched.stop).start()
    t0 = time.perf_counter()
    res = sched.run(g)
    assert time.perf_counter() - t0 < 1.5 and res.interrupted
    n = len(res.values[("col", "data")]["t_us"])  # finish() ran: the collected packets are there
    assert 4 <= n <= 12


def test_ctrl_c_stops_the_run(env, tmp_path):
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 10000, "paced": True}},
                    "slow": {"type": "test.slow", "in": {"x": "src.x"}, "params": {"ms": 5}},
                    "col": {"type": "test.collect", "in": {"x": "slow.y"}}})
    threading.Timer(0.3, _thread.interrupt_main).start()
    t0 = time.perf_counter()
    res, ev = stream(env, g, tmp_path)
    assert time.perf_counter() - t0 < 1.5 and res.interrupted
    assert any("interrupted" in r.get("message", "") for r in ev.log if r["event"] == "warning")


def test_values_first_from_the_cache(env, tmp_path):
    nodes = {"train_src": {"type": "test.counter", "params": {"n": 4}},
             "train": {"type": "test.sum", "in": {"x": "train_src.x"}},  # total 6
             "live": {"type": "test.counter", "params": {"n": 3}},
             "off": {"type": "test.offset", "in": {"x": "live.x", "offset": "train.total"}},
             "col": {"type": "test.collect", "in": {"x": "off.y"}}}
    g = graph(env, nodes, mode="stream")
    value_phase, live = StreamScheduler.partition(g)
    assert value_phase == {"train_src", "train"} and live == ["live", "off", "col"]
    res, _ = stream(env, g, tmp_path)
    assert res.values[("col", "data")]["x"].ravel().tolist() == [6.0, 7.0, 8.0]
    CALLS.clear()
    res2, _ = stream(env, g, tmp_path)
    assert CALLS["test.sum"] == 0 and "train" in res2.cached
    assert res2.values[("col", "data")]["x"].ravel().tolist() == [6.0, 7.0, 8.0]


def test_setup_error_names_node_and_closes(env, tmp_path):
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 3}},
                    "c": {"type": "test.const", "params": {"value": "not a number"}},
                    "off": {"type": "test.offset", "in": {"x": "src.x", "offset": "c.value"}},
                    "col": {"type": "test.collect", "in": {"x": "off.y"}}})
    with pytest.raises(NodeError, match="node 'off' .*could not convert string"):
        stream(env, g, tmp_path)


def test_source_with_stream_and_value_generates_once(env, tmp_path):
    g = graph(env, {"av": {"type": "test.withvalue", "params": {"n": 4}},
                    "off": {"type": "test.offset", "in": {"x": "av.x", "offset": "av.n"}},
                    "col": {"type": "test.collect", "in": {"x": "off.y"}}})
    value_phase, live = StreamScheduler.partition(g)
    assert value_phase == {"av"} and live == ["av", "off", "col"]
    CALLS.clear()
    res, _ = stream(env, g, tmp_path)
    assert CALLS["test.withvalue"] == 1  # its value came from setup + finish: one generate
    assert res.values[("col", "data")]["x"].ravel().tolist() == [4.0, 5.0, 6.0, 7.0]
    b = BatchScheduler(env, use_cache=False).run(g)
    np.testing.assert_array_equal(b.values[("col", "data")]["x"], res.values[("col", "data")]["x"])


def test_paced_source_in_both_phases_replays_once(env, tmp_path):
    from facegraph.runtime.cache import signatures
    nodes = {"av": {"type": "test.withvalue", "params": {"n": 25, "paced": True}},
             "off": {"type": "test.offset", "in": {"x": "av.x", "offset": "av.n"}},
             "col": {"type": "test.collect", "in": {"x": "off.y"}}}
    g = graph(env, nodes)
    unpaced = graph(env, {**nodes, "av": {"type": "test.withvalue", "params": {"n": 25}}})
    assert signatures(g) == signatures(unpaced)  # paced is timing, not part of the result
    t0 = time.perf_counter()
    res, _ = stream(env, g, tmp_path, use_cache=False)
    wall = time.perf_counter() - t0
    assert res.values[("col", "data")]["x"].shape == (25, 1)
    assert wall < 1.7  # the value phase ran unpaced; only the live phase took real time (1 s)


def test_flow_limiter_counts_fan_out_and_joins(env, tmp_path):
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 40, "paced": True}},
                    "slow": {"type": "test.slow", "in": {"x": "src.x"}, "params": {"ms": 60}},
                    "fast": {"type": "test.scale", "in": {"x": "src.x"}},
                    "add": {"type": "test.add", "in": {"a": "slow.y", "b": "fast.y"}},
                    "col": {"type": "test.collect", "in": {"x": "add.y"}}})
    sched = StreamScheduler(env, events=NullEvents(), cache_dir=tmp_path / "cache")
    res = sched.run(g)
    st = res.stats
    assert 0.35 <= st["src"]["drops"] / 40 <= 0.6
    assert st["col"]["packets"] == st["src"]["packets"] and st["add"]["drops"] == 0
    assert sched._in_flight == {"src": 0} and sched._refs == {}  # every packet accounted for
    x = res.values[("col", "data")]["x"].ravel()
    np.testing.assert_array_equal(x, 3 * res.values[("col", "data")]["t_us"] / 40000)


@pytest.mark.parametrize("mode", ["batch", "stream"])
def test_unconnected_optional_stream_input_means_no_process_call(env, tmp_path, mode):
    nodes = {"o": {"type": "test.optional"}, "src": {"type": "test.counter", "params": {"n": 3}},
             "o2": {"type": "test.optional", "in": {"x": "src.x"}}}
    g = graph(env, nodes)
    if mode == "batch":
        res = BatchScheduler(env, use_cache=False).run(g)
    else:
        res, _ = stream(env, g, tmp_path, use_cache=False)
    assert res.values[("o", "calls")] == 0
    assert res.values[("o2", "calls")] == (1 if mode == "batch" else 3)

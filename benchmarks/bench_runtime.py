"""Runtime figures: streaming scheduler overhead, paced-source flow limiting, cached re-runs.

Uses its own trivial node types (the runtime knows nothing about faces).
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from facegraph.runtime import Chunk, Node, Param, Port, hookimpl, load_environment, value
from facegraph.runtime.batch import BatchScheduler
from facegraph.runtime.graphfile import load_graph_doc
from facegraph.runtime.stream import StreamScheduler
from facegraph.runtime.validate import build_graph

FIGURES = ["stream_overhead_us", "stream_paced_drop_fraction", "stream_paced_latency_p95_ms",
           "batch_cached_rerun_s"]


class Source(Node):
    """Packets of one float, period_us apart."""
    type_name = "bench.source"
    outputs = {"x": Port("Array")}
    params = {"n": Param(int, 1000), "period_us": Param(int, 40000),
              "paced": Param(bool, False)}

    def generate(self):
        period = self.p["period_us"]
        for i in range(self.p["n"]):
            yield {"x": Chunk(np.array([[float(i)]]), [i * period])}


class Pass(Node):
    """Passes packets through (optionally after sleeping ``ms`` per packet)."""
    type_name = "bench.pass"
    inputs = {"x": Port("Array")}
    outputs = {"y": Port("Array")}
    params = {"ms": Param(float, 0.0)}

    def process(self, chunks):
        if self.p["ms"]:
            time.sleep(self.p["ms"] / 1000.0 * len(chunks["x"]))
        return {"y": chunks["x"]}


class Count(Node):
    """Stream -> value: the number of packets and their sum."""
    type_name = "bench.count"
    inputs = {"x": Port("Array")}
    outputs = {"n": value("Json")}

    def setup(self, values):
        self.n, self.s = 0, 0.0

    def process(self, chunks):
        self.n += len(chunks["x"])
        self.s += float(np.sum(chunks["x"].data))
        return {}

    def finish(self):
        return {"n": {"n": self.n, "sum": self.s}}


class Matrix(Node):
    """A value node doing real work: a seeded random matrix product (size x size)."""
    type_name = "bench.matrix"
    outputs = {"m": value("Array")}
    params = {"size": Param(int, 300), "seed": Param(int, 0)}

    def finish(self):
        rng = np.random.default_rng(self.p["seed"])
        a = rng.standard_normal((self.p["size"], self.p["size"]))
        return {"m": a @ a.T}


class Combine(Node):
    """Two matrices -> their product's trace and the product itself."""
    type_name = "bench.combine"
    inputs = {"a": value("Array"), "b": value("Array")}
    outputs = {"m": value("Array")}

    def setup(self, values):
        self.a, self.b = values["a"], values["b"]

    def finish(self):
        return {"m": self.a @ self.b}


class _Plugin:
    @hookimpl
    def facegraph_register_nodes(self, registry):
        for cls in (Source, Pass, Count, Matrix, Combine):
            registry.add(cls)


def _env():
    return load_environment(extra_plugins=[("bench", _Plugin())], use_entry_points=False)


def _chain(n_packets, n_nodes=10, paced=False, ms=0.0):
    nodes = {"src": {"type": "bench.source", "params": {"n": n_packets, "paced": paced}}}
    prev = "src.x"
    for i in range(n_nodes):
        nodes[f"p{i}"] = {"type": "bench.pass", "in": {"x": prev}, "params": {"ms": ms}}
        prev = f"p{i}.y"
    nodes["count"] = {"type": "bench.count", "in": {"x": prev}}
    return {"facegraph": 1, "nodes": nodes}


def stream_overhead(env, n_packets, cache):
    """Seconds per packet per node of a free-running 10-node chain (best of 3)."""
    g = build_graph(load_graph_doc(_chain(n_packets)), env)
    best = None
    for _ in range(3):
        t0 = time.perf_counter()
        res = StreamScheduler(env, use_cache=False, cache_dir=cache).run(g)
        dt = time.perf_counter() - t0
        assert res.values[("count", "n")]["n"] == n_packets
        best = dt if best is None else min(best, dt)
    # a 10-node chain has 10 pass nodes + the counting sink: 11 nodes handle every packet
    return best / (n_packets * 11)


def paced(env, n_packets, cache):
    doc = _chain(n_packets, n_nodes=1, paced=True, ms=60.0)
    g = build_graph(load_graph_doc(doc), env)
    res = StreamScheduler(env, use_cache=False, cache_dir=cache).run(g)
    st = res.stats
    return st["src"]["drops"] / n_packets, st["count"]["latency_p95_ms"], st["count"]["latency_max_ms"]


def cached_rerun(env, cache):
    nodes = {f"m{i}": {"type": "bench.matrix", "params": {"seed": i}} for i in range(6)}
    for i in range(3):
        nodes[f"c{i}"] = {"type": "bench.combine", "in": {"a": f"m{2 * i}.m", "b": f"m{2 * i + 1}.m"}}
    nodes["top"] = {"type": "bench.combine", "in": {"a": "c0.m", "b": "c1.m"}}
    nodes["top2"] = {"type": "bench.combine", "in": {"a": "top.m", "b": "c2.m"}}
    doc = {"facegraph": 1, "nodes": nodes}
    t0 = time.perf_counter()
    BatchScheduler(env, cache_dir=cache).run(build_graph(load_graph_doc(doc), env))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = BatchScheduler(env, cache_dir=cache).run(build_graph(load_graph_doc(doc), env))
    second = time.perf_counter() - t0
    assert res.executed == [], res.executed
    return second, first, len(nodes)


def run(quick: bool):
    env = _env()
    with tempfile.TemporaryDirectory(prefix="fg-bench-") as cache:
        per = stream_overhead(env, 500 if quick else 3000, cache)
        frac, p95, mx = paced(env, 25 if quick else 75, cache)
        second, first, n_nodes = cached_rerun(env, cache)
    n_p = 25 if quick else 75
    return {
        "stream_overhead_us": {
            "value": per * 1e6, "unit": "us", "aim": "< 20",
            "note": "streaming scheduler cost per packet per node, 10 pass-through nodes + sink, "
                    "free-running, best of 3"},
        "stream_paced_drop_fraction": {
            "value": frac, "unit": "fraction", "aim": "about 0.5",
            "note": f"paced 25 fps source, {n_p} packets, into a 60 ms node; flow limiter "
                    "(1 packet in flight) drops instead of queueing"},
        "stream_paced_latency_p95_ms": {
            "value": p95, "unit": "ms", "aim": "bounded, about 60",
            "note": f"same run: source release to sink done, 95th percentile (max {mx:.1f} ms)"},
        "batch_cached_rerun_s": {
            "value": second, "unit": "s", "aim": "< 0.1",
            "note": f"second run of an unchanged {n_nodes}-node graph of 300x300 matrix values "
                    f"(first run {first:.2f} s): validate, sign, load the sink from the cache"},
    }


if __name__ == "__main__":
    for k, v in run(quick=True).items():
        print(f"{k:32} {v['value']:10.4g} {v['unit']:8} {v['note']}")

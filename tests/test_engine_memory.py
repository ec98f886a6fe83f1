"""Flat streaming memory: per-packet statistics as bounded summaries, no event log kept by the
command line (issue 12, item 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facegraph.runtime.stream import LatencySummary

TESTS = Path(__file__).resolve().parent


def test_latency_summary_percentiles_match_numpy_in_constant_memory():
    rng = np.random.default_rng(0)
    x = np.exp(rng.normal(np.log(0.004), 1.0, 50_000))  # seconds, log-normal around 4 ms
    s = LatencySummary()
    for v in x:
        s.add(float(v))
    for q in (50, 95, 99):
        assert s.percentile(q) == pytest.approx(np.percentile(x, q), rel=0.07)
    assert s.mean() == pytest.approx(x.mean()) and s.max == x.max() and s.n == len(x)
    assert s.counts.nbytes < 4096  # whatever the number of packets
    assert LatencySummary().percentile(95) == 0.0


def peak_rss_of_stream_run(tmp_path, n):
    """Peak RSS (bytes) of a real `facegraph run --mode stream` of n packets through 3 nodes."""
    g = tmp_path / f"chain{n}.json"
    g.write_text(json.dumps({"facegraph": 1, "nodes": {
        "src": {"type": "test.counter", "params": {"n": n}},
        "scale": {"type": "test.scale", "in": {"x": "src.x"}},
        "sum": {"type": "test.sum", "in": {"x": "scale.y"}},  # a progress event per packet
        "w": {"type": "test.write", "in": {"value": "sum.total"},
              "params": {"path": f"out/{n}.json"}}}}))
    env = dict(os.environ, PYTHONPATH=str(TESTS), FACEGRAPH_PLUGINS="testnodes=runtime_testnodes",
               FACEGRAPH_DISABLE_PLUGINS="facegraph", FACEGRAPH_CACHE=str(tmp_path / "cache"))
    proc = subprocess.Popen([sys.executable, "-m", "facegraph", "run", str(g), "--mode",
                             "stream", "--no-cache", "--quiet"], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak, not all children's
    finally:
        if proc.poll() is None:
            proc.kill()
    proc.returncode = os.waitstatus_to_exitcode(status)
    assert proc.returncode == 0, proc.stderr.read()
    total = json.loads((tmp_path / "out" / f"{n}.json").read_text())
    assert total == pytest.approx(2.0 * n * (n - 1) / 2)
    return usage.ru_maxrss * 1024


@pytest.mark.slow
def test_stream_memory_does_not_grow_with_packets(tmp_path):
    small, large = 5_000, 60_000
    growth = (peak_rss_of_stream_run(tmp_path, large)
              - peak_rss_of_stream_run(tmp_path, small)) / (large - small)
    print(f"stream memory growth: {growth:.1f} bytes per packet")
    assert growth < 30, f"{growth:.1f} bytes per packet"


def test_running_out_of_memory_in_batch_mode_says_what_to_do(cli, tmp_path, capsys, monkeypatch):
    from facegraph.runtime import load_environment, plugins
    import runtime_testnodes
    env = load_environment(extra_plugins=[("testnodes", runtime_testnodes)],
                           use_entry_points=False)
    monkeypatch.setattr(plugins, "_default_env", env)
    g = tmp_path / "big.json"
    g.write_text(json.dumps({"facegraph": 1, "nodes": {
        "src": {"type": "test.counter", "params": {"n": 2}},
        "big": {"type": "test.alloc", "in": {"x": "src.x"}, "params": {"gib": 1e6}}}}))
    assert cli("run", g, "--no-cache") == 1
    err = capsys.readouterr().err
    assert "MemoryError" in err and "--mode stream" in err and "Traceback" not in err

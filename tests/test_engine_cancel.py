"""Cancellation: the first Ctrl-C (or SIGTERM) reaches a running node through ctx.cancelled, the
run exits 130 within seconds and writes nothing partial; an interrupted stream's MP4 keeps what
was rendered, its sound cut to match (issue 12, item 3). Real signals to real subprocesses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent


def start(args, cwd, plugins="test", **env):
    e = dict(os.environ)
    e.update(env)
    if plugins == "test":  # the runtime's test nodes only (fast start)
        e["PYTHONPATH"] = str(TESTS)
        e["FACEGRAPH_PLUGINS"] = "testnodes=runtime_testnodes"
        e["FACEGRAPH_DISABLE_PLUGINS"] = "facegraph"
    return subprocess.Popen([sys.executable, "-m", "facegraph", *map(str, args)], cwd=cwd,
                            env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_event(events, name, proc, timeout=120, **fields):
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if events.exists():
            for line in events.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("event") == name and all(rec.get(k) == v for k, v in fields.items()):
                    return rec
        time.sleep(0.05)
    raise AssertionError(f"no {name} event {fields} (exit {proc.poll()}): "
                         f"{proc.stderr.read() if proc.poll() is not None else ''}")


def signal_and_time(proc, sig):
    t0 = time.perf_counter()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    return time.perf_counter() - t0, out, err


def leftovers(folder):
    return sorted(p.name for p in Path(folder).rglob(".*") if p.name != ".facegraph_cache")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_first_signal_cancels_a_long_batch_node(tmp_path, sig, procs):
    g = tmp_path / "busy.json"
    g.write_text(json.dumps({"facegraph": 1, "nodes": {
        "busy": {"type": "test.busy", "params": {"seconds": 120}},
        "w": {"type": "test.write", "in": {"value": "busy.value"},
              "params": {"path": "out/busy.json"}}}}))
    proc = start(["run", g, "--events", "ev.jsonl", "--no-cache"], tmp_path,
                 FACEGRAPH_CACHE=str(tmp_path / "cache"))
    procs.append(proc)
    wait_for_event(tmp_path / "ev.jsonl", "progress", proc, node="busy")
    seconds, _, err = signal_and_time(proc, sig)
    assert proc.returncode == 130, err
    # one signal is enough, and prompt: "a few seconds" here, under any load; the figure
    # (cancel_latency_s, aim <= 3 s) is measured by benchmarks/bench_engine.py
    assert seconds < 6.0, seconds
    assert "Traceback" not in err and "interrupted" in err
    assert not (tmp_path / "out").exists()  # the sink never ran: nothing partial
    last = json.loads((tmp_path / "ev.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "run_done" and last["ok"] is False


@pytest.mark.slow
def test_ctrl_c_while_the_sample_model_builds(tmp_path, procs):
    """The issue's case: one Ctrl-C while GRID s1's sample model builds (fresh cache)."""
    g = tmp_path / "sample.json"
    g.write_text(json.dumps({"facegraph": 1, "nodes": {"s": {"type": "aam.sample"}}}))
    cache = tmp_path / "cache"
    proc = start(["run", g, "--events", "ev.jsonl"], tmp_path, plugins="all",
                 FACEGRAPH_CACHE=str(cache))
    procs.append(proc)
    wait_for_event(tmp_path / "ev.jsonl", "progress", proc, timeout=240, node="s")
    time.sleep(1.0)
    seconds, _, err = signal_and_time(proc, signal.SIGINT)
    assert proc.returncode == 130, err
    assert seconds < 6.0, seconds  # as above: cancel_latency_s is the benchmark's figure
    assert "Traceback" not in err
    sample = cache / "sample_model"
    assert not (sample / "recipe.json").exists()  # no half-built model left as if complete
    assert not [p for p in sample.parent.rglob(".sample_model.*") if p.is_dir()]


def test_interrupted_stream_mp4_is_cut_with_its_sound(tmp_path, grid_s1, procs):
    """Paced replay of a GRID clip (3 s) into an MP4, Ctrl-C after about a second: the file
    holds the frames rendered so far and only their sound, not the whole clip's."""
    from facegraph.nodes.io.media import read_audio, video_info
    g = tmp_path / "live.json"
    g.write_text(json.dumps({"facegraph": 1, "mode": "stream", "nodes": {
        "src": {"type": "io.read_video",
                "params": {"path": str(grid_s1 / "video" / "bbaf2n.mpg"), "paced": True}},
        "write": {"type": "io.write_video", "in": {"frames": "src.frames", "audio": "src.audio"},
                  "params": {"path": "out/live.mp4"}}}}))
    proc = start(["run", g, "--events", "ev.jsonl", "--no-cache"], tmp_path, plugins="all",
                 FACEGRAPH_CACHE=str(tmp_path / "cache"))
    procs.append(proc)
    wait_for_event(tmp_path / "ev.jsonl", "node_start", proc, node="write")
    time.sleep(1.2)
    seconds, _, err = signal_and_time(proc, signal.SIGINT)
    assert proc.returncode == 130, err
    assert seconds < 8.0  # a drain: the encoder finishes the frames in flight (loaded machine)
    import av
    info = video_info(tmp_path / "out" / "live.mp4")
    assert info["has_audio"] and 5 <= info["n_frames"] < 70, info
    with av.open(str(tmp_path / "out" / "live.mp4")) as c:  # file time of the last frame's end
        last = max(float(f.pts * f.time_base) for f in c.decode(video=0))
    video_s = last + 1 / 25.0
    sound = read_audio(tmp_path / "out" / "live.mp4")
    sound_s = len(sound.samples) / sound.sr
    assert video_s < 2.6 and abs(sound_s - video_s) < 0.1, (sound_s, video_s)  # not the clip's 3 s
    assert leftovers(tmp_path / "out") == []

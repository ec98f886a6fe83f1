"""Engine figures at scale and under faults (issue 12): batch peak memory against the input's
length, streaming memory growth per packet, Ctrl-C latency, Dask speed-up over 2 workers.

Every figure runs real `facegraph run` subprocesses (peak RSS from ``os.wait4``, so it is that
process's own peak). Long inputs are made in a temporary folder by looping a real GRID s1 clip
with PyAV; nothing is written into the repository. ``FACEGRAPH_CACHE`` is passed on, so the GRID s1
sample model comes from the cache when it is there. The whole module takes hours on a busy
machine (an hour of video, an hour of sound, a 10-minute soak); one part runs alone with
``python benchmarks/bench_engine.py PART [--quick]`` (PART: a function named in ``PARTS``).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
FIGURES = ["batch_peak_rss_mb_75_frames", "batch_peak_rss_mb_4800_frames",
           "batch_peak_rss_mb_90000_frames", "stream_peak_rss_mb_4800_frames",
           "batch_peak_rss_mb_voice_to_face_3s", "batch_peak_rss_mb_voice_to_face_1h",
           "stream_rss_growth_bytes_per_packet",
           "soak_drop_fraction", "soak_rss_growth_kb_per_s", "cancel_latency_s",
           "dask_speedup_2_workers"]


def _env(bench_only=False):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(ROOT / "tests"),
                                         env.get("PYTHONPATH", "")])
    if bench_only:  # the runtime's own test nodes (tests/runtime_testnodes.py): no face families
        env["FACEGRAPH_PLUGINS"] = "testnodes=runtime_testnodes"
        env["FACEGRAPH_DISABLE_PLUGINS"] = "facegraph"
    return env


def run_peak(cmd, cwd, env=None, timeout=3600, samples=None, stdout=None):
    """Run ``cmd``; ``(exit code, peak RSS bytes, seconds, stderr tail)``. The peak is the
    child's ``VmHWM`` (/proc/PID/status), polled: unlike ``ru_maxrss`` it starts afresh at
    ``exec``, so the parent's size (copied by fork) is not counted. ``samples``: a list that
    gets ``(seconds, VmRSS bytes, RssAnon bytes)``; ``stdout``: a file for the child's output."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=stdout or subprocess.DEVNULL,
                                stderr=err, text=True)
        peak = 0
        try:
            while proc.poll() is None:
                try:
                    status = Path(f"/proc/{proc.pid}/status").read_text()
                    peak = max(peak, int(status.split("VmHWM:")[1].split()[0]) * 1024)
                    if samples is not None:  # (seconds, VmRSS, RssAnon: not file pages)
                        samples.append((time.perf_counter() - t0,
                                        int(status.split("VmRSS:")[1].split()[0]) * 1024,
                                        int(status.split("RssAnon:")[1].split()[0]) * 1024))
                except (OSError, IndexError, ValueError):  # exiting
                    pass
                if time.perf_counter() - t0 > timeout:
                    proc.kill()
                time.sleep(0.05)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err.seek(0)
        tail = err.read()[-2000:]
    return proc.returncode, peak, time.perf_counter() - t0, tail


def _run(args, cwd, bench_only=False, timeout=3600):
    """``(exit code, peak RSS bytes, seconds, stderr)`` of one `facegraph` subprocess."""
    return run_peak([sys.executable, "-m", "facegraph", *map(str, args)], cwd, _env(bench_only),
                    timeout)


# --- long inputs ------------------------------------------------------------------------------
def looped_video(path, n_frames, clip="bbaf2n"):
    """An MP4 of ``n_frames`` 360x288 frames at 25 fps (with sound) looping a GRID s1 clip.

    The clip is encoded once; longer files repeat its packets (video and sound) with shifted
    timestamps, so an hour (90,000 frames) takes seconds to make, not an hour of encoding."""
    import av
    from facegraph.nodes.common import Waveform
    from facegraph.nodes.io.media import read_audio, read_video
    from facegraph.nodes.io.writers import Mp4Writer
    from facegraph.runtime.paths import data_root
    path = Path(path)
    src = data_root() / "grid_s1" / "video" / f"{clip}.mpg"
    frames, _, fps = read_video(src)
    wave = read_audio(src)
    one = path.with_name(f".one_{clip}.mp4")
    if not one.exists():
        w = Mp4Writer(one, fps, Waveform(np.asarray(wave.samples)[:int(round(
            len(frames) / fps * wave.sr))], wave.sr, str(src)), preset="ultrafast")
        w.write(frames)
        w.close()
    reps = -(-n_frames // len(frames))
    with av.open(str(one)) as inp, av.open(str(path), "w", format="mp4") as out:
        vin, ain = inp.streams.video[0], inp.streams.audio[0]
        vout, aout = out.add_stream_from_template(vin), out.add_stream_from_template(ain)
        packets = [p for p in inp.demux() if p.size]
        # one loop's length in each stream's time base: frames / sound exactly one clip long
        span = {vin.index: int(round(len(frames) / fps / vin.time_base)),
                ain.index: int(round(len(frames) / fps / ain.time_base))}
        n_video = 0
        for k in range(reps):
            for p in packets:
                if p.stream.index == vin.index:
                    if n_video >= n_frames:
                        continue
                    n_video += 1
                shift = k * span[p.stream.index]
                q = av.Packet(bytes(p))
                q.pts, q.dts = p.pts + shift, p.dts + shift
                q.duration, q.time_base = p.duration, p.time_base
                q.is_keyframe = p.is_keyframe
                q.stream = vout if p.stream.index == vin.index else aout
                out.mux(q)
    return path


def track_peak_mb(folder, video, mode):
    code, rss, secs, err = _run(["run", ROOT / "graphs" / "track_video.json", "--set",
                                 f"video={video}", "--set", f"out={folder}/track_{mode}",
                                 "--mode", mode, "--no-cache", "--quiet"], folder)
    if code != 0:
        raise RuntimeError(f"track_video ({mode}) failed: {err}")
    return rss / 2**20, secs


def batch_memory(quick, folder):
    """track_video in batch mode on 75 frames, 4,800 (200 s) and 90,000 (1 hour; quick: 1,500
    and no hour), and the 4,800 in streaming mode."""
    lengths = (75, 1500) if quick else (75, 4800, 90000)
    out, base = {}, None
    for n in lengths:
        video = looped_video(folder / f"v{n}.mp4", n)
        mb, secs = track_peak_mb(folder, video, "batch")
        base = base or mb
        out[f"batch_peak_rss_mb_{n}_frames"] = {
            "value": round(mb, 1), "unit": "MiB",
            "aim": "flat in the input length" if n == 75 else "<= 1.5x the 75-frame run",
            "note": f"track_video.json, batch (chunks of 25 frames), {n} frames "
                    f"({n / 25:.0f} s) of a looped GRID s1 clip with its sound: "
                    f"{mb / base:.2f}x the 75-frame run, {secs:.0f} s wall "
                    f"({n / secs:.0f} frames/s)"}
        if n == lengths[1]:
            mb_stream, secs = track_peak_mb(folder, video, "stream")
            out["stream_peak_rss_mb_4800_frames" if not quick else
                f"stream_peak_rss_mb_{n}_frames"] = {
                "value": round(mb_stream, 1), "unit": "MiB", "aim": "flat",
                "note": f"the same {n} frames with --mode stream, {secs:.0f} s"}
        if n > 75:
            video.unlink()  # 90,000 frames are 500 MB of MP4
    return out


def looped_wav(path, seconds, clip="bbaf2n"):
    """A 16 kHz mono 16-bit WAV of ``seconds`` looping a GRID s1 clip's sound."""
    import scipy.io.wavfile
    from facegraph.nodes.io.media import read_audio
    from facegraph.runtime.paths import data_root
    w = read_audio(data_root() / "grid_s1" / "video" / f"{clip}.mpg", sr=16000, mono=True)
    one = (np.asarray(w.samples)[:, 0] * 32767).astype(np.int16)
    n = int(seconds * 16000)
    scipy.io.wavfile.write(path, 16000, np.tile(one, -(-n // len(one)))[:n])
    return path


def voice_memory(quick, folder):
    """voice_to_face.json (batch) on one GRID s1 clip's sound (3 s) and on an hour of it
    looped (quick: 5 minutes): completes, peak RSS of each (the trained maps come from the
    cache: a cold run trains them first, and that training's peak is not the input's)."""
    seconds = 300 if quick else 3600
    out, base = {}, None
    for secs_in in (3, seconds):
        wav = looped_wav(folder / f"voice{secs_in}.wav", secs_in)
        code, rss, secs, err = _run(["run", ROOT / "graphs" / "voice_to_face.json", "--set",
                                     f"audio={wav}", "--set", f"out={folder}/voice.mp4",
                                     "--quiet"], folder, timeout=7200)
        if code != 0:
            raise RuntimeError(f"voice_to_face failed: {err}")
        from facegraph.nodes.io.media import video_info
        n = video_info(folder / "voice.mp4")["n_frames"]
        (folder / "voice.mp4").unlink()
        wav.unlink()
        mb = rss / 2**20
        base = base or mb
        name = {3: "3s", 300: "5min", 3600: "1h"}[secs_in]
        out[f"batch_peak_rss_mb_voice_to_face_{name}"] = {
            "value": round(mb, 1), "unit": "MiB",
            "aim": "completes" if secs_in == 3 else "completes; <= 1.5x the 3 s run",
            "note": f"voice_to_face.json in batch mode on {secs_in} s of looped GRID s1 sound "
                    f"(16 kHz WAV): {n} frames written, {secs:.0f} s wall, {mb / base:.2f}x the "
                    "3 s run (trained maps from the cache)"}
    return out


def soak(quick, folder):
    """A paced clone_live (real-time replay of a looped GRID s1 clip) for 10 minutes (quick:
    1): the fraction of frames the flow limiter dropped, and RSS growth after the first
    minute's warm-up."""
    seconds = 60 if quick else 600
    video = looped_video(folder / "soak.mp4", seconds * 25)
    rss, report = [], folder / "soak.json"
    with open(report, "w") as f:
        code, peak, secs, err = run_peak(
            [sys.executable, "-m", "facegraph", "run", ROOT / "graphs" / "clone_live.json",
             "--set", f"video={video}", "--set", f"out={folder}/soak_out.mp4", "--json",
             "--quiet"], folder, _env(), timeout=seconds * 3 + 600, samples=rss, stdout=f)
    if code != 0:
        raise RuntimeError(f"clone_live soak failed: {err}")
    stats = json.loads(report.read_text())["stats"]["src"]
    dropped = stats["drops"] / max(1, stats["drops"] + stats["packets"])
    warm = [(t, r) for t, r, _ in rss if t >= 60] or [(t, r) for t, r, _ in rss]
    slope = np.polyfit([t for t, _ in warm], [r for _, r in warm], 1)[0] if len(warm) > 2 else 0
    nodes = json.loads(report.read_text())["stats"]
    worst = ", ".join(f"{n} {s['latency_max_ms']:.0f}/{s['latency_p95_ms']:.0f}"
                      for n, s in nodes.items() if n != "src")
    note = (f"`clone_live.json` paced at 25 fps for {seconds} s ({stats['packets']} frames in, "
            f"{stats['drops']} dropped), {secs:.0f} s wall, load {os.getloadavg()[0]:.1f}; "
            f"latency max/p95 ms from the source: {worst}")
    return {"soak_drop_fraction": {"value": round(dropped, 4), "unit": "fraction",
                                   "aim": "0 on a quiet machine", "note": note},
            "soak_rss_growth_kb_per_s": {
                "value": round(slope / 1024, 2), "unit": "KiB/s", "aim": "~0",
                "note": f"slope of the same run's RSS after its first minute (peak "
                        f"{peak / 2**20:.0f} MiB)"}}


def stream_growth(quick, folder):
    small, large = (20_000, 200_000) if quick else (50_000, 1_000_000)
    rss = {}
    for n in (small, large):
        g = folder / f"chain{n}.json"
        g.write_text(json.dumps({"facegraph": 1, "nodes": {
            "src": {"type": "test.counter", "params": {"n": n}},
            "scale": {"type": "test.scale", "in": {"x": "src.x"}},
            "sum": {"type": "test.sum", "in": {"x": "scale.y"}},
            "w": {"type": "test.write", "in": {"value": "sum.total"},
                  "params": {"path": f"out/{n}.json"}}}}))
        code, rss[n], secs, err = _run(["run", g, "--mode", "stream", "--no-cache", "--quiet"],
                                       folder, bench_only=True)
        if code != 0:
            raise RuntimeError(err)
    growth = (rss[large] - rss[small]) / (large - small)
    return {"stream_rss_growth_bytes_per_packet": {
        "value": round(growth, 2), "unit": "bytes", "aim": "< 1",
        "note": f"peak RSS of a 3-node stream (progress event per packet), {large:,} vs "
                f"{small:,} packets: {rss[small] / 2**20:.0f} -> {rss[large] / 2**20:.0f} MiB"}}


def cancel_latency(quick, folder):
    g = folder / "busy.json"
    g.write_text(json.dumps({"facegraph": 1, "nodes": {
        "busy": {"type": "test.busy", "params": {"seconds": 120}},
        "w": {"type": "test.write", "in": {"value": "busy.value"},
              "params": {"path": "out/busy.json"}}}}))
    latencies = []
    for k in range(2 if quick else 5):
        ev = folder / f"ev{k}.jsonl"
        proc = subprocess.Popen([sys.executable, "-m", "facegraph", "run", str(g), "--events",
                                 str(ev), "--no-cache", "--quiet"], cwd=folder,
                                env=_env(True), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        try:
            deadline = time.time() + 120
            while time.time() < deadline and not (ev.exists() and '"progress"' in ev.read_text()):
                time.sleep(0.05)
            time.sleep(0.5)
            t0 = time.perf_counter()
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=60)
            latencies.append(time.perf_counter() - t0)
            assert proc.returncode == 130, proc.returncode
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return {"cancel_latency_s": {
        "value": round(max(latencies), 3), "unit": "s", "aim": "<= 3",
        "note": f"one SIGINT to `facegraph run` in a long batch node until exit 130: worst of "
                f"{len(latencies)}, median {statistics.median(latencies):.3f} s"}}


def dask_speedup(quick, folder):
    """The same mapped graph (tracking GRID s1 clips with the sample model) on an embedded
    cluster of 1 and of 2 worker processes; model loading is part of each item, as in real use.
    Also the cores each run used (CPU seconds of the whole process tree / wall seconds): with
    Linux's autogroup scheduling every session gets an equal share of the machine, so on a
    machine busy with other sessions 2 workers get no more CPU than 1."""
    import resource
    from facegraph.runtime.paths import data_root
    clips = sorted(p.stem for p in (data_root() / "grid_s1" / "video").glob("*.mpg"))
    clips = clips[:6 if quick else 16]
    (folder / "clips.txt").write_text("\n".join(clips))
    g = folder / "track_map.json"
    doc = json.loads((ROOT / "graphs" / "track_video.json").read_text())
    doc["params"].update({"clip": clips[0], "video": "data:grid_s1/video/${clip}.mpg",
                          "out": str(folder / "map" / "${clip}")})
    g.write_text(json.dumps(doc))
    secs, cores = {}, {}
    for workers in (1, 2):
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        code, secs[workers], err = _run_workers(g, folder, workers)
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if code != 0:
            raise RuntimeError(err)
        cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
        cores[workers] = cpu / secs[workers]
    load = os.getloadavg()[0]
    return {"dask_speedup_2_workers": {
        "value": round(secs[1] / secs[2], 2), "unit": "x", "aim": ">= 1.7",
        "note": f"--map over {len(clips)} GRID s1 clips (track_video), 2 workers "
                f"{secs[2]:.1f} s vs 1 worker {secs[1]:.1f} s, wall time incl. cluster start; "
                f"cores used {cores[2]:.2f} vs {cores[1]:.2f}; load average {load:.1f}"}}


def _run_workers(g, folder, n_workers):
    """The mapped run on an embedded cluster of ``n_workers`` (the CLI's own cluster, its size
    patched): ``(exit code, seconds, stderr tail)``."""
    script = ("import sys; from facegraph.runtime import mapping; "
              "orig = mapping.local_cluster; "
              f"mapping.local_cluster = lambda n_workers=2, dashboard=False: "
              f"orig({int(n_workers)}, dashboard); "
              "from facegraph.runtime.cli import main; sys.exit(main())")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", script, "run", str(g), "--map", "clip=@clips.txt",
                           "--executor", "dask", "--no-cache", "--quiet"], cwd=folder,
                          env=_env(), capture_output=True, text=True)
    return proc.returncode, time.perf_counter() - t0, proc.stderr[-2000:]


PARTS = (cancel_latency, stream_growth, batch_memory, voice_memory, soak, dask_speedup)


def run(quick):
    out = {}
    with tempfile.TemporaryDirectory(prefix="bench_engine_") as tmp:
        folder = Path(tmp)
        for part in PARTS:
            out.update(part(quick, folder))
    return out


if __name__ == "__main__":  # one part alone: python benchmarks/bench_engine.py soak [--quick]
    names = [a for a in sys.argv[1:] if not a.startswith("--")]
    with tempfile.TemporaryDirectory(prefix="bench_engine_") as tmp:
        for part in PARTS:
            if part.__name__ in names:
                print(json.dumps(part("--quick" in sys.argv, Path(tmp)), indent=1), flush=True)

"""The newcomer's figures: a cold quick start, CLI start-up, and lip-sync from audio alone.

quickstart_cold_s              ``facegraph run graphs/text_to_face.json`` with an empty cache (what
                               ``quickstart.sh`` runs after pip): the sample model, tracking and
                               aligning the 270 training clips, the unit index, the video
quickstart_cold_cpu_s          the same run's CPU seconds (user + system of all its processes):
                               what a shared machine does not blur (the wall time on 2 idle cores
                               is about half of it plus the serial tail)
cli_startup_s                  the slowest of ``facegraph validate GRAPH``, ``facegraph nodes`` and
                               ``facegraph --help`` (median of 5 runs each, a fresh process each)
audio_only_lipsync_mouth_corr  held-out GRID s1 clips: unit selection driven by phones recognised
                               from the audio alone (pocketsphinx phone loop); Pearson r of the
                               synthesised vs the tracked mouth opening, averaged over clips
phone_frame_agreement          recognised phones vs the forced alignment of GRID's transcripts,
                               10 ms frames with the same phone (pauses as one class)
phone_viseme_agreement         the same over Rhubarb's mouth shapes (A-H, X)
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FIGURES = ["quickstart_cold_s", "quickstart_cold_cpu_s", "cli_startup_s", "audio_only_lipsync_mouth_corr",
           "phone_frame_agreement", "phone_viseme_agreement"]
ROOT = Path(__file__).resolve().parents[1]


def _load():
    try:
        return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    except OSError:
        return "load unknown"


def _children_cpu():
    """CPU seconds (user + system) of the finished child processes (and theirs) so far."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _user_env(**extra):
    """The environment a user runs facegraph in: bytecode caches written (a session that sets
    PYTHONDONTWRITEBYTECODE would otherwise compile every module at every start)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(extra)
    return env


def quickstart_cold():
    """``(wall s, CPU s of the whole process tree, load note)`` of the main job from an empty
    cache (a fresh FACEGRAPH_CACHE). The CPU seconds say more than the wall time on a shared
    machine: on 2 idle cores the wall time is about half of them plus the serial tail."""
    with tempfile.TemporaryDirectory(prefix="facegraph-cold-") as tmp:
        env = _user_env(FACEGRAPH_CACHE=str(Path(tmp) / "cache"))
        before = _load()
        cpu0, t0 = _children_cpu(), time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "facegraph", "run",
                            str(ROOT / "graphs" / "text_to_face.json"), "--quiet",
                            "--set", f"out={Path(tmp) / 'out.mp4'}"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600)
        secs, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
        if r.returncode != 0:
            raise RuntimeError(f"text_to_face failed:\n{r.stderr[-2000:]}")
    return secs, cpu, f"{before} before, {_load()} after"


def cold_stages():
    """``[(stage, wall s, CPU s here, CPU s in worker processes)]`` of the cold run's work done
    one stage after another in this process (an empty cache in a temporary folder): where the
    CPU seconds of ``quickstart_cold_cpu_s`` go. Run by ``bench_newcomer.py --stages``."""
    from facegraph.nodes.aam.corpus import build_from_corpus, track_corpus_parallel
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.io.corpus import corpus_sound, read_grid_corpus
    from facegraph.nodes.text.align import align_corpus
    from facegraph.nodes.text.unitsel import build_units
    from facegraph.runtime.paths import data_root
    from threadpoolctl import threadpool_limits

    def cpu():
        s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
            resource.RUSAGE_CHILDREN)
        return time.perf_counter(), s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime

    rows, last = [], [cpu()]

    def stage(name):
        now = cpu()
        rows.append((name,) + tuple(b - a for a, b in zip(last[0], now)))
        last[0] = now

    root = data_root() / "grid_s1"
    corpus = read_grid_corpus(root)
    train, _ = split_clips(corpus.names())
    with tempfile.TemporaryDirectory(prefix="facegraph-stages-") as tmp:
        with threadpool_limits(1):   # as aam.sample builds it beside the alignment workers
            aam = build_from_corpus(corpus, train[:40])
        stage("sample AAM from 40 clips' labels")
        tracks, _ = track_corpus_parallel(aam, root, train, Path(tmp) / "tracks")
        stage(f"tracking {len(train)} clips (workers)")
        sound = corpus_sound(corpus, train, cache=Path(tmp) / "cache")
        stage(f"decoding {len(train)} clips' sound")
        alignment = align_corpus(root, train, sound=sound)
        stage(f"aligning {len(train)} clips (workers)")
        with threadpool_limits(1):
            build_units(aam, tracks, alignment, train)
        stage("unit index")
    return rows


def cli_startup(repeats=5):
    """``{command: (median wall s, median CPU s)}`` of the quick commands, each in a fresh
    process (after one untimed run, so the bytecode caches exist as they do for a user)."""
    graph = str(ROOT / "graphs" / "text_to_face.json")
    cmds = {"validate": ["validate", graph], "nodes": ["nodes"], "--help": ["--help"]}
    out = {}
    for name, args in cmds.items():
        times, cpus = [], []
        for i in range(repeats + 1):
            cpu0, t0 = _children_cpu(), time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "facegraph", *args], cwd=ROOT,
                               env=_user_env(), capture_output=True, text=True, timeout=120)
            if i:
                times.append(time.perf_counter() - t0)
                cpus.append(_children_cpu() - cpu0)
            if r.returncode != 0:
                raise RuntimeError(f"facegraph {' '.join(args)} failed:\n{r.stderr[-1000:]}")
        out[name] = (float(np.median(times)), float(np.median(cpus)))
    return out


def _cached_alignment(root, names):
    """align_corpus of ``names``, kept as JSON in the facegraph cache (keyed by the clips)."""
    from facegraph.nodes.text.align import align_corpus
    from facegraph.runtime.paths import cache_root
    key = hashlib.sha1(json.dumps([str(root)] + list(names)).encode()).hexdigest()[:12]
    path = cache_root() / "newcomer_bench" / f"alignment_{key}.json"
    if path.exists():
        return json.loads(path.read_text())
    out = align_corpus(root, names)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(out))
    os.replace(tmp, path)
    return out


def frame_labels(track, n):
    """One label per 10 ms frame (pauses as SIL)."""
    lab = np.array(["SIL"] * n, dtype=object)
    for p, a, b in zip(track["phone"], track["start_s"], track["end_s"]):
        lab[int(round(a * 100)):int(round(b * 100))] = "SIL" if p in ("SIL", "SP") else p
    return lab


def lipsync_quality(heldout_count=None):
    """Held-out mouth correlation with recognised and with aligned phones, and phone agreement."""
    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.io.media import read_audio
    from facegraph.nodes.retarget.measures import mouth_opening
    from facegraph.nodes.text.align import PhoneRecogniser, grid_clips
    from facegraph.nodes.text.export import RHUBARB
    from facegraph.nodes.text.unitsel import build_units
    from facegraph.runtime.paths import data_root
    root = data_root() / "grid_s1"
    train, held = split_clips(grid_clips(root))
    held = held[:heldout_count] if heldout_count else held
    aam, tracks = sample_model()
    units = build_units(aam, tracks, _cached_alignment(root, train), train)
    aligned = _cached_alignment(root, held)
    rec = PhoneRecogniser()
    res = {"audio": [], "transcript": [], "frames": [], "visemes": []}
    for c in held:
        if c not in aligned["clips"]:
            continue
        w = read_audio(root / "video" / f"{c}.mpg")
        recognised = rec.recognise(w.mono(), w.sr, c)
        real = mouth_opening(np.asarray(tracks[c]["landmarks"]))
        for key, phones in (("audio", recognised), ("transcript", aligned["clips"][c])):
            synth, _ = units.synthesize(phones)
            pred = mouth_opening(aam.landmarks(synth))
            T = min(len(real), len(pred))
            res[key].append(float(np.corrcoef(real[:T], pred[:T])[0, 1]))
        n = int(round(w.duration_s * 100))
        ref, hyp = frame_labels(aligned["clips"][c], n), frame_labels(recognised, n)
        res["frames"].append(float(np.mean(ref == hyp)))
        res["visemes"].append(float(np.mean([RHUBARB[a] == RHUBARB[b]
                                              for a, b in zip(ref, hyp)])))
    return res


def run(quick=False):
    figs = {}
    if not quick:
        secs, cpu, load = quickstart_cold()
        figs["quickstart_cold_s"] = {"value": round(secs, 1), "unit": "s", "aim": "<= 40",
                                     "note": f"text_to_face.json from an empty cache, "
                                             f"{cpu:.0f} CPU s in all its processes; {load}"}
        figs["quickstart_cold_cpu_s"] = {"value": round(cpu, 1), "unit": "CPU s",
                                         "note": f"user + system of the same run's processes; "
                                                 f"{load}"}
    start = cli_startup(3 if quick else 5)
    worst = max(start, key=lambda k: start[k][0])
    figs["cli_startup_s"] = {"value": round(start[worst][0], 3), "unit": "s", "aim": "< 1",
                             "note": "slowest of " + ", ".join(
                                 f"{k} {w:.2f} s ({c:.2f} CPU s)" for k, (w, c) in start.items())
                             + f" (median of runs); {_load()}"}
    res = lipsync_quality(10 if quick else None)
    n = len(res["audio"])
    figs["audio_only_lipsync_mouth_corr"] = {
        "value": float(np.mean(res["audio"])), "unit": "r", "aim": ">= 0.75",
        "note": f"{n} held-out GRID s1 clips, phones recognised from the audio alone "
                "(pocketsphinx phone loop), unit selection defaults; mouth opening vs the "
                f"clip's AAM track (with the transcript: {np.mean(res['transcript']):.3f})"}
    figs["phone_frame_agreement"] = {
        "value": float(np.mean(res["frames"])), "unit": "fraction",
        "note": f"{n} held-out clips: recognised phone = forced-aligned phone per 10 ms frame "
                "(pauses one class)"}
    figs["phone_viseme_agreement"] = {
        "value": float(np.mean(res["visemes"])), "unit": "fraction",
        "note": "the same frames compared as Rhubarb mouth shapes (A-H, X)"}
    return figs


if __name__ == "__main__":
    if "--stages" in sys.argv:
        print(f"{'stage':<36} {'wall s':>7} {'CPU s':>7} {'workers CPU s':>14}   ({_load()})")
        for name, wall, here, workers in cold_stages():
            print(f"{name:<36} {wall:7.1f} {here:7.1f} {workers:14.1f}")
        sys.exit(0)
    for name, fig in run(quick="--quick" in sys.argv).items():
        print(f"{name:<32} {fig['value']:.4g} {fig['unit']}  {fig['note']}")

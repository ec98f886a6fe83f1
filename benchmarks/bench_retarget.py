"""Expression cloning: speed, latency and quality figures (issue 5).

    python benchmarks/run.py retarget [--quick]

The source is GRID s1's sample model (``facegraph.nodes.aam.sample_model``) when its cache
exists; otherwise (to keep this benchmark from tracking all 300 clips) a model built from the
sparse labels of 40 GRID s1 training clips, saved under the cache. Held-out clips are those of
``split_clips``; the targets are built by ``facegraph.nodes.retarget.targets.build_target``.

Figures
-------
clone_stream_fps        unpaced fit (warm-started tracking) -> map -> AAM render, frames/s
clone_latency_ms        graphs/clone_live.json streamed, paced at 25 fps: p95 source-to-sink
                        latency (the note gives the mean and the drops)
clone_mouth_corr        the lowest of the per-target figures below
clone_mouth_corr_<t>    held-out GRID s1 clips tracked by the source, mapped onto target <t>:
                        Pearson correlation of the source's and the mapped target's mouth
                        opening (inner-lip distance / inter-ocular distance)
clone_self_error_iod    two GRID s1 models from disjoint training clips; held-out labelled
                        frames projected on the first, mapped onto the second: mean landmark
                        distance to the second model's own projection, over the IOD
"""

from __future__ import annotations

import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

FIGURES = ["clone_stream_fps", "clone_latency_ms", "clone_mouth_corr", "clone_mouth_corr_woman",
           "clone_mouth_corr_man", "clone_mouth_corr_fgnet", "clone_self_error_iod"]
TARGETS = ("woman", "man", "fgnet")
ROOT = Path(__file__).resolve().parent.parent


def _cached_model(name, clips):
    """An AAM from the labels of ``clips``, kept in the runtime cache (``memo``)."""
    from facegraph.nodes.aam import AAM
    from facegraph.nodes.retarget.targets import model_from_clips
    from facegraph.runtime.cache import memo
    key = {"what": "bench_retarget.model", "v": 2, "name": name,
           "clips": [str(c.video) for c in clips]}
    return memo(key, lambda: model_from_clips(clips), save=lambda m, f: m.save(f), load=AAM.load)


def _source():
    """(model, tracks, what): GRID s1's sample model and its tracks."""
    from facegraph.nodes.aam import sample_model
    model, tracks = sample_model()
    return model, tracks, "sample_model"


def _heldout_tracks(model, tracks, n):
    from facegraph.nodes.aam import track_clip
    from facegraph.nodes.io.corpus import read_grid_corpus
    from facegraph.runtime.paths import data_root
    clips = read_grid_corpus(data_root() / "grid_s1", split="heldout").clips[:n]
    if tracks is not None and all(c.name in tracks for c in clips):
        return {c.name: tracks[c.name] for c in clips}
    return {c.name: track_clip(model, c) for c in clips}


def mouth_figures(source, tracks, targets):
    from facegraph.nodes.retarget.mapping import Retargeting
    from facegraph.nodes.retarget.measures import mouth_opening, pearson
    params = np.concatenate([t["params"][t["converged"]] for t in tracks.values()])
    mo_src = mouth_opening(source.shape_instance(params[:, 4:4 + source.n_shape]))
    out = {}
    for name, target in targets.items():
        r = Retargeting().fit(source, target, source_name="grid_s1", target_name=name)
        q = r.transform(params)
        mo = mouth_opening(target.shape_instance(q[:, 4:4 + target.n_shape]))
        rep = r.report_
        out[f"clone_mouth_corr_{name}"] = {
            "value": round(pearson(mo_src, mo), 4), "unit": "r", "aim": ">= 0.8",
            "note": (f"{len(params)} converged frames of {len(tracks)} held-out clips; target "
                     f"{target.n_shape} shape modes ({target.manifest.get('target', {}).get('labelled', '?')}"
                     f" labels, {target.manifest.get('target', {}).get('tracked', 0)} tracked); "
                     f"captures {rep['shape_captured_variance']:.0%} of the source's shape "
                     f"variance; opening sd ratio {mo.std() / mo_src.std():.2f}")}
    worst = min(out, key=lambda k: out[k]["value"])
    out["clone_mouth_corr"] = dict(out[worst], note=f"lowest of {len(out)} targets ({worst})")
    return out


def self_error(quick):
    from facegraph.nodes.io.corpus import read_clip_landmarks, read_grid_corpus, stack_landmarks
    from facegraph.nodes.retarget.mapping import Retargeting
    from facegraph.nodes.retarget.measures import inter_ocular
    from facegraph.runtime.paths import data_root
    root = data_root() / "grid_s1"
    train = read_grid_corpus(root, split="train").clips
    n = 20 if quick else 40
    a = _cached_model(f"grid_s1_even{n}", train[0::2][::len(train) // (2 * n)][:n])
    b = _cached_model(f"grid_s1_odd{n}", train[1::2][::len(train) // (2 * n)][:n])
    held = read_grid_corpus(root, split="heldout").clips
    L = np.concatenate([stack_landmarks(read_clip_landmarks(c, image_size=None))[1]
                        for c in held])
    mapped = b.shape_instance(Retargeting().fit(a, b).transform(
        a.params_from_landmarks(L))[:, 4:4 + b.n_shape])
    direct = b.shape_instance(b.params_from_landmarks(L)[:, 4:4 + b.n_shape])
    iod = inter_ocular(b.shape_mean)
    err = np.linalg.norm(mapped - direct, axis=2).mean() / iod
    base = np.linalg.norm(b.shape_mean - direct, axis=2).mean() / iod
    return {"clone_self_error_iod": {
        "value": round(float(err), 4), "unit": "IOD", "aim": "<= 0.03",
        "note": (f"{len(L)} held-out labelled frames; models of {n} + {n} disjoint training "
                 f"clips ({a.n_shape}/{b.n_shape} shape modes); the mean shape alone: "
                 f"{base:.4f}")}}


def stream_fps(source, target, quick):
    from facegraph.nodes.aam import Tracker
    from facegraph.nodes.io.media import read_video
    from facegraph.nodes.io.corpus import read_grid_corpus
    from facegraph.nodes.render.cartoon import render_cartoon
    from facegraph.nodes.retarget.mapping import Retargeting
    from facegraph.runtime.paths import data_root
    clip = read_grid_corpus(data_root() / "grid_s1", split="heldout").clips[0]
    frames, _, _ = read_video(clip.video, 0, 40 if quick else None)
    r = Retargeting().fit(source, target)
    tr = Tracker(source.fitter)
    fit_s = map_s = render_s = cartoon_s = 0.0
    for f in frames:
        t0 = time.perf_counter()
        res = tr.step(f)
        t1 = time.perf_counter()
        q = r.transform(res["params"][None])
        t2 = time.perf_counter()
        target.render(q)
        t3 = time.perf_counter()
        render_cartoon(target.landmarks(q), target.frame_size)
        t4 = time.perf_counter()
        fit_s, map_s, render_s, cartoon_s = (fit_s + t1 - t0, map_s + t2 - t1,
                                             render_s + t3 - t2, cartoon_s + t4 - t3)
    n = len(frames)
    total = fit_s + map_s + render_s
    return {"clone_stream_fps": {
        "value": round(n / total, 1), "unit": "frames/s", "aim": ">= 150",
        "note": (f"one thread, {n} frames of {clip.name}: fit {1e3 * fit_s / n:.1f} ms, map "
                 f"{1e3 * map_s / n:.3f} ms, AAM render {1e3 * render_s / n:.1f} ms per frame; "
                 f"with render.cartoon instead {n / (fit_s + map_s + cartoon_s):.0f} frames/s")}}


def latency(source, quick):
    from facegraph.runtime import default_environment
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph
    env = default_environment()
    with tempfile.TemporaryDirectory() as tmp:
        source.save(f"{tmp}/source")  # the graph loads its source model from a folder
        sets = [("source_model", f"{tmp}/source"), ("out", f"{tmp}/live.mp4"),
                ("src.stop", 50 if quick else 75)]
        gdoc = load_graph_doc(ROOT / "graphs" / "clone_live.json", sets=sets)
        graph = build_graph(gdoc, env)
        # the flow limit the graph asks for in its meta (2: latency within two frames)
        mif = int(gdoc.doc.get("meta", {}).get("max_in_flight", 1))
        StreamScheduler(env, max_in_flight=mif).run(graph)  # values into the cache (not timed)
        t0 = time.perf_counter()
        res = StreamScheduler(env, max_in_flight=mif).run(build_graph(gdoc, env))
        wall = time.perf_counter() - t0
    st = res.stats
    drops = sum(s.get("drops", 0) for s in st.values())
    sink = st["write"]
    return {"clone_latency_ms": {
        "value": round(sink["latency_p95_ms"], 1), "unit": "ms", "aim": "p95 <= 80, no drops",
        "note": (f"paced 25 fps, {mif} in flight, {st['src']['out']} frames in {wall:.1f} s; mean "
                 f"{sink['latency_mean_ms']:.1f} ms, max {sink['latency_max_ms']:.1f} ms; "
                 f"{drops} drops; per node p95: "
                 + ", ".join(f"{k} {v['latency_p95_ms']:.0f}" for k, v in st.items()
                             if k in ("fit", "map", "render", "sbs")))}}


def run(quick=False):
    from facegraph.nodes.retarget.targets import build_target
    warnings.simplefilter("ignore", RuntimeWarning)
    source, tracks, what = _source()
    targets = {t: build_target(t, source=source) for t in TARGETS}
    figures = {}
    figures.update(stream_fps(source, targets["woman"], quick))
    figures.update(latency(source, quick))
    figures.update(mouth_figures(source, _heldout_tracks(source, tracks, 6 if quick else 30),
                                 targets))
    figures.update(self_error(quick))
    load = os.getloadavg()[0]
    for v in figures.values():
        v["note"] = f"source: {what}; load average {load:.1f} on {os.cpu_count()} cores; " + v["note"]
    return figures


if __name__ == "__main__":
    print(json.dumps(run(quick=True), indent=1))

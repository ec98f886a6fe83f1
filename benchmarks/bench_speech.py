#!/usr/bin/env python3
"""Voice network figures (issue 7), and the study behind its defaults.

    python benchmarks/run.py speech [--quick]        # the figures below
    python benchmarks/bench_speech.py --study        # the study: table, CSV, plots

Data: GRID s1's sample model and tracks (``facegraph.nodes.aam.sample_model``); MFCCs of every
clip (``speech.common.corpus_features``, cached). Training uses the training clips of
``split_clips``; every quality figure is measured on the 30 held-out clips (never trained on),
the same clips and the same measure (``speech.common.evaluate_clips``: per-clip Pearson
correlation of the first 3 shape parameters, averaged) as the linear map's ``linear_corr``.

Figures
-------
net_corr               held-out mean Pearson r, first 3 shape parameters (aim >= 0.7, > linear)
net_articulation       held-out predicted / real standard deviation (aim 0.8..1.2)
net_articulation_raw   the same without the articulation gain (the least-squares output)
net_linear_corr        the linear map (CCA + least squares) on the same clips, for comparison
net_linear_articulation
net_mouth_corr         held-out per-clip r of the mouth opening (inner-lip gap from the landmarks)
net_linear_mouth_corr  the same for the linear map
net_train_s            seconds to train the default network on the training clips
net_stream_latency_ms  live mode: paced audio file -> MFCC -> network; mean delay from a frame's
                       instant to its face (aim <= context * 40 ms + 50 ms)
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

FIGURES = ["net_corr", "net_articulation", "net_articulation_raw", "net_linear_corr",
           "net_linear_articulation", "net_mouth_corr", "net_linear_mouth_corr", "net_train_s",
           "net_stream_latency_ms"]

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
FIGURES_DIR = ROOT / "docs" / "figures"  # plots the docs show (tracked); tables stay in RESULTS
DOC = ROOT / "docs" / "speech_network.md"
FPS = 25.0


# ------------------------------------------------------------------------------------------
# data
# ------------------------------------------------------------------------------------------
def load_sample(kind="mfcc", options=None):
    """``(aam, tracks, features, train, heldout, corpus)`` for GRID s1 (all cached on disk)."""
    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.io.corpus import read_grid_corpus
    from facegraph.nodes.speech.common import corpus_features
    from facegraph.runtime.paths import cache_root, data_root

    aam, tracks = sample_model()
    corpus = read_grid_corpus(data_root() / "grid_s1")
    names = sorted(set(tracks) & set(corpus.names()))
    train, held = split_clips(names)
    feats = corpus_features(corpus, kind, clips=train + held,
                            n_frames={c: len(tracks[c]["params"]) for c in train + held},
                            cache_dir=cache_root(), options=options or {})
    return aam, tracks, feats, train, held, corpus


def evaluate(model, feats, tracks, clips):
    """``evaluate_clips`` of a speech map (network or linear) on ``clips``."""
    from facegraph.nodes.speech.common import evaluate_clips
    predict = getattr(model, "predict_clip", None) or model.predict
    pred = {c: predict(feats[c]) for c in clips}
    return evaluate_clips(pred, tracks, clips)


UPPER_LIP, LOWER_LIP = 62, 66   # inner-lip midpoints in the iBUG 68-point scheme (0-based)


def mouth_corr(model, feats, tracks, clips, aam):
    """Per-clip Pearson correlation between the predicted and the tracked mouth opening (the
    inner-lip gap in pixels, from the AAM landmarks), averaged over ``clips``: the movement that
    speech drives, whatever the AAM's mode order (GRID s1's first shape modes are mostly head
    pose, which the audio does not carry)."""
    from facegraph.nodes.speech.common import full_params, pearson
    predict = getattr(model, "predict_clip", None) or model.predict
    rs, arts = [], []
    for c in clips:
        lm = aam.landmarks(full_params(predict(feats[c]), aam.default_similarity))
        pred = np.linalg.norm(lm[:, LOWER_LIP] - lm[:, UPPER_LIP], axis=1)
        real_lm = np.asarray(tracks[c]["landmarks"])
        real = np.linalg.norm(real_lm[:, LOWER_LIP] - real_lm[:, UPPER_LIP], axis=1)
        rs.append(float(pearson(pred[:, None], real[:, None])[0]))
        arts.append(pred.std() / max(real.std(), 1e-9))
    return float(np.mean(rs)), float(np.mean(arts))


def train_net(feats, tracks, clips, aam, **params):
    from facegraph.nodes.speech.network import train_voice_network
    return train_voice_network(feats, tracks, clips, aam=aam, feature="mfcc",
                               feature_options={}, **params)


def train_linear(feats, tracks, clips, aam):
    """The linear map as its own benchmark trains it (``linear_corr``: MFCC, its default
    context)."""
    from facegraph.nodes.speech.linear import train_linear_map
    from facegraph.nodes.speech.nodes_linear import DEFAULT_COMPONENTS, DEFAULT_CONTEXT
    return train_linear_map(feats, tracks, clips, feature="mfcc", feature_options={"n_mfcc": 13},
                            context=DEFAULT_CONTEXT, n_components=DEFAULT_COMPONENTS, aam=aam)


# ------------------------------------------------------------------------------------------
# live mode
# ------------------------------------------------------------------------------------------
def stream_latency(net_folder, audio_path, context, seconds=None):
    """Run the live graph (paced audio file -> audio.frames -> audio.mfcc -> speech.map_network)
    in the streaming scheduler; return per-frame delays in ms from each frame's instant on the
    playback clock to its face parameters leaving the network, and the run's drops."""
    from facegraph.runtime import Node, Port, default_environment
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph

    arrivals = []

    class Probe(Node):  # a sink that notes when each face packet arrives
        type_name = "bench.probe"
        inputs = {"params": Port("AAMParams")}

        def process(self, chunks):
            arrivals.append((int(chunks["params"].t_us[0]), time.perf_counter()))
            return {}

    env = default_environment()
    env.nodes.add(Probe)
    doc = {"facegraph": 1, "name": "bench_voice_live", "nodes": {
        "audio": {"type": "io.read_audio", "params": {"path": str(audio_path)}},
        "net": {"type": "speech.load_network", "params": {"path": str(net_folder)}},
        "frames": {"type": "audio.frames", "in": {"audio": "audio.audio"},
                   "params": {"paced": True}},
        "mfcc": {"type": "audio.mfcc", "in": {"blocks": "frames.blocks"}},
        "map": {"type": "speech.map_network", "in": {"features": "mfcc.features",
                                                     "network": "net.network"},
                "params": {"context": int(context)}},
        "probe": {"type": "bench.probe", "in": {"params": "map.params"}}}}
    graph = build_graph(load_graph_doc(doc), env)
    sched = StreamScheduler(env, use_cache=False, max_in_flight=4)
    result = sched.run(graph)
    t0 = sched._t0  # the scheduler's wall-clock origin: frame 0's instant on the playback clock
    delays = np.array([(wall - t0) * 1000.0 - t / 1000.0 for t, wall in arrivals])
    drops = result.stats.get("frames", {}).get("drops", 0)
    return delays, drops, len(arrivals)


# ------------------------------------------------------------------------------------------
# figures
# ------------------------------------------------------------------------------------------
def run(quick=False):
    from facegraph.nodes.speech.nodes_network import DEFAULT_CONTEXT, DEFAULT_HIDDEN
    aam, tracks, feats, train, held, corpus = load_sample()
    clips = train[:90] if quick else train
    t0 = time.perf_counter()
    net = train_net(feats, tracks, clips, aam, hidden=DEFAULT_HIDDEN, context=DEFAULT_CONTEXT)
    train_s = time.perf_counter() - t0
    r = evaluate(net, feats, tracks, held)
    mouth = mouth_corr(net, feats, tracks, held, aam)
    gain = net.gain_
    net.gain_ = np.ones_like(gain)
    raw = evaluate(net, feats, tracks, held)
    net.gain_ = gain
    linear = train_linear(feats, tracks, clips, aam)
    lin = evaluate(linear, feats, tracks, held)
    lin_mouth = mouth_corr(linear, feats, tracks, held, aam)
    where = f"{len(held)} held-out GRID s1 clips, trained on {len(clips)}"
    out = {
        "net_corr": {"value": r["corr"], "unit": "r", "aim": ">= 0.7 and > linear",
                     "note": f"{where}; linear {lin['corr']:.3f}"},
        "net_articulation": {"value": r["articulation"], "unit": "ratio", "aim": "0.8..1.2",
                             "note": f"{where}; linear {lin['articulation']:.3f}"},
        "net_articulation_raw": {"value": raw["articulation"], "unit": "ratio",
                                 "note": "without the articulation gain"},
        "net_linear_corr": {"value": lin["corr"], "unit": "r", "note": where},
        "net_linear_articulation": {"value": lin["articulation"], "unit": "ratio",
                                    "note": where},
        "net_mouth_corr": {"value": mouth[0], "unit": "r",
                           "note": f"{where}; opening std ratio {mouth[1]:.2f}"},
        "net_linear_mouth_corr": {"value": lin_mouth[0], "unit": "r",
                                  "note": f"{where}; opening std ratio {lin_mouth[1]:.2f}"},
        "net_train_s": {"value": train_s, "unit": "s",
                        "note": f"H={DEFAULT_HIDDEN}, C={DEFAULT_CONTEXT}, {net.n_iter_} "
                                f"L-BFGS iterations, {len(clips)} clips"},
    }
    with tempfile.TemporaryDirectory() as tmp:
        net.save(Path(tmp) / "net")
        clip = next(c for c in corpus.clips if c.name == held[0])
        delays, drops, n = stream_latency(Path(tmp) / "net", clip.video, DEFAULT_CONTEXT)
    out["net_stream_latency_ms"] = {
        "value": float(np.mean(delays)), "unit": "ms",
        "aim": f"<= {DEFAULT_CONTEXT * 40 + 50}",
        "note": f"p95 {np.percentile(delays, 95):.0f} ms, max {delays.max():.0f} ms, {n} "
                f"frames, {drops} dropped, context {DEFAULT_CONTEXT} frames"}
    return out


# ------------------------------------------------------------------------------------------
# the study: held-out quality against training data, hidden units, context
# ------------------------------------------------------------------------------------------
DATA_CLIPS = (10, 20, 40, 80, 160, 270)
HIDDEN = (5, 10, 20, 50)
ALPHAS = (10.0, 30.0, 100.0, 300.0)
CONTEXTS = tuple(range(8))


def study(quick=False, sample=None):
    """Train networks over the three axes of the paper's study and measure each on the
    held-out clips. Returns a list of row dicts (one per configuration, averaged over seeds)."""
    from facegraph.nodes.speech.nodes_network import DEFAULT_ALPHA, DEFAULT_CONTEXT, DEFAULT_HIDDEN
    from facegraph.runtime import InputError
    from facegraph.runtime.cache import memo
    aam, tracks, feats, train, held, _ = sample or load_sample()
    seeds = (0,) if quick else (0, 1)
    rows = []

    code = _study_code()

    def net_row(axis, n_clips, hidden, context, alpha=None):
        alpha = DEFAULT_ALPHA if alpha is None else alpha
        key = {"what": "bench_speech.study_row", "code": code, "n_clips": n_clips,
               "hidden": hidden, "context": context, "alpha": alpha, "seeds": list(seeds)}
        return dict(memo(key, lambda: _net_row(axis, n_clips, hidden, context, alpha)),
                    axis=axis)

    def _net_row(axis, n_clips, hidden, context, alpha):
        clips = train[:n_clips]
        got = []
        for seed in seeds:
            try:
                net = train_net(feats, tracks, clips, aam, hidden=hidden, context=context,
                                alpha=alpha, random_state=seed)
            except InputError as exc:
                msg = str(exc)
                need = msg.split("about ")[1].split(" clips")[0] if "about " in msg else "?"
                return {"axis": axis, "model": "network", "clips": len(clips), "hidden": hidden,
                        "context": context, "alpha": alpha, "corr": None, "corr_sd": None,
                        "articulation": None, "articulation_raw": None, "train_s": None,
                        "mouth_r": None, "note": f"too little data (needs about {need} clips)"}
            r = evaluate(net, feats, tracks, held)
            m = mouth_corr(net, feats, tracks, held, aam)[0]
            gain = net.gain_
            net.gain_ = np.ones_like(gain)
            raw = evaluate(net, feats, tracks, held)
            got.append((r["corr"], r["articulation"], raw["articulation"], net.train_s_, m))
        g = np.array(got)
        row = {"axis": axis, "model": "network", "clips": len(clips), "hidden": hidden,
               "context": context, "alpha": alpha, "corr": g[:, 0].mean(), "corr_sd": g[:, 0].std(),
               "articulation": g[:, 1].mean(), "articulation_raw": g[:, 2].mean(),
               "train_s": g[:, 3].mean(), "mouth_r": g[:, 4].mean(), "note": ""}
        print(f"  {axis:8s} clips={len(clips):3d} H={hidden:2d} C={context} alpha={alpha:g} "
              f"r={row['corr']:.3f}+-{row['corr_sd']:.3f} art={row['articulation']:.2f} "
              f"(raw {row['articulation_raw']:.2f}) {row['train_s']:.1f}s", flush=True)
        return row

    data_clips = [n for n in DATA_CLIPS if n < len(train)] + [len(train)]
    if quick:
        data_clips = data_clips[::2] + ([len(train)] if data_clips[-1::2] != [len(train)] else [])
    for n in data_clips:
        rows.append(net_row("data", n, DEFAULT_HIDDEN, DEFAULT_CONTEXT))
        linear = train_linear(feats, tracks, train[:n], aam)
        lin = evaluate(linear, feats, tracks, held)
        rows.append({"axis": "data", "model": "linear", "clips": n, "hidden": None,
                     "context": linear.context_[0], "alpha": None, "corr": lin["corr"], "corr_sd": 0.0,
                     "articulation": lin["articulation"], "articulation_raw": lin["articulation"],
                     "train_s": None, "mouth_r": mouth_corr(linear, feats, tracks, held, aam)[0],
                     "note": f"CCA ({linear.n_components} factors) + least squares"})
        print(f"  data     clips={n:3d} linear r={lin['corr']:.3f} C={linear.context_[0]} "
              f"art={lin['articulation']:.2f}", flush=True)
    for h in HIDDEN:
        rows.append(net_row("hidden", len(train), h, DEFAULT_CONTEXT))
    for c in (CONTEXTS[::2] if quick else CONTEXTS):
        rows.append(net_row("context", len(train), DEFAULT_HIDDEN, c))
    for a in (ALPHAS[::2] if quick else ALPHAS):
        rows.append(net_row("alpha", len(train), DEFAULT_HIDDEN, DEFAULT_CONTEXT, a))
    rows.extend(sklearn_rows(feats, tracks, train, held, aam, DEFAULT_HIDDEN, DEFAULT_CONTEXT))
    return rows


def sklearn_rows(feats, tracks, train, held, aam, hidden, context):
    """scikit-learn's MLPRegressor on the same standardised inputs and outputs: L-BFGS with the
    same penalty (no early stopping: it has none for L-BFGS), and Adam with its own early
    stopping (on a random 15% of *frames*)."""
    from sklearn.neural_network import MLPRegressor

    from facegraph.nodes.speech.common import Standardizer, stack_context, visual_params
    from facegraph.nodes.speech.network import VoiceNetwork
    xs = Standardizer().fit(np.concatenate([feats[c] for c in train]))
    ys = Standardizer().fit(np.concatenate([visual_params(tracks[c]["params"]) for c in train]))

    def design(c):
        return stack_context(xs.transform(feats[c]), context, context)

    X = np.concatenate([design(c) for c in train])
    Y = ys.transform(np.concatenate([visual_params(tracks[c]["params"]) for c in train]))
    alpha = VoiceNetwork().alpha
    rows = []
    for solver, extra in (("lbfgs", {"max_iter": 400}),
                          ("adam", {"max_iter": 200, "early_stopping": True,
                                    "validation_fraction": 0.15, "n_iter_no_change": 10})):
        t0 = time.perf_counter()
        m = MLPRegressor(hidden_layer_sizes=(hidden,), activation="tanh", solver=solver,
                         alpha=alpha,
                         random_state=0, **extra).fit(X, Y)
        secs = time.perf_counter() - t0

        class Wrapped:
            def predict(self, f):
                return ys.inverse_transform(m.predict(stack_context(xs.transform(f), context,
                                                                    context)))

        r = evaluate(Wrapped(), feats, tracks, held)
        row = {"axis": "sklearn", "model": f"MLPRegressor {solver}", "clips": len(train),
               "hidden": hidden, "context": context, "alpha": alpha, "corr": r["corr"], "corr_sd": 0.0,
               "articulation": r["articulation"], "articulation_raw": r["articulation"],
               "train_s": secs, "mouth_r": mouth_corr(Wrapped(), feats, tracks, held, aam)[0],
               "note": f"{m.n_iter_} iterations, no articulation gain"}
        print(f"  sklearn  {solver}: r={r['corr']:.3f} art={r['articulation']:.2f} "
              f"{secs:.1f}s", flush=True)
        rows.append(row)
    return rows


def _study_code():
    """What the study's cached rows depend on: the network code and the sample model's recipe
    (a rerun only trains what is new; see :func:`facegraph.runtime.cache.memo`)."""
    import hashlib

    from facegraph.nodes.aam.corpus import SAMPLE_VERSION, SAMPLE_TRAIN_CLIPS
    from facegraph.nodes.speech import network
    return hashlib.sha1(Path(network.__file__).read_bytes()
                        + f"{SAMPLE_VERSION}/{SAMPLE_TRAIN_CLIPS}".encode()).hexdigest()[:12]


def _fmt(v, spec=".3f"):
    return "" if v is None else format(v, spec)


def write_study(rows, held, n_train):
    """CSV, markdown table (docs/speech_network.md) and plot of the study."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facegraph.nodes.speech.nodes_network import DEFAULT_HIDDEN
    RESULTS.mkdir(parents=True, exist_ok=True)
    cols = ["axis", "model", "clips", "hidden", "context", "alpha", "corr", "corr_sd", "articulation",
            "articulation_raw", "mouth_r", "train_s", "note"]
    tmp = RESULTS / ".speech_study.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in cols})
    os.replace(tmp, RESULTS / "speech_study.csv")

    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6), dpi=110)
    d = [r for r in rows if r["axis"] == "data"]
    for model, color in (("network", "C3"), ("linear", "C0")):
        for key, style, what in (("corr", "o-", "p1-p3"), ("mouth_r", "s--", "mouth")):
            pts = [(r["clips"], r[key]) for r in d if r["model"] == model and r[key] is not None]
            if pts:
                axes[0].plot(*zip(*pts), style, color=color, label=f"{model}, {what}")
    axes[0].set_xscale("log")
    axes[0].set_xlabel("training clips (75 frames each)")
    axes[0].set_title("training data")
    axes[0].legend(fontsize=8)
    series = [(axes[1], "hidden", "hidden", "hidden units", "C3", "")]
    series.append((axes[2], "context", "context", "context frames each side", "C3",
                   f" (H={DEFAULT_HIDDEN})"))
    series.append((axes[3], "alpha", "alpha", "L2 penalty alpha", "C3", ""))
    for ax, axis, key, label, color, tag in series:
        pts = [(r[key], r["corr"], r["corr_sd"], r["mouth_r"]) for r in rows
               if r["axis"] == axis and r["corr"] is not None]
        if pts:
            x, y, e, m = zip(*pts)
            ax.errorbar(x, y, yerr=e, fmt="o-", color=color, capsize=3, label="p1-p3" + tag)
            ax.plot(x, m, "s--", color=color, label="mouth opening" + tag)
            ax.legend(fontsize=7)
        ax.set_xlabel(label)
        ax.set_title(label + ("" if axis in ("hidden", "alpha") else tag), fontsize=10)
    from matplotlib.ticker import NullFormatter
    axes[1].set_xscale("log")
    axes[1].set_xticks(HIDDEN)
    axes[1].set_xticklabels([str(h) for h in HIDDEN])
    axes[1].xaxis.set_minor_formatter(NullFormatter())
    axes[3].set_xscale("log")
    for ax in axes:
        ax.set_ylabel("held-out r")
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"Voice network on GRID s1: {len(held)} held-out clips", fontsize=10)
    fig.tight_layout()
    FIGURES_DIR.mkdir(parents=True, exist_ok=True)
    tmp = FIGURES_DIR / ".speech_study.tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, FIGURES_DIR / "speech_study.png")

    lines = ["| axis | model | clips | hidden | context | alpha | r (p1-p3) | sd over seeds | "
             "mouth r | articulation | articulation (no gain) | train s | note |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append("| " + " | ".join([
            r["axis"], r["model"], str(r["clips"]), "" if r["hidden"] is None else str(r["hidden"]),
            str(r["context"]), _fmt(r["alpha"], "g"), _fmt(r["corr"]), _fmt(r["corr_sd"]),
            _fmt(r["mouth_r"]),
            _fmt(r["articulation"], ".2f"), _fmt(r["articulation_raw"], ".2f"),
            _fmt(r["train_s"], ".1f"), r["note"]]) + " |")
    return "\n".join(lines)


def figure7(sample=None, clip=None, index=0):
    """Figure 7 style: tracked against synthesised trajectory (network and linear map) of the
    first shape parameter over a held-out utterance."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from facegraph.nodes.speech.nodes_network import DEFAULT_CONTEXT, DEFAULT_HIDDEN
    aam, tracks, feats, train, held, _ = sample or load_sample()
    net = train_net(feats, tracks, train, aam, hidden=DEFAULT_HIDDEN, context=DEFAULT_CONTEXT)
    lin = train_linear(feats, tracks, train, aam)
    from facegraph.nodes.speech.common import full_params

    def opening(lm):
        return np.linalg.norm(lm[:, LOWER_LIP] - lm[:, UPPER_LIP], axis=1)

    clips = [clip] if clip else held[:3]
    fig, axes = plt.subplots(len(clips), 2, figsize=(11, 2.4 * len(clips)), dpi=110,
                             squeeze=False)
    for row, c in zip(axes, clips):
        pn, pl = net.predict(feats[c]), lin.predict_clip(feats[c])
        real = tracks[c]["params"][:, 4 + index]
        t = np.arange(len(real)) / FPS
        series = [
            (row[0], real, pn[:, index], pl[:, index], f"shape parameter {index + 1}"),
            (row[1], opening(np.asarray(tracks[c]["landmarks"])),
             opening(aam.landmarks(full_params(pn, aam.default_similarity))),
             opening(aam.landmarks(full_params(pl, aam.default_similarity))),
             "mouth opening (px)")]
        for ax, y, yn, yl, what in series:
            ax.plot(t, y, "k-", lw=1.6, label="tracked (real)")
            ax.plot(t, yn, "r-", lw=1.3, label="network")
            ax.plot(t, yl, "b--", lw=1.1, label="linear map")
            rn, rl = np.corrcoef(y, yn)[0, 1], np.corrcoef(y, yl)[0, 1]
            ax.set_title(f"{c}: {what}; r network {rn:.2f}, linear {rl:.2f}", fontsize=9)
            ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    axes[-1, 1].set_xlabel("time (s)")
    fig.tight_layout()
    FIGURES_DIR.mkdir(parents=True, exist_ok=True)
    tmp = FIGURES_DIR / ".speech_fig7.tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, FIGURES_DIR / "speech_fig7.png")
    return FIGURES_DIR / "speech_fig7.png"


def study_main(quick=False):
    sample = load_sample()
    train, held = sample[3], sample[4]
    print(f"study: {len(train)} training clips, {len(held)} held-out", flush=True)
    t0 = time.perf_counter()
    rows = study(quick=quick, sample=sample)
    table = write_study(rows, held, len(train))
    figure7(sample)
    print(table)
    tmp = RESULTS / "speech_study.md"
    tmp.write_text(table + "\n")
    print(f"study took {time.perf_counter() - t0:.0f} s; wrote {RESULTS}/speech_study.csv, "
          f"speech_study.md (plots in {FIGURES_DIR}: speech_study.png, speech_fig7.png)", flush=True)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", action="store_true", help="run the study (table, CSV, plots)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.study:
        study_main(quick=args.quick)
    else:
        print(json.dumps(run(quick=args.quick), indent=2))

"""Audio features, CCA and the linear voice-to-face map on GRID s1 (issue 6).

Figures
-------
audio_features_rtf        seconds of audio per second of compute, MFCC + LPC + LSF + formants
                          together (mono 16 kHz resampling, framing and features; decoding not
                          included), over GRID s1 clips; wall clock (``_cpu``: per CPU-second)
cca_first_corr_<kind>     first canonical correlation between the feature set and the AAM
                          parameters (shape + appearance) of GRID s1, 1000 frames drawn at random
                          from all tracked clips, mean of 100 draws
cca_speedup_vs_sklearn    time of sklearn's NIPALS CCA over this closed-form CCA, first pair,
                          1000 frames of MFCC vs AAM parameters
linear_corr               held-out clips (the 30 of split_clips): mean Pearson correlation between
                          the linear map's predicted and the tracked trajectories of the first 3
                          shape parameters (map trained on the 270 training clips)
linear_articulation       predicted / real standard deviation of those trajectories (mean)
linear_rmse_vs_mean       RMSE of the map over RMSE of predicting the training mean (same columns)
linear_corr_<kind>        linear_corr with LSF, LPC or formant features instead of MFCC

Side outputs (not committed, ``out/``): ``cca_figure5.csv``/``.png`` (the full Figure 5, 25 to
3000 frames, 100 draws) and ``figure6_linear_<clip>_p<i>.png`` (Figure 6 style trajectories of
the first 3 shape parameters on the first held-out clip).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

FIGURES = ["audio_features_rtf", "audio_features_rtf_cpu", "cca_first_corr_mfcc",
           "cca_first_corr_lsf", "cca_first_corr_lpc", "cca_first_corr_formants",
           "cca_speedup_vs_sklearn", "linear_corr", "linear_articulation", "linear_rmse_vs_mean",
           "linear_corr_lsf", "linear_corr_lpc", "linear_corr_formants"]

OUT = Path(__file__).resolve().parent.parent / "out"


def _grid_corpus():
    from facegraph.nodes.io.corpus import read_grid_corpus
    from facegraph.runtime.paths import data_root
    return read_grid_corpus(data_root() / "grid_s1")


def bench_rtf(corpus, n_clips):
    from facegraph.nodes.audio.features import frame_audio, frame_features_many, to_mono
    from facegraph.nodes.io.media import read_audio
    waves = [read_audio(c.video) for c in corpus.clips[:n_clips]]
    kinds = ("mfcc", "lpc", "lsf", "formants")
    frame_features_many(frame_audio(to_mono(waves[0]), 16000), kinds)  # warm caches / numba
    seconds, t0, c0 = 0.0, time.perf_counter(), time.process_time()
    for w in waves:
        y = to_mono(w, 16000)
        frame_features_many(frame_audio(y, 16000), kinds)
        seconds += w.duration_s
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return seconds / wall, seconds, seconds / cpu


def run(quick=False):
    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.audio.cca import CCA, correlation_vs_frames, write_figure5
    from facegraph.nodes.audio.nodes_cca import pooled_frames
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.speech.common import corpus_features, evaluate_clips
    from facegraph.nodes.speech.linear import plot_trajectories, train_linear_map
    from facegraph.runtime.paths import cache_root

    out = {}
    corpus = _grid_corpus()
    import os
    rtf, secs, rtf_cpu = bench_rtf(corpus, 10 if quick else 40)
    load = os.getloadavg()[0]
    out["audio_features_rtf"] = {
        "value": round(rtf, 1), "unit": "x realtime", "aim": ">= 200",
        "note": f"wall clock; MFCC+LPC+LSF+formants incl. resampling to 16 kHz, {secs:.0f} s "
                f"of GRID s1 audio, one process; load average {load:.1f} on "
                f"{os.cpu_count()} cores while measured"}
    out["audio_features_rtf_cpu"] = {
        "value": round(rtf_cpu, 1), "unit": "x realtime",
        "note": "the same, per CPU-second of this process (less sensitive to a shared machine)"}

    aam, tracks = sample_model()
    cache = cache_root()
    names = sorted(set(tracks) & set(corpus.names()))
    kinds = ["mfcc", "lsf", "lpc", "formants"]
    feats, Y = pooled_frames(corpus, tracks, kinds, clips=names, cache_dir=cache)
    draws = 20 if quick else 100
    res = correlation_vs_frames(feats, Y, sizes=(1000,), n_draws=draws, seed=0)
    for k in kinds:
        v = res["kinds"][k]
        out[f"cca_first_corr_{k}"] = {
            "value": round(float(v["mean"][0]), 4), "unit": "corr",
            "note": f"1000 frames x {draws} draws (sd {float(v['sd'][0]):.3f}), "
                    f"D={feats[k].shape[1]} vs {Y.shape[1]} AAM params, {len(Y)} converged "
                    f"frames of {len(names)} clips"}
    # Figure 5 in full (CSV + PNG) when not quick
    if not quick:
        full = correlation_vs_frames(feats, Y, n_draws=100, seed=0)
        write_figure5(full, OUT / "cca_figure5.csv", OUT / "cca_figure5.png",
                      title=f"GRID s1, {len(names)} clips, {len(Y)} frames")

    # CCA speed against scikit-learn
    from sklearn.cross_decomposition import CCA as SkCCA
    rng = np.random.default_rng(0)
    idx = rng.choice(len(Y), 1000, replace=False)
    X1, Y1 = feats["mfcc"][idx], Y[idx]
    t0 = time.perf_counter()
    for _ in range(20):
        CCA(1).fit(X1, Y1)
    ours = (time.perf_counter() - t0) / 20
    t0 = time.perf_counter()
    SkCCA(n_components=1, max_iter=500).fit(X1, Y1)
    theirs = time.perf_counter() - t0
    out["cca_speedup_vs_sklearn"] = {
        "value": round(theirs / ours, 1), "unit": "x",
        "note": f"ours {ours * 1e3:.2f} ms, sklearn {theirs * 1e3:.1f} ms"}

    # the linear map: train on the training clips, measure on the 30 held-out ones
    train, held = split_clips(names)
    n_frames = {c: len(tracks[c]["params"]) for c in names}
    mf = corpus_features(corpus, "mfcc", clips=names, n_frames=n_frames, cache_dir=cache,
                         options={"n_mfcc": 13})
    model = train_linear_map(mf, tracks, train, feature="mfcc", feature_options={"n_mfcc": 13},
                             context=4, n_components=5, aam=aam)
    pred = {c: model.predict_clip(mf[c]) for c in held}
    train_mean = np.concatenate([np.asarray(tracks[c]["params"])[:, 4:] for c in train]).mean(0)
    ev = evaluate_clips(pred, tracks, held, columns=(0, 1, 2), baseline_mean=train_mean)
    out["linear_corr"] = {"value": round(ev["corr"], 4), "unit": "pearson",
                          "note": f"first 3 shape params, {len(held)} held-out clips, "
                                  f"MFCC +-4 frames, 5 canonical factors, trained on "
                                  f"{len(train)} clips"}
    out["linear_articulation"] = {"value": round(ev["articulation"], 3), "unit": "std ratio",
                                  "note": "predicted / tracked std, first 3 shape params "
                                          "(1 = full; under 1 = under-articulated)"}
    out["linear_rmse_vs_mean"] = {
        "value": round(ev["rmse"] / ev["baseline_rmse"], 3), "unit": "ratio",
        "note": f"RMSE {ev['rmse']:.3f} vs {ev['baseline_rmse']:.3f} predicting the training "
                f"mean (under 1 beats the mean)"}
    # the same map on the other feature sets (same clips, same settings)
    for kind in ("lsf", "lpc", "formants"):
        fk = corpus_features(corpus, kind, clips=names, n_frames=n_frames, cache_dir=cache)
        mk = train_linear_map(fk, tracks, train, feature=kind, context=4, n_components=5,
                              aam=aam)
        evk = evaluate_clips({c: mk.predict_clip(fk[c]) for c in held}, tracks, held,
                             columns=(0, 1, 2), baseline_mean=train_mean)
        out[f"linear_corr_{kind}"] = {
            "value": round(evk["corr"], 4), "unit": "pearson",
            "note": f"as linear_corr with {kind} features (articulation "
                    f"{evk['articulation']:.2f})"}
    # Figure 6: real against synthesised trajectory of shape parameter 1 on a held-out clip
    clip = held[0]
    real = np.asarray(tracks[clip]["params"])[:, 4:]
    for i in range(3):
        plot_trajectories(real, pred[clip], OUT / f"figure6_linear_{clip}_p{i + 1}.png", index=i,
                          label=f"shape parameter p{i + 1}",
                          title=f"{clip} (held out): tracked vs linear map")
    return out


if __name__ == "__main__":
    import json
    import sys
    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))

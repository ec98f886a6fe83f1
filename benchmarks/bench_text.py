"""Text-driven animation: alignment accuracy, unit-selection quality and speed, graph wall time.

Quality is measured on GRID s1's held-out clips (``split_clips``): each is synthesised from its
own aligned phones (pocketsphinx timings of its transcript) with a unit index built from the
training clips only, and compared with its AAM track. Writes the Figure 8 plot, Table 1 and the
viseme clusters to ``out/text/``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FIGURES = ["align_word_boundary_ms", "unitsel_corr", "unitsel_dtw", "unitsel_rtf",
           "text_to_video_s"]
ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "text"


def _alignment(root, names):
    """``(corpus alignment, seconds or None when it came from the cache)``, kept in the
    runtime cache (``memo``, keyed by data root and clip list)."""
    from facegraph.nodes.text.align import align_corpus
    from facegraph.runtime.cache import memo
    took = {}

    def compute():
        t0 = time.perf_counter()
        out = align_corpus(root, names)
        took["s"] = time.perf_counter() - t0
        return out

    out = memo({"what": "bench_text.alignment", "v": 2, "data": str(root), "clips": names},
               compute)
    return out, took.get("s")


def evaluate(aam, tracks, alignment, heldout, *, k=12, context=1, smoothing=0.1, n_params=3):
    """Index every clip but ``heldout`` (the global split_clips held-out list); per held-out clip: Pearson r of the first ``n_params`` shape parameters, DTW cost per
    frame (sd-normalised), and the synthesis time. Returns dict of lists and the index."""
    import librosa
    from scipy.spatial.distance import cdist

    from facegraph.nodes.text.unitsel import build_units
    held = set(heldout)
    units = build_units(aam, tracks, alignment, [c for c in sorted(tracks) if c not in held])
    res = {"clip": [], "r": [], "dtw": [], "secs": [], "speech_s": [], "synth": [], "real": []}
    sd = np.asarray(aam.shape_sd[:n_params])
    for c in heldout:
        if c not in alignment["clips"] or c not in tracks:
            continue
        ph = alignment["clips"][c]
        real = np.asarray(tracks[c]["params"])[:, 4:4 + n_params]
        t0 = time.perf_counter()
        synth, _ = units.synthesize(ph, k=k, context=context, smoothing=smoothing)
        res["secs"].append(time.perf_counter() - t0)
        res["speech_s"].append(len(synth) / units.fps)
        synth = synth[:, 4:4 + n_params]
        T = min(len(real), len(synth))
        real, synth = real[:T], synth[:T]
        rs = [np.corrcoef(real[:, i], synth[:, i])[0, 1] for i in range(n_params)]
        D, wp = librosa.sequence.dtw(C=cdist(real / sd, synth / sd))
        res["clip"].append(c)
        res["r"].append(rs)
        res["dtw"].append(float(D[-1, -1] / len(wp)))
        res["synth"].append(synth)
        res["real"].append(real)
    return res, units


def _graph_time(text):
    """Wall time of ``facegraph run graphs/text_to_face.json`` (second of two runs)."""
    cmd = [sys.executable, "-m", "facegraph", "run", str(ROOT / "graphs" / "text_to_face.json"),
           "--set", f"text={text}", "--set", f"out={OUT / 'bench_text_to_face.mp4'}"]
    warm = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if warm.returncode != 0:
        raise RuntimeError(f"text_to_face failed:\n{warm.stderr[-2000:]}")
    t0 = time.perf_counter()
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    secs = time.perf_counter() - t0
    if run.returncode != 0:
        raise RuntimeError(f"text_to_face failed:\n{run.stderr[-2000:]}")
    return secs


def run(quick=False):
    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.text.align import grid_clips, word_boundary_errors
    from facegraph.nodes.text.plot import plot_trajectories
    from facegraph.runtime.paths import data_root
    root = data_root() / "grid_s1"
    names = grid_clips(root)
    aam, tracks = sample_model()
    alignment, align_secs = _alignment(root, names)
    figs = {}
    clips = sorted(alignment["clips"])[::10] if quick else sorted(alignment["clips"])
    errs = np.concatenate([word_boundary_errors(alignment["clips"][c],
                                                alignment["grid_words"][c]) for c in clips])
    note = f"{len(clips)} GRID s1 clips, word starts and ends vs GRID .align"
    if align_secs is not None:
        note += f"; aligning 300 clips took {align_secs:.0f} s"
    figs["align_word_boundary_ms"] = {"value": float(np.median(errs) * 1000), "unit": "ms",
                                      "note": note, "aim": "<= 20"}
    _, held = split_clips(names)
    res, units = evaluate(aam, tracks, alignment, held[:10] if quick else held)
    r = np.asarray(res["r"])
    figs["unitsel_corr"] = {"value": float(np.nanmean(r)), "unit": "r",
                            "note": f"{len(r)} held-out clips, first 3 shape params "
                                    f"(per param {np.round(np.nanmean(r, 0), 2).tolist()}), "
                                    "k=12 context=1 smoothing=0.1 (defaults)",
                            "aim": ">= 0.75"}
    figs["unitsel_dtw"] = {"value": float(np.mean(res["dtw"])), "unit": "sd/frame",
                           "note": "DTW cost per path step, first 3 shape params / shape_sd"}
    figs["unitsel_rtf"] = {"value": float(np.sum(res["speech_s"]) / np.sum(res["secs"])),
                           "unit": "x real time",
                           "note": f"{np.sum(res['speech_s']):.0f} s of trajectories",
                           "aim": ">= 20"}
    # Figure 8, Table 1, visemes
    OUT.mkdir(parents=True, exist_ok=True)
    best = int(np.argsort(np.nanmean(r, 1))[len(r) // 2])   # the median clip, not the best
    c = res["clip"][best]
    plot_trajectories(OUT / "fig8_real_vs_synth.png", res["real"][best], res["synth"][best],
                      names=["p1", "p2", "p3"], phones=alignment["clips"][c],
                      title=f"held-out {c}: tracked vs unit selection (median clip)")
    report = units.similarity_report()
    (OUT / "similarity.json").write_text(json.dumps(report, indent=1))
    if not quick:
        figs["text_to_video_s"] = {"value": _graph_time("place green with q nine soon"),
                                   "unit": "s", "note": "graphs/text_to_face.json, warm cache, "
                                                        "one GRID-length sentence"}
    return figs


if __name__ == "__main__":
    for k, v in run(quick="--quick" in sys.argv).items():
        print(k, v)

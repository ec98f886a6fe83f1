"""AAM core figures: rendering, warping, tracking speed and accuracy, building and bootstrapping.

The measured model is the default recipe of ``sample_model``: the sparse labels of the first 40
GRID s1 training clips (``split_clips``); ``aam_build_s`` builds from 100 clips' labels as the
issue asks, and the table has a row for that model too. Tracking is measured on the held-out
clips (30, ``--quick``: 6), on one core (BLAS and OpenCV limited to one thread). Tracking starts from the label of frame 0 and the error is the
mean point-to-point distance over the inter-ocular distance (outer eye corners 36, 45) at the
other labelled frames (15, 30, 45, 60). Speeds are CPU time of this process
(``time.process_time``, one thread), so other jobs on a shared machine do not inflate them. A table of variants (shape modes, appearance modes,
fitting scales, iterations) follows the headline figures.

    python benchmarks/run.py aam [--quick]
"""

from __future__ import annotations

import sys
import time
import tracemalloc

import numpy as np

FIGURES = [
    "aam_render_fps", "aam_warp_ms", "aam_sample_ms", "aam_fit_fps", "aam_track_error_iod",
    "aam_track_fail_fraction", "aam_track_error_iod_detect", "aam_build_s", "aam_build_peak_mb",
    "aam_bootstrap_s", "aam_bootstrap_peak_mb", "aam_bootstrap_error_iod",
]


def _one_thread():
    import cv2
    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits
        return threadpool_limits(1)
    except ImportError:  # pragma: no cover
        return None


def _iod_error(found, truth):
    iod = np.linalg.norm(truth[..., 36, :] - truth[..., 45, :], axis=-1)
    return np.linalg.norm(found - truth, axis=-1).mean(-1) / iod


def _evaluate(aam, clips, fitter=None, detect=False):
    """Track the clips; return (errors at labelled frames, frames per second)."""
    from facegraph.nodes.aam import track
    errs, n, dt = [], 0, 0.0
    for frames, labels in clips:
        init = None if detect else labels.get(0)
        t0 = time.process_time()
        tr = track(aam, frames, init=init, fitter=fitter)
        dt += time.process_time() - t0
        n += len(frames)
        errs += [_iod_error(tr["landmarks"][k], L) for k, L in labels.items()
                 if detect or k > 0]
    return np.array(errs), n / dt


def _best_time(fn, repeat=5, number=1):
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(number):
            fn()
        best = min(best, (time.process_time() - t0) / number)
    return best


def run(quick=False):
    from facegraph.nodes.aam import AAM, Fitter, bootstrap, build_aam, track_corpus
    from facegraph.nodes.aam.corpus import labelled_frames
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.io.corpus import read_clip_landmarks, read_grid_corpus
    from facegraph.nodes.io.media import read_video
    from facegraph.runtime.paths import data_root

    limits = _one_thread()
    corpus = read_grid_corpus(data_root() / "grid_s1")
    by = {c.name: c for c in corpus.clips}
    train, held = split_clips(corpus.names())
    from facegraph.nodes.aam.corpus import SAMPLE_TRAIN_CLIPS
    n_build, n_held = (40, 6) if quick else (100, 30)
    held = held[:n_held]
    L100, F100, _ = labelled_frames(corpus, train[:n_build])
    clips = [(read_video(by[c].video)[0], read_clip_landmarks(by[c])) for c in held]
    out = {}

    tracemalloc.start()
    t0 = time.process_time()
    aam100 = build_aam(L100, F100)
    build_s = time.process_time() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    out["aam_build_s"] = {"value": build_s, "unit": "CPU s", "note": f"{len(L100)} labelled "
                          f"frames of {n_build} clips, {aam100!r} (frames decoded beforehand)"}
    out["aam_build_peak_mb"] = {"value": peak, "unit": "MiB",
                                "note": "peak traced allocations while building (tracemalloc)"}
    n_train = SAMPLE_TRAIN_CLIPS
    train = train[:n_train]
    L, F, _ = labelled_frames(corpus, train)
    aam = build_aam(L, F)

    # render and warp
    frames0, labels0 = clips[0]
    params = aam.params_from_landmarks(np.stack(list(labels0.values())),
                                       frames0[list(labels0)])
    batch = np.repeat(params, 40, axis=0)[:200]
    t = _best_time(lambda: aam.render(batch), repeat=3)
    out["aam_render_fps"] = {"value": len(batch) / t, "unit": "frames/s", "aim": ">= 1000",
                             "note": f"360x288 colour, {aam.n_app} appearance modes, "
                                     f"{aam.reference.n_pixels} face pixels, batches of 200"}
    shape = labels0[0]
    t = _best_time(lambda: aam.reference.warp(frames0[0], shape), repeat=5, number=200)
    out["aam_warp_ms"] = {"value": t * 1e3, "unit": "ms", "aim": "<= 0.5",
                          "note": f"360x288 RGB frame to the {aam.ref_size} reference frame"}
    t = _best_time(lambda: aam.reference.sample(frames0[0], shape), repeat=5, number=200)
    out["aam_sample_ms"] = {"value": t * 1e3, "unit": "ms",
                            "note": "the same, only the masked pixels (what fitting uses)"}

    # tracking
    errs, fps = _evaluate(aam, clips)
    out["aam_fit_fps"] = {"value": fps, "unit": "frames/s", "aim": ">= 300",
                          "note": f"warm-started tracking of {n_held} held-out clips, with "
                                  "the colour appearance solve"}
    out["aam_track_error_iod"] = {"value": float(errs.mean()), "unit": "IOD", "aim": "<= 0.011",
                                  "note": f"{len(errs)} labelled frames of {n_held} held-out "
                                          f"clips (median {np.median(errs):.4f})"}
    out["aam_track_fail_fraction"] = {"value": float((errs > 0.05).mean()), "unit": "",
                                      "aim": "0", "note": "fraction of those frames > 0.05 IOD"}
    derrs, _ = _evaluate(aam, clips, detect=True)
    out["aam_track_error_iod_detect"] = {
        "value": float(derrs.mean()), "unit": "IOD",
        "note": f"started from a Haar detection instead (all labelled frames; "
                f"> 0.05: {(derrs > 0.05).mean():.3f})"}

    # bootstrapping: track the training clips' frames, rebuild from the converged ones
    all_train = split_clips(corpus.names())[0]
    boot_clips, boot_from = (train[:5], aam) if quick else (all_train[:n_build], aam100)
    tracemalloc.start()
    t0 = time.process_time()
    tracks = track_corpus(boot_from, corpus, boot_clips)
    boot = bootstrap(boot_from, corpus, tracks, boot_clips)
    boot_s = time.process_time() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    n_frames = sum(len(t["converged"]) for t in tracks.values())
    berrs, _ = _evaluate(boot, clips)
    out["aam_bootstrap_s"] = {"value": boot_s, "unit": "CPU s",
                              "note": f"track {n_frames} frames of {len(boot_clips)} clips "
                                      "(decoding included) and rebuild"}
    out["aam_bootstrap_peak_mb"] = {"value": peak, "unit": "MiB", "note": "tracemalloc peak"}
    out["aam_bootstrap_error_iod"] = {"value": float(berrs.mean()), "unit": "IOD",
                                      "note": f"held-out tracking error of the model bootstrapped"
                                              f" from {len(boot_clips)} clips"}

    # the variants table (error and speed against modes, scales and iterations)
    variants = [  # each row changes one thing from the defaults (DEFAULTS, Fitter())
        ("shape 20", {"max_shape": 20}, {}),
        ("shape 30", {"max_shape": 30, "shape_variance": 0.995}, {}),
        ("app_fit 5", {"max_app_fit": 5}, {}),
        ("app_fit 30", {"max_app_fit": 30}, {}),
        ("scales 0.25,0.5,1", {"scales": (0.25, 0.5, 1.0)}, {}),
        ("scales 0.5,0.75", {"scales": (0.5, 0.75)}, {}),
        ("scales 0.25,0.5", {"scales": (0.25, 0.5)}, {}),
        ("2 iters", None, {"warm_iters": 2}),
        ("6 iters", None, {"warm_iters": 6}),
        ("tol 0.05", None, {"tol": 0.05}),
        ("2 warm levels", None, {"warm_levels": 2, "warm_iters": (3, 3)}),
        ("no shape prior", None, {"prior": 0.0}),
        ("no appearance solve", None, {"appearance": False}),
    ]
    if quick:
        variants = [variants[2], variants[6], variants[7]]
    else:
        variants.append((f"{n_build} labelled clips", "aam100", {}))
    rows = [(f"default ({n_train} clips)", aam.n_shape, aam.levels[-1].app_modes.shape[0],
             [lv.scale for lv in aam.levels], float(errs.mean()), fps)]
    for name, build_opts, fit_opts in variants:
        model = (aam if build_opts is None else aam100 if build_opts == "aam100"
                 else build_aam(L, F, **build_opts))
        e, f = _evaluate(model, clips, fitter=Fitter(model, **fit_opts))
        rows.append((name, model.n_shape, model.levels[-1].app_modes.shape[0],
                     [lv.scale for lv in model.levels], float(e.mean()), f))
        key = "aam_variant_" + name.replace(" ", "_").replace(",", "_")
        out[key] = {"value": float(e.mean()), "unit": "IOD",
                    "note": f"{f:.0f} frames/s; n_shape {model.n_shape}, "
                            f"fit appearance modes {rows[-1][2]}, scales {rows[-1][3]}"}
    print(f"\n{'variant':<24} {'n_shape':>7} {'app_fit':>7} {'scales':<18} {'error':>7} "
          f"{'fps':>6}", file=sys.stderr)
    for name, ns, na, sc, e, f in rows:
        print(f"{name:<24} {ns:>7} {na:>7} {str(sc):<18} {e:7.4f} {f:6.0f}", file=sys.stderr)
    if limits is not None:
        limits.unregister() if hasattr(limits, "unregister") else None
    del AAM
    return out

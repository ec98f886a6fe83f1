"""Target faces for expression cloning, built from the other people in the sample data.

``grid_others/`` has one clip (75 frames, 5 labelled) for each of 10 speakers; ``talking_face/``
has the FGNET talking face (4800 frames, 200 labelled). The women and men of ``grid_others``
were told apart by looking at the frames (brbk7n, lbbc2a, lrwp9a, lwbsza are women; the other six
are men). The shipped targets:

``woman``  GRID ``brbk7n`` (a young woman)
``man``    GRID ``swiz3n`` (a man with a moustache)
``fgnet``  the FGNET talking face (a man, another camera and lighting)

Five labelled frames give a model of at most four shape modes, which cannot follow much of the
source's motion. :func:`build_target` therefore augments a GRID target (``augment=True``): the
five-frame model is extended by the source directions it lacks (``Retargeting.append_missing``),
that richer model tracks the whole clip (the AAM fitter, started from the labels), and the
model is rebuilt from the labels plus every converged tracked frame. The rebuilt modes are the
target's own deformations, as far as the fitter found them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.nodes.aam import build_aam, AAM, Fitter
from facegraph.nodes.io.corpus import read_clip_landmarks
from facegraph.nodes.io.media import iter_video_frames
from facegraph.runtime import InputError
from facegraph.runtime.cache import memo
from facegraph.runtime.paths import data_root as _data_root

from .mapping import Retargeting

__all__ = ["TARGETS", "labelled_frames", "build_target", "target_names", "model_from_clips"]

TARGETS = {
    "woman": {"video": "grid_others/video/brbk7n.mpg", "landmarks": "grid_others/landmarks/brbk7n",
              "doc": "GRID brbk7n, a woman (5 labelled frames of 75)"},
    "man": {"video": "grid_others/video/swiz3n.mpg", "landmarks": "grid_others/landmarks/swiz3n",
            "doc": "GRID swiz3n, a man (5 labelled frames of 75)"},
    "fgnet": {"video": "talking_face/franck.mp4", "landmarks": "talking_face/landmarks",
              "doc": "FGNET talking face, a man (200 labelled frames of 4800)"},
}
BUILD_VERSION = 2  # 2: kept by the runtime cache's memo


def target_names():
    return sorted(TARGETS)


def labelled_frames(video, landmarks_dir, *, all_frames=False):
    """The labelled frames of a video.

    Parameters
    ----------
    video : path
    landmarks_dir : path
        ``<frame>.pts`` files (frame numbers 0-based).
    all_frames : bool
        Also return every decoded frame (for tracking a short clip).

    Returns
    -------
    indices : np.ndarray [shape=(K,), dtype=int]
    landmarks : np.ndarray [shape=(K, 68, 2)]   0-based pixels
    frames : np.ndarray [shape=(K, H, W, 3), dtype=uint8]   RGB of the labelled frames
    everything : np.ndarray [shape=(T, H, W, 3)] or None   when ``all_frames``
    """
    labels = read_clip_landmarks(landmarks_dir, image_size=None)
    if len(labels) < 3:
        raise InputError(f"{landmarks_dir}: {len(labels)} labelled frames; a target model "
                         f"needs at least 3")
    wanted = set(labels)
    picked, every = {}, []
    last = max(wanted)
    for i, (_, frame) in enumerate(iter_video_frames(video)):
        if i in wanted:
            picked[i] = frame
        if all_frames:
            every.append(frame)
        elif i >= last:
            break
    missing = sorted(wanted - set(picked))
    if missing:
        raise InputError(f"{video}: labelled frames {missing[:5]} are beyond the video's end")
    idx = np.array(sorted(picked))
    return (idx, np.stack([labels[i] for i in idx]), np.stack([picked[i] for i in idx]),
            np.stack(every) if all_frames else None)


def model_from_clips(clips, **aam_options):
    """An AAM from the labelled frames of corpus clips (``Clip`` objects with ``video`` and
    ``landmarks_dir``): e.g. two GRID s1 models from disjoint clips, or a small source model."""
    parts = [labelled_frames(c.video, c.landmarks_dir)[1:3] for c in clips]
    return build_aam(np.concatenate([p[0] for p in parts]),
                     np.concatenate([p[1] for p in parts]), **aam_options)


def _track_clip(model, source, every, idx, lms, label, progress=None):
    """Track the unlabelled frames of a short clip with ``model`` extended by the source's
    missing shape directions; labelled frames restart the track from their labels.

    A five-frame model reproduces its training frames exactly, so its training residual (the
    fitter's lost test) is ~0 and every other frame would count as lost: the fitter's own test
    is relaxed to plausibility (``lost_factor``) and a frame is kept when its residual is within
    twice the clip's median. Returns ``landmarks`` (T, n, 2) and ``ok`` (T,) bool (False at the
    labelled frames, which keep their labels).
    """

    helper = Retargeting(append_missing=True, appearance=False, min_missing=0.2).fit(
        source, model, source_name="source", target_name=label)
    rich = helper.augment_target(model)
    fitter = Fitter(rich, lost_factor=1e6)
    labels = {int(i): lm for i, lm in zip(idx, lms)}
    out = np.zeros((len(every),) + lms.shape[1:])
    ok = np.zeros(len(every), bool)
    residual = np.full(len(every), np.inf)
    prev = lms[0]
    for t, frame in enumerate(every):
        if t in labels:
            prev = out[t] = labels[t]
            continue
        res = fitter.fit(frame, prev)
        out[t], ok[t] = res["landmarks"], res["converged"]
        residual[t] = res["residual"] if np.isfinite(res["residual"]) else np.inf
        prev = res["landmarks"] if res["converged"] else prev
        if progress is not None:
            progress(t + 1, len(every), "tracking the target clip")
    if ok.any():
        ok &= residual <= 2.0 * np.median(residual[ok])
    return {"landmarks": out, "ok": ok}


def _source_key(source):
    """What of the source model a target built with its help depends on."""
    return [source.manifest.get("created"), int(source.n_shape),
            float(np.asarray(source.shape_sd).sum())]


def build_target(name, *, source=None, augment=True, data_root=None, cache=None,
                 min_converged=0.5, progress=None, **aam_options):
    """Build (or load from the cache) a target AAM.

    Parameters
    ----------
    name : str or dict
        A key of :data:`TARGETS`, or ``{"video": path, "landmarks": folder}`` (paths relative to
        the data root unless absolute).
    source : AAM or None
        The source model whose missing directions help track the clip (``augment``).
    augment : bool
        Track the unlabelled frames and rebuild from labels + converged tracked frames (only
        for clips of at most 300 frames, and only with a ``source``).
    data_root, cache : path or None
        The data root and the cache root (``--cache``): targets are kept in the runtime's one
        cache (:func:`facegraph.runtime.cache.memo`). Defaults: the project's data root and
        :func:`facegraph.runtime.paths.cache_root`.
    min_converged : float
        Tracked frames are used only when at least this fraction of the clip converged.
    **aam_options
        Passed to ``build_aam``.

    Returns
    -------
    AAM
        With ``manifest["target"]`` describing how it was built.
    """
    spec = TARGETS.get(name) if isinstance(name, str) else dict(name)
    if spec is None:
        raise InputError(f"unknown target {name!r}; known: {target_names()}")
    root = _data_root(data_root)
    video = Path(spec["video"]) if Path(spec["video"]).is_absolute() else root / spec["video"]
    lm_dir = (Path(spec["landmarks"]) if Path(spec["landmarks"]).is_absolute()
              else root / spec["landmarks"])
    label = name if isinstance(name, str) else video.stem
    key = {"what": "retarget.target", "version": BUILD_VERSION, "name": label, "spec": spec,
           "video": str(video), "landmarks": str(lm_dir), "augment": bool(augment),
           "source": _source_key(source) if augment and source is not None else None,
           "min_converged": min_converged, "options": aam_options}
    return memo(key, lambda: _build(label, video, lm_dir, source, augment, min_converged,
                                    progress, aam_options),
                root=cache, save=lambda m, f: m.save(f), load=AAM.load)


def _build(label, video, lm_dir, source, augment, min_converged, progress, aam_options):
    # Augment only short clips (a GRID clip is 75 frames): judged from the last labelled
    # frame, so a long video (FGNET: 4800 frames) is never held in memory whole.
    labels = read_clip_landmarks(lm_dir, image_size=None)
    short = augment and source is not None and bool(labels) and max(labels) < 300
    idx, lms, frames, every = labelled_frames(video, lm_dir, all_frames=short)
    if short and len(every) > 300:
        short, every = False, None
    model = build_aam(lms, frames, **aam_options)
    info = {"name": label, "video": str(video), "labelled": len(idx), "tracked": 0,
            "augmented": False, "n_shape_labels_only": int(model.n_shape)}
    if short:
        extra = _track_clip(model, source, every, idx, lms, label, progress)
        info["converged_fraction"] = float(extra["ok"].mean())
        ok = extra["ok"]
        if ok.mean() >= min_converged and ok.any():
            all_lm = np.concatenate([lms, extra["landmarks"][ok]])
            all_fr = np.concatenate([frames, every[ok]])
            model = build_aam(all_lm, all_fr, **aam_options)
            info.update(augmented=True, tracked=int(ok.sum()))
    model.manifest["target"] = info
    return model

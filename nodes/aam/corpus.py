"""Corpus-level AAM work: building from sparse labels, tracking every clip, bootstrapping,
the cached GRID s1 sample model, and the ``CorpusTracks`` codec.

A *ClipTrack* is a dict of arrays for one clip: ``params`` (T, n_params), ``landmarks``
(T, n_points, 2) 0-based frame pixels, ``converged`` (T,) bool, ``timestamps_us`` (T,) int64,
``residual`` (T,) float (project-out residual RMS, grey levels). *CorpusTracks* maps clip
names to ClipTracks.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from facegraph.nodes.common import Corpus, split_clips
from facegraph.runtime import InputError
from facegraph.runtime.files import atomic_folder, sha256_file

from .fit import track
from .model import AAM, DEFAULTS, build_aam

__all__ = ["labelled_frames", "build_from_corpus", "track_clip", "track_corpus", "bootstrap",
           "sample_model", "save_tracks", "load_tracks", "TRACKS_FORMAT"]

TRACKS_FORMAT = "facegraph.corpus_tracks"
TRACKS_VERSION = 1
SAMPLE_VERSION = 3  # bump when the sample model's recipe changes (invalidates caches)
# The sample model is built from the labels of the first 40 training clips: measured on the 30
# held-out clips (benchmarks/bench_aam.py), models from more labelled clips tracked *worse*
# (40 clips: 0.0108 IOD, 100: 0.0121, all 270: 0.0153, with 20 shape modes and scales
# 0.25/0.5/1), their larger appearance subspaces projecting out more of the alignment signal.
SAMPLE_TRAIN_CLIPS = 40


def _clip_map(corpus, clips):
    if not isinstance(corpus, Corpus):
        raise InputError(f"corpus: expected a Corpus, got {type(corpus).__name__}")
    by_name = {c.name: c for c in corpus.clips}
    if clips is None:
        return list(corpus.clips)
    unknown = [c for c in clips if c not in by_name]
    if unknown:
        raise InputError(f"corpus {corpus.root}: no clips named {unknown[:5]}")
    return [by_name[c] for c in clips]


def _labels(clip):
    from facegraph.nodes.io.corpus import read_clip_landmarks
    return read_clip_landmarks(clip) if clip.landmarks_dir else {}


def labelled_frames(corpus, clips=None):
    """The sparse labels of ``clips`` (default: all) with their frames.

    Returns
    -------
    landmarks : np.ndarray [shape=(N, n_points, 2)]
    frames : np.ndarray [shape=(N, H, W, 3), dtype=uint8]
    where : list of (clip name, frame index)
    """
    from facegraph.nodes.io.media import read_video
    L, F, where = [], [], []
    for clip in _clip_map(corpus, clips):
        labels = _labels(clip)
        if not labels:
            continue
        frames, _, _ = read_video(clip.video, stop=max(labels) + 1)
        for k, pts in labels.items():
            if k >= len(frames):
                raise InputError(f"{clip.landmarks_dir}: landmarks for frame {k} but "
                                 f"{clip.video} has {len(frames)} frames")
            L.append(pts)
            F.append(frames[k])
            where.append((clip.name, k))
    if not L:
        raise InputError(f"corpus {corpus.root}: no labelled frames in the chosen clips")
    return np.stack(L), np.stack(F), where


def build_from_corpus(corpus, clips=None, *, progress=None, **options):
    """:func:`build_aam` from the sparse labels of ``clips`` of ``corpus``."""
    L, F, where = labelled_frames(corpus, clips)
    aam = build_aam(L, F, progress=progress, **options)
    aam.manifest["training_clips"] = sorted({c for c, _ in where})
    return aam


def track_clip(aam, clip, fitter=None, frames=None):
    """Track every frame of one clip (a :class:`facegraph.nodes.common.Clip`).

    Starts from the clip's label of frame 0 when there is one, else a face detection; when the
    track is lost at a labelled frame it restarts from the label, elsewhere from a detection.

    Returns
    -------
    ClipTrack dict (see the module docstring).
    """
    from facegraph.nodes.io.media import read_video
    if frames is None:
        frames, t_us, _ = read_video(clip.video)
    else:
        frames, t_us = frames
    labels = _labels(clip)
    out = track(aam, frames, init=labels.get(0), init_at=labels, fitter=fitter)
    out["timestamps_us"] = np.asarray(t_us, dtype=np.int64)
    return out


def track_corpus(aam, corpus, clips=None, progress=None, fitter=None):
    """Track every frame of every clip (warm start; re-initialised from labels or detection).

    Parameters
    ----------
    aam : AAM
    corpus : Corpus
    clips : list of str or None
        Clip names (default: all of the corpus).
    progress : callable or None
        ``progress(done_clips, total_clips, clip_name)``.

    Returns
    -------
    dict {clip name: ClipTrack}
    """
    chosen = _clip_map(corpus, clips)
    fitter = fitter or aam.fitter
    out = {}
    for i, clip in enumerate(chosen):
        out[clip.name] = track_clip(aam, clip, fitter)
        if progress is not None:
            progress(i + 1, len(chosen), clip.name)
    return out


class _TrackedFrames:
    """Frames of converged tracked frames, decoded lazily clip by clip (a sequence for
    :func:`build_aam` that never holds more than one clip's video)."""

    def __init__(self, corpus, where):
        self.clips = {c.name: c for c in corpus.clips}
        self.where = where
        self._name, self._frames = None, None

    def __len__(self):
        return len(self.where)

    def __getitem__(self, i):
        from facegraph.nodes.io.media import read_video
        name, k = self.where[i]
        if name != self._name:
            self._frames, _, _ = read_video(self.clips[name].video)
            self._name = name
        return self._frames[k]


def bootstrap(aam, corpus, tracks, clips=None, *, progress=None, **options):
    """Rebuild a model from the converged frames of ``tracks`` (of ``clips``, default all
    tracked clips): every converged frame's landmarks for the shape model, an even subset of
    at most ``max_app_frames`` of them for the appearance (frames decoded again, one clip at a
    time, so memory stays bounded)."""
    names = sorted(tracks) if clips is None else list(clips)
    where, L = [], []
    for name in names:
        tr = tracks[name]
        for k in np.flatnonzero(tr["converged"]):
            where.append((name, int(k)))
            L.append(tr["landmarks"][k])
    if len(L) < 3:
        raise InputError("bootstrap: fewer than 3 converged frames to rebuild from")
    opts = {k: v for k, v in aam.manifest.get("build_params", {}).items() if k in DEFAULTS}
    opts.update(options)
    new = build_aam(np.stack(L), _TrackedFrames(corpus, where), progress=progress, **opts)
    new.manifest["training_clips"] = names
    new.manifest["bootstrapped_from"] = {"frames": len(L), "clips": len(names)}
    return new


# --- CorpusTracks codec ----------------------------------------------------------------------
def save_tracks(tracks, folder):
    """Write CorpusTracks: one ``<clip>.npz`` per clip and ``index.json`` (format, version,
    per-clip file, frame count, sha256), atomically (temporary sibling folder, then rename)."""
    if not isinstance(tracks, dict):
        raise InputError(f"tracks: expected a dict of clip tracks, got {type(tracks).__name__}")
    folder = Path(folder)
    with atomic_folder(folder) as tmp:
        index = {"format": TRACKS_FORMAT, "format_version": TRACKS_VERSION, "clips": {}}
        for name, tr in tracks.items():
            if not isinstance(tr, dict) or "landmarks" not in tr:
                raise InputError(f"tracks[{name!r}]: a clip track needs 'landmarks'")
            arrays = {k: np.asarray(v) for k, v in tr.items()}
            for k, a in arrays.items():
                if a.dtype == object:
                    raise InputError(f"tracks[{name!r}][{k!r}]: not a numeric array")
            path = tmp / f"{name}.npz"
            np.savez(path, **arrays)
            index["clips"][name] = {"file": path.name, "frames": int(len(arrays["landmarks"])),
                                    "sha256": sha256_file(path)}
        (tmp / "index.json").write_text(json.dumps(index, indent=1))
    return folder


def load_tracks(folder, clips=None):
    """Read CorpusTracks written by :func:`save_tracks` (``clips``: only these)."""
    folder = Path(folder)
    ipath = folder / "index.json"
    try:
        index = json.loads(ipath.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{ipath}: not a readable tracks index ({exc})") from None
    if index.get("format") != TRACKS_FORMAT:
        raise InputError(f"{ipath}: not a CorpusTracks index")
    if not isinstance(index.get("format_version"), int) or index["format_version"] > TRACKS_VERSION:
        raise InputError(f"{ipath}: tracks format version {index.get('format_version')!r} is "
                         f"newer than this facegraph reads ({TRACKS_VERSION})")
    names = list(index["clips"]) if clips is None else list(clips)
    out = {}
    for name in names:
        info = index["clips"].get(name)
        if info is None:
            raise InputError(f"{ipath}: no track for clip {name!r}")
        path = folder / info["file"]
        if not path.is_file():
            raise InputError(f"{path}: track file missing")
        if sha256_file(path) != info["sha256"]:
            raise InputError(f"{path}: checksum mismatch (corrupt or changed)")
        with np.load(path, allow_pickle=False) as z:
            out[name] = {k: z[k] for k in z.files}
    return out


# --- the GRID s1 sample model ------------------------------------------------------------------
def sample_model(data_root=None, cache_dir=None, n_train=None, *, bootstrap_model=False,
                 progress=None, **options):
    """GRID s1's default person-specific AAM and its tracks of all 300 clips, cached.

    Built from the sparse labels of the first ``n_train`` training clips of
    :func:`facegraph.nodes.common.split_clips` (default :data:`SAMPLE_TRAIN_CLIPS` = 40, the
    best measured; ``n_train=0`` uses all 270),
    optionally rebuilt from the converged tracked frames of the training clips
    (``bootstrap_model``), then every clip of the corpus tracked with the final model. The
    result is cached under ``cache_dir`` (default ``cache_root() / "sample_model"``); a second
    call with the same recipe loads it.

    Returns
    -------
    (AAM, dict {clip name: ClipTrack})
    """
    from facegraph.runtime.paths import cache_root
    base = Path(cache_dir) if cache_dir is not None else cache_root() / "sample_model"
    recipe = {"version": SAMPLE_VERSION, "n_train": n_train, "bootstrap": bool(bootstrap_model),
              "options": {k: (list(v) if isinstance(v, tuple) else v)
                          for k, v in sorted(options.items())}}
    n_train = SAMPLE_TRAIN_CLIPS if n_train is None else int(n_train)
    recipe["n_train"] = n_train
    default = n_train == SAMPLE_TRAIN_CLIPS and not bootstrap_model and not options
    folder = base if default else base / "variants" / hashlib.sha1(
        json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:12]
    cached = _load_sample(folder, recipe)
    if cached is not None:
        return cached
    # One builder at a time: a second process waits for the first, then loads its result.
    import fcntl
    base.mkdir(parents=True, exist_ok=True)
    with open(base.parent / f".{base.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            cached = _load_sample(folder, recipe)
            if cached is not None:
                return cached
            return _build_sample(folder, recipe, default, data_root, n_train, bootstrap_model,
                                 progress, options)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _load_sample(folder, recipe):
    info_path = folder / "recipe.json"
    if info_path.is_file():
        try:
            if json.loads(info_path.read_text()).get("recipe") == recipe:
                return AAM.load(folder / "model"), load_tracks(folder / "tracks")
        except (InputError, ValueError):
            pass  # a damaged cache is rebuilt
    return None


def _build_sample(folder, recipe, default, data_root, n_train, bootstrap_model, progress,
                  options):
    from facegraph.nodes.io.corpus import read_grid_corpus
    from facegraph.runtime.paths import data_root as _data_root
    root = _data_root(data_root) / "grid_s1"
    report = progress or (lambda *a: None)
    corpus = read_grid_corpus(root)
    train, _ = split_clips(corpus.names())
    train = train[:n_train] if n_train else train
    t0 = time.perf_counter()
    aam = build_from_corpus(corpus, train, **options)
    t_build = time.perf_counter() - t0
    if bootstrap_model:
        tr = track_corpus(aam, corpus, train, progress=lambda i, n, c: report(i, n, "bootstrap"))
        aam = bootstrap(aam, corpus, tr, train)
    tracks = track_corpus(aam, corpus, progress=lambda i, n, c: report(i, n, "tracking"))
    # write everything aside, then swap the folder in
    with atomic_folder(folder) as tmp:
        aam.save(tmp / "model")
        save_tracks(tracks, tmp / "tracks")
        conv = np.concatenate([t["converged"] for t in tracks.values()])
        (tmp / "recipe.json").write_text(json.dumps({
            "recipe": recipe, "data": str(root), "train_clips": train,
            "build_s": round(t_build, 2), "total_s": round(time.perf_counter() - t0, 2),
            "converged_fraction": float(conv.mean())}, indent=1))
        keep = {"variants"} if default else set()
        for child in keep:  # keep other variants living under the default folder
            if (folder / child).exists():
                os.replace(folder / child, tmp / child)
    return AAM.load(folder / "model"), load_tracks(folder / "tracks")

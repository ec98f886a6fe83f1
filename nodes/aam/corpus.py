"""Corpus-level AAM work: building from sparse labels, tracking every clip, bootstrapping,
the cached GRID s1 sample model, and the ``CorpusTracks`` codec.

A *ClipTrack* is a dict of arrays for one clip: ``params`` (T, n_params), ``landmarks``
(T, n_points, 2) 0-based frame pixels, ``converged`` (T,) bool, ``timestamps_us`` (T,) int64,
``residual`` (T,) float (project-out residual RMS, grey levels). *CorpusTracks* maps clip
names to ClipTracks.
"""

from __future__ import annotations

import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from facegraph.nodes.common import Corpus, split_clips
from facegraph.nodes.io.corpus import read_clip_landmarks, read_grid_corpus
from facegraph.nodes.io.media import iter_video_frames, read_video
from facegraph.runtime import InputError
from facegraph.runtime.cache import memo, memo_load
from facegraph.runtime.models import read_model, write_model
from facegraph.runtime.parallel import process_map, task_parts, worker_kept
from facegraph.runtime.paths import data_root as _data_root

from .fit import track
from .model import AAM, DEFAULTS, build_aam

__all__ = ["labelled_frames", "build_from_corpus", "track_clip", "track_corpus",
           "track_corpus_parallel", "bootstrap", "sample_model", "save_tracks", "load_tracks",
           "TRACKS_KIND", "SAMPLE_CLIPS"]

TRACKS_KIND = "corpus_tracks"
TRACKS_VERSION = 2  # 2: the runtime's model layer (one arrays.npz)
SAMPLE_VERSION = 5  # 5: the training clips' tracks apart from the held-out ones; bump when the sample model's recipe changes (invalidates caches)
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
    return read_clip_landmarks(clip) if clip.landmarks_dir else {}


def labelled_frames(corpus, clips=None):
    """The sparse labels of ``clips`` (default: all) with their frames.

    Returns
    -------
    landmarks : np.ndarray [shape=(N, n_points, 2)]
    frames : np.ndarray [shape=(N, H, W, 3), dtype=uint8]
    where : list of (clip name, frame index)
    """
    L, F, where = [], [], []
    for clip in _clip_map(corpus, clips):
        labels = _labels(clip)
        if not labels:
            continue
        # only the labelled frames are kept (5 of a GRID clip's first 61, not all stacked)
        frames, n = {}, 0
        for n, (_, frame) in enumerate(iter_video_frames(clip.video, stop=max(labels) + 1), 1):
            if n - 1 in labels:
                frames[n - 1] = frame
        for k, pts in labels.items():
            if k not in frames:
                raise InputError(f"{clip.landmarks_dir}: landmarks for frame {k} but "
                                 f"{clip.video} has {n} frames")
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
    if frames is None:   # the decoded frames as a list: read_video's stacked copy is not needed
        t_us, frames = zip(*iter_video_frames(clip.video))
    else:
        frames, t_us = frames
    # the labels checked against the decoded frames' size (not the video opened again for it)
    labels = (read_clip_landmarks(clip, image_size=np.shape(frames[0])[:2])
              if clip.landmarks_dir else {})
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


def _track_part(model_dir, root, names, out_dir):
    """Worker task of :func:`track_corpus_parallel`: track ``names`` of the GRID folder
    ``root`` with the model in ``model_dir``, write them to ``out_dir``. A worker loads the
    model (and makes its fitter) and scans the corpus folder once for all its tasks
    (:func:`~facegraph.runtime.parallel.worker_kept`; 0.25 CPU s a load: 7 s over 300 clips in
    tasks of 10; 70 ms a scan, which reads all 300 clips' transcripts whatever the task's
    clips); the model folder is the caller's own temporary one, new for every call, so neither
    changes between the tasks of a key."""
    aam, corpus = worker_kept(("aam.track_corpus", model_dir, root),
                              lambda: (AAM.load(model_dir), read_grid_corpus(root)))
    save_tracks(track_corpus(aam, corpus, names), out_dir)
    return out_dir


def track_corpus_parallel(aam, root, names, work_dir, *, progress=None, per_task=10):
    """:func:`track_corpus` over the clips ``names`` of the GRID folder ``root``, spread over
    the machine's cores (:func:`facegraph.runtime.parallel.process_map`): the model goes to the
    workers as a model folder and their tracks come back as track folders under ``work_dir``.
    The same numbers as :func:`track_corpus` (each clip is tracked on its own) up to float32
    rounding (the workers' single BLAS thread sums in another order).

    Returns
    -------
    (dict {clip name: ClipTrack}, list of str)
        The tracks, and the warnings the workers raised (damaged frames), for the caller to
        summarise once.
    """
    work = Path(work_dir)
    aam.save(work / "model")
    parts = task_parts(names, per_task)
    tasks = [(str(work / "model"), str(root), part, str(work / f"part{i:03d}"))
             for i, part in enumerate(parts)]
    tell = None if progress is None else (
        lambda done, total: progress(sum(len(p) for p in parts[:done]), len(names), "tracking"))
    dirs, messages = process_map(_track_part, tasks, progress=tell)
    tracks = {}
    for d in dirs:
        tracks.update(load_tracks(d))
    return {n: tracks[n] for n in names}, messages


def summarise_warnings(messages, what):
    """One line for many repeated warnings (``what``: what they were about), or ``None``."""
    if not messages:
        return None
    shown = "; ".join(dict.fromkeys(messages))
    return f"{what}: {len(messages)} warning(s): {shown}"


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
    """Write CorpusTracks as a model folder of kind ``corpus_tracks`` (runtime model layer):
    one ``arrays.npz`` holding ``<clip>/<array>`` for every clip, the clips and their frame
    counts in the manifest."""
    if not isinstance(tracks, dict):
        raise InputError(f"tracks: expected a dict of clip tracks, got {type(tracks).__name__}")
    arrays, clips = {}, {}
    for name, tr in tracks.items():
        if not isinstance(tr, dict) or "landmarks" not in tr:
            raise InputError(f"tracks[{name!r}]: a clip track needs 'landmarks'")
        for k, v in tr.items():
            a = np.asarray(v)
            if a.dtype == object:
                raise InputError(f"tracks[{name!r}][{k!r}]: not a numeric array")
            arrays[f"{name}/{k}"] = a
        clips[name] = {"frames": int(len(tr["landmarks"])), "arrays": sorted(tr)}
    return write_model(folder, TRACKS_KIND, TRACKS_VERSION, arrays=arrays,
                       fields={"clips": clips})


def load_tracks(folder, clips=None):
    """Read CorpusTracks written by :func:`save_tracks` (``clips``: only these)."""
    m = read_model(folder, TRACKS_KIND, TRACKS_VERSION, min_version=TRACKS_VERSION)
    index = m.field("clips", dict)
    names = list(index) if clips is None else list(clips)
    out = {}
    for name in names:
        keys = m.field(f"clips.{name}.arrays", list) if name in index else None
        if keys is None:
            raise InputError(f"{m.folder / 'manifest.json'}: no track for clip {name!r}")
        out[name] = {k: m.array(f"{name}/{k}") for k in keys}
    return out


# --- the GRID s1 sample model ------------------------------------------------------------------
SAMPLE_CLIPS = ("all", "train")


def sample_model(data_root=None, cache=None, n_train=None, *, bootstrap_model=False,
                 progress=None, with_tracks=True, clips="all", **options):
    """GRID s1's default person-specific AAM and its tracks of the corpus, cached.

    Built from the sparse labels of the first ``n_train`` training clips of
    :func:`facegraph.nodes.common.split_clips` (default :data:`SAMPLE_TRAIN_CLIPS` = 40, the
    best measured; ``n_train=0`` uses all 270),
    optionally rebuilt from the converged tracked frames of the training clips
    (``bootstrap_model``), then the clips tracked with the final model. The result is kept in
    the runtime's one cache (``cache``: its root, as ``--cache``; default
    :func:`facegraph.runtime.paths.cache_root`) through :func:`facegraph.runtime.cache.memo`,
    as two entries: the model with the 270 training clips' tracks, and the 30 held-out clips'
    tracks (made only when first asked for: the text job indexes the training clips only, so
    its first run does not track the held-out ones). A second call with the same recipe loads
    them, and concurrent callers wait for one build.

    ``clips``: ``"all"`` (the 300 clips) or ``"train"`` (the training clips only).
    ``with_tracks=False`` returns only the AAM, and reads only the model from a cached entry
    (its tracks take most of the loading time).

    Returns
    -------
    (AAM, dict {clip name: ClipTrack} in corpus order), or the AAM alone with
    ``with_tracks=False``
    """
    if clips not in SAMPLE_CLIPS:
        raise InputError(f"sample_model: clips must be one of {SAMPLE_CLIPS}, got {clips!r}")
    root = _data_root(data_root) / "grid_s1"
    n_train = SAMPLE_TRAIN_CLIPS if n_train is None else int(n_train)
    key = {"what": "aam.sample_model", "version": SAMPLE_VERSION, "data": str(root),
           "n_train": n_train, "bootstrap": bool(bootstrap_model),
           "options": {k: (list(v) if isinstance(v, tuple) else v)
                       for k, v in sorted(options.items())}}
    if not with_tracks:
        aam = memo_load(key, root=cache, load=lambda folder: AAM.load(Path(folder) / "model"))
        if aam is not None:
            return aam
    aam, tracks = memo(key, lambda: _build_sample(root, n_train, bootstrap_model, progress,
                                                  options),
                       root=cache, save=_save_sample, load=_load_sample)
    if not with_tracks:
        return aam
    names = read_grid_corpus(root).names()
    if clips == "all":
        held = [n for n in names if n not in tracks]
        tracks = {**tracks, **memo({**key, "tracks": "held-out"},
                                   lambda: _track_sample(aam, root, held, progress),
                                   root=cache, save=save_tracks, load=load_tracks)}
    return aam, {n: tracks[n] for n in names if n in tracks}


def _save_sample(value, folder):
    value[0].save(Path(folder) / "model")
    save_tracks(value[1], Path(folder) / "tracks")


def _load_sample(folder):
    return AAM.load(Path(folder) / "model"), load_tracks(Path(folder) / "tracks")


def _track_sample(aam, root, names, progress):
    """Tracks of ``names`` over every core; damaged-frame warnings summarised once."""
    with tempfile.TemporaryDirectory(prefix="facegraph-tracking-") as work:
        tracks, messages = track_corpus_parallel(aam, root, names, work,
                                                 progress=progress or (lambda *a: None))
    note = summarise_warnings(messages, f"tracking {len(tracks)} clips of {root.name}")
    if note:
        warnings.warn(note, stacklevel=3)
    return tracks


def _build_sample(root, n_train, bootstrap_model, progress, options):
    """The sample model and its tracks of the training clips."""
    report = progress or (lambda *a: None)
    corpus = read_grid_corpus(root)
    all_train, _ = split_clips(corpus.names())
    train = all_train[:n_train] if n_train else all_train
    t0 = time.perf_counter()
    # one BLAS thread: the model builds beside the corpus alignment's workers (text_to_face),
    # where OpenBLAS's threads only spin against them (measured at load ~10: 3.5-5.1 -> 3.1-3.3
    # CPU s)
    with threadpool_limits(1, user_api="blas"):
        aam = build_from_corpus(corpus, train, progress=report, **options)
    t_build = time.perf_counter() - t0
    if bootstrap_model:
        tr = track_corpus(aam, corpus, train, progress=lambda i, n, c: report(i, n, "bootstrap"))
        aam = bootstrap(aam, corpus, tr, train)
    tracks = _track_sample(aam, root, all_train, progress)
    conv = np.concatenate([t["converged"] for t in tracks.values()])
    aam.manifest["sample"] = {"data": str(root), "build_s": round(t_build, 2),
                              "total_s": round(time.perf_counter() - t0, 2),
                              "tracked": "training clips",
                              "converged_fraction": float(conv.mean())}
    return aam, tracks

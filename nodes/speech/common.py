"""Helpers shared by the audio-to-face maps (the CCA-linear map and the network).

Names here are stable: both speech maps build on them.

- :func:`stack_context`, :func:`stack_context_valid`: ``+-k`` frames of context per row, with the
  edge rows repeated past the ends (the padding the schedulers apply to a node with context), so
  a map trained on stacked clips runs unchanged as a stream node.
- :class:`Standardizer`: per-column mean and scale (sklearn's ``StandardScaler`` contract, plus
  array round-trips for model files).
- :func:`visual_params`, :func:`full_params`: between the AAMParams layout (similarity, shape p,
  appearance lambda) and the visual parameters the maps predict (p and lambda).
- :func:`corpus_features`, :func:`corpus_features_many`: per-clip audio features of a corpus,
  aligned to its video frames, cached on disk.
- :func:`training_pairs`: (audio rows, visual rows) over clips, converged frames only.
- :func:`pearson`, :func:`articulation_ratio`, :func:`evaluate_clips`: the quality figures.
- :func:`save_model_folder`, :func:`load_model_folder`: a model folder (JSON manifest + one
  ``arrays.npz``), atomic, without pickle.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from facegraph.runtime import InputError
from facegraph.runtime.files import atomic_folder

MODEL_FORMAT = 1


# --------------------------------------------------------------------------------------------
# context and scaling
# --------------------------------------------------------------------------------------------
def stack_context(X, before, after):
    """Rows ``t - before .. t + after`` of ``X`` side by side, edges repeated.

    Parameters
    ----------
    X : np.ndarray [shape=(T, D)]
    before, after : int >= 0

    Returns
    -------
    np.ndarray [shape=(T, (before + 1 + after) * D)]
        Row t is ``[X[t-before], ..., X[t], ..., X[t+after]]`` (indices clamped to [0, T-1]).
    """
    X = np.asarray(X)
    if X.ndim != 2 or len(X) == 0:
        raise InputError(f"stack_context: expected (T, D) with T >= 1, got shape {X.shape}")
    if before == 0 and after == 0:
        return X
    padded = np.concatenate([np.repeat(X[:1], before, 0), X, np.repeat(X[-1:], after, 0)])
    return stack_context_valid(padded, before, after)


def stack_context_valid(padded, before, after):
    """:func:`stack_context` of an already padded array: ``(T + before + after, D)`` in,
    ``(T, (before + 1 + after) * D)`` out (what a node with context receives)."""
    padded = np.asarray(padded)
    T = len(padded) - before - after
    if T < 1:
        raise InputError(f"stack_context: {len(padded)} rows cannot hold context "
                         f"({before}, {after})")
    return np.concatenate([padded[k:k + T] for k in range(before + 1 + after)], axis=1)


class Standardizer:
    """Per-column standardisation ``(x - mean_) / scale_``; constant columns get scale 1.

    Attributes
    ----------
    mean_ : np.ndarray [shape=(D,)]
    scale_ : np.ndarray [shape=(D,)]
    """

    def __init__(self, eps=1e-8):
        self.eps = eps

    def fit(self, X):
        X = np.asarray(X, dtype=np.float64)
        self.mean_ = X.mean(axis=0)
        sd = X.std(axis=0)
        self.scale_ = np.where(sd > self.eps, sd, 1.0)
        return self

    def transform(self, X):
        return (np.asarray(X, dtype=np.float64) - self.mean_) / self.scale_

    def fit_transform(self, X):
        return self.fit(X).transform(X)

    def inverse_transform(self, Z):
        return np.asarray(Z, dtype=np.float64) * self.scale_ + self.mean_

    def to_arrays(self, prefix):
        return {f"{prefix}mean": self.mean_, f"{prefix}scale": self.scale_}

    @classmethod
    def from_arrays(cls, arrays, prefix):
        s = cls()
        s.mean_ = np.asarray(arrays[f"{prefix}mean"], dtype=np.float64)
        s.scale_ = np.asarray(arrays[f"{prefix}scale"], dtype=np.float64)
        return s


# --------------------------------------------------------------------------------------------
# AAMParams layout
# --------------------------------------------------------------------------------------------
N_SIMILARITY = 4


def visual_params(params):
    """The visual parameters (shape p then appearance lambda) of AAMParams rows:
    ``(T, 4 + n_shape + n_app)`` -> ``(T, n_shape + n_app)``."""
    params = np.asarray(params, dtype=np.float64)
    if params.ndim != 2 or params.shape[1] <= N_SIMILARITY:
        raise InputError(f"expected AAMParams (T, 4 + n_shape + n_app), got shape {params.shape}")
    return params[:, N_SIMILARITY:]


def full_params(visual, similarity):
    """AAMParams rows from visual parameters ``(T, n_shape + n_app)`` and one similarity (4,)
    (or per-frame similarities (T, 4))."""
    visual = np.asarray(visual, dtype=np.float64)
    sim = np.broadcast_to(np.asarray(similarity, dtype=np.float64), (len(visual), N_SIMILARITY))
    return np.concatenate([sim, visual], axis=1)


# --------------------------------------------------------------------------------------------
# corpus features and training pairs
# --------------------------------------------------------------------------------------------
def _features_key(kind, options, sr, fps, window_s):
    blob = json.dumps({"kind": kind, "options": options, "sr": sr, "fps": fps,
                       "window_s": window_s, "v": 1}, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def corpus_features(corpus, kind, *, clips=None, n_frames=None, sr=16000, fps=25.0,
                    window_s=0.040, cache_dir=None, options=None, progress=None):
    """Audio features of a corpus's clips, one row per video frame.

    Parameters
    ----------
    corpus : Corpus
    kind : str  feature kind (``facegraph.nodes.audio.KINDS``)
    clips : list of str or None  clip names (default: all)
    n_frames : dict clip -> int or None  rows per clip (the tracks' lengths); default from the
        audio duration
    cache_dir : path or None  folder for one ``.npz`` per clip and option set (skipped if None)
    options : dict  feature options (``n_mfcc``, ``order``, ...)
    progress : callable(done, total) or None

    Returns
    -------
    dict clip -> np.ndarray [shape=(T, D), dtype=float32]
    """
    return corpus_features_many(corpus, {kind: options or {}}, clips=clips, n_frames=n_frames,
                                sr=sr, fps=fps, window_s=window_s, cache_dir=cache_dir,
                                progress=progress)[kind]


def corpus_features_many(corpus, kinds, *, clips=None, n_frames=None, sr=16000, fps=25.0,
                         window_s=0.040, cache_dir=None, progress=None):
    """Several feature sets of a corpus's clips at once (each clip's audio decoded once):
    ``{kind: {clip: (T, D) float32}}``. ``kinds`` is a list of kinds or a dict kind -> options;
    the rest as :func:`corpus_features`."""
    from facegraph.nodes.audio.features import (frame_audio, frame_features_many,
                                                to_mono)
    from facegraph.nodes.io.media import read_audio

    kinds = {k: {} for k in kinds} if not isinstance(kinds, dict) else dict(kinds)
    kinds = {k: dict(v or {}) for k, v in kinds.items()}
    by_name = {c.name: c for c in corpus.clips}
    names = list(clips) if clips is not None else [c.name for c in corpus.clips]
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(f"corpus_features: clips not in the corpus: {missing[:5]}")
    keys = {k: _features_key(k, o, sr, fps, window_s) for k, o in kinds.items()}
    folder = Path(cache_dir) / "audio_features" if cache_dir else None
    out = {k: {} for k in kinds}
    for i, name in enumerate(names):
        T = None if n_frames is None else n_frames.get(name)
        todo = []
        src = _source_stamp(by_name[name].video)
        for k in kinds:
            path = folder / f"{name}_{keys[k]}_{src}.npz" if folder else None
            f = None
            if path is not None and path.exists():
                with np.load(path, allow_pickle=False) as z:
                    f = z["features"]
                if T is not None and len(f) != T:
                    f = None
            if f is None:
                todo.append(k)
            else:
                out[k][name] = f
        if todo:
            y = to_mono(read_audio(by_name[name].video), sr)
            frames = frame_audio(y, sr, fps=fps, n_frames=T, window_s=window_s)
            got = frame_features_many(frames, todo, sr=sr, options=kinds)
            for k in todo:
                out[k][name] = got[k]
                if folder is not None:
                    folder.mkdir(parents=True, exist_ok=True)
                    _atomic_savez(folder / f"{name}_{keys[k]}_{src}.npz", features=got[k])
        if progress is not None:
            progress(i + 1, len(names))
    return out


def _source_stamp(path):
    """A short digest of a media file's path, size and modification time: cached features of
    another file (another corpus with the same clip names, a re-encoded clip) never match."""
    try:
        st = os.stat(path)
        blob = f"{os.path.abspath(path)}|{st.st_size}|{st.st_mtime_ns}"
    except OSError:
        blob = str(path)
    return hashlib.sha1(blob.encode()).hexdigest()[:8]


def _atomic_savez(path, **arrays):
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.stem, suffix=".npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def select_training_clips(corpus, tracks, mode="train", n_clips=None, *, where="speech",
                          minimum=1):
    """The clips a speech map trains on: tracked clips of the corpus, the training part of
    :func:`facegraph.nodes.common.split_clips` (``mode="train"``; held-out clips are never used)
    or all of them (``mode="all"``), the first ``n_clips`` when given.

    Raises :class:`InputError` naming ``where`` when fewer than ``minimum`` remain.
    """
    from facegraph.nodes.common import split_clips
    names = sorted(set(tracks) & set(corpus.names()))
    if mode == "train":  # the split of the whole corpus, not of the tracked subset
        train = set(split_clips(corpus.names())[0])
        clips = [n for n in names if n in train]
    else:
        clips = names
    if n_clips:
        clips = clips[:n_clips]
    if len(clips) < minimum:
        raise InputError(f"{where}: {len(clips)} tracked clips to train on (corpus and tracks "
                         f"share {len(names)}); need at least {minimum}")
    return clips


def training_pairs(features, tracks, clips, *, context=(0, 0), converged_only=True):
    """Stack per-clip audio rows and visual targets over clips.

    Parameters
    ----------
    features : dict clip -> (T, D) audio features (rows aligned with the track's frames)
    tracks : dict clip -> ClipTrack dict (``params`` (T, 4 + n_shape + n_app), ``converged``)
    clips : list of str
    context : (before, after)  frames of audio context stacked per row (within each clip)
    converged_only : bool  drop frames where the AAM track did not converge

    Returns
    -------
    X : np.ndarray [shape=(N, (before + 1 + after) * D)]
    Y : np.ndarray [shape=(N, n_shape + n_app)]
    """
    Xs, Ys = [], []
    for name in clips:
        if name not in features or name not in tracks:
            raise InputError(f"training_pairs: clip {name!r} lacks features or a track")
        f, tr = np.asarray(features[name]), tracks[name]
        v = visual_params(tr["params"])
        if len(f) != len(v):
            raise InputError(f"training_pairs: clip {name!r} has {len(f)} audio frames but "
                             f"{len(v)} tracked frames")
        x = stack_context(f, *context)
        keep = np.ones(len(v), bool)
        if converged_only and tr.get("converged") is not None:
            keep = np.asarray(tr["converged"], bool)
        keep &= np.isfinite(v).all(1) & np.isfinite(x).all(1)
        Xs.append(x[keep])
        Ys.append(v[keep])
    if not Xs or sum(len(x) for x in Xs) == 0:
        raise InputError("training_pairs: no usable frames (no clips, or none converged)")
    return np.concatenate(Xs).astype(np.float64), np.concatenate(Ys)


# --------------------------------------------------------------------------------------------
# quality figures
# --------------------------------------------------------------------------------------------
def pearson(a, b):
    """Pearson correlation per column of ``a`` and ``b`` ``(T, K)`` -> ``(K,)``; 0 where either
    column is constant."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a - a.mean(0)
    b = b - b.mean(0)
    den = np.sqrt((a * a).sum(0) * (b * b).sum(0))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (a * b).sum(0) / den
    return np.where(den > 1e-12, r, 0.0)


def articulation_ratio(pred, real):
    """Standard deviation of predicted over real trajectories, per column (1 = full
    articulation; the linear map is expected below 1)."""
    sp = np.asarray(pred, dtype=np.float64).std(0)
    sr = np.asarray(real, dtype=np.float64).std(0)
    return np.where(sr > 1e-12, sp / np.maximum(sr, 1e-12), 0.0)


def evaluate_clips(predicted, tracks, clips, *, columns=(0, 1, 2), baseline_mean=None):
    """Per-clip trajectory figures of a speech map on held-out clips.

    Parameters
    ----------
    predicted : dict clip -> (T, n_shape + n_app) predicted visual parameters
    tracks : dict clip -> ClipTrack (the tracked truth)
    clips : list of str
    columns : visual-parameter columns to score (default: the first 3 shape parameters)
    baseline_mean : (n_shape + n_app,) or None
        The constant prediction to compare with (the training mean); default: the mean of the
        scored clips' real parameters.

    Returns
    -------
    dict with ``corr`` (mean over clips and columns of the per-clip Pearson correlation),
    ``articulation`` (mean predicted/real std ratio), ``rmse`` (over scored columns and
    frames), ``baseline_rmse`` (of always predicting ``baseline_mean``), ``per_clip``
    correlations (n_clips, len(columns)).
    """
    cols = list(columns)
    corr, art, err, allreal = [], [], [], []
    for name in clips:
        real = visual_params(tracks[name]["params"])[:, cols]
        pred = np.asarray(predicted[name], dtype=np.float64)[:, cols]
        keep = np.ones(len(real), bool)
        if tracks[name].get("converged") is not None:
            keep = np.asarray(tracks[name]["converged"], bool)
        real, pred = real[keep], pred[keep]
        if len(real) < 3:
            continue
        corr.append(pearson(pred, real))
        art.append(articulation_ratio(pred, real))
        err.append(((pred - real) ** 2).mean(0))
        allreal.append(real)
    if not corr:
        raise InputError("evaluate_clips: no clip has 3 or more converged frames")
    mean = (np.concatenate(allreal).mean(0) if baseline_mean is None
            else np.asarray(baseline_mean, dtype=np.float64)[cols])
    base = [((r - mean) ** 2).mean(0) for r in allreal]
    return {"corr": float(np.mean(corr)), "articulation": float(np.mean(art)),
            "rmse": float(np.sqrt(np.mean(err))), "baseline_rmse": float(np.sqrt(np.mean(base))),
            "per_clip": np.asarray(corr)}


# --------------------------------------------------------------------------------------------
# model folders
# --------------------------------------------------------------------------------------------
def save_model_folder(folder, manifest, arrays):
    """Write ``manifest.json`` and ``arrays.npz`` into ``folder`` atomically (a sibling temp
    folder renamed over it). The manifest gets ``format`` and the arrays' SHA-1 checksums."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in arrays.items():
        if v.dtype == object:
            raise InputError(f"save_model_folder: array {k!r} has dtype object (not savable "
                             f"without pickle)")
    manifest = dict(manifest, format=MODEL_FORMAT,
                    checksums={k: hashlib.sha1(np.ascontiguousarray(v).tobytes()).hexdigest()
                               for k, v in arrays.items()})
    with atomic_folder(folder) as tmp:
        np.savez(tmp / "arrays.npz", **arrays)
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
    return folder


def load_model_folder(folder, expect_kind=None):
    """``(manifest, arrays)`` of a folder written by :func:`save_model_folder`; checks the
    format, the kind (``manifest["kind"]``) and the checksums; never unpickles."""
    folder = Path(folder)
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{folder}: not a model folder (manifest.json: {exc})") from None
    if manifest.get("format") != MODEL_FORMAT:
        raise InputError(f"{folder}: model format {manifest.get('format')!r} is not "
                         f"{MODEL_FORMAT}")
    if expect_kind is not None and manifest.get("kind") != expect_kind:
        raise InputError(f"{folder}: holds a {manifest.get('kind')!r} model, "
                         f"not {expect_kind!r}")
    try:
        with np.load(folder / "arrays.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(f"{folder}: cannot read arrays.npz ({exc})") from None
    for k, want in manifest.get("checksums", {}).items():
        if k not in arrays or hashlib.sha1(
                np.ascontiguousarray(arrays[k]).tobytes()).hexdigest() != want:
            raise InputError(f"{folder}: array {k!r} is missing or does not match its checksum")
    return manifest, arrays

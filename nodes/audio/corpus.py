"""Audio features of a whole corpus, aligned to its video frames, and the (audio, visual) rows
that relate them to AAM tracks: what the CCA analysis (here) and the speech maps train on.

- :func:`stack_context`, :func:`stack_context_valid`: ``+-k`` frames of context per row, with the
  edge rows repeated past the ends (the padding the schedulers apply to a node with context), so
  a map trained on stacked clips runs unchanged as a stream node.
- :func:`corpus_features`, :func:`corpus_features_many`: per-clip audio features of a corpus,
  aligned to its video frames, kept in the runtime's cache (``memo``).
- :func:`warped_features`: vocal-tract-length-warped copies of them (training augmentation).
- :func:`training_pairs`: (audio rows, visual rows) over clips, converged frames only.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np

from facegraph.nodes.common import visual_params
from facegraph.nodes.io.media import read_audio
from facegraph.runtime import InputError
from facegraph.runtime.cache import memo_load, memo_store

from .features import frame_audio, frame_features, frame_features_many, to_mono

__all__ = ["stack_context", "stack_context_valid", "corpus_features", "corpus_features_many",
           "warped_features", "training_pairs"]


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


def _features_key(kind, options, sr, fps, window_s, source, n_frames):
    """The memo key of one clip's feature set (see :func:`facegraph.runtime.cache.memo`)."""
    return {"what": "speech.audio_features", "v": 2, "kind": kind, "options": options,
            "sr": sr, "fps": fps, "window_s": window_s, "source": source, "n_frames": n_frames}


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
    cache_dir : path or None  the cache root (``--cache``, ``ctx.cache_root``): one memo entry
        per clip and option set (:func:`facegraph.runtime.cache.memo`); None: not cached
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
    a dict key may also be any label whose options name the kind (``{"warp0.9": {"kind":
    "mfcc", "warp": 0.9}}``), to have one kind with several option sets. The rest as
    :func:`corpus_features`."""
    kinds = {k: {} for k in kinds} if not isinstance(kinds, dict) else dict(kinds)
    kinds = {k: dict(v or {}) for k, v in kinds.items()}
    by_name = {c.name: c for c in corpus.clips}
    names = list(clips) if clips is not None else [c.name for c in corpus.clips]
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(f"corpus_features: clips not in the corpus: {missing[:5]}")
    out = {k: {} for k in kinds}
    for i, name in enumerate(names):
        T = None if n_frames is None else n_frames.get(name)
        src = _source_stamp(by_name[name].video)
        keys = {k: _features_key(k, o, sr, fps, window_s, src, T) for k, o in kinds.items()}
        todo = []
        for k in kinds:
            f = memo_load(keys[k], root=cache_dir) if cache_dir else None
            if f is None:
                todo.append(k)
            else:
                out[k][name] = f
        if todo:
            y = to_mono(read_audio(by_name[name].video), sr)
            frames = frame_audio(y, sr, fps=fps, n_frames=T, window_s=window_s)
            plain = [k for k in todo if "kind" not in kinds[k]]
            got = frame_features_many(frames, plain, sr=sr, options=kinds)
            for k in todo:
                if k not in got:
                    opts = dict(kinds[k])
                    got[k] = frame_features(frames, opts.pop("kind"), sr=sr, **opts)
            for k in todo:
                out[k][name] = got[k]
                if cache_dir:
                    memo_store(keys[k], got[k], root=cache_dir)
        if progress is not None:
            progress(i + 1, len(names))
    return out


def warped_features(corpus, kind, warps, *, options=None, **kwargs):
    """Vocal-tract-length-warped copies of a corpus's features, for training augmentation:
    ``{"warp0.9": {clip: (T, D)}, ...}``, one per warp other than 1 (``features.mfcc``'s
    ``warp``: the spectrum's frequency axis scaled, as from a shorter or longer vocal tract).
    Only MFCCs take a warp; other kinds get no copies. ``kwargs`` as :func:`corpus_features`
    (each copy cached on disk like the originals; each clip's audio decoded once)."""
    if kind != "mfcc":
        return {}
    labels = {}
    for w in warps:
        if isinstance(w, bool) or not (isinstance(w, (int, float)) and float(w) > 0):
            raise InputError(f"warped_features: warps must be numbers > 0, got {w!r}")
        if float(w) != 1.0:
            labels[f"warp{float(w):g}"] = dict(options or {}, kind=kind, warp=float(w))
    return corpus_features_many(corpus, labels, **kwargs) if labels else {}


def _source_stamp(path):
    """A short digest of a media file's path, size and modification time: cached features of
    another file (another corpus with the same clip names, a re-encoded clip) never match."""
    try:
        st = os.stat(path)
        blob = f"{os.path.abspath(path)}|{st.st_size}|{st.st_mtime_ns}"
    except OSError:
        blob = str(path)
    return hashlib.sha1(blob.encode()).hexdigest()[:8]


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

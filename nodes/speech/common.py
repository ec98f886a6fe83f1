"""Helpers shared by the audio-to-face maps (the CCA-linear map and the network).

Names here are stable: both speech maps build on them. Some live lower in the family graph
(docs/families.md) and are imported here so the maps have one place to import from:
:func:`stack_context`, :func:`stack_context_valid`, :func:`corpus_features`,
:func:`corpus_features_many`, :func:`warped_features`, :func:`training_pairs`
(``facegraph.nodes.audio.corpus``) and the
AAMParams layout :func:`visual_params`, :func:`full_params` (``facegraph.nodes.common``).

- :class:`Standardizer`: per-column mean and scale (sklearn's ``StandardScaler`` contract, plus
  array round-trips for model files).
- :class:`SilenceFloor`: input frames quieter than the training corpus's silence read as it.
- :func:`phone_features`, :func:`with_phones`: per-frame mouth-shape classes of recognised
  phones, the speaker-independent inputs the network reads beside MFCCs.
- :func:`select_training_clips`: the tracked training clips of a corpus.
- :func:`pearson`, :func:`articulation_ratio`, :func:`evaluate_clips`: the quality figures.

Model folders are written and read through the runtime's model layer
(:mod:`facegraph.runtime.models`).
"""

from __future__ import annotations

import numpy as np

from facegraph.nodes.audio.corpus import (corpus_features, corpus_features_many, stack_context,
                                          stack_context_valid, training_pairs, warped_features)
from facegraph.nodes.common import (N_SIMILARITY, RHUBARB, full_params, split_clips,
                                    visual_params)
from facegraph.runtime import InputError

from ..constraints import Interval, validate_params


# --------------------------------------------------------------------------------------------
# context and scaling
# --------------------------------------------------------------------------------------------
class Standardizer:
    """Per-column standardisation ``(x - mean_) / scale_``; constant columns get scale 1.

    Attributes
    ----------
    mean_ : np.ndarray [shape=(D,)]
    scale_ : np.ndarray [shape=(D,)]
    """

    _parameter_constraints = {"eps": [Interval(float, 0, None)]}

    def __init__(self, eps=1e-8):
        self.eps = eps

    def fit(self, X):
        validate_params(self)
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


class SilenceFloor:
    """Frames quieter than anything in training read as the training corpus's own silence.

    A map fitted on one corpus has seen that corpus's room noise in its pauses, never digital
    silence or a quieter microphone; fed those, it extrapolates (measured: the network opened
    the mouth 0.8 standard deviations past rest in appended digital silence). Rows whose
    energy column (MFCC 0, the log mel energy) lies below ``floor_`` (its ``quantile`` over
    the training rows) are replaced by ``row_``, the mean training row under that floor: the
    face rests as it did in the corpus's pauses. Frame by frame, so streaming is unchanged.

    Parameters
    ----------
    column : int or None
        The energy column (None: a no-op, for features without one).
    quantile : float in (0, 1)

    Attributes
    ----------
    floor_ : float  (NaN when ``column`` is None)
    row_ : np.ndarray [shape=(D,)]
    """

    _parameter_constraints = {"column": [Interval(int, 0, None), None],
                              "quantile": [Interval(float, 0, 1, closed="neither")]}

    def __init__(self, column=0, quantile=0.02):
        self.column = column
        self.quantile = quantile

    def fit(self, X):
        validate_params(self)
        X = np.asarray(X, dtype=np.float64)
        if self.column is None:
            self.floor_, self.row_ = np.nan, np.zeros(X.shape[1])
            return self
        e = X[:, self.column]
        self.floor_ = float(np.quantile(e, self.quantile))
        quiet = e <= self.floor_
        self.row_ = X[quiet].mean(0) if quiet.any() else X.mean(0)
        return self

    def transform(self, X):
        """Rows ``(N, D)`` with the quiet ones replaced; or context-stacked rows ``(N, k * D)``
        (:func:`stack_context`), each of the k frames floored on its own."""
        X = np.asarray(X, dtype=np.float64)
        if self.column is None or not np.isfinite(self.floor_):
            return X
        D = len(self.row_)
        if X.ndim != 2 or X.shape[1] % D:
            raise InputError(f"SilenceFloor: rows of {D} features (or a multiple) expected, "
                             f"got shape {X.shape}")
        out = None
        for j in range(0, X.shape[1], D):
            quiet = X[:, j + self.column] < self.floor_
            if quiet.any():
                out = X.copy() if out is None else out
                out[quiet, j:j + D] = self.row_
        return X if out is None else out


# --------------------------------------------------------------------------------------------
# phone classes from the recogniser
# --------------------------------------------------------------------------------------------
# The classes are Rhubarb's mouth shapes (A closed ... X rest): few enough that every class has
# thousands of training frames, and what the recogniser confuses within a class (T/D/N, EH/AE)
# looks alike on the lips anyway. Measured against the 40 ARPAbet phones in bench_voice --study.
PHONE_CLASSES = tuple(sorted(set(RHUBARB.values())))


def phone_features(track, t_s, *, window_s=0.040):
    """Per-frame phone-class inputs ``(T, len(PHONE_CLASSES))`` float32: the fraction of the
    ``window_s`` window centred on each instant ``t_s`` (seconds) that each class covers in a
    PhoneTrack (phones outside the Rhubarb table count as rest). Instants are clipped into the
    track, so frames past its ends (a stream's edge padding) read its first or last phone.

    The phones come from pocketsphinx's phone loop (``text.align`` without a transcript), whose
    acoustic model is trained on many speakers and which normalises each recording's cepstra
    (batch CMN): unlike MFCCs they carry little of the speaker's voice, so a map that reads
    them beside MFCCs follows voices it never heard better (``benchmarks/bench_voice.py``).
    """
    ph = track["phone"]
    a = np.asarray(track["start_s"], np.float64)
    b = np.asarray(track["end_s"], np.float64)
    t = np.asarray(t_s, np.float64).reshape(-1)
    out = np.zeros((len(t), len(PHONE_CLASSES)), np.float32)
    if not len(ph):
        out[:, PHONE_CLASSES.index("X")] = 1
        return out
    half = 0.5 * float(window_s)
    t = np.clip(t, a[0] + half, max(b[-1] - half, a[0] + half))
    cls = np.array([PHONE_CLASSES.index(RHUBARB.get(p, "X")) for p in ph])
    # overlap (T, n_phones) of each frame's window with each phone, summed into its class
    ov = np.clip(np.minimum(b[None], (t + half)[:, None]) - np.maximum(a[None], (t - half)[:, None]),
                 0, None) / (2 * half)
    np.add.at(out.T, cls, ov.T.astype(np.float32))
    return out


def with_phones(features, track, t_s=None, *, fps=25.0):
    """``features (T, D)`` with :func:`phone_features` of ``track`` appended ``(T, D + 9)``;
    ``t_s`` the rows' instants (default ``t / fps``, row t at video frame t)."""
    f = np.asarray(features, dtype=np.float32)
    if t_s is None:
        t_s = np.arange(len(f)) / float(fps)
    return np.concatenate([f, phone_features(track, t_s)], axis=1)


# --------------------------------------------------------------------------------------------
# corpus features and training pairs
# --------------------------------------------------------------------------------------------
def select_training_clips(corpus, tracks, mode="train", n_clips=None, *, where="speech",
                          minimum=1):
    """The clips a speech map trains on: tracked clips of the corpus, the training part of
    :func:`facegraph.nodes.common.split_clips` (``mode="train"``; held-out clips are never used)
    or all of them (``mode="all"``), the first ``n_clips`` when given.

    Raises :class:`InputError` naming ``where`` when fewer than ``minimum`` remain.
    """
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

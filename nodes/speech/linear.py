"""The linear voice-to-face map (the paper's Eqs. 6-8): CCA projection, then least squares.

Training data are pairs of audio rows ``x_t`` (per-frame features, optionally with +-k frames of
context stacked) and visual rows ``y_t`` (the AAM shape parameters p and appearance parameters
lambda of the same video frame).

1. CCA between audio and visual rows (:class:`facegraph.nodes.audio.CCA`) gives canonical audio
   weights ``W_a`` (Eq. 6): the audio directions most correlated with the face.
2. Project the (standardised) audio on the first ``n_components`` canonical factors:
   ``u_t = W_a^T x~_t`` (Eq. 7).
3. Regress the visual parameters on the projections by least squares: ``y_t = B^T [u_t, 1]``
   (Eq. 8), ``B = argmin ||Y - [U, 1] B||^2``.

Prediction is then one affine map of the audio row, and the predicted p and lambda render
through the AAM with its default similarity (``default_similarity``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from facegraph.nodes.audio.cca import CCA
from facegraph.nodes.audio.features import KINDS
from facegraph.runtime import InputError
from facegraph.runtime.models import read_model, write_model

from ..constraints import Interval, Items, Options, validate_params
from .common import SilenceFloor, full_params, stack_context, training_pairs

MODEL_KIND = "speech.linear"
FORMAT_VERSION = 2  # 2: the runtime's model layer (runtime/models.py)
MAX_CONTEXT = 5  # frames either side that speech.map_linear can supply (its declared context)
_CONTEXT = Interval(int, 0, MAX_CONTEXT)


def _context_pair(context):
    """(before, after) of a checked ``context`` (one number for both sides, or a pair)."""
    if isinstance(context, (int, np.integer)):
        return int(context), int(context)
    before, after = (int(c) for c in context)
    return before, after


class LinearVoiceMap:
    """CCA-projection + least-squares map from audio feature rows to AAM visual parameters.

    Parameters
    ----------
    n_components : int or None
        Canonical factors kept (default: all, ``min(audio dims, visual dims)``).
    context : int or (int, int)
        Frames of audio context stacked before and after each row (at most ``MAX_CONTEXT``).
    reg : float
        CCA ridge (fraction of the mean variance).
    feature : str
        The audio feature kind the map expects (recorded, checked at prediction).
    feature_options : dict
        Options of the features (``n_mfcc``, ``order``, ...), recorded with the model.
    silence_column : int or None
        The energy column of a frame's features (0 for MFCCs): frames quieter than the
        training corpus's quietest read as its silence (:class:`~.common.SilenceFloor`), so a
        quieter recording or digital silence rests the face instead of extrapolating the
        regression. None turns it off.

    Attributes
    ----------
    cca_ : CCA  the fitted CCA (its ``x_*`` attributes are all prediction needs)
    coef_ : np.ndarray [shape=(n_components, n_visual)]  B without its intercept row
    intercept_ : np.ndarray [shape=(n_visual,)]
    correlations_ : np.ndarray [shape=(n_components,)]  canonical correlations on the training set
    n_audio_, n_visual_ : int
    meta_ : dict  facts for rendering: ``n_shape``, ``n_app``, ``default_similarity``,
        ``frame_size``, ``sr``, ``fps``, ``window_s`` (filled by :func:`train_linear_map`)
    """

    _parameter_constraints = {
        "n_components": [Interval(int, 1, None), None],
        "context": [_CONTEXT, Items(_CONTEXT, 2)],
        "reg": [Interval(float, 0, 10)],
        "feature": [Options(*KINDS)],
        "feature_options": [dict, None],
        "silence_column": [Interval(int, 0, None), None],
    }

    model_kind = MODEL_KIND  # model.load's kind

    def __init__(self, n_components=None, *, context=0, reg=1e-3, feature="mfcc",
                 feature_options=None, silence_column=None):
        self.n_components = n_components
        self.context = context
        self.reg = reg
        self.feature = feature
        self.feature_options = feature_options
        self.silence_column = silence_column

    @property
    def context_(self):
        return _context_pair(self.context)

    def fit(self, X, Y):
        """Fit on audio rows ``X`` (N, D) (context already stacked) and visual rows ``Y``
        (N, n_shape + n_app). Returns self."""
        validate_params(self)
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        before, after = _context_pair(self.context)
        D = X.shape[1] // (before + 1 + after)
        centre = X[:, before * D:(before + 1) * D]      # each frame once
        self.silence_ = SilenceFloor(self.silence_column).fit(centre)
        X = self.silence_.transform(X)
        self.cca_ = CCA(self.n_components, reg=self.reg).fit(X, Y)
        U = self.cca_.transform(X)
        A = np.concatenate([U, np.ones((len(U), 1))], axis=1)
        B, *_ = np.linalg.lstsq(A, Y, rcond=None)
        self.coef_, self.intercept_ = B[:-1], B[-1]
        self.correlations_ = self.cca_.correlations_
        self.n_audio_, self.n_visual_ = X.shape[1], Y.shape[1]
        self.meta_ = getattr(self, "meta_", {})
        return self

    def _check_fitted(self):
        if not hasattr(self, "coef_"):
            raise InputError("LinearVoiceMap: call fit() (or load()) before predict()")

    def predict(self, X):
        """Visual parameters (N, n_visual) of audio rows (N, D) (context already stacked)."""
        self._check_fitted()
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_audio_:
            raise InputError(f"LinearVoiceMap: expected audio rows (N, {self.n_audio_}) "
                             f"({self.feature} with context {self.context_}), got {X.shape}")
        if not np.isfinite(X).all():
            raise InputError("LinearVoiceMap: audio features contain NaN or infinite values")
        if hasattr(self, "silence_"):
            X = self.silence_.transform(X)
        return self.cca_.transform(X) @ self.coef_ + self.intercept_

    def predict_clip(self, features):
        """Visual parameters (T, n_visual) of one clip's per-frame features (T, D): stacks the
        model's context (edges repeated), then :meth:`predict`."""
        return self.predict(stack_context(np.asarray(features), *self.context_))

    def predict_params(self, features, similarity=None):
        """AAMParams rows (T, 4 + n_shape + n_app): the clip's predicted p and lambda behind
        ``similarity`` (default: the model's ``default_similarity``)."""
        sim = self.meta_.get("default_similarity") if similarity is None else similarity
        if sim is None:
            raise InputError("LinearVoiceMap: no similarity given and the model has no "
                             "default_similarity")
        return full_params(self.predict_clip(features), sim)

    # --- persistence: JSON manifest + npz, no pickle ------------------------------------
    def save(self, folder):
        """Write the model folder (``manifest.json`` + ``arrays.npz``) atomically."""
        self._check_fitted()
        c = self.cca_
        arrays = {"x_mean": c.x_mean_, "x_scale": c.x_scale_, "x_weights": c.x_weights_,
                  "correlations": c.correlations_, "coef": self.coef_,
                  "intercept": self.intercept_}
        if self.silence_column is not None:
            arrays.update(silence_floor=np.float64(self.silence_.floor_),
                          silence_row=self.silence_.row_)
        meta = dict(self.meta_)
        if meta.get("default_similarity") is not None:
            arrays["default_similarity"] = np.asarray(meta.pop("default_similarity"), float)
        fields = {"params": {"n_components": self.n_components, "context": list(self.context_),
                             "reg": self.reg, "feature": self.feature,
                             "feature_options": self.feature_options or {},
                             "silence_column": self.silence_column},
                  "n_audio": self.n_audio_, "n_visual": self.n_visual_, "meta": meta}
        return write_model(folder, MODEL_KIND, FORMAT_VERSION, arrays=arrays, fields=fields,
                           built_by={"module": __name__})

    @classmethod
    def load(cls, folder):
        """Read a model folder written by :meth:`save` (runtime model layer: checksums,
        :class:`InputError` naming the file and the field)."""
        st = read_model(folder, MODEL_KIND, FORMAT_VERSION, min_version=FORMAT_VERSION)
        f, a = st.field, st.array
        n, reg = f("params.n_components", (int, type(None))), f("params.reg", float)
        m = cls(n, context=tuple(f("params.context", list)), reg=reg,
                feature=f("params.feature", str),
                feature_options=f("params.feature_options", dict),
                silence_column=f("params.silence_column", (int, type(None)), default=None))
        validate_params(m)
        c = CCA(n, reg=reg)
        c.x_mean_, c.x_scale_, c.x_weights_ = a("x_mean"), a("x_scale"), a("x_weights")
        c.correlations_ = a("correlations")
        m.cca_, m.coef_, m.intercept_ = c, a("coef"), a("intercept")
        m.correlations_ = c.correlations_
        if "silence_row" in st.arrays:   # models saved before the silence floor have none
            m.silence_ = SilenceFloor(m.silence_column)
            m.silence_.floor_ = float(a("silence_floor"))
            m.silence_.row_ = a("silence_row", ndim=1, dtype=np.float64)
        m.n_audio_, m.n_visual_ = f("n_audio", int), f("n_visual", int)
        m.meta_ = dict(f("meta", dict, default={}))
        if "default_similarity" in st.arrays:
            m.meta_["default_similarity"] = a("default_similarity")
        return m


def train_linear_map(features, tracks, clips, *, feature="mfcc", feature_options=None,
                     n_components=None, context=0, reg=1e-3, aam=None, sr=16000, fps=25.0,
                     window_s=0.040, augmented=None):
    """Fit a :class:`LinearVoiceMap` on the given clips.

    Parameters
    ----------
    features : dict clip -> (T, D)  per-frame audio features (``speech.common.corpus_features``)
    tracks : dict clip -> ClipTrack  the AAM tracks (``params``, ``converged``)
    clips : list of str  the training clips (never the held-out ones)
    aam : AAM or None  supplies ``n_shape``, ``n_app``, ``default_similarity``, ``frame_size``
        for rendering (else the similarity is the median tracked one)
    augmented : dict label -> (dict clip -> (T, D)) or None  extra feature sets of the same
        clips (``speech.common.warped_features``), fitted with the clips' own targets

    Returns
    -------
    LinearVoiceMap
    """
    model = LinearVoiceMap(n_components, context=context, reg=reg, feature=feature,
                           feature_options=feature_options,
                           silence_column=0 if feature in ("mfcc", "energy") else None)
    validate_params(model)  # before the training pairs are built
    pairs = [training_pairs(f, tracks, clips, context=_context_pair(context))
             for f in [features, *(augmented or {}).values()]]
    X = np.concatenate([x for x, _ in pairs])
    Y = np.concatenate([y for _, y in pairs])
    model.fit(X, Y)
    sims = np.concatenate([np.asarray(tracks[c]["params"], float)[:, :4] for c in clips])
    meta = {"sr": sr, "fps": fps, "window_s": window_s, "n_train_frames": int(len(X)),
            "n_train_clips": len(clips), "default_similarity": np.median(sims, axis=0),
            "augmented": [str(k) for k in (augmented or {})]}
    if aam is not None:
        meta.update(n_shape=int(aam.n_shape), n_app=int(aam.n_app),
                    frame_size=[int(v) for v in aam.frame_size],
                    default_similarity=np.asarray(aam.default_similarity, float))
    model.meta_ = meta
    return model


def plot_trajectories(real, predicted, path, *, index=0, fps=25.0, label=None, title=None):
    """A Figure 6 style plot: a real against a synthesised parameter trajectory over an
    utterance, written as PNG (atomic).

    Parameters
    ----------
    real, predicted : np.ndarray [shape=(T, K)] or (T,)  visual parameters of one clip
    index : int  the column to plot
    """

    import matplotlib  # deferred: heavy (CONTRIBUTING.md, "Imports")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: heavy (CONTRIBUTING.md, "Imports")
    real = np.asarray(real, float)
    predicted = np.asarray(predicted, float)
    r = real[:, index] if real.ndim == 2 else real
    p = predicted[:, index] if predicted.ndim == 2 else predicted
    t = np.arange(len(r)) / fps
    fig, ax = plt.subplots(figsize=(6.4, 3.2), dpi=110)
    ax.plot(t, r, "k-", lw=1.5, label="tracked (real)")
    ax.plot(t, p, "r--", lw=1.5, label="synthesised (linear map)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(label or f"visual parameter {index}")
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("." + path.stem + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path

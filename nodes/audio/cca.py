"""Canonical correlation analysis, closed form, and the paper's Figure 5 analysis.

Why not ``sklearn.cross_decomposition.CCA``: scikit-learn fits CCA with NIPALS, an iterative
power method run once per component with deflation of the data matrices in between
(``max_iter``, ``tol``, a ConvergenceWarning when it stops early). Each component costs several
passes over the full (N, p) and (N, q) matrices, and without regularisation the problem is
ill-posed when N < p + q (every first canonical correlation is 1 and NIPALS wanders). This
implementation solves the same problem exactly and in closed form: one pass over the data to
form the covariances, ridge regularisation of the two auto-covariances (relative to their mean
variance, so it is scale free), whitening by their inverse square roots (``eigh``, which unlike
Cholesky degrades gracefully on near-singular matrices) and one SVD of the small (p, q)
whitened cross-covariance, whose singular values are all the canonical correlations at once.
For Figure 5 (thousands of fits on small samples) that is orders of magnitude faster
(``benchmarks/bench_audio.py`` reports the ratio as ``cca_speedup_vs_sklearn``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from facegraph.runtime import InputError

from ..constraints import Interval, validate_params


def _inv_sqrt(C):
    w, V = np.linalg.eigh(C)
    w = np.maximum(w, w.max() * 1e-12 if w.max() > 0 else 1e-12)
    return (V / np.sqrt(w)) @ V.T


def _check_xy(X, Y, where="CCA"):
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    if X.ndim == 1:
        X = X[:, None]
    if Y.ndim == 1:
        Y = Y[:, None]
    if X.ndim != 2 or Y.ndim != 2 or len(X) != len(Y):
        raise InputError(f"{where}: X and Y must be (N, p) and (N, q) with the same N, got "
                         f"{X.shape} and {Y.shape}")
    if len(X) < 2:
        raise InputError(f"{where}: need at least 2 samples, got {len(X)}")
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise InputError(f"{where}: X or Y contains NaN or infinite values")
    return X, Y


class CCA:
    """Regularised canonical correlation analysis (closed form: whitening + SVD).

    Parameters
    ----------
    n_components : int or None
        Canonical pairs to keep (default ``min(p, q)``).
    reg : float >= 0
        Ridge added to each auto-covariance, as a fraction of its mean variance
        (``C + reg * trace(C) / p * I``).
    scale : bool
        Standardise each column first (then ``reg`` is relative to unit variances).

    Attributes
    ----------
    x_mean_, y_mean_ : (p,), (q,)
    x_scale_, y_scale_ : (p,), (q,)  column scales used (ones when ``scale`` is False)
    x_weights_ : (p, k)  canonical weights: ``u = ((X - x_mean_) / x_scale_) @ x_weights_``
    y_weights_ : (q, k)
    correlations_ : (k,)  canonical correlations, decreasing, in [0, 1]
    """

    _parameter_constraints = {"n_components": [Interval(int, 1, None), None],
                              "reg": [Interval(float, 0, 10)],  # x the mean variance
                              "scale": [bool]}

    def __init__(self, n_components=None, *, reg=1e-3, scale=True):
        self.n_components = n_components
        self.reg = reg
        self.scale = scale

    def fit(self, X, Y):
        validate_params(self)
        X, Y = _check_xy(X, Y)
        p, q = X.shape[1], Y.shape[1]
        k = min(p, q) if self.n_components is None else int(self.n_components)
        if k > min(p, q):  # the bound the data sets
            raise InputError(f"CCA: n_components must be in [1, {min(p, q)}], got "
                             f"{self.n_components}")
        self.x_mean_, self.y_mean_ = X.mean(0), Y.mean(0)
        Xc, Yc = X - self.x_mean_, Y - self.y_mean_
        if self.scale:
            sx, sy = Xc.std(0), Yc.std(0)
            self.x_scale_ = np.where(sx > 1e-12, sx, 1.0)
            self.y_scale_ = np.where(sy > 1e-12, sy, 1.0)
        else:
            self.x_scale_, self.y_scale_ = np.ones(p), np.ones(q)
        Xc, Yc = Xc / self.x_scale_, Yc / self.y_scale_
        n = len(X) - 1
        Cxx, Cyy, Cxy = Xc.T @ Xc / n, Yc.T @ Yc / n, Xc.T @ Yc / n
        Cxx += (self.reg * max(np.trace(Cxx) / p, 1e-12)) * np.eye(p)
        Cyy += (self.reg * max(np.trace(Cyy) / q, 1e-12)) * np.eye(q)
        Kx, Ky = _inv_sqrt(Cxx), _inv_sqrt(Cyy)
        U, s, Vt = np.linalg.svd(Kx @ Cxy @ Ky, full_matrices=False)
        # Sign convention (like sklearn's _svd_flip_1d): the largest |x weight| is positive.
        Wx, Wy = Kx @ U[:, :k], Ky @ Vt[:k].T
        flip = np.sign(Wx[np.argmax(np.abs(Wx), axis=0), np.arange(k)])
        flip[flip == 0] = 1
        self.x_weights_, self.y_weights_ = Wx * flip, Wy * flip
        self.correlations_ = np.clip(s[:k], 0.0, 1.0)
        return self

    def _check_fitted(self):
        if not hasattr(self, "x_weights_"):
            raise InputError("CCA: call fit() before transform()")

    def transform(self, X, Y=None):
        """Canonical variates ``U = X~ @ x_weights_`` (and ``V`` for ``Y``): (N, k)."""
        self._check_fitted()
        U = ((np.asarray(X, dtype=np.float64) - self.x_mean_) / self.x_scale_) @ self.x_weights_
        if Y is None:
            return U
        V = ((np.asarray(Y, dtype=np.float64) - self.y_mean_) / self.y_scale_) @ self.y_weights_
        return U, V

    def fit_transform(self, X, Y):
        return self.fit(X, Y).transform(X, Y)


def _whiten(X, reg):
    """Centred, standardised ``X`` times the inverse square root of its regularised
    covariance: (N, p) with (regularised) identity covariance."""
    X = X - X.mean(0)
    sd = X.std(0)
    X = X / np.where(sd > 1e-12, sd, 1.0)
    C = X.T @ X / (len(X) - 1)
    C += reg * max(np.trace(C) / X.shape[1], 1e-12) * np.eye(X.shape[1])
    return X @ _inv_sqrt(C)


def first_canonical_correlation(X, Y, *, reg=1e-3, Y_white=None):
    """The largest canonical correlation of ``X`` (N, p) and ``Y`` (N, q) (standardised,
    regularised as :class:`CCA`): the spectral norm of the whitened cross-covariance, without
    forming the weights. ``Y_white``: ``Y`` already whitened (reused across feature sets)."""
    X, Y = _check_xy(X, Y, "first_canonical_correlation")
    Yw = _whiten(Y, reg) if Y_white is None else Y_white
    M = _whiten(X, reg).T @ Yw / (len(X) - 1)
    return float(min(1.0, np.linalg.norm(M, 2)))


FIGURE5_SIZES = (25, 50, 100, 200, 300, 500, 750, 1000, 1500, 2000, 3000)


def correlation_vs_frames(features, Y, *, sizes=FIGURE5_SIZES, n_draws=100, seed=0, reg=1e-3,
                          progress=None):
    """The paper's Figure 5: first canonical correlation against the number of frames drawn.

    For each sample size n and each of ``n_draws`` draws, the same n frames (drawn at random
    without replacement from the N available) are used for every feature set, so the sets are
    compared on identical data.

    Parameters
    ----------
    features : dict kind -> np.ndarray [shape=(N, D_kind)]  audio features, rows = frames
    Y : np.ndarray [shape=(N, q)]  the visual parameters of the same frames
    sizes : sequence of int  sample sizes (those above N are skipped)
    n_draws : int  draws per size
    seed : int

    Returns
    -------
    dict with ``sizes`` (n_sizes,), and per kind ``{kind: {"mean": (n_sizes,), "sd": ...}}``
    under ``"kinds"``.
    """
    Y = np.asarray(Y, dtype=np.float64)
    N = len(Y)
    for k, X in features.items():
        if len(X) != N:
            raise InputError(f"correlation_vs_frames: {k} has {len(X)} rows, Y has {N}")
    sizes = [int(s) for s in sizes if 2 <= int(s) <= N]
    if not sizes:
        raise InputError(f"correlation_vs_frames: no sample size fits the {N} frames available")
    rng = np.random.default_rng(seed)
    vals = {k: np.zeros((len(sizes), n_draws)) for k in features}
    for i, n in enumerate(sizes):
        for d in range(n_draws):
            idx = rng.choice(N, size=n, replace=False)
            Yw = _whiten(Y[idx], reg)  # the same for every feature set: whiten once
            for k, X in features.items():
                vals[k][i, d] = first_canonical_correlation(X[idx], Y[idx], reg=reg, Y_white=Yw)
        if progress is not None:
            progress(i + 1, len(sizes))
    return {"sizes": np.asarray(sizes),
            "kinds": {k: {"mean": v.mean(1), "sd": v.std(1)} for k, v in vals.items()}}


def figure5_table(result):
    """Rows ``(n_frames, kind, mean, sd)`` of :func:`correlation_vs_frames` as a Table (dict of
    equal-length columns)."""
    rows = [(int(n), k, float(v["mean"][i]), float(v["sd"][i]))
            for k, v in result["kinds"].items() for i, n in enumerate(result["sizes"])]
    return {"n_frames": np.array([r[0] for r in rows]), "kind": [r[1] for r in rows],
            "mean_corr": np.array([r[2] for r in rows]), "sd_corr": np.array([r[3] for r in rows])}


def write_figure5(result, csv_path=None, png_path=None, title="GRID s1"):
    """Write the Figure 5 CSV and/or PNG (matplotlib, Agg) atomically; returns the paths."""
    written = []
    if csv_path:
        table = figure5_table(result)
        lines = ["n_frames,kind,mean_first_canonical_corr,sd"]
        lines += [f"{n},{k},{m:.6f},{s:.6f}" for n, k, m, s in
                  zip(table["n_frames"], table["kind"], table["mean_corr"], table["sd_corr"])]
        path = Path(csv_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name("." + path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        os.replace(tmp, path)
        written.append(path)
    if png_path:
        import matplotlib  # deferred: heavy (CONTRIBUTING.md, "Imports")
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # deferred: heavy (CONTRIBUTING.md, "Imports")
        fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
        for k, v in result["kinds"].items():
            ax.errorbar(result["sizes"], v["mean"], yerr=v["sd"], marker="o", ms=3,
                        capsize=2, label=k)
        ax.set_xscale("log")
        ax.set_xlabel("frames drawn at random")
        ax.set_ylabel("first canonical correlation (mean of draws, +-1 sd)")
        ax.set_title(f"Audio features vs AAM parameters ({title})")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        written.append(_save_fig(fig, png_path))
        plt.close(fig)
    return written


def _save_fig(fig, png_path):
    path = Path(png_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("." + path.stem + ".tmp.png")
    fig.savefig(tmp)
    os.replace(tmp, path)
    return path

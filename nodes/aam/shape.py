"""Statistical shape and appearance models: principal components without a (D, D) covariance.

The geometry (similarities, Procrustes, triangulation, warps) is ``facegraph.nodes.geometry``.
"""

from __future__ import annotations

import numpy as np

from facegraph.runtime import InputError

from ..geometry import apply_similarity, check_shapes, fit_similarity, invert_similarity

__all__ = ["pca", "project_shape"]


def project_shape(shape_mean, shape_modes, landmarks):
    """Pose and shape parameters of frame landmarks in a shape model.

    The similarity that places the mean on the points is fitted (linear least squares), then
    undone; exact when the modes are orthogonal to the similarity directions of the mean, as an
    AAM's are.

    Parameters
    ----------
    shape_mean : np.ndarray [shape=(n_points, 2)]
    shape_modes : np.ndarray [shape=(n_shape, 2 * n_points)] orthonormal rows
    landmarks : np.ndarray [shape=(T, n_points, 2) or (n_points, 2)]
        Points in any frame (pixels).

    Returns
    -------
    sim : np.ndarray [shape=(T, 4)]
    p : np.ndarray [shape=(T, n_shape)]
    """
    s0 = np.asarray(shape_mean, dtype=np.float64)
    L = check_shapes(landmarks, "landmarks", len(s0))
    sim = fit_similarity(s0, L)
    ref = apply_similarity(invert_similarity(sim), L)
    return sim, (ref.reshape(len(L), -1) - s0.ravel()) @ np.asarray(shape_modes, np.float64).T


def pca(X, *, variance=0.98, max_modes=None, dtype=np.float32):
    """Principal components of the rows of ``X`` without an (D, D) covariance when N < D.

    With N samples of dimension D, the eigenvectors come from the smaller of the (N, N) Gram
    matrix ``Xc Xc^T`` (mapped back by ``Xc^T``) and the (D, D) covariance, so memory is
    O(N D + min(N, D)^2), in ``dtype``.

    Parameters
    ----------
    X : np.ndarray [shape=(N, D)]
    variance : float in (0, 1]
        Keep the fewest modes explaining this fraction of the variance ...
    max_modes : int or None
        ... but no more than this.

    Returns
    -------
    mean : np.ndarray [shape=(D,)]
    modes : np.ndarray [shape=(k, D)] orthonormal rows
    eigenvalues : np.ndarray [shape=(k,)] variance of each mode (per sample, ``/ (N - 1)``)
    total_variance : float
    """
    X = np.asarray(X, dtype=dtype)
    N, D = X.shape
    if N < 2:
        raise InputError(f"PCA needs at least 2 samples, got {N}")
    mean = X.mean(0)
    Xc = X - mean

    def n_keep(ev):
        ev = ev / (N - 1)
        k = int(np.searchsorted(np.cumsum(ev) / ev.sum(), min(variance, 1.0) - 1e-12) + 1)
        return min(k, len(ev)) if max_modes is None else min(k, len(ev), int(max_modes))

    if N <= D:
        G = (Xc @ Xc.T).astype(np.float64)
        ev, U = np.linalg.eigh(G)
        ev, U = ev[::-1], U[:, ::-1]
        keep = ev > ev[0] * 1e-10
        ev, U = ev[keep], U[:, keep]
        k = n_keep(ev)
        # map back only the kept eigenvectors: (k, D), never (N, D)
        modes = (U[:, :k].T.astype(dtype) @ Xc) / np.sqrt(ev[:k])[:, None].astype(dtype)
    else:
        C = (Xc.T @ Xc).astype(np.float64)
        ev, V = np.linalg.eigh(C)
        ev, V = ev[::-1], V[:, ::-1]
        keep = ev > ev[0] * 1e-10
        ev, V = ev[keep], V[:, keep]
        k = n_keep(ev)
        modes = V[:, :k].T.astype(dtype)
    del Xc
    ev = ev / (N - 1)
    total = float(ev.sum())
    # re-orthonormalise (float32 round-off of the Gram route)
    q, r = np.linalg.qr(modes.T.astype(np.float64))
    modes = (q * np.sign(np.diag(r))).T.astype(dtype)
    return mean, modes, ev[:k], total

"""Shape geometry: similarity transforms, generalised Procrustes, PCA, triangulation.

Shapes are arrays of points ``(..., n_points, 2)`` holding ``x, y`` in pixels. A similarity is
the 4-vector ``(a, b, tx, ty)`` mapping a point ``u`` to ``[[a, -b], [b, a]] @ u + (tx, ty)``
(``a = s cos(theta)``, ``b = s sin(theta)``), the AAMParams layout's first four entries.
"""

from __future__ import annotations

import numpy as np

from facegraph.runtime import InputError

__all__ = [
    "apply_similarity", "fit_similarity", "invert_similarity", "generalized_procrustes",
    "similarity_basis", "pca", "delaunay", "check_shapes",
]


def check_shapes(shapes, name="landmarks", n_points=None):
    """``shapes`` as float64 ``(N, n_points, 2)``; :class:`InputError` naming ``name`` when the
    shape is wrong or a value is not finite."""
    arr = np.asarray(shapes, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 2:
        raise InputError(f"{name}: expected shape (N, n_points, 2), got {np.shape(shapes)}")
    if n_points is not None and arr.shape[1] != n_points:
        raise InputError(f"{name}: expected {n_points} points, got {arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return arr


def apply_similarity(sim, points):
    """Map ``points`` (..., n, 2) by similarities ``sim`` (..., 4); broadcasting over the
    leading axes."""
    sim = np.asarray(sim, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    a, b, tx, ty = (sim[..., i, None] for i in range(4))
    x, y = points[..., 0], points[..., 1]
    return np.stack([a * x - b * y + tx, b * x + a * y + ty], axis=-1)


def invert_similarity(sim):
    """The inverse similarity (..., 4)."""
    sim = np.asarray(sim, dtype=np.float64)
    a, b, tx, ty = (sim[..., i] for i in range(4))
    d = a * a + b * b
    ia, ib = a / d, -b / d
    return np.stack([ia, ib, -(ia * tx - ib * ty), -(ib * tx + ia * ty)], axis=-1)


def fit_similarity(src, dst):
    """Least-squares similarity mapping ``src`` onto ``dst``.

    Parameters
    ----------
    src : np.ndarray [shape=(n, 2) or (T, n, 2)]
    dst : np.ndarray [shape=(T, n, 2) or (n, 2)]

    Returns
    -------
    sim : np.ndarray [shape=(T, 4) or (4,)]
        ``(a, b, tx, ty)`` minimising ``||A src + t - dst||^2``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    single = src.ndim == 2 and dst.ndim == 2
    # Complex numbers make the 2-D similarity fit a 1-D linear regression: dst = c src + t.
    zs = src[..., 0] + 1j * src[..., 1]
    zd = dst[..., 0] + 1j * dst[..., 1]
    ms, md = zs.mean(-1, keepdims=True), zd.mean(-1, keepdims=True)
    cs, cd = zs - ms, zd - md
    c = (np.conj(cs) * cd).sum(-1) / np.maximum((np.abs(cs) ** 2).sum(-1), 1e-12)
    t = md[..., 0] - c * ms[..., 0]
    out = np.stack(np.broadcast_arrays(c.real, c.imag, t.real, t.imag), axis=-1)
    return out if not single else out.reshape(4)


def generalized_procrustes(shapes, n_iter=20, tol=1e-9):
    """Generalised Procrustes alignment.

    Parameters
    ----------
    shapes : np.ndarray [shape=(N, n, 2)]

    Returns
    -------
    aligned : np.ndarray [shape=(N, n, 2)]
        Every shape mapped by a similarity onto the mean (centred at 0, unit Frobenius norm).
    mean : np.ndarray [shape=(n, 2)]
    sims : np.ndarray [shape=(N, 4)]
        The similarity taking each *original* shape onto its aligned version.
    """
    shapes = check_shapes(shapes, "shapes")
    mean = shapes[0] - shapes[0].mean(0)
    mean /= np.linalg.norm(mean)
    for _ in range(n_iter):
        sims = fit_similarity(shapes, mean[None])
        aligned = apply_similarity(sims, shapes)
        new = aligned.mean(0)
        new -= new.mean(0)
        new /= np.linalg.norm(new)
        # keep the mean's orientation fixed (the first shape's), so it cannot drift
        new = apply_similarity(fit_similarity(new, mean), new)
        new /= np.linalg.norm(new - new.mean(0))
        done = np.linalg.norm(new - mean) < tol
        mean = new
        if done:
            break
    sims = fit_similarity(shapes, mean[None])
    return apply_similarity(sims, shapes), mean, sims


def similarity_basis(mean):
    """Orthonormal basis (4, 2n) of the similarity transforms' tangent space at ``mean`` (n, 2):
    scale, rotation, x and y translation (Matthews & Baker 2004, section 4.3)."""
    mean = np.asarray(mean, dtype=np.float64)
    n = len(mean)
    rot = np.stack([-mean[:, 1], mean[:, 0]], axis=1)
    tx = np.tile([1.0, 0.0], n)
    ty = np.tile([0.0, 1.0], n)
    q, _ = np.linalg.qr(np.stack([mean.ravel(), rot.ravel(), tx, ty], axis=1))
    return q.T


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


def delaunay(points):
    """Delaunay triangles (n_tri, 3) int of ``points`` (n, 2), counter-clockwise in x-right,
    y-down image coordinates dropped of degenerate (zero-area) triangles."""
    from scipy.spatial import Delaunay
    tri = Delaunay(np.asarray(points, dtype=np.float64)).simplices.astype(np.int64)
    p = np.asarray(points)[tri]
    area = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
            - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))
    tri = tri[np.abs(area) > 1e-9]
    flip = area[np.abs(area) > 1e-9] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri

"""Non-rigid structure from motion: a 3D shape basis and per-frame poses from tracked 2D shapes.

Model (scaled orthographic camera, per frame t, points j)::

    x_tj = s_t * R_t[:2] @ (mean_j + sum_k c_tk * modes_kj) + d_t

Method (:class:`NRSfM`), prior-free by default:

1. **Rigid start.** Tomasi-Kanade factorisation of the centred 2T x P measurement matrix
   (rank 3) with the metric upgrade (the symmetric G = Q Q^T that makes each frame's two rows
   orthogonal and of equal length, linear least squares), giving rotations and a rigid shape.
   The depth-reversal ambiguity is resolved against the generic face (the nose points to the
   camera), and the world frame is turned to face the camera.
2. **Non-rigid refinement** by alternating least squares (in the manner of Torresani et al.
   2001 and Paladini et al. 2009's metric projection), adding modes one at a time, each
   initialised from the leading component of the back-projected residual:
   coefficients given poses and basis (per-frame least squares), mean and modes given poses
   and coefficients (one least-squares solve shared by all points: the design does not depend
   on the point), then poses given shapes (affine least squares projected onto scaled
   orthonormal rows). After each sweep the deformations are re-expressed in orthonormal modes
   (PCA of the per-frame deformations) to remove the gauge freedom.
3. **Priors.** ``prior="regularise"`` pulls the mean shape towards the generic mesh's 68
   mapped vertices (similarity-aligned each sweep) with weight ``prior_weight``.
   When the rotations are too small for the rigid factorisation to see depth, ``"regularise"``
   starts from the generic face posed on every frame instead of falling back.
   ``prior="rigid"``, and the automatic fallback when there are too few frames or too little
   head rotation to see depth, takes the depth from the generic mesh: the 3D mean is the mean
   2D shape with the generic face's depth, the modes are the in-plane (2D) deformation modes.

``init="dai"`` starts step 2 from Dai, Li & He's (2012) prior-free rotation recovery instead
of the rigid factorisation (:func:`dai_rotations`: the rank-3 PSD corrective matrix of the
rank-3K factorisation, found by alternating projections rather than their trace-norm SDP).
It matters when deformations are large enough to make the rigid metric upgrade degenerate.
Shapes are then refined by the alternation above, not by Dai's nuclear-norm shape step, and
Xiao, Chai & Kanade's closed form (basis constraints) is not implemented. Accuracy on
synthetic ground truth is measured in ``benchmarks/bench_3d.py``.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
from threadpoolctl import threadpool_limits

from facegraph.runtime import InputError

from ..constraints import Interval, Options, validate_params
from ..geometry import apply_similarity, procrustes_error, umeyama
from .dense import load_face_mesh

PRIORS = ("none", "regularise", "rigid")
INITS = ("rigid", "dai")


class NRSfMWarning(UserWarning):
    """NRSfM fell back to the rigid prior (the message names the reason)."""


def _polar_rows(M):
    """Scales and the nearest matrices with orthonormal rows: M (..., 2, 3) -> (...,), (..., 2, 3)."""
    U, S, Vt = np.linalg.svd(M, full_matrices=False)
    return S.mean(-1), U @ Vt


def _complete(R2):
    """Rotations (..., 3, 3) from their first two (orthonormal) rows (..., 2, 3)."""
    return np.concatenate([R2, np.cross(R2[..., 0, :], R2[..., 1, :])[..., None, :]], axis=-2)


def rotation_spread_deg(rotations):
    """Angles (degrees) between each frame's viewing direction and the mean direction.

    Parameters
    ----------
    rotations : np.ndarray [shape=(T, 3, 3)]

    Returns
    -------
    np.ndarray [shape=(T,)]
    """
    z = rotations[:, 2, :]
    m = z.mean(0)
    m /= np.linalg.norm(m)
    return np.degrees(np.arccos(np.clip(z @ m, -1, 1)))


def rigid_factorisation(W):
    """Tomasi-Kanade factorisation with the metric upgrade.

    Parameters
    ----------
    W : np.ndarray [shape=(T, P, 2)]
        Centred 2D shapes (each frame's centroid at 0).

    Returns
    -------
    rotations : (T, 3, 3)
    scales : (T,)
    shape : (P, 3)
    ok : bool
        False when the metric upgrade is degenerate (G not positive definite: too little
        rotation to see depth).
    """
    T, P, _ = W.shape
    Wm = W.transpose(0, 2, 1).reshape(2 * T, P)
    U, S, Vt = np.linalg.svd(Wm, full_matrices=False)
    Mh = U[:, :3] * np.sqrt(S[:3])
    Bh = np.sqrt(S[:3])[:, None] * Vt[:3]
    a, b = Mh[0::2], Mh[1::2]

    def row(u, v):  # coefficients of u^T G v in the 6 unknowns of symmetric G
        return np.stack([u[:, 0] * v[:, 0], u[:, 1] * v[:, 1], u[:, 2] * v[:, 2],
                         u[:, 0] * v[:, 1] + u[:, 1] * v[:, 0],
                         u[:, 0] * v[:, 2] + u[:, 2] * v[:, 0],
                         u[:, 1] * v[:, 2] + u[:, 2] * v[:, 1]], axis=1)

    A = np.vstack([row(a, a) - row(b, b), row(a, b)])
    g = np.linalg.svd(A)[2][-1]
    G = np.array([[g[0], g[3], g[4]], [g[3], g[1], g[5]], [g[4], g[5], g[2]]])
    norm = (row(a, a) + row(b, b)) @ g / 2
    G /= np.mean(norm)
    w, V = np.linalg.eigh(G)
    ok = bool(w.min() > 1e-6 * w.max())
    Q = V * np.sqrt(np.clip(w, 1e-6 * w.max(), None))
    M = Mh @ Q
    shape = (np.linalg.inv(Q) @ Bh).T
    scales, R2 = _polar_rows(M.reshape(T, 2, 3))
    return _complete(R2), scales, shape, ok


def _sym_coefficients(u, v):
    """Rows c with ``c @ q = u_t^T Q v_t`` for each t, q the upper triangle of symmetric Q.
    u, v (T, r) -> (T, r (r + 1) / 2)."""
    r = u.shape[1]
    iu = np.triu_indices(r)
    outer = u[:, :, None] * v[:, None, :]
    c = (outer + outer.transpose(0, 2, 1))[:, iu[0], iu[1]]
    c[:, iu[0] == iu[1]] /= 2
    return c


def dai_rotations(W, n_bases, *, n_iter=300):
    """Per-frame rotations from the rank-3K factorisation alone (Dai, Li & He 2012).

    The first column triple g (3K x 3) of the corrective matrix satisfies the orthonormality
    constraints of every frame through Q = g g^T (PSD, rank 3). Dai et al. find Q by a
    trace-norm SDP; here (no convex solver in the dependencies) by alternating projections
    between the affine set of the linear constraints (with a scale normalisation) and the
    rank-3 PSD matrices, started from the least-norm solution.

    Parameters
    ----------
    W : np.ndarray [shape=(T, P, 2)]
        Centred 2D shapes.
    n_bases : int
        K: rank 3K of the measurement matrix (mean + modes).

    Returns
    -------
    rotations : (T, 3, 3), scales : (T,), residual : float (constraint residual)
    """
    T, P, _ = W.shape
    r = 3 * n_bases
    Wm = W.transpose(0, 2, 1).reshape(2 * T, P)
    U, S, _ = np.linalg.svd(Wm, full_matrices=False)
    Mh = U[:, :r] * np.sqrt(S[:r])
    a, b = Mh[0::2], Mh[1::2]
    caa, cbb = _sym_coefficients(a, a), _sym_coefficients(b, b)
    C = np.vstack([caa - cbb, _sym_coefficients(a, b), ((caa + cbb) / 2).mean(0)])
    d = np.zeros(len(C))
    d[-1] = 1.0
    Cp = np.linalg.pinv(C)
    iu = np.triu_indices(r)
    q = Cp @ d
    for _ in range(n_iter):
        q = q - Cp @ (C @ q - d)                       # onto {C q = d}
        Q = np.zeros((r, r))
        Q[iu] = q
        Q = Q + Q.T - np.diag(np.diag(Q))
        w, V = np.linalg.eigh(Q)                       # onto rank-3 PSD
        w3 = np.clip(w[-3:], 0, None)
        q = ((V[:, -3:] * w3) @ V[:, -3:].T)[iu]
    g = V[:, -3:] * np.sqrt(w3)
    scales, R2 = _polar_rows((Mh @ g).reshape(T, 2, 3))
    return _complete(R2), scales, float(np.linalg.norm(C @ q - d))


def _poses(shapes, W):
    """Per-frame scaled-orthographic poses: affine least squares ``W_t ~ S_t M_t^T``, projected
    onto scaled orthonormal rows. shapes (T, P, 3), W (T, P, 2) -> rotations (T, 3, 3), scales."""
    StS = np.einsum("tpd,tpe->tde", shapes, shapes)
    StW = np.einsum("tpd,tpi->tdi", shapes, W)
    M = np.linalg.solve(StS, StW).transpose(0, 2, 1)                            # (T, 2, 3)
    scales, R2 = _polar_rows(M)
    return _complete(R2), scales


class NRSfM:
    """Non-rigid structure from motion (see the module docstring for the method).

    Parameters
    ----------
    n_modes : int >= 0
        Number of 3D deformation modes K.
    prior : {"none", "regularise", "rigid"}
        See the module docstring.
    prior_weight : float >= 0
        Weight of the generic-mesh prior on the mean shape (``"regularise"``), relative to the
        whole data term (it is multiplied by the number of frames).
    prior_shape : np.ndarray [shape=(P, 3)] or None
        The generic 3D face at the landmarks (x, y down, z to the camera); default: the
        generic mesh's mapped vertices (:func:`facegraph.nodes.aam.dense.load_face_mesh`).
    init : {"rigid", "dai"}
        Starting rotations: the rigid factorisation, or :func:`dai_rotations` (Dai, Li & He's
        prior-free rotation recovery from the rank-3K factorisation).
    n_iter : int
        Alternation sweeps of the last stage (earlier stages, one per added mode, run at most
        15).
    tol : float
        Stop a stage when the RMS reprojection error improves by less than ``tol`` (relative).
    min_frames : int or None
        Fewer frames fall back to the rigid prior (default ``max(10, 3 * (n_modes + 1))``).
    min_rotation_deg : float
        Fall back to the rigid prior when the 90th percentile of the viewing-direction spread
        (rigid factorisation) is below this.
    ridge : float
        Small Tikhonov term on the modes (stabilises the alternation).

    Attributes
    ----------
    mean_ : (P, 3) mean 3D shape, centred, data units (pixels)
    modes_ : (K, P, 3) orthonormal deformation modes (unit Frobenius norm each)
    coefs_ : (T, K) per-frame coefficients
    rotations_ : (T, 3, 3), scales_ : (T,), translations_ : (T, 2)
    shapes_ : (T, P, 3) per-frame 3D shapes (property)
    x2d_ : (T, P, 2) the 2D shapes fitted
    rms_px_ : float, RMS reprojection error in data units
    fallback_ : str or None, why the rigid prior was used
    info_ : dict, JSON-able summary
    """

    _parameter_constraints = {
        "n_modes": [Interval(int, 0, None)],
        "prior": [Options(*PRIORS)],
        "prior_weight": [Interval(float, 0, None)],
        "init": [Options(*INITS)],
        "n_iter": [Interval(int, 1, None)],
        "tol": [Interval(float, 0, None)],
        "min_frames": [Interval(int, 2, None), None],
        "min_rotation_deg": [Interval(float, 0, 90)],
        "ridge": [Interval(float, 0, None)],
    }

    def __init__(self, n_modes=5, *, prior="none", prior_weight=0.005, prior_shape=None,
                 init="rigid", n_iter=60, tol=1e-4, min_frames=None, min_rotation_deg=5.0,
                 ridge=1e-6):
        self.n_modes = n_modes
        self.init = init
        self.prior = prior
        self.prior_weight = prior_weight
        self.prior_shape = prior_shape
        self.n_iter = n_iter
        self.tol = tol
        self.min_frames = min_frames
        self.min_rotation_deg = min_rotation_deg
        self.ridge = ridge

    # ---------------------------------------------------------------------------------------
    def _validate(self, X):
        validate_params(self)
        X = np.asarray(X, float)
        if X.ndim != 3 or X.shape[2] != 2 or X.shape[1] < 4:
            raise InputError(f"NRSfM: expected 2D shapes (T, n_points, 2), got {X.shape}")
        if not np.isfinite(X).all():
            raise InputError("NRSfM: the 2D shapes contain NaN or infinite values")
        prior = self.prior_shape
        if prior is None:
            prior = load_face_mesh(n_landmarks=X.shape[1]).landmarks
        prior = np.asarray(prior, float)
        if prior.shape != (X.shape[1], 3):
            raise InputError(f"NRSfM: prior_shape is {prior.shape}, expected ({X.shape[1]}, 3)")
        return X, prior

    def fit(self, X):
        """Fit to tracked 2D shapes.

        Parameters
        ----------
        X : np.ndarray [shape=(T, P, 2)]
            2D shapes in pixels (y down), one per frame.

        Returns
        -------
        self
        """
        # Small matrices: BLAS threads only contend (5x slower on a busy 2-core machine).

        with threadpool_limits(1):
            return self._fit(X)

    def _fit(self, X):
        X, prior = self._validate(X)
        T, P, _ = X.shape
        self.x2d_ = X
        K = int(self.n_modes)
        self.translations_ = X.mean(1)
        W = X - self.translations_[:, None]
        self.fallback_ = None
        self.init_ = None
        min_frames = self.min_frames or max(10, 3 * (K + 1))
        reason = None
        if self.prior == "rigid":
            reason = "prior='rigid' was asked for"
        elif T < min_frames:
            reason = f"too few frames ({T} < {min_frames}) to recover 3D"
        else:
            self.init_ = "rigid factorisation"
            if self.init == "dai" and K > 0:
                rots, scales, _ = dai_rotations(W, K + 1)
                # the rigid shape that best explains the images under these poses
                Rs = (scales[:, None, None] * rots[:, :2, :]).reshape(2 * T, 3)
                shape = np.linalg.lstsq(Rs, W.transpose(0, 2, 1).reshape(2 * T, P),
                                        rcond=None)[0].T
                ok = True
                self.init_ = "Dai, Li & He rotations"
            else:
                rots, scales, shape, ok = rigid_factorisation(W)
            spread = float(np.percentile(rotation_spread_deg(rots), 90)) if ok else 0.0
            if not ok:
                reason = ("too little head rotation: the rigid metric upgrade is degenerate "
                          "(depth is not observable)")
            elif spread < self.min_rotation_deg:
                reason = (f"too little head rotation (90th percentile {spread:.1f} deg < "
                          f"min_rotation_deg {self.min_rotation_deg})")
        if reason is not None and self.prior == "regularise" and T >= min_frames:
            # The generic face supplies the depth the rotations cannot: start from it.
            rots, scales, shape = self._init_from_prior(W, prior)
            self.init_ = f"generic face ({reason})"
            reason = None
        if reason is not None:
            if self.prior != "rigid":
                warnings.warn(f"NRSfM falls back to the rigid prior: {reason}", NRSfMWarning,
                              stacklevel=2)
            self.fallback_ = reason
            self._fit_rigid_prior(W, prior, K)
        else:
            self._fit_nonrigid(W, rots, scales, shape, prior, K)
        self.rms_px_ = float(np.sqrt(np.mean((self.reproject() - X) ** 2)))
        self.info_ = {"method": "rigid prior" if self.fallback_ else "alternating NRSfM",
                      "prior": self.prior, "fallback": self.fallback_, "n_frames": T,
                      "init": None if self.fallback_ else self.init_,
                      "n_points": P, "n_modes": int(len(self.modes_)),
                      "rms_px": self.rms_px_,
                      "rotation_spread_deg_p90": float(np.percentile(
                          rotation_spread_deg(self.rotations_), 90))}
        return self

    # ---------------------------------------------------------------------------------------
    def _orient(self, shape, prior):
        """(Rg, flip): the rotation turning ``shape`` to face the camera like ``prior``, and
        whether depth must be reversed first (the factorisation's reflection ambiguity)."""
        best = None
        for flip in (False, True):
            S = shape * [1, 1, -1] if flip else shape
            sim = umeyama(S, prior)
            err = np.linalg.norm(apply_similarity(sim, S) - prior)
            if best is None or err < best[0]:
                best = (err, sim.rotation, flip)
        return best[1], best[2]

    @staticmethod
    def _init_from_prior(W, prior):
        """Rotations, scales and a rigid shape from the generic face posed on each frame."""
        s, R, _ = umeyama(prior[:, :2], W.mean(0))
        R3 = np.eye(3)
        R3[:2, :2] = R
        shape = s * (prior - prior.mean(0)) @ R3.T
        rots, scales = _poses(np.broadcast_to(shape, (len(W),) + shape.shape), W)
        return rots, scales, shape

    def _fit_nonrigid(self, W, rots, scales, shape, prior, K):
        T, P, _ = W.shape
        Rg, flip = self._orient(shape, prior)
        D = np.diag([1.0, 1.0, -1.0]) if flip else np.eye(3)
        # x = s R S = s (R D Rg^T)(Rg D S): new shape Rg D S, new rotation R D Rg^T.
        shape = shape @ D @ Rg.T
        rots = np.einsum("tij,jk->tik", rots, D @ Rg.T)
        rots = _complete(rots[:, :2])
        mean = shape - shape.mean(0)
        modes = np.zeros((0, P, 3))
        coefs = np.zeros((T, 0))
        state = [mean, modes, coefs, rots, scales]
        state = self._alternate(W, *state, prior)
        for k in range(K):
            mean, modes, coefs, rots, scales = state
            # New mode: leading component of the residuals back-projected into 3D.
            res = W - self._project(mean, modes, coefs, rots, scales)
            back = np.einsum("tpi,tij->tpj", res, rots[:, :2, :]) / scales[:, None, None]
            U, S, Vt = np.linalg.svd(back.reshape(T, -1), full_matrices=False)
            new = Vt[0].reshape(1, P, 3)
            modes = np.concatenate([modes, new])
            coefs = np.column_stack([coefs, U[:, 0] * S[0]])
            # intermediate stages only need to settle roughly; the last one runs to tol
            state = self._alternate(W, mean, modes, coefs, rots, scales, prior,
                                    n_iter=self.n_iter if k == K - 1 else min(self.n_iter, 15))
        (self.mean_, self.modes_, self.coefs_, self.rotations_, self.scales_) = state

    @staticmethod
    def _project(mean, modes, coefs, rots, scales):
        shapes = mean + np.einsum("tk,kpd->tpd", coefs, modes)
        return scales[:, None, None] * np.einsum("tpd,tid->tpi", shapes, rots[:, :2, :])

    def _alternate(self, W, mean, modes, coefs, rots, scales, prior, n_iter=None):
        T, P, _ = W.shape
        K = len(modes)
        prev = np.inf
        w_prior = self.prior_weight * T if self.prior == "regularise" else 0.0
        for _ in range(n_iter or self.n_iter):
            # 1. coefficients, per frame: W_t - s R mean = sum_k c_k s R modes_k
            if K:
                Rs = scales[:, None, None] * rots[:, :2, :]                       # (T, 2, 3)
                A = np.einsum("tid,kpd->tpik", Rs, modes).reshape(T, 2 * P, K)
                b = (W - np.einsum("tid,pd->tpi", Rs, mean)).reshape(T, 2 * P)
                AtA = np.einsum("tnk,tnl->tkl", A, A) + self.ridge * np.eye(K)
                coefs = np.linalg.solve(AtA, np.einsum("tnk,tn->tk", A, b)[..., None])[..., 0]
            # 2. mean and modes, all points in one solve (the design is point-independent)
            Rs = scales[:, None, None] * rots[:, :2, :]
            blocks = [Rs] + [coefs[:, k, None, None] * Rs for k in range(K)]
            Amat = np.concatenate(blocks, axis=2).reshape(2 * T, 3 * (K + 1))
            B = W.transpose(0, 2, 1).reshape(2 * T, P)                          # (2T, P)
            reg = np.full(3 * (K + 1), self.ridge * T)
            rhs = Amat.T @ B
            if w_prior > 0:
                target = apply_similarity(umeyama(prior, mean), prior)              # (P, 3)
                reg[:3] += w_prior
                rhs[:3] += w_prior * target.T
            X = np.linalg.solve(Amat.T @ Amat + np.diag(reg), rhs)            # (3(K+1), P)
            X = X.reshape(K + 1, 3, P).transpose(0, 2, 1)
            mean, modes = X[0], X[1:]
            # Gauge: zero-mean coefficients, orthonormal modes (PCA of the deformations).
            # The deformations C M have rank K: orthonormalise through a QR of M^T and an SVD
            # of the small (T, K) factor instead of an SVD of the (T, 3P) matrix.
            if K:
                cm = coefs.mean(0)
                mean = mean + np.einsum("k,kpd->pd", cm, modes)
                Qm, Rm = np.linalg.qr(modes.reshape(K, -1).T)                   # (3P, K), (K, K)
                U, S, Vt = np.linalg.svd((coefs - cm) @ Rm.T, full_matrices=False)
                modes = (Qm @ Vt.T).T.reshape(K, P, 3)
                coefs = U * S
            c = mean.mean(0)
            mean = mean - c
            # 3. poses: affine least squares per frame, projected to scaled orthonormal rows
            shapes = mean + np.einsum("tk,kpd->tpd", coefs, modes)
            rots, scales = _poses(shapes, W)
            err = np.sqrt(np.mean((W - self._project(mean, modes, coefs, rots, scales)) ** 2))
            if prev - err < self.tol * max(err, 1e-12):
                break
            prev = err
        return mean, modes, coefs, rots, scales

    def _fit_rigid_prior(self, W, prior, K):
        """Depth from the generic face; in-plane pose and deformations from the 2D shapes."""
        T, P, _ = W.shape
        ref = W.mean(0)
        for _ in range(3):  # generalised Procrustes in 2D
            sims = [umeyama(w, ref) for w in W]
            aligned = np.stack([apply_similarity(sim, w) for w, sim in zip(W, sims)])
            ref = aligned.mean(0)
            ref -= ref.mean(0)
        s, R, t = umeyama(prior[:, :2], ref)
        mean = np.column_stack([ref, s * (prior[:, 2] - prior[:, 2].mean())])
        mean -= mean.mean(0)
        defo = aligned - ref
        U, S, Vt = np.linalg.svd(defo.reshape(T, -1), full_matrices=False)
        K = min(K, T - 1, len(S))
        modes2 = Vt[:K].reshape(K, P, 2)
        self.modes_ = np.concatenate([modes2, np.zeros((K, P, 1))], axis=2)
        self.coefs_ = U[:, :K] * S[:K]
        self.mean_ = mean
        rots, scales = np.zeros((T, 3, 3)), np.zeros(T)
        for i, (si, Ri, _) in enumerate(sims):  # aligned = si Ri w  =>  w = Ri^T aligned / si
            scales[i] = 1.0 / si
            rots[i] = np.eye(3)
            rots[i][:2, :2] = Ri.T
        self.rotations_, self.scales_ = rots, scales

    # ---------------------------------------------------------------------------------------
    @property
    def shapes_(self):
        return self.mean_ + np.einsum("tk,kpd->tpd", self.coefs_, self.modes_)

    def reproject(self):
        """(T, P, 2) the fitted model's 2D shapes, data units."""
        return (self._project(self.mean_, self.modes_, self.coefs_, self.rotations_,
                              self.scales_) + self.translations_[:, None])

    def to_dict(self):
        """Numpy arrays and a JSON string: the value form graphs cache."""
        return {"mean": self.mean_, "modes": self.modes_, "coefs": self.coefs_,
                "rotations": self.rotations_, "scales": self.scales_,
                "translations": self.translations_, "x2d": self.x2d_,
                "info": json.dumps(self.info_)}

    @classmethod
    def from_dict(cls, d):
        try:
            info = d.get("info", "{}")
            info = json.loads(str(info)) if not isinstance(info, dict) else info
            self = cls(n_modes=int(np.asarray(d["modes"]).shape[0]),
                       prior=info.get("prior", "none"))
            self.mean_ = np.asarray(d["mean"], float)
            self.modes_ = np.asarray(d["modes"], float)
            self.coefs_ = np.asarray(d["coefs"], float)
            self.rotations_ = np.asarray(d["rotations"], float)
            self.scales_ = np.asarray(d["scales"], float)
            self.translations_ = np.asarray(d["translations"], float)
            self.x2d_ = np.asarray(d["x2d"], float) if "x2d" in d else None
        except (KeyError, TypeError, AttributeError, ValueError) as exc:
            raise InputError(f"not an NRSfM basis: {exc}") from exc
        self.info_ = info
        self.fallback_ = info.get("fallback")
        self.rms_px_ = info.get("rms_px")
        return self


# --------------------------------------------------------------------------------------------
# Synthetic ground truth (tests and benchmarks)
# --------------------------------------------------------------------------------------------
def random_rotations(n, max_deg, rng):
    """(n, 3, 3) rotations with yaw, pitch (uniform in +-max_deg) and roll (+-max_deg/3)."""
    yaw, pitch = rng.uniform(-max_deg, max_deg, (2, n)) * np.pi / 180
    roll = rng.uniform(-max_deg / 3, max_deg / 3, n) * np.pi / 180
    out = np.zeros((n, 3, 3))
    for i in range(n):
        cy, sy, cp, sp, cr, sr = (np.cos(yaw[i]), np.sin(yaw[i]), np.cos(pitch[i]),
                                  np.sin(pitch[i]), np.cos(roll[i]), np.sin(roll[i]))
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
        out[i] = Rz @ Rx @ Ry
    return out


def make_synthetic(n_frames=200, n_modes=5, *, noise=0.02, max_rotation_deg=30.0,
                   deformation=0.08, base=None, seed=0):
    """Ground truth for NRSfM: the generic face's landmarks deformed by known smooth modes,
    seen under known rotations, orthographically projected, with Gaussian image noise.

    Parameters
    ----------
    n_frames, n_modes : int
    noise : float
        Image noise standard deviation, relative to the shape size (RMS radius of the base).
    max_rotation_deg : float
        Yaw and pitch range (+-).
    deformation : float
        Standard deviation of the first mode's displacement, relative to the shape size (later
        modes decay as 1/k).
    base : (P, 3) or None
        Default: the generic mesh's 68 mapped vertices.

    Returns
    -------
    dict with ``x2d`` (T, P, 2), ``shapes`` (T, P, 3) true 3D shapes, ``rotations`` (T, 3, 3),
    ``mean`` (P, 3), ``modes`` (K, P, 3) (orthonormal), ``coefs`` (T, K), ``size`` (float).
    """
    rng = np.random.default_rng(seed)
    if base is None:
        base = load_face_mesh().landmarks
    base = np.asarray(base, float) - np.mean(base, 0)
    P = len(base)
    size = float(np.sqrt((base ** 2).sum(1).mean()))
    # Smooth modes: random Gaussian-RBF displacement fields over the face.
    centres = base[rng.choice(P, size=min(P, 8), replace=False)]
    phi = np.exp(-((base[:, None] - centres[None]) ** 2).sum(-1) / (0.5 * size) ** 2)
    raw = np.stack([phi @ rng.normal(size=(len(centres), 3)) for _ in range(n_modes)]) \
        if n_modes else np.zeros((0, P, 3))
    raw -= raw.mean(1, keepdims=True)
    Q = np.linalg.qr(raw.reshape(n_modes, -1).T)[0].T if n_modes else np.zeros((0, 3 * P))
    modes = Q.reshape(n_modes, P, 3)
    sd = deformation * size * np.sqrt(P) / np.arange(1, n_modes + 1)
    coefs = rng.normal(size=(n_frames, n_modes)) * sd
    shapes = base + np.einsum("tk,kpd->tpd", coefs, modes)
    rots = random_rotations(n_frames, max_rotation_deg, rng)
    scale = 100.0 / size  # pixels: shape radius ~100 px
    x2d = scale * np.einsum("tpd,tid->tpi", shapes, rots[:, :2]) + rng.uniform(150, 250, (n_frames, 1, 2))
    x2d += rng.normal(size=x2d.shape) * noise * 100.0
    return {"x2d": x2d, "shapes": shapes, "rotations": rots, "mean": base, "modes": modes,
            "coefs": coefs, "size": size}


def nrsfm_error(model, truth):
    """Mean relative 3D error of a fitted :class:`NRSfM` against :func:`make_synthetic` truth
    (per-frame similarity alignment, :func:`facegraph.nodes.geometry.procrustes_error`)."""
    return procrustes_error(model.shapes_, truth["shapes"])

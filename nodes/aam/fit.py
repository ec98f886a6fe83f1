"""Fitting an AAM to frames: project-out inverse compositional with the global similarity
(Matthews & Baker 2004), multi-resolution, and tracking with warm starts and re-detection.

Per fitting level (a scaled reference frame with its grey appearance model) the steepest-descent
images of the mean appearance, projected out of the appearance subspace, and the inverse Hessian
are computed once (:class:`Fitter`). Each iteration is then: one warp of the frame into the
level's reference frame (one ``cv2.remap``), one (m, n_pixels) product for the update, and the
inverse-compositional update of the landmarks through the current piecewise-affine warp's
vertex Jacobians (M&B section 4.1.1), followed by a projection onto the shape model. The
appearance parameters are solved after the shape (in colour, at the model's reference frame).

A fit is flagged not converged ("lost") when the project-out residual's RMS exceeds
``lost_factor`` times the largest residual of the training frames, when the shape is far from
the model (a scale outside a factor 2 of the training faces, or leaving the frame), or when it
did not settle within the iterations.
"""

from __future__ import annotations

import numpy as np

from facegraph.runtime import InputError

from .model import detect_faces, grey_pyramid
from .shape import apply_similarity, check_shapes, similarity_basis

__all__ = ["Fitter", "track"]


class _Level:
    """Precomputed project-out inverse-compositional quantities for one fitting level."""

    def __init__(self, aam, level):
        ref = level.ref
        self.level = level
        self.ref = ref
        s0 = ref.points
        J = np.concatenate([similarity_basis(s0), aam.shape_modes], axis=0)  # (m, 2n)
        self.J = J
        Bm = ref.B[ref.flat_index]  # (n_pixels, n_points)
        Jx = Bm @ J[:, 0::2].T  # (n_pixels, m): d(x position)/d(param)
        Jy = Bm @ J[:, 1::2].T
        h, w = ref.size
        A0 = ref.image_from_pixels(level.app_mean).astype(np.float64)
        gy, gx = np.gradient(A0)
        gx = gx.ravel()[ref.flat_index][:, None]
        gy = gy.ravel()[ref.flat_index][:, None]
        SD = gx * Jx + gy * Jy
        A = level.app_modes.astype(np.float64)
        SD -= A.T @ (A @ SD)  # project out the appearance variation
        H = SD.T @ SD
        self.R = np.linalg.solve(H, SD.T).astype(np.float32)  # (m, n_pixels)
        self.A0 = level.app_mean.astype(np.float32)
        self.A = level.app_modes.astype(np.float32)
        tri = aam.triangles
        r = s0[tri]  # (n_tri, 3, 2)
        E = np.stack([r[:, 1] - r[:, 0], r[:, 2] - r[:, 0]], axis=-1)  # columns are edges
        self.E_inv = np.linalg.inv(E)
        n = len(s0)
        inc = np.zeros((n, len(tri)))
        for k in range(3):
            inc[tri[:, k], np.arange(len(tri))] = 1.0
        self.incidence = inc / inc.sum(1, keepdims=True)
        self.tri = tri
        self.scale = 0.5 ** level.pyramid

    def residual(self, pyr, L):
        e = self.ref.sample(pyr[self.level.pyramid], L, self.scale) - self.A0
        return e

    def cost(self, e):
        """Squared norm of the residual ``e`` (n_pixels,) outside the appearance subspace."""
        c = self.A @ e
        return float(e @ e - c @ c)

    def vertex_jacobians(self, L):
        """dW/dx (n_points, 2, 2) at each vertex: the average of the incident triangles'
        affine parts (reference -> frame)."""
        c = L[self.tri]
        Ec = np.stack([c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]], axis=-1)
        A = Ec @ self.E_inv  # (n_tri, 2, 2)
        return (self.incidence @ A.reshape(len(A), 4)).reshape(-1, 2, 2)


class Fitter:
    """Fits an :class:`~facegraph.nodes.aam.model.AAM` to frames.

    Parameters
    ----------
    aam : AAM
    max_iters : sequence of int or None
        Iterations per level, coarse to fine (warm-started tracking usually stops earlier);
        default 10 per coarse level and 6 at the finest.
    init_iters : sequence of int or None
        Iterations per level when starting from a detection (default: twice ``max_iters``).
    tol : float
        Convergence: the largest landmark move of an iteration, in frame pixels.
    lost_factor : float
        Lost when the final residual RMS exceeds this times the training frames' largest one.
    shape_limit : float
        Shape parameters are clamped to +- this many standard deviations.
    appearance : bool
        Solve the colour appearance parameters after the shape (else lambda = 0).
    levels : sequence of int or None
        Which of the model's fitting levels to use (default: all).
    """

    def __init__(self, aam, *, max_iters=None, init_iters=None, tol=0.05, lost_factor=2.0,
                 shape_limit=3.0, appearance=True, levels=None):
        self.aam = aam
        idx = list(range(len(aam.levels))) if levels is None else list(levels)
        self.levels = [_Level(aam, aam.levels[i]) for i in idx]
        if max_iters is None:  # coarse levels do the travelling; the finest one refines
            max_iters = [10] * (len(self.levels) - 1) + [6]
        self.max_iters = _per_level(max_iters, len(self.levels), "max_iters")
        self.init_iters = (_per_level(init_iters, len(self.levels), "init_iters")
                           if init_iters is not None else [2 * k for k in self.max_iters])
        self.tol = float(tol)
        self.lost_factor = float(lost_factor)
        self.shape_limit = float(shape_limit)
        self.appearance = bool(appearance)
        self.n_pyramid = max(aam.levels[i].pyramid for i in idx)
        self._ref_scale = float(np.mean(np.hypot(*aam.default_similarity[:2])))
        self._threshold = self.lost_factor * float(aam.train_residual[-1])
        # the finest level's residual is measured on the model's own finest level only
        self._finest_is_model_finest = idx[-1] == len(aam.levels) - 1

    # --- shape bookkeeping ---------------------------------------------------------------
    def _constrain(self, L):
        """Project frame landmarks onto the model: similarity + clamped p -> landmarks."""
        aam = self.aam
        sim, p = aam.project_shape(L[None])
        lim = self.shape_limit * aam.shape_sd
        p = np.clip(p, -lim, lim)
        return apply_similarity(sim, aam.shape_instance(p))[0], sim[0], p[0]

    def init_from_detection(self, frame):
        """Landmarks (n, 2) of the mean shape placed in the largest detected face, or None."""
        boxes = detect_faces(frame)
        if not len(boxes):
            return None
        x, y, w, h = boxes[0]
        c = self.aam.detector_calibration
        sim = np.array([c[0] * w, c[1] * w, x + c[2] * w, y + c[3] * w])
        return apply_similarity(sim, self.aam.shape_mean)

    # --- fitting --------------------------------------------------------------------------
    def fit(self, frame, init=None, iters=None):
        """Fit one RGB frame (H, W, 3) uint8.

        Parameters
        ----------
        init : np.ndarray [shape=(n_points, 2)] or None
            Starting landmarks (a previous frame's, or labels); ``None``: face detection.
        iters : sequence of int or None
            Iterations per level (default ``max_iters``, or ``init_iters`` after a detection).

        Returns
        -------
        dict with ``params`` (n_params,), ``landmarks`` (n_points, 2), ``converged`` (bool),
        ``residual`` (float, grey levels RMS), ``iterations`` (int), ``detected`` (bool: the
        start came from the detector).
        """
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise InputError(f"frame: expected (H, W, 3) uint8 RGB, got {frame.shape} {frame.dtype}")
        detected = False
        if init is None:
            init = self.init_from_detection(frame)
            detected = True
            if init is None:
                return self._failed(frame, None, detected=True)
            iters = iters or self.init_iters
        L = check_shapes(init, "init", self.aam.n_points)[0]
        L, sim, p = self._constrain(L)
        pyr = grey_pyramid(frame, self.n_pyramid)
        total = 0
        settled = False
        for lv, n_it in zip(self.levels, iters or self.max_iters):
            e = lv.residual(pyr, L)
            cost = lv.cost(e)
            step = 1.0
            for _ in range(n_it):
                delta = lv.R @ e
                d = -(delta @ lv.J).reshape(-1, 2)  # inverse of the incremental warp, ref pixels
                M = lv.vertex_jacobians(L)
                L_new, sim_new, p_new = self._constrain(L + step * np.einsum("nij,nj->ni", M, d))
                e_new = lv.residual(pyr, L_new)
                cost_new = lv.cost(e_new)
                total += 1
                move = np.abs(L_new - L).max()
                if cost_new > cost:  # the linearisation overshot: halve the step (backtracking)
                    step *= 0.5
                    settled = move * 2 < self.tol or step < 0.1
                    if settled:
                        break
                    continue
                L, sim, p, e, cost = L_new, sim_new, p_new, e_new, cost_new
                step = min(1.0, step * 2)
                settled = move < self.tol
                if settled:
                    break
        lv = self.levels[-1]
        rms = float(np.sqrt(cost / lv.ref.n_pixels))
        ok = self._plausible(frame, L, sim) and rms <= self._threshold
        lam = (self.aam.appearance_params(frame, L) if self.appearance
               else np.zeros(self.aam.n_app))
        params = np.concatenate([sim, p, lam])
        return {"params": params, "landmarks": L, "converged": bool(ok), "residual": rms,
                "iterations": total, "detected": detected, "settled": bool(settled)}

    def _plausible(self, frame, L, sim):
        H, W = frame.shape[:2]
        scale = float(np.hypot(sim[0], sim[1]))
        if not (0.5 * self._ref_scale <= scale <= 2.0 * self._ref_scale):
            return False
        inside = ((L[:, 0] >= 0) & (L[:, 0] < W) & (L[:, 1] >= 0) & (L[:, 1] < H)).mean()
        return bool(inside > 0.9 and np.all(np.isfinite(L)))

    def _failed(self, frame, L, detected):
        aam = self.aam
        if L is None:
            sim = aam.default_similarity.copy()
            p = np.zeros(aam.n_shape)
            L = apply_similarity(sim, aam.shape_mean)
        else:
            sim, p = aam.project_shape(L[None])
            sim, p = sim[0], p[0]
        params = np.concatenate([sim, p, np.zeros(aam.n_app)])
        return {"params": params, "landmarks": L, "converged": False, "residual": float("inf"),
                "iterations": 0, "detected": detected, "settled": False}


def _per_level(v, n, name):
    v = [int(v)] * n if np.isscalar(v) else [int(x) for x in v]
    if len(v) != n:
        raise InputError(f"{name}: {len(v)} entries for {n} fitting levels")
    return v


class Tracker:
    """Frame-to-frame tracking with warm starts (stateful; see :func:`track`).

    Parameters
    ----------
    fitter : Fitter
    """

    def __init__(self, fitter):
        self.fitter = fitter
        self.previous = None  # landmarks of the last converged frame

    def reset(self, landmarks=None):
        """Forget the track; start the next frame from ``landmarks`` (else detection)."""
        self.previous = None if landmarks is None else check_shapes(
            landmarks, "landmarks", self.fitter.aam.n_points)[0]

    def step(self, frame, init=None):
        """Fit the next frame: from ``init`` when given, else the previous frame's landmarks,
        else a detection. A lost frame re-initialises from a detection at once (and again at
        the next frame when that fails too)."""
        start = init if init is not None else self.previous
        res = self.fitter.fit(frame, start)
        if not res["converged"] and not res["detected"]:
            again = self.fitter.fit(frame, None)
            if again["converged"] or again["residual"] < res["residual"]:
                res = again
        self.previous = res["landmarks"] if res["converged"] else None
        return res


def track(aam, frames, init=None, init_at=None, fitter=None, progress=None):
    """Track a sequence of RGB frames.

    Parameters
    ----------
    aam : AAM
    frames : np.ndarray [shape=(T, H, W, 3), dtype=uint8] or iterable of (H, W, 3)
    init : np.ndarray [shape=(n_points, 2)] or None
        Landmarks of the first frame (else a detection).
    init_at : dict {frame index: (n_points, 2)} or None
        Landmarks to start from at given frames (labels), instead of the warm start, when the
        track is lost there.
    fitter : Fitter or None

    Returns
    -------
    dict: ``params`` (T, n_params), ``landmarks`` (T, n, 2), ``converged`` (T,) bool,
    ``residual`` (T,) float.
    """
    fitter = fitter or aam.fitter
    tr = Tracker(fitter)
    if init is not None:
        tr.reset(init)
    init_at = init_at or {}
    out = {"params": [], "landmarks": [], "converged": [], "residual": []}
    for t, frame in enumerate(frames):
        start = init_at.get(t) if tr.previous is None else None
        res = tr.step(frame, start)
        for k in out:
            out[k].append(res[k])
        if progress is not None:
            progress(t + 1, None, "frames")
    if not out["params"]:
        raise InputError("track: no frames")
    return {"params": np.array(out["params"]), "landmarks": np.array(out["landmarks"]),
            "converged": np.array(out["converged"], dtype=bool),
            "residual": np.array(out["residual"])}

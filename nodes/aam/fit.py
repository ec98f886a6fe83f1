"""Fitting an AAM to frames: project-out inverse compositional with the global similarity
(Matthews & Baker 2004), multi-resolution, and tracking with warm starts and re-detection.

Per fitting level (a scaled reference frame with its grey appearance model) the steepest-descent
images of the mean appearance, projected out of the appearance subspace, and the inverse Hessian
are computed once (:class:`Fitter`). Each iteration is then: one warp of the frame into the
level's reference frame (one ``cv2.remap``), one (m, n_pixels) product for the update, and the
inverse-compositional update of the landmarks through the current piecewise-affine warp's
vertex Jacobians (M&B section 4.1.1), followed by a projection onto the shape model and a
backtracking check of the project-out cost. A Gaussian prior on the shape parameters enters the
Gauss-Newton step (MAP). The appearance parameters are solved after the shape (in colour, at
the model's reference frame).

Tracking (warm start from the previous frame) fits only the finest level, on a crop around the
face; a cold start (detection, or ``warm=False``) runs every level coarse to fine.

A fit is flagged not converged ("lost") when the project-out residual's RMS exceeds
``lost_factor`` times the largest residual of the training frames, when the shape is far from
the model (a scale outside a factor 2 of the training faces, or leaving the frame), or when it
did not settle within the iterations.
"""

from __future__ import annotations

import cv2
import numpy as np

from facegraph.runtime import InputError

from ..geometry import apply_similarity, check_shapes, masked_map, similarity_basis
from .image import detect_faces, grey_pyramid

__all__ = ["Fitter", "track"]


class _Level:
    """Precomputed project-out inverse-compositional quantities for one fitting level."""

    def __init__(self, aam, level, n_app=None, prior=1.0):
        ref = level.ref
        self.level = level
        self.ref = ref
        s0 = ref.points
        J = np.concatenate([similarity_basis(s0), aam.shape_modes], axis=0)  # (m, 2n)
        self.J = J
        Bm = ref.B_masked  # (n_pixels, n_points)
        Jx = Bm @ J[:, 0::2].T  # (n_pixels, m): d(x position)/d(param)
        Jy = Bm @ J[:, 1::2].T
        h, w = ref.size
        A0 = ref.image_from_pixels(level.app_mean).astype(np.float64)
        gy, gx = np.gradient(A0)
        gx = gx.ravel()[ref.flat_index][:, None]
        gy = gy.ravel()[ref.flat_index][:, None]
        SD = gx * Jx + gy * Jy
        A = level.app_modes[:n_app].astype(np.float64)
        SD -= A.T @ (A @ SD)  # project out the appearance variation
        H = SD.T @ SD
        # Gaussian prior on the shape parameters (MAP Gauss-Newton): with residual noise
        # sigma_n (grey levels) and mode standard deviations sd (level pixels), the Hessian
        # gains sigma_n^2 / sd^2 on the shape diagonal. Without it, directions the image barely
        # constrains (the jaw over smooth cheeks) random-walk while tracking.
        self.sigma = level.scale  # level pixels per reference pixel
        noise = float(aam.train_residual[0]) ** 2
        lam = np.zeros(len(J))
        lam[4:] = prior * noise / np.maximum(aam.shape_sd * self.sigma, 1e-6) ** 2
        Hp = H + np.diag(lam)
        self.R = np.linalg.solve(Hp, SD.T).astype(np.float32)  # (m, n_pixels)
        self.P = np.linalg.solve(Hp, np.diag(lam))[:, 4:] * self.sigma  # (m, n_shape), per p
        self.A0 = level.app_mean.astype(np.float32)
        self.A = A.astype(np.float32)
        # the vertex Jacobians are linear in the landmarks: one (4n, 2n) matrix (one product
        # an iteration instead of six array operations: 31 -> 6 us, the same values to 1e-13)
        self.K = _vertex_jacobian_matrix(s0, aam.triangles)
        self.scale = 0.5 ** level.pyramid
        # only the masked pixels are sampled: the remap runs over a (1, n_pixels) map
        self.Bm = (Bm * self.scale).astype(np.complex128).tocsr()   # for masked_map
        self.tol_scale = level.scale  # a level pixel is 1/scale reference (~ frame) pixels
        # one product gives the update (R e) and the appearance projection (A e) for the cost
        self.RA = np.ascontiguousarray(np.vstack([self.R, self.A]))
        self.m = len(self.R)

    def project(self, e):
        """``(delta, cost)`` of a residual ``e``: the Gauss-Newton update (m,) and the squared
        norm of ``e`` outside the appearance subspace."""
        y = self.RA @ e
        c = y[self.m:]
        return y[:self.m].astype(np.float64), float(e @ e - c @ c)

    def residual(self, pyr, L):
        """Warped frame minus the mean appearance, (n_pixels,) float32."""
        out = cv2.remap(pyr[self.level.pyramid], masked_map(self.Bm, L), None,
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.ravel() - self.A0

    def vertex_jacobians(self, L):
        """dW/dx (n_points, 2, 2) at each vertex: the average of the incident triangles'
        affine parts (reference -> frame)."""
        return (self.K @ np.ravel(L)).reshape(-1, 2, 2)


def _vertex_jacobian_matrix(s0, tri):
    """``K`` (4n, 2n): ``(K @ L.ravel()).reshape(n, 2, 2)`` is dW/dx at each vertex of the
    reference shape ``s0`` (n, 2) warped onto landmarks ``L``, the average of the incident
    triangles' affine parts; built by applying that per-triangle formula to each unit shape."""
    r = s0[tri]  # (n_tri, 3, 2)
    E_inv = np.linalg.inv(np.stack([r[:, 1] - r[:, 0], r[:, 2] - r[:, 0]], axis=-1))  # edges
    n = len(s0)
    inc = np.zeros((n, len(tri)))
    for k in range(3):
        inc[tri[:, k], np.arange(len(tri))] = 1.0
    incidence = inc / inc.sum(1, keepdims=True)
    t0, t1, t2 = tri[:, 0], tri[:, 1], tri[:, 2]

    def by_triangles(L):
        Ec = np.empty((len(t0), 2, 2))
        Ec[:, :, 0] = L[t1] - L[t0]
        Ec[:, :, 1] = L[t2] - L[t0]
        return (incidence @ (Ec @ E_inv).reshape(len(tri), 4)).ravel()
    return np.stack([by_triangles(e.reshape(n, 2)) for e in np.eye(2 * n)], axis=1)


class Fitter:
    """Fits an :class:`~facegraph.nodes.aam.model.AAM` to frames.

    Parameters
    ----------
    aam : AAM
    max_iters : sequence of int or None
        Iterations per level, coarse to fine, for a cold start (a detection or a far guess);
        default 20 per coarse level and 10 at the finest.
    warm_levels : int
        A warm start (the previous frame's landmarks, or given labels) fits only this many of
        the finest levels: coarse levels travel far but refine worse.
    warm_iters : sequence of int or None
        Iterations per warm level (default 4 each).
    tol : float
        Convergence: the largest landmark move of an iteration, in pixels of the level's
        reference frame (about ``scale`` times frame pixels). 0.1: on the 120 labelled frames
        of the 30 held-out GRID s1 clips the same error as 0.05 (0.01036 IOD, median 0.00965,
        from labels and from detections) in 20% less tracking time.
    lost_factor : float
        Lost when the final residual RMS exceeds this times the training frames' largest one.
    shape_limit : float
        Shape parameters are clamped to +- this many standard deviations.
    appearance : bool
        Solve the colour appearance parameters after the shape (else lambda = 0).
    levels : sequence of int or None
        Which of the model's fitting levels to use (default: all).
    prior : float
        Weight of the Gaussian prior on the shape parameters (0: none; 1: the MAP weight for
        the training frames' residual noise).
    n_app : int or None
        Project out only the first ``n_app`` grey appearance modes of each level (default: all
        the model has).
    """

    def __init__(self, aam, *, max_iters=None, warm_levels=1, warm_iters=None, tol=0.1,
                 lost_factor=2.0, shape_limit=3.0, appearance=True, levels=None, n_app=None,
                 prior=10.0):
        self.aam = aam
        idx = list(range(len(aam.levels))) if levels is None else list(levels)
        self.levels = [_Level(aam, aam.levels[i], n_app, prior) for i in idx]
        if max_iters is None:  # coarse levels do the travelling; the finest one refines
            max_iters = [20] * (len(self.levels) - 1) + [10]
        self.max_iters = _per_level(max_iters, len(self.levels), "max_iters")
        self.warm_levels = int(min(max(warm_levels, 1), len(self.levels)))
        self.warm_iters = _per_level(4 if warm_iters is None else warm_iters, self.warm_levels,
                                     "warm_iters")
        self.tol = float(tol)
        self.lost_factor = float(lost_factor)
        self.shape_limit = float(shape_limit)
        self.appearance = bool(appearance)
        self.n_pyramid = max(aam.levels[i].pyramid for i in idx)
        self._ref_scale = float(np.mean(np.hypot(*aam.default_similarity[:2])))
        self._threshold = self.lost_factor * float(aam.train_residual[-1])
        z0 = aam.shape_mean[:, 0] + 1j * aam.shape_mean[:, 1]
        self._z0m = z0.mean()
        self._z0c = z0 - self._z0m
        self._z0n = float(np.vdot(self._z0c, self._z0c).real)
        self._s0flat = aam.shape_mean.ravel()
        self._lim = self.shape_limit * aam.shape_sd
        # the finest level's residual is measured on the model's own finest level only
        self._finest_is_model_finest = idx[-1] == len(aam.levels) - 1

    # --- shape bookkeeping ---------------------------------------------------------------
    def _constrain(self, L):
        """Project frame landmarks onto the model: similarity + clamped p -> landmarks.

        The same as ``AAM.project_shape`` followed by ``AAM.landmarks``, written with complex
        numbers for one shape because it runs every iteration: (n, 2) float64 rows read as
        complex x + iy in place (a view, not built from the columns; the same values)."""
        z = np.ascontiguousarray(L, dtype=np.float64).view(np.complex128)[:, 0]
        zm = z.sum() / len(z)  # np.mean's own overhead is 13 us here; the same number
        c = np.vdot(self._z0c, z - zm) / self._z0n  # scale-rotation of the similarity
        t = zm - c * self._z0m
        r = (z - t) / c  # the landmarks in the reference frame
        p = self.aam.shape_modes @ (r.view(np.float64) - self._s0flat)
        np.clip(p, -self._lim, self._lim, out=p)
        s = self._s0flat + p @ self.aam.shape_modes
        zs = c * s.view(np.complex128) + t
        return zs.view(np.float64).reshape(-1, 2), np.array([c.real, c.imag, t.real, t.imag]), p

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
    def fit(self, frame, init=None, iters=None, warm=True, appearance=None):
        """Fit one RGB frame (H, W, 3) uint8.

        Parameters
        ----------
        init : np.ndarray [shape=(n_points, 2)] or None
            Starting landmarks (a previous frame's, or labels); ``None``: face detection.
        iters : sequence of int or None
            Iterations per level used (default ``warm_iters`` or ``max_iters``).
        warm : bool
            ``init`` is close (tracking): fit only the ``warm_levels`` finest levels. A cold
            start (``warm=False``, or a detection) runs every level.
        appearance : bool or None
            Solve lambda (default: the fitter's ``appearance``); False leaves it 0 (for a
            caller that solves many frames at once, as :func:`track` does).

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
            warm = False
        L = check_shapes(init, "init", self.aam.n_points)[0]
        levels = self.levels[-self.warm_levels:] if warm else self.levels
        # a warm start stays near its start: work on a crop around it
        image, off = _crop_around(frame, L) if warm else (frame, np.zeros(2))
        L, sim, p = self._constrain(L - off)
        pyr = grey_pyramid(image, max(lv.level.pyramid for lv in levels))
        total = 0
        settled = False
        iters = iters or (self.warm_iters if warm else self.max_iters)
        for lv, n_it in zip(levels, iters):
            e = lv.residual(pyr, L)
            delta, cost = lv.project(e)
            step = 1.0
            for _ in range(n_it):
                delta = delta + lv.P @ p  # the prior pulls p towards the mean shape
                d = -(delta @ lv.J).reshape(-1, 2)  # inverse of the incremental warp, ref pixels
                M = lv.vertex_jacobians(L)
                L_new, sim_new, p_new = self._constrain(L + step * np.einsum("nij,nj->ni", M, d))
                e_new = lv.residual(pyr, L_new)
                delta_new, cost_new = lv.project(e_new)
                total += 1
                move = np.abs(L_new - L).max()
                if cost_new > cost:  # the linearisation overshot: halve the step (backtracking)
                    step *= 0.5
                    settled = move * 2 * lv.tol_scale < self.tol or step < 0.2
                    if settled:
                        break
                    continue
                L, sim, p, delta, cost = L_new, sim_new, p_new, delta_new, cost_new
                step = min(1.0, step * 2)
                settled = move * lv.tol_scale < self.tol
                if settled:
                    break
        lv = self.levels[-1]
        rms = float(np.sqrt(max(cost, 0.0) / lv.ref.n_pixels))
        L = L + off
        sim = sim + np.r_[0.0, 0.0, off]
        ok = self._plausible(frame, L, sim) and rms <= self._threshold
        solve = self.appearance if appearance is None else appearance
        lam = self.aam.appearance_params(frame, L) if solve else np.zeros(self.aam.n_app)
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


def _crop_around(frame, L):
    """``(crop, offset)``: the part of ``frame`` around landmarks ``L`` (n, 2) with half the
    face's size (+ 8 px) on every side, and its top-left corner x, y; the whole frame and
    (0, 0) when the crop would be tiny."""
    H, W = frame.shape[:2]
    lo, hi = L.min(0), L.max(0)
    pad = 0.5 * (hi - lo).max() + 8
    x0, y0 = (int(max(np.floor(v - pad), 0)) for v in lo)
    x1, y1 = int(min(np.ceil(hi[0] + pad), W)), int(min(np.ceil(hi[1] + pad), H))
    if x1 - x0 > 16 and y1 - y0 > 16:
        return frame[y0:y1, x0:x1], np.array([x0, y0], dtype=np.float64)
    return frame, np.zeros(2)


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

    def step(self, frame, init=None, appearance=None):
        """Fit the next frame: from ``init`` when given, else the previous frame's landmarks,
        else a detection. A lost frame re-initialises from a detection at once (and again at
        the next frame when that fails too). ``appearance``: as :meth:`Fitter.fit`."""
        start = init if init is not None else self.previous
        res = self.fitter.fit(frame, start, appearance=appearance)
        if not res["converged"] and not res["detected"]:
            again = self.fitter.fit(frame, None, warm=False, appearance=appearance)
            if again["converged"] or again["residual"] < res["residual"]:
                res = again
        self.previous = res["landmarks"] if res["converged"] else None
        return res


_APP_BLOCK = 64   # frames whose appearance track() solves in one product (6 MB of samples)


def _solve_appearance(aam, pending):
    """Write lambda into each pending ``(params row, samples)`` and empty the list."""
    if pending:
        lam = aam.appearance_from_samples(np.stack([v for _, v in pending]))
        for (row, _), l in zip(pending, lam):
            row[4 + aam.n_shape:] = l
        pending.clear()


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
    pending = []   # (params row, face samples) whose lambda is solved in one block
    for t, frame in enumerate(frames):
        start = init_at.get(t) if tr.previous is None else None
        res = tr.step(frame, start, appearance=False)
        for k in out:
            out[k].append(res[k])
        # a frame without a face (no detection: infinite residual) keeps lambda = 0, as fit()
        if fitter.appearance and np.isfinite(res["residual"]):
            pending.append((res["params"], aam.reference.sample(frame, res["landmarks"])))
        if len(pending) == _APP_BLOCK:
            _solve_appearance(aam, pending)
        if progress is not None:
            progress(t + 1, None, "frames")
    _solve_appearance(aam, pending)
    if not out["params"]:
        raise InputError("track: no frames")
    return {"params": np.array(out["params"]), "landmarks": np.array(out["landmarks"]),
            "converged": np.array(out["converged"], dtype=bool),
            "residual": np.array(out["residual"])}

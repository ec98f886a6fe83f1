"""Expression cloning: map one person's AAM parameters onto another person's AAM.

DESIGN.md "Expression cloning" (the paper's section 3.1). Both models are brought into one space:

- **Shape.** Both use the same 68-point scheme. The source mean shape is aligned to the target
  mean shape by a similarity (Procrustes: scale ``a``, rotation ``Q``); the source shape modes
  are rotated by ``Q`` (still orthonormal) and a unit of source parameter moves the points by
  ``a`` target-frame pixels.
- **Appearance.** The two models sample different pixel grids (their reference frames differ),
  so the source's mean and modes are warped, as images, from the source reference frame to the
  target's with a piecewise-affine warp over the target's triangulation (the same landmark
  indices, so the same triangles exist in both means), and resampled bilinearly at the target's
  reference pixels. The warp is one sparse matrix ``W`` built once
  (:func:`facegraph.nodes.geometry.reference_warp_matrix`).

Then, per basis, ``R = [<t_i, s_j>]`` (target modes against the source modes brought into the
target space) and the mapped target parameters are ``q = D R p`` with ``p`` the source's deviation
from its neutral (its mean by default), ``D`` the standard-deviation scaling (below), times a
gain, added to the target's neutral and clamped to ``+-clamp`` standard deviations of the
target's training data. Signs come from the inner products: a target mode that points the other
way has a negative entry in ``R``, so the same physical motion is reproduced.

Scaling (``scaling``):

``"geometric"``
    ``D = a I``: the target moves by exactly the source's displacement, in target pixels (the
    orthogonal projection of the source's motion onto the target basis).
``"sd"`` (default)
    Each target parameter is rescaled so that, when the source moves as it did in its training
    data (independent parameters with standard deviations ``sd_s``), the mapped parameter has the
    target's training standard deviation: ``D_ii = sd_t_i / sqrt(sum_j (a R_ij sd_s_j)^2)``
    times ``a``, the factor bounded to ``[1/max_sd_ratio, max_sd_ratio]`` so that a target
    mode the source hardly reaches is not blown up. This carries each person's own range of motion over: a
    small-mouthed source opening fully opens the target's mouth fully.

Optional extra modes (``append_missing``): the part of each source direction outside the target
basis, orthonormalised (Gram-Schmidt in source-variance order), kept when more than
``min_missing`` of a source mode's energy lies outside; they extend the target basis
(:meth:`Retargeting.augment_target`).

The models are duck-typed: anything with the attributes of ``facegraph.nodes.aam.AAM`` listed in
docs/CONTRACTS.md (``shape_mean``, ``shape_modes``, ``shape_sd``, ``app_mean``, ``app_modes``,
``app_sd``, ``ref_size``, ``ref_mask``, ``ref_pixels``, ``triangles``, ``default_similarity``).
"""

from __future__ import annotations

import copy

import numpy as np

from facegraph.runtime import InputError
from facegraph.runtime.models import EstimatorFolder

from ..aam.shape import project_shape
from ..constraints import Interval, Options, validate_params
from ..geometry import (apply_similarity, reference_warp_matrix, signed_areas,
                        similarity_matrix, umeyama)

__all__ = ["Retargeting", "shape_params_from_landmarks", "warp_appearance_basis",
           "FORMAT_VERSION"]

FORMAT_VERSION = 2  # 2: the runtime's model layer (runtime/models.py)
SCALINGS = ("sd", "geometric")
POSES = ("fixed", "follow")


# --------------------------------------------------------------------------------------------
# plain functions
# --------------------------------------------------------------------------------------------
def shape_params_from_landmarks(model, landmarks):
    """Shape parameters of ``landmarks`` in ``model`` (pose removed by Procrustes to the mean).

    Parameters
    ----------
    model : AAM-like
    landmarks : np.ndarray [shape=(n_points, 2) or (T, n_points, 2)]
        Points in any frame (pixels).

    Returns
    -------
    p : np.ndarray [shape=(n_shape,) or (T, n_shape)]
    """
    lm = np.asarray(landmarks, float)
    s0 = np.asarray(model.shape_mean, float)
    if lm.shape[-2:] != s0.shape or lm.ndim not in (2, 3):
        raise InputError(f"landmarks have shape {lm.shape[-2:]}, the model needs {s0.shape}")
    _, p = project_shape(s0, model.shape_modes, lm)
    return p[0] if lm.ndim == 2 else p


def warp_appearance_basis(warp, mean, modes):
    """Apply a warp matrix (:func:`facegraph.nodes.geometry.reference_warp_matrix`) to an
    appearance mean and its modes.

    Parameters
    ----------
    warp : sparse [shape=(n_dst, n_src)]
    mean : np.ndarray [shape=(n_src, 3)]
    modes : np.ndarray [shape=(n_app, 3 * n_src)]
        Rows are images flattened pixel-major (r, g, b of pixel 0, then pixel 1, ...).

    Returns
    -------
    mean : np.ndarray [shape=(n_dst, 3)]
    modes : np.ndarray [shape=(n_app, 3 * n_dst)]
        Resampled, so no longer exactly orthonormal.
    """
    mean = np.asarray(mean, float)
    modes = np.asarray(modes, float)
    n_app, n_src = len(modes), warp.shape[1]
    stacked = modes.reshape(n_app, n_src, 3).transpose(1, 0, 2).reshape(n_src, -1)
    out = np.asarray(warp @ stacked).reshape(warp.shape[0], n_app, 3)
    return np.asarray(warp @ mean), out.transpose(1, 0, 2).reshape(n_app, -1)


def _model_name(model, given, default):
    return given or getattr(model, "name", None) or default


def _orthonormal_extras(directions, basis, sd, min_missing):
    """Gram-Schmidt of ``directions`` (rows, any norm) against ``basis`` (orthonormal rows), in
    decreasing ``sd`` order; keeps a residual when it holds more than ``min_missing`` of the
    direction's energy. Returns the extra unit rows (k, D)."""
    extras = []
    for j in np.argsort(-np.asarray(sd)):
        d = directions[j]
        norm = np.linalg.norm(d)
        if norm < 1e-12:
            continue
        r = d - basis.T @ (basis @ d)
        for e in extras:
            r = r - e * (e @ r)
        if (r @ r) / (norm * norm) > min_missing:
            extras.append(r / np.linalg.norm(r))
    return np.array(extras).reshape(len(extras), directions.shape[1])


def _common_frame(s0_s, s0_t, tri, sname, tname):
    """The similarity aligning the source mean to the target mean (Procrustes), and how many of
    the target's triangles fold over on the aligned source mean (count, fraction of the area).

    Delaunay of a face has slivers (along the brows, the jaw) that may fold on another person's
    mean without harm to the warp; a fold over more than 5% of the face is no common
    triangulation (:class:`InputError`).
    """
    alignment = umeyama(s0_s, s0_t)
    aligned = apply_similarity(alignment, s0_s)
    area_t, area_s = signed_areas(s0_t, tri), signed_areas(aligned, tri)
    flipped = np.flatnonzero(np.sign(area_t) != np.sign(area_s))
    folded = float(np.abs(area_t[flipped]).sum() / max(np.abs(area_t).sum(), 1e-12))
    if folded > 0.05:
        raise InputError(
            f"Retargeting: models {sname!r} and {tname!r} have no common triangulation: "
            f"{len(flipped)} of {tname!r}'s triangles ({folded:.0%} of the face) fold over on "
            f"{sname!r}'s mean shape (first: {tri[flipped[0]].tolist()})")
    return alignment, (len(flipped), folded)


# --------------------------------------------------------------------------------------------
# the estimator
# --------------------------------------------------------------------------------------------
class Retargeting(EstimatorFolder):
    """Map source-AAM parameters onto a target AAM (expression cloning).

    Parameters
    ----------
    clamp : float > 0
        Mapped parameters are clamped to ``+-clamp`` standard deviations of the target's
        training data (``None`` or ``inf``: no clamp).
    gain : float >= 0
        Multiplies the mapped deviation from neutral: ``> 1`` exaggerates, ``< 1`` attenuates.
    scaling : {"sd", "geometric"}
        How parameters are scaled between the models (see the module docstring).
    max_sd_ratio : float >= 1
        Bound on the ``"sd"`` scaling relative to the geometric one. The standard deviations
        of a target built from a few dozen frames are rough; 1.5 measured best on the shipped
        targets (held-out mouth-opening correlation 0.97-0.99; 4 gave 0.97-0.98).
    appearance : bool
        Map appearance too; when False the target keeps its neutral appearance.
    append_missing : bool
        Append the source directions the target basis lacks as extra target modes.
    min_missing : float in (0, 1)
        The fraction of a source mode's energy outside the target basis above which an extra
        direction is appended.
    pose : {"fixed", "follow"}
        ``"fixed"``: the target sits at its ``default_similarity``; ``"follow"``: the source's
        similarity relative to its own default is applied to the target's default.
    source_neutral, target_neutral : None or array
        Each person's neutral face: landmarks ``(n_points, 2)`` (any frame), shape parameters
        ``(n_shape,)`` or full AAMParams ``(n_params,)``. Deviations from the source's neutral map
        onto the target's neutral. ``None``: the model's mean.

    Attributes
    ----------
    shape_matrix_ : np.ndarray [shape=(n_shape_t + n_extra_shape, n_shape_s)]
        ``D R`` for shape: target shape parameters per unit source shape parameter.
    app_matrix_ : np.ndarray [shape=(n_app_t + n_extra_app, n_app_s)]
    shape_inner_ : np.ndarray [shape=(n_shape_t, n_shape_s)]
        ``R`` for shape: inner products of the target modes with the aligned source modes.
    app_inner_ : np.ndarray [shape=(n_app_t, n_app_s)]
        ``R`` for appearance, normalised by the warped source modes' norms.
    extra_shape_modes_, extra_app_modes_ : np.ndarray [shape=(k, D)]
        Appended directions (empty unless ``append_missing``).
    target_sd_shape_, target_sd_app_ : np.ndarray
        The clamp's standard deviations (target's, then the extras').
    source_neutral_, target_neutral_ : np.ndarray [shape=(n_params_s,), (n_params_t,)]
    target_similarity_ : np.ndarray [shape=(4,)]
    report_ : dict
        How much of each source mode the target captures, the alignment, the mode counts.
    """

    _parameter_constraints = {
        "clamp": [Interval(float, 0, None, closed="neither"), None],
        "gain": [Interval(float, 0, None)],
        "scaling": [Options(*SCALINGS)],
        "max_sd_ratio": [Interval(float, 1, None)],
        "appearance": [bool],
        "append_missing": [bool],
        "min_missing": [Interval(float, 0, 1, closed="neither")],
        "pose": [Options(*POSES)],
    }

    def __init__(self, clamp=3.0, gain=1.0, *, scaling="sd", max_sd_ratio=1.5, appearance=True,
                 append_missing=False, min_missing=0.2, pose="fixed", source_neutral=None,
                 target_neutral=None):
        self.clamp = clamp
        self.gain = gain
        self.scaling = scaling
        self.max_sd_ratio = max_sd_ratio
        self.appearance = appearance
        self.append_missing = append_missing
        self.min_missing = min_missing
        self.pose = pose
        self.source_neutral = source_neutral
        self.target_neutral = target_neutral

    # --- validation ---------------------------------------------------------------------
    @staticmethod
    def _check_model(model, name):
        need = ("shape_mean", "shape_modes", "shape_sd", "app_mean", "app_modes", "app_sd",
                "ref_pixels", "ref_size", "triangles")
        missing = [a for a in need if not hasattr(model, a)]
        if missing:
            raise InputError(f"Retargeting: model {name!r} is not an AAM (lacks {missing})")
        for a in ("shape_mean", "shape_modes", "shape_sd", "app_modes", "app_sd"):
            if not np.all(np.isfinite(np.asarray(getattr(model, a), float))):
                raise InputError(f"Retargeting: model {name!r} has NaN or infinite {a}")

    def _neutral(self, model, given, what):
        n_shape, n_app = len(model.shape_modes), len(model.app_modes)
        out = np.zeros(4 + n_shape + n_app)
        out[:4] = np.asarray(getattr(model, "default_similarity", np.zeros(4)), float)
        if given is None:
            return out
        g = np.asarray(given, float)
        if g.ndim == 2:
            out[4:4 + n_shape] = shape_params_from_landmarks(model, g)
        elif g.shape == (n_shape,):
            out[4:4 + n_shape] = g
        elif g.shape == (len(out),):
            out = g.copy()
        else:
            raise InputError(f"Retargeting: {what} must be landmarks (n_points, 2), shape "
                             f"parameters ({n_shape},) or AAMParams ({len(out)},); "
                             f"got shape {g.shape}")
        if not np.all(np.isfinite(out)):
            raise InputError(f"Retargeting: {what} has NaN or infinite values")
        return out

    # --- fit ----------------------------------------------------------------------------
    def fit(self, source, target, *, source_name=None, target_name=None):
        """Compute the mappings from the two models' bases.

        Parameters
        ----------
        source, target : AAM-like
        source_name, target_name : str
            Names for messages and the report (default: the models' ``name`` attribute).

        Returns
        -------
        self
        """
        validate_params(self)
        sname = _model_name(source, source_name, "source")
        tname = _model_name(target, target_name, "target")
        tri = self._check_pair(source, target, sname, tname)
        alignment, folds = _common_frame(np.asarray(source.shape_mean, float),
                                         np.asarray(target.shape_mean, float), tri, sname, tname)
        shape_captured, shape_scale = self._fit_shape(source, target, alignment)
        app_captured, app_scale = self._fit_appearance(source, target, tri)
        self.n_shape_source_, self.n_app_source_ = len(source.shape_modes), len(source.app_modes)
        self.n_shape_target_, self.n_app_target_ = len(target.shape_modes), len(target.app_modes)
        self.source_neutral_ = self._neutral(source, self.source_neutral, "source_neutral")
        self.target_neutral_ = self._neutral(target, self.target_neutral, "target_neutral")
        self.source_similarity_ = np.asarray(
            getattr(source, "default_similarity", np.zeros(4)), float).copy()
        self.target_similarity_ = np.asarray(
            getattr(target, "default_similarity", np.zeros(4)), float).copy()
        a, _, shift = alignment
        self.alignment_ = {"scale": a, "rotation_deg": alignment.angle_deg,
                           "shift": shift.tolist()}
        self.report_ = self._report(sname, tname, source, shape_captured, app_captured,
                                    shape_scale, app_scale, folds)
        return self

    def _check_pair(self, source, target, sname, tname):
        """The target's triangles, once both models are AAM-like with one landmark scheme."""
        self._check_model(source, sname)
        self._check_model(target, tname)
        s0_s = np.asarray(source.shape_mean, float)
        s0_t = np.asarray(target.shape_mean, float)
        if s0_s.shape != s0_t.shape:
            raise InputError(
                f"Retargeting: model {sname!r} has {len(s0_s)} landmarks but model {tname!r} "
                f"has {len(s0_t)}: expression cloning needs the same landmark scheme")
        tri = np.asarray(target.triangles, int)
        if tri.ndim != 2 or tri.shape[1] != 3 or tri.min() < 0 or tri.max() >= len(s0_t):
            raise InputError(f"Retargeting: model {tname!r} has no valid triangulation")
        return tri

    def _fit_shape(self, source, target, alignment):
        """Shape: the source modes rotated into the target frame; sets ``shape_inner_``,
        ``extra_shape_modes_``, ``shape_matrix_``, ``target_sd_shape_``. Returns the captured
        fraction per source mode and the sd scaling."""
        a, rot, _ = alignment
        S_s = np.asarray(source.shape_modes, float)
        S_t = np.asarray(target.shape_modes, float)
        n_pts = len(np.asarray(source.shape_mean))
        S_s_rot = (S_s.reshape(len(S_s), n_pts, 2) @ rot.T).reshape(len(S_s), -1)
        sd_s = np.asarray(source.shape_sd, float)
        sd_t = np.asarray(target.shape_sd, float)
        self.shape_inner_ = S_t @ S_s_rot.T
        shape_extra = (_orthonormal_extras(S_s_rot, S_t, sd_s, self.min_missing)
                       if self.append_missing else np.zeros((0, S_t.shape[1])))
        self.extra_shape_modes_ = shape_extra
        self.shape_matrix_, self.target_sd_shape_, shape_scale = self._scaled(
            a * self.shape_inner_, a * (shape_extra @ S_s_rot.T), sd_s, sd_t)
        return (self.shape_inner_ ** 2).sum(0), shape_scale

    def _fit_appearance(self, source, target, tri):
        """Appearance: the source basis warped into the target reference frame; sets
        ``app_inner_``, ``extra_app_modes_``, ``app_matrix_``, ``target_sd_app_``. Returns the
        captured fraction per source mode (NaN without appearance) and the sd scaling."""
        A_t = np.asarray(target.app_modes, float)
        sd_as = np.asarray(source.app_sd, float)
        sd_at = np.asarray(target.app_sd, float)
        n_app_s = len(source.app_modes)
        if not (self.appearance and n_app_s and len(A_t)):
            self.extra_app_modes_ = np.zeros((0, A_t.shape[1] if A_t.ndim == 2 else 0))
            self.app_inner_ = np.zeros((len(A_t), n_app_s))
            self.app_matrix_ = np.zeros((len(A_t), n_app_s))
            self.target_sd_app_ = sd_at.copy()
            return np.full(n_app_s, np.nan), np.ones(len(A_t))
        warp = reference_warp_matrix(np.asarray(source.shape_mean, float), source.ref_pixels,
                                     source.ref_size, np.asarray(target.shape_mean, float),
                                     target.ref_pixels, tri, getattr(target, "reference", None))
        _, A_s_w = warp_appearance_basis(warp, source.app_mean, source.app_modes)
        norms = np.maximum(np.linalg.norm(A_s_w, axis=1), 1e-12)
        geo = A_t @ A_s_w.T
        self.app_inner_ = geo / norms
        self.extra_app_modes_ = (_orthonormal_extras(A_s_w, A_t, sd_as, self.min_missing)
                                 if self.append_missing else np.zeros((0, A_t.shape[1])))
        self.app_matrix_, self.target_sd_app_, app_scale = self._scaled(
            geo, self.extra_app_modes_ @ A_s_w.T, sd_as, sd_at)
        return (self.app_inner_ ** 2).sum(0), app_scale

    def _report(self, sname, tname, source, shape_captured, app_captured, shape_scale,
                app_scale, folds):
        def weighted(cap, sd):
            cap, w = np.nan_to_num(cap), np.asarray(sd, float) ** 2
            return float((cap * w).sum() / w.sum()) if w.sum() > 0 else float("nan")

        n_shape_s, n_app_s = self.n_shape_source_, self.n_app_source_
        n_shape_t, n_app_t = self.n_shape_target_, self.n_app_target_
        return {
            "source": sname, "target": tname,
            "n_shape": {"source": n_shape_s, "target": n_shape_t,
                        "extra": len(self.extra_shape_modes_)},
            "n_app": {"source": n_app_s, "target": n_app_t, "extra": len(self.extra_app_modes_)},
            "target_fewer_modes": bool(n_shape_t < n_shape_s or n_app_t < n_app_s),
            "shape_captured": shape_captured.tolist(),
            "app_captured": app_captured.tolist(),
            "shape_captured_variance": weighted(shape_captured, source.shape_sd),
            "app_captured_variance": weighted(app_captured, source.app_sd),
            "shape_scale": shape_scale.tolist(), "app_scale": app_scale.tolist(),
            "alignment": self.alignment_, "scaling": self.scaling,
            "folded_triangles": folds[0], "folded_area": folds[1],
        }

    def _scaled(self, geo, extra_geo, sd_s, sd_t):
        """``D R`` (stacked with the extras' rows) and the clamp sd's; see the module doc."""
        extra_sd = np.sqrt(((extra_geo * sd_s) ** 2).sum(1))
        if self.scaling == "geometric":
            scale = np.ones(len(geo))
        else:
            reach = np.sqrt(((geo * sd_s) ** 2).sum(1))
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = np.where(reach > 0, sd_t / reach, self.max_sd_ratio)
            scale = np.clip(scale, 1.0 / self.max_sd_ratio, self.max_sd_ratio)
        matrix = np.vstack([geo * scale[:, None], extra_geo])
        return matrix, np.concatenate([sd_t, extra_sd]), scale

    # --- transform ----------------------------------------------------------------------
    def _check_fitted(self):
        if not hasattr(self, "shape_matrix_"):
            raise InputError("Retargeting: not fitted yet (call fit(source, target) or load)")

    @property
    def n_params_source(self):
        self._check_fitted()
        return 4 + self.n_shape_source_ + self.n_app_source_

    @property
    def n_shape_out(self):
        self._check_fitted()
        return len(self.shape_matrix_)

    @property
    def n_app_out(self):
        self._check_fitted()
        return len(self.app_matrix_)

    @property
    def n_params_target(self):
        return 4 + self.n_shape_out + self.n_app_out

    def transform(self, params, *, source_neutral=None):
        """Map source AAMParams to target AAMParams.

        Parameters
        ----------
        params : np.ndarray [shape=(n_params_s,) or (T, n_params_s)]
            Similarity (4), shape p, appearance lambda of the source model.
        source_neutral : np.ndarray [shape=(n_params_s,)], optional
            Overrides the fitted source neutral (e.g. a frame of the stream being mapped).

        Returns
        -------
        np.ndarray [shape=(n_params_t,) or (T, n_params_t)]
            In the target layout (with extra modes after each block when ``append_missing``).
        """
        self._check_fitted()
        x = np.asarray(params, float)
        single = x.ndim == 1
        x = x[None] if single else x
        if x.ndim != 2 or x.shape[1] != self.n_params_source:
            raise InputError(f"Retargeting.transform: expected parameters of length "
                             f"{self.n_params_source} (the source layout 4 + "
                             f"{self.n_shape_source_} + {self.n_app_source_}), got shape "
                             f"{np.shape(params)}")
        ns = self.n_shape_source_
        neutral_s = self.source_neutral_ if source_neutral is None else np.asarray(
            source_neutral, float)
        dev = x - neutral_s
        nt_shape, nt_app = self.n_shape_target_, self.n_app_target_
        base_shape = np.concatenate([self.target_neutral_[4:4 + nt_shape],
                                     np.zeros(len(self.shape_matrix_) - nt_shape)])
        base_app = np.concatenate([self.target_neutral_[4 + nt_shape:],
                                   np.zeros(len(self.app_matrix_) - nt_app)])
        gain = float(self.gain)
        shape = base_shape + gain * dev[:, 4:4 + ns] @ self.shape_matrix_.T
        if self.appearance:
            app = base_app + gain * dev[:, 4 + ns:] @ self.app_matrix_.T
        else:
            app = np.broadcast_to(base_app, (len(x), len(base_app)))
        if self.clamp is not None and np.isfinite(float(self.clamp)):
            k = float(self.clamp)
            shape = np.clip(shape, -k * self.target_sd_shape_, k * self.target_sd_shape_)
            app = np.clip(app, -k * self.target_sd_app_, k * self.target_sd_app_)
        sim = np.broadcast_to(self.target_neutral_[:4], (len(x), 4)).copy()
        if self.pose == "follow":
            sim = self._follow_pose(x[:, :4], neutral_s[:4])
        out = np.hstack([sim, shape, app])
        return out[0] if single else out

    def _follow_pose(self, sim_s, neutral_sim_s):
        """Apply the source's similarity relative to its neutral to the target's neutral.

        A similarity ``(a, b, tx, ty)`` maps reference-frame points to frame pixels:
        ``x' = a x - b y + tx``, ``y' = b x + a y + ty`` (facegraph.nodes.geometry). The source's
        relative motion ``S0^-1 S`` (in its reference frame) is carried into the target's
        reference frame by the mean-shape alignment ``A`` and applied to the target's default:
        ``T = T0 A S0^-1 S A^-1``.
        """
        al = self.alignment_
        ang = np.radians(al["rotation_deg"])
        A = similarity_matrix([al["scale"] * np.cos(ang), al["scale"] * np.sin(ang),
                               *al["shift"]])
        rel = np.linalg.inv(similarity_matrix(neutral_sim_s)) @ similarity_matrix(
            np.atleast_2d(sim_s))
        out = similarity_matrix(self.target_neutral_[:4]) @ A @ rel @ np.linalg.inv(A)
        return np.column_stack([out[:, 0, 0], out[:, 1, 0], out[:, 0, 2], out[:, 1, 2]])

    def augment_target(self, target):
        """A copy of ``target`` with the appended extra modes (``append_missing``), so it renders
        the parameters :meth:`transform` returns. Without extras, ``target`` itself."""
        self._check_fitted()
        if not len(self.extra_shape_modes_) and not len(self.extra_app_modes_):
            return target
        if hasattr(target, "_arrays") and hasattr(target, "manifest"):
            # facegraph.nodes.aam.AAM: rebuild from its arrays so every derived table (and its
            # saved folder) agrees with the extended bases.
            arrays = dict(target._arrays)
            arrays.update(shape_modes=np.vstack([target.shape_modes, self.extra_shape_modes_]),
                          shape_sd=self.target_sd_shape_.copy(),
                          app_modes=np.vstack([target.app_modes, self.extra_app_modes_]).astype(
                              np.asarray(target.app_modes).dtype),
                          app_sd=self.target_sd_app_.copy())
            manifest = dict(target.manifest)
            manifest["retarget_extra_modes"] = {"shape": len(self.extra_shape_modes_),
                                                "app": len(self.extra_app_modes_),
                                                "from": self.report_.get("source")}
            return type(target)(arrays, manifest)
        out = copy.copy(target)
        out.shape_modes = np.vstack([target.shape_modes, self.extra_shape_modes_])
        out.shape_sd = self.target_sd_shape_.copy()
        out.app_modes = np.vstack([target.app_modes, self.extra_app_modes_]).astype(
            np.asarray(target.app_modes).dtype)
        out.app_sd = self.target_sd_app_.copy()
        return out

    # --- persistence (JSON + npz, no pickle) --------------------------------------------
    model_kind = "retargeting"
    format_version = FORMAT_VERSION
    _ARRAYS = ("shape_matrix_", "app_matrix_", "shape_inner_", "app_inner_",
               "extra_shape_modes_", "extra_app_modes_", "target_sd_shape_", "target_sd_app_",
               "source_neutral_", "target_neutral_", "source_similarity_", "target_similarity_")
    _INTS = ("n_shape_source_", "n_app_source_", "n_shape_target_", "n_app_target_")
    _PARAMS = tuple(_parameter_constraints)  # the estimator parameters a folder keeps

    def _fields(self):
        return {"counts": {k: int(getattr(self, k)) for k in self._INTS},
                "alignment": self.alignment_, "report": self.report_}

    def _set_fields(self, m):
        for k in self._INTS:
            setattr(self, k, m.field(f"counts.{k}", int))
        self.alignment_ = m.field("alignment")
        self.report_ = m.field("report")

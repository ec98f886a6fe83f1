"""The Active Appearance Model: building, the model folder on disk, shape and appearance
instances, rendering.

Parameter layout (``AAMParams``, one row per frame): ``(a, b, tx, ty, p_1..p_n_shape,
lambda_1..lambda_n_app)``. The similarity ``(a, b, tx, ty)`` maps reference-frame pixels to
frame pixels (:func:`facegraph.nodes.geometry.apply_similarity`); the shape in the reference
frame is ``shape_mean + sum_i p_i shape_modes[i]``; the appearance (RGB, 0..255, at
``ref_pixels``) is ``app_mean + sum_i lambda_i app_modes[i]``. ``p`` and ``lambda`` are in pixels
and grey levels along orthonormal modes (divide by ``shape_sd`` / ``app_sd`` for units of
standard deviations).
"""

from __future__ import annotations

import datetime

import cv2
import numpy as np

from facegraph.runtime import InputError
from facegraph.runtime.models import ModelFolder, read_model, write_model

from ..geometry import (ReferenceFrame, apply_similarity, check_shapes, delaunay, fit_similarity,
                        generalized_procrustes, invert_similarity, render_into, similarity_basis)
from .fit import Fitter
from .image import detect_faces, grey_pyramid, load_detector
from .shape import pca, project_shape

__all__ = ["AAM", "build_aam", "FORMAT_VERSION", "DEFAULTS"]

FORMAT_VERSION = 2  # 2: the runtime's model layer (runtime/models.py)
# The arrays every model folder holds (besides level<i>_points/_app_mean/_app_modes per level).
_ARRAYS = ["shape_mean", "shape_modes", "shape_sd", "triangles", "ref_size", "frame_size",
           "default_similarity", "app_mean", "app_modes", "app_sd", "detector_calibration",
           "train_residual"]

# Build options and their defaults (chosen from benchmarks/bench_aam.py's table; see README).
DEFAULTS = {
    "shape_variance": 0.98,   # fraction of the (similarity-free) shape variance kept
    "max_shape": 10,          # cap on shape modes
    "app_variance": 0.98,     # fraction of the colour appearance variance kept
    "max_app": 30,            # cap on colour appearance modes (rendering model)
    "max_app_fit": 15,        # cap on grey appearance modes per fitting level (project-out)
    "scales": (0.25, 0.5, 0.75),  # fitting levels, relative to the reference frame (coarse first)
    "margin": 5,              # pixels around the mean shape in the reference frame
    "fit_margin": 0,          # fitting levels also sample this far outside the shape (pixels)
    "max_app_frames": 2000,   # appearance PCA uses at most this many frames (evenly spread)
}


def _pyramid_level(scale):
    """How many ``pyrDown`` steps suit sampling at ``scale`` (0.5 -> 1, 0.25 -> 2, 1 -> 0)."""
    return max(int(np.floor(np.log2(1.0 / scale) + 1e-6)), 0)


def _check_frames(frames, n, name="frames"):
    if frames is None:
        raise InputError(f"{name}: frames are needed")
    if isinstance(frames, np.ndarray):
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise InputError(f"{name}: expected (N, H, W, 3) RGB frames, got {frames.shape}")
    if len(frames) != n:
        raise InputError(f"{name}: {len(frames)} frames for {n} landmark sets")
    return frames


class FitLevel:
    """One fitting scale: a smaller reference frame with its grey appearance model.

    Attributes
    ----------
    scale : float             relative to the model's reference frame
    pyramid : int             pyrDown steps of the frame sampled at this level
    ref : ReferenceFrame
    app_mean : (n_pixels,) float32 grey 0..255
    app_modes : (k, n_pixels) float32 orthonormal rows
    """

    def __init__(self, scale, pyramid, points, triangles, size, app_mean, app_modes, dilate=0):
        self.scale = float(scale)
        self.pyramid = int(pyramid)
        self.ref = ReferenceFrame(points, triangles, size, dilate)
        self.app_mean = np.asarray(app_mean, dtype=np.float32)
        self.app_modes = np.asarray(app_modes, dtype=np.float32)

    @property
    def points(self):
        return self.ref.points

    def sample(self, pyramid_images, shape):
        """Grey pixels (n_pixels,) of a frame (its grey pyramid) whose face has ``shape``."""
        return self.ref.sample(pyramid_images[self.pyramid], shape, 0.5 ** self.pyramid)


class AAM(ModelFolder):
    """An Active Appearance Model (see the module docstring for the parameter layout).

    Build one with :func:`build_aam`, load one with :meth:`AAM.load`. The attributes are those
    of docs/CONTRACTS.md ("aam"); arrays are read-only in spirit (do not modify them).
    """

    model_kind = "aam"
    format_version = FORMAT_VERSION

    def __init__(self, arrays, manifest):
        a = arrays
        self.manifest = manifest
        self.shape_mean = np.asarray(a["shape_mean"], dtype=np.float64)
        self.shape_modes = np.asarray(a["shape_modes"], dtype=np.float64)
        self.shape_sd = np.asarray(a["shape_sd"], dtype=np.float64)
        self.sim_basis = similarity_basis(self.shape_mean)
        self.triangles = np.asarray(a["triangles"], dtype=np.int64)
        self.ref_size = tuple(int(v) for v in a["ref_size"])
        self.frame_size = tuple(int(v) for v in a["frame_size"])
        self.default_similarity = np.asarray(a["default_similarity"], dtype=np.float64)
        self.reference = ReferenceFrame(self.shape_mean, self.triangles, self.ref_size)
        self.ref_mask = self.reference.mask
        self.ref_pixels = self.reference.pixels
        self.app_mean = np.asarray(a["app_mean"], dtype=np.float32)
        self.app_modes = np.asarray(a["app_modes"], dtype=np.float32)
        self.app_sd = np.asarray(a["app_sd"], dtype=np.float64)
        if self.app_mean.shape != (self.reference.n_pixels, 3):
            raise InputError(
                f"model arrays: app_mean has shape {self.app_mean.shape}, expected "
                f"({self.reference.n_pixels}, 3) for the reference frame")
        self.detector_calibration = np.asarray(a["detector_calibration"], dtype=np.float64)
        self.train_residual = np.asarray(a["train_residual"], dtype=np.float64)
        self.levels = []
        for i, lv in enumerate(manifest["levels"]):
            self.levels.append(FitLevel(lv["scale"], lv["pyramid"], a[f"level{i}_points"],
                                        self.triangles, lv["size"], a[f"level{i}_app_mean"],
                                        a[f"level{i}_app_modes"], lv.get("dilate", 0)))
        self._arrays = {k: np.asarray(v) for k, v in a.items()}
        self._fitter = None

    # --- sizes ------------------------------------------------------------------------
    @property
    def n_points(self):
        return len(self.shape_mean)

    @property
    def n_shape(self):
        return len(self.shape_modes)

    @property
    def n_app(self):
        return len(self.app_modes)

    @property
    def n_params(self):
        return 4 + self.n_shape + self.n_app

    def split_params(self, params):
        """``(similarity (T, 4), p (T, n_shape), lambda (T, n_app))`` of params (T, n_params)."""
        params = self.check_params(params)
        return params[:, :4], params[:, 4:4 + self.n_shape], params[:, 4 + self.n_shape:]

    def check_params(self, params, name="params"):
        params = np.asarray(params, dtype=np.float64)
        if params.ndim == 1:
            params = params[None]
        if params.ndim != 2 or params.shape[1] != self.n_params:
            raise InputError(f"{name}: expected (T, {self.n_params}) AAM parameters "
                             f"(4 + {self.n_shape} shape + {self.n_app} appearance), "
                             f"got {np.shape(params)}")
        if not np.all(np.isfinite(params)):
            raise InputError(f"{name}: contains NaN or infinite values")
        return params

    # --- instances --------------------------------------------------------------------
    def shape_instance(self, p):
        """Shapes in the reference frame: p (n_shape,) or (T, n_shape) -> (n, 2) or (T, n, 2)."""
        p = np.asarray(p, dtype=np.float64)
        s = self.shape_mean.ravel() + p @ self.shape_modes
        return s.reshape(p.shape[:-1] + (self.n_points, 2))

    def appearance_vector(self, lam):
        """Appearances (..., n_pixels, 3) float32 of lambda (..., n_app), not clipped."""
        lam = np.asarray(lam, dtype=np.float32)
        v = self.app_mean.ravel() + lam @ self.app_modes
        return v.reshape(lam.shape[:-1] + (self.reference.n_pixels, 3))

    def appearance_image(self, lam):
        """The appearance lambda (n_app,) as an (h, w, 3) uint8 image of the reference frame
        (pixels outside ``ref_mask`` are black)."""
        v = np.clip(self.appearance_vector(lam), 0, 255).astype(np.uint8)
        img = np.zeros(self.ref_size + (3,), np.uint8)
        img[self.ref_mask] = v
        return img

    def landmarks(self, params):
        """Frame landmarks (T, n_points, 2), 0-based pixels, of params (T, n_params)."""
        sim, p, _ = self.split_params(params)
        return apply_similarity(sim, self.shape_instance(p))

    def project_shape(self, landmarks):
        """``(similarity (T, 4), p (T, n_shape))`` of frame landmarks (T, n, 2)."""
        return project_shape(self.shape_mean, self.shape_modes, landmarks)

    def params_from_landmarks(self, landmarks, frames=None):
        """AAM parameters (T, n_params) of frame landmarks (T, n_points, 2).

        The similarity and p come from the landmarks (projected onto the shape model); lambda
        from ``frames`` (T, H, W, 3) RGB when given (the frame warped to the reference frame and
        projected onto the appearance modes), else 0.
        """
        L = check_shapes(landmarks, "landmarks", self.n_points)
        sim, p = self.project_shape(L)
        lam = np.zeros((len(L), self.n_app))
        if frames is not None:
            frames = _check_frames(frames, len(L))
            for t in range(len(L)):
                lam[t] = self.appearance_params(frames[t], L[t])
        return np.concatenate([sim, p, lam], axis=1)

    def appearance_params(self, frame, shape):
        """lambda (n_app,) of an RGB frame (H, W, 3) whose face has ``shape`` (n, 2)."""
        return self.appearance_from_samples(self.reference.sample(frame, shape)[None])[0]

    def appearance_from_samples(self, samples):
        """lambda (k, n_app) of ``k`` faces sampled in the reference frame (``k`` results of
        ``reference.sample``, (k, n_pixels, 3) or (k, n_pixels * 3) float32): one product for
        all of them (tracking solves a block of frames at once: a matrix product reads the
        modes once, 64 matrix-vector products read them 64 times, 3x the time)."""
        if getattr(self, "_mean_proj", None) is None:  # modes @ mean, once
            # C order: the loaded modes are Fortran-ordered, and that product is 25-80x
            # slower (0.13 ms -> 3.5-10 ms per frame, threaded OpenBLAS on 2 busy cores), which
            # made it 80% of tracking time
            self._modes_c = np.ascontiguousarray(self.app_modes)
            self._mean_proj = self._modes_c @ self.app_mean.ravel()
        V = np.asarray(samples, dtype=np.float32).reshape(len(samples), -1)
        return (V @ self._modes_c.T - self._mean_proj).astype(np.float64)

    # --- rendering --------------------------------------------------------------------
    def render(self, params, frame_size=None, background=None, alpha=1.0, feather=0,
               match_colour=False):
        """Synthesise faces placed by their similarity, as RGB frames.

        Parameters
        ----------
        params : np.ndarray [shape=(T, n_params)]
        frame_size : (H, W) or None
            Output size; ``None``: the background's size, else the training frames' size.
        background : np.ndarray [shape=(H, W, 3) or (T, H, W, 3), dtype=uint8] or None
            Drawn under the face (black when ``None``).
        alpha : float in [0, 1]
            Opacity of the face over the background.
        feather : int
            Soft edge width in pixels (0: hard edge).
        match_colour : bool
            Shift each face's colour to the background along its edge (no colour seam).

        Returns
        -------
        frames : np.ndarray [shape=(T, H, W, 3), dtype=uint8]
        """
        params = self.check_params(params)
        T = len(params)
        if background is not None:
            background = np.asarray(background)
            if background.ndim not in (3, 4) or background.shape[-1] != 3:
                raise InputError(f"background: expected (H, W, 3) or (T, H, W, 3) RGB, got "
                                 f"{background.shape}")
            if background.ndim == 4 and len(background) != T:
                raise InputError(f"background: {len(background)} frames for {T} parameter rows")
            frame_size = background.shape[-3:-1]
        H, W = frame_size if frame_size is not None else self.frame_size
        shapes = self.landmarks(params)
        lam = params[:, 4 + self.n_shape:].astype(np.float32)
        ref_pts = self.shape_instance(params[:, 4:4 + self.n_shape])
        out = np.empty((T, H, W, 3), np.uint8)
        if background is None:
            out[:] = 0
        else:
            out[:] = background.astype(np.uint8) if background.ndim == 4 else background[None]
        rect_mean, rect_modes = self._rect_appearance()
        h, w = self.ref_size
        for s in range(0, T, 32):  # appearance synthesis in blocks of frames (one BLAS call)
            apps = lam[s:s + 32] @ rect_modes
            apps += rect_mean
            np.clip(apps, 0, 255, out=apps)
            apps = apps.astype(np.uint8).reshape(-1, h, w, 3)
            for j, ref_img in enumerate(apps):
                t = s + j
                render_into(out[t], ref_img, ref_pts[t], shapes[t], self.triangles, alpha,
                            feather, match_colour)
        return out

    def _rect_appearance(self):
        """Mean and modes laid out over the whole reference rectangle (outside pixels copy
        their nearest inside pixel), so synthesis needs no scatter before the remap."""
        if getattr(self, "_rect", None) is None:
            idx = self.reference.fill_index
            mean = self.app_mean[idx].reshape(-1)
            modes = self.app_modes.reshape(self.n_app, -1, 3)[:, idx].reshape(self.n_app, -1)
            self._rect = (np.ascontiguousarray(mean), np.ascontiguousarray(modes))
        return self._rect

    def render_reference(self, params):
        """Faces in the reference frame (shape-normalised): (T, h, w, 3) uint8."""
        params = self.check_params(params)
        return np.stack([self.appearance_image(lam) for lam in params[:, 4 + self.n_shape:]])

    # --- fitting (see fit.py) -----------------------------------------------------------
    @property
    def fitter(self):
        """The default :class:`facegraph.nodes.aam.fit.Fitter` of this model (precomputed once)."""
        if self._fitter is None:
            self._fitter = Fitter(self)
        return self._fitter

    def fit_frame(self, frame, init=None, **options):
        """Fit the model to one RGB frame (an image, not training data: the model is already
        built); see :meth:`facegraph.nodes.aam.fit.Fitter.fit`."""
        fitter = self.fitter if not options else Fitter(self, **options)
        return fitter.fit(frame, init)

    # --- disk (the runtime's model layer) -------------------------------------------------
    def save(self, folder):
        """Write the model folder (``manifest.json`` + ``arrays.npz``) atomically."""
        return write_model(folder, self.model_kind, self.format_version, arrays=self._arrays,
                           fields=self.manifest, built_by={"module": __name__})

    @classmethod
    def load(cls, folder):
        """Read a model folder written by :meth:`save`; :class:`InputError` naming the file and
        the field or array for anything missing, malformed, changed or from another format."""
        m = read_model(folder, cls.model_kind, cls.format_version,
                       min_version=cls.format_version)
        for i in range(len(m.field("levels", list))):
            m.field(f"levels[{i}].scale", float)
            m.field(f"levels[{i}].pyramid", int)
            size = m.field(f"levels[{i}].size", list)
            if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
                raise InputError(f"{m.folder / 'manifest.json'}: field 'fields.levels[{i}].size' "
                                 f"must be two positive integers, got {size!r}")
            m.field(f"levels[{i}].dilate", int, default=0)
        arrays = {}
        names = _ARRAYS + [f"level{i}_{a}" for i in range(len(m.fields["levels"]))
                           for a in ("points", "app_mean", "app_modes")]
        for name in names:
            arrays[name] = m.array(name)
        return cls(arrays, m.fields)

    def __repr__(self):
        return (f"AAM(n_points={self.n_points}, n_shape={self.n_shape}, n_app={self.n_app}, "
                f"ref_size={self.ref_size}, levels={[lv.scale for lv in self.levels]})")


# --- building -------------------------------------------------------------------------------
def _even_subset(n, k):
    """Indices of at most ``k`` of ``n`` items, evenly spread."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


def build_aam(landmarks, frames, *, progress=None, **options):
    """Build an AAM from labelled frames.

    Parameters
    ----------
    landmarks : np.ndarray [shape=(N, n_points, 2)]
        0-based frame pixels.
    frames : np.ndarray [shape=(N, H, W, 3), dtype=uint8] or sequence of (H, W, 3)
        RGB frames: an array, or any object with ``__len__`` and ``__getitem__`` (frames are
        read in increasing index order, and only the appearance subset of them), so a caller
        can decode them lazily instead of holding every frame.
    progress : callable or None
        ``progress(done, total, what)``.
    **options
        See :data:`DEFAULTS`: ``shape_variance``, ``max_shape``, ``app_variance``, ``max_app``,
        ``max_app_fit``, ``scales``, ``margin``, ``max_app_frames``.

    Returns
    -------
    AAM
    """
    opt, L, frames = _check_build_inputs(landmarks, frames, options)
    N, n = L.shape[:2]
    H, W = np.asarray(frames[0]).shape[:2]
    report = progress or (lambda *a: None)
    s0_raw, s0, ref_size, sims, modes, shape_sd = _shape_model(L, opt)
    triangles = delaunay(s0)
    ref = ReferenceFrame(s0, triangles, ref_size)
    report(1, 4, "shape model")
    levels = _fitting_levels(s0_raw, triangles, opt)
    subset = _even_subset(N, int(opt["max_app_frames"]))
    colour, grey = _sample_appearance(frames, L, subset, ref, levels, report)
    app_mean, app_modes, app_ev, _ = pca(colour, variance=opt["app_variance"],
                                         max_modes=opt["max_app"])
    del colour
    report(3, 4, "appearance model")
    arrays = {
        "shape_mean": s0, "shape_modes": modes, "shape_sd": shape_sd,
        "triangles": triangles, "ref_size": np.array(ref_size), "frame_size": np.array([H, W]),
        "default_similarity": sims.mean(0),
        "app_mean": app_mean.reshape(-1, 3), "app_modes": app_modes,
        "app_sd": np.sqrt(np.maximum(app_ev, 0)),
    }
    arrays.update(_level_models(grey, levels, opt))
    arrays["detector_calibration"] = _calibrate_detector(frames, L, s0, _even_subset(N, 100))
    manifest = {
        "built_by": "facegraph.nodes.aam.build_aam",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "build_params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in opt.items()},
        "n_training_frames": int(N), "n_appearance_frames": int(len(subset)),
        "n_points": int(n), "n_shape": int(len(modes)), "n_app": int(len(app_modes)),
        "ref_size": list(ref_size), "frame_size": [int(H), int(W)],
        "shape_variance": (shape_sd ** 2).tolist(),
        "app_variance": app_ev.tolist(),
        "levels": [{"scale": lv["scale"], "pyramid": lv["pyramid"], "size": lv["size"],
                    "dilate": lv["dilate"]} for lv in levels],
        "train_residual_percentiles": {"50": float(arrays["train_residual"][0]),
                                       "90": float(arrays["train_residual"][1]),
                                       "99": float(arrays["train_residual"][2]),
                                       "100": float(arrays["train_residual"][3])},
    }
    report(4, 4, "done")
    return AAM(arrays, manifest)


def _check_build_inputs(landmarks, frames, options):
    """``(options with defaults, landmarks (N, n, 2), frames)`` checked for :func:`build_aam`."""
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise InputError(f"build_aam: unknown option(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    opt = {**DEFAULTS, **options}
    for name in ("shape_variance", "app_variance"):
        if not 0 < float(opt[name]) <= 1:
            raise InputError(f"build_aam: {name} must lie in (0, 1], got {opt[name]}")
    scales = sorted(float(s) for s in opt["scales"])
    if not scales or scales[0] <= 0 or scales[-1] > 1:
        raise InputError(f"build_aam: scales must lie in (0, 1], got {opt['scales']}")
    L = check_shapes(landmarks, "landmarks")
    N = len(L)
    if N < 3:
        raise InputError(f"build_aam: need at least 3 labelled frames, got {N}")
    frames = _check_frames(frames, N)
    H, W = np.asarray(frames[0]).shape[:2]
    slack = 0.1 * max(H, W)
    outside = ((L[..., 0] < -slack) | (L[..., 0] > W + slack) | (L[..., 1] < -slack)
               | (L[..., 1] > H + slack)).any(1)
    if outside.any():
        raise InputError(f"landmarks[{int(np.flatnonzero(outside)[0])}]: points lie outside the "
                         f"{W}x{H} frame")
    return opt, L, frames


def _shape_model(L, opt):
    """Procrustes, the reference frame at the average face size, similarity-free PCA.

    Returns ``(s0_raw, s0, ref_size, sims, modes, shape_sd)``: the mean shape at the origin
    and with the margin, the reference frame's (h, w), each shape's similarity (N, 4) from the
    reference frame, the orthonormal shape modes (k, 2n) and their standard deviations.
    """
    N, margin = len(L), int(opt["margin"])
    _, mean, gpa_sims = generalized_procrustes(L)
    size_scale = float(np.mean(1.0 / np.hypot(gpa_sims[:, 0], gpa_sims[:, 1])))
    s0_raw = mean * size_scale
    s0_raw -= s0_raw.min(0)
    s0 = s0_raw + margin
    ref_size = (int(np.ceil(s0[:, 1].max())) + margin + 1, int(np.ceil(s0[:, 0].max())) + margin + 1)
    sims = fit_similarity(s0, L)
    ref_shapes = apply_similarity(invert_similarity(sims), L).reshape(N, -1)
    Q = similarity_basis(s0)
    D = ref_shapes - s0.ravel()
    D -= (D @ Q.T) @ Q  # what a similarity explains is the global transform's job
    _, modes, ev, _ = pca(D, variance=opt["shape_variance"],
                          max_modes=opt["max_shape"], dtype=np.float64)
    modes -= (modes @ Q.T) @ Q
    qm, _ = np.linalg.qr(modes.T)
    modes = np.sign(np.sum(qm.T * modes, axis=1, keepdims=True)) * qm.T
    return s0_raw, s0, ref_size, sims, modes, np.sqrt(np.maximum(ev, 0))


def _fitting_levels(s0_raw, triangles, opt):
    """One dict per fitting scale (coarse first): scale, pyramid level, size, dilation and its
    :class:`ReferenceFrame`."""
    margin, levels = int(opt["margin"]), []
    for s in sorted(float(s) for s in opt["scales"]):
        pts = s0_raw * s + margin
        size = (int(np.ceil(pts[:, 1].max())) + margin + 1, int(np.ceil(pts[:, 0].max())) + margin + 1)
        dilate = int(round(opt["fit_margin"] * s)) if opt["fit_margin"] else 0
        dilate = max(dilate, 1) if opt["fit_margin"] else 0
        levels.append({"scale": s, "pyramid": _pyramid_level(s), "size": list(size),
                       "dilate": dilate, "ref": ReferenceFrame(pts, triangles, size, dilate)})
    return levels


def _sample_appearance(frames, L, subset, ref, levels, report):
    """The colour samples (len(subset), 3 n_pixels) at the reference frame and the grey samples
    of every fitting level, of the frames ``subset``."""
    H, W = np.asarray(frames[0]).shape[:2]
    n_pyr = max(lv["pyramid"] for lv in levels)
    colour = np.empty((len(subset), ref.n_pixels * 3), np.float32)
    grey = [np.empty((len(subset), lv["ref"].n_pixels), np.float32) for lv in levels]
    for j, i in enumerate(subset):
        frame = np.asarray(frames[i])
        if frame.shape[:2] != (H, W) or frame.dtype != np.uint8:
            raise InputError(f"frames[{i}]: expected ({H}, {W}, 3) uint8 like frames[0], "
                             f"got {frame.shape} {frame.dtype}")
        colour[j] = ref.sample(frame, L[i]).ravel()
        pyr = grey_pyramid(frame, n_pyr)
        for k, lv in enumerate(levels):
            grey[k][j] = lv["ref"].sample(pyr[lv["pyramid"]], L[i], 0.5 ** lv["pyramid"])
        if j % 100 == 0:
            report(1 + j / len(subset), 4, "sampling appearance")
    return colour, grey


def _level_models(grey, levels, opt):
    """The grey appearance model arrays of every fitting level and the training residual
    percentiles after project-out at the finest level (the lost-track test's scale)."""
    arrays = {}
    for k, lv in enumerate(levels):
        m, md, _, _ = pca(grey[k], variance=opt["app_variance"], max_modes=opt["max_app_fit"])
        arrays[f"level{k}_points"] = lv["ref"].points
        arrays[f"level{k}_app_mean"] = m
        arrays[f"level{k}_app_modes"] = md
    e = grey[-1] - m
    e -= (e @ md.T) @ md
    arrays["train_residual"] = np.percentile(np.sqrt((e ** 2).mean(1)), [50, 90, 99, 100])
    return arrays


def _calibrate_detector(frames, L, s0, indices):
    """The similarity, relative to a detected box, that places the mean shape where the
    labelled faces sit: (4,) ``(a/w, b/w, (tx-x)/w, (ty-y)/w)``, median over ``indices``."""
    rel = []
    for i in indices:
        boxes = detect_faces(np.asarray(frames[i]))
        if not len(boxes):
            continue
        c = L[i].mean(0)
        centres = boxes[:, :2] + boxes[:, 2:] / 2
        x, y, w, h = boxes[np.argmin(np.linalg.norm(centres - c, axis=1))]
        if not (x <= c[0] <= x + w and y <= c[1] <= y + h):
            continue
        a, b, tx, ty = fit_similarity(s0, L[i])
        rel.append([a / w, b / w, (tx - x) / w, (ty - y) / w])
    if not rel:  # no detection on the training frames: a box-shaped guess
        w = np.ptp(s0[:, 0])
        return np.array([1.0 / w, 0.0, 0.0, 0.1])
    return np.median(np.array(rel), axis=0)

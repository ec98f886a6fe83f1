"""Automatic 68-point landmarks: face detection, then a landmark predictor, with a per-frame
confidence and the checks that reject bad detections.

The built-in detector is dlib's: its HOG face detector (more reliable than OpenCV's Haar cascade
on real video; the cascade stays as the fallback for frames where HOG finds no face) and its
68-point shape predictor (Kazemi & Sullivan's regression-tree ensemble) from the
``face-recognition-models`` wheel. It is the annotator that made the sample data's labels, so
its labels and the shipped ones agree by construction.

**Licence:** the 68-point model was trained on the iBUG 300-W data set, whose licence restricts
it to non-commercial use; so does the model file. Install it with ``pip install
"facegraph[landmarks]"`` (``dlib-bin`` and ``face-recognition-models``).

Another detector replaces dlib's through :class:`LandmarkDetector`: a subclass (or any object
with ``name``, ``n_points`` and ``detect(frame) -> [Face, ...]``) named by an entry point in the
group ``facegraph.detectors``, or by ``"module:attribute"``, wherever a detector name is taken
(:func:`get_detector`, the ``detector`` parameter of the ``detect.*`` nodes).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.resources
import json
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from facegraph.nodes.aam.image import detect_faces
from facegraph.nodes.geometry import apply_similarity, fit_similarity
from facegraph.runtime import InputError

__all__ = ["Face", "LandmarkDetector", "DlibDetector", "HaarDetector", "get_detector",
           "check_face", "detect_landmarks", "largest_face", "mean_shape", "shape_error",
           "predictor_path", "REASONS", "LICENCE_NOTE"]

LICENCE_NOTE = ("dlib's 68-point model was trained on iBUG 300-W, which restricts it to "
                "non-commercial use")
INSTALL_HINT = 'install the landmark extra: pip install "facegraph[landmarks]"'

# Why a detection is not used (report.json counts these).
REASONS = ("no face", "low confidence", "outside the frame", "implausible shape")


@dataclass
class Face:
    """One face found in a frame.

    Attributes
    ----------
    box : np.ndarray [shape=(4,)]       x, y, w, h in frame pixels
    score : float                        the detector's confidence (dlib HOG: ~0..3, higher is surer)
    landmarks : np.ndarray [shape=(68, 2)] or None   0-based frame pixels
    method : str                         which detector found the box ("hog", "haar", ...)
    """

    box: np.ndarray
    score: float
    landmarks: np.ndarray | None = None
    method: str = ""


class LandmarkDetector:
    """The detector interface: ``detect(frame)`` returns the faces of one RGB frame (H, W, 3)
    uint8, largest first, each with its landmarks. Subclasses set ``name`` and ``n_points``."""

    name = ""
    n_points = 68

    def detect(self, frame):  # pragma: no cover - the interface
        raise NotImplementedError


def predictor_path():
    """The 68-point shape predictor shipped in ``face-recognition-models``, found with
    ``importlib.resources`` (the package's own helper imports ``pkg_resources``, which new
    setuptools no longer ships)."""
    try:
        root = importlib.resources.files("face_recognition_models")
    except ModuleNotFoundError:
        raise InputError(f"face-recognition-models is not installed: {INSTALL_HINT}") from None
    path = Path(str(root / "models" / "shape_predictor_68_face_landmarks.dat"))
    if not path.is_file():
        raise InputError(f"{path}: the 68-point shape predictor is missing ({INSTALL_HINT})")
    return path


def _import_dlib():
    try:
        import dlib  # deferred: optional (CONTRIBUTING.md, "Imports")
    except ImportError:
        raise InputError(f"dlib is not installed: {INSTALL_HINT}") from None
    return dlib


class DlibDetector(LandmarkDetector):
    """dlib's HOG face detector + 68-point shape predictor; OpenCV's Haar cascade when HOG finds
    no face (those faces get ``score`` 0 and ``method`` "haar").

    Parameters
    ----------
    upsample : int
        Times the frame is doubled before HOG detection (finds faces under ~80 pixels; each step
        costs about 4x).
    detect_width : int
        Frames wider than this are shrunk for the face detection only (the landmarks are
        predicted at full resolution), so HD video costs what 640-pixel video does.
    haar_fallback : bool
    """

    name = "dlib"

    def __init__(self, *, upsample=0, detect_width=640, haar_fallback=True):
        dlib = _import_dlib()
        self.upsample = int(upsample)
        self.detect_width = int(detect_width)
        self.haar_fallback = bool(haar_fallback)
        self._hog = dlib.get_frontal_face_detector()
        self._predictor = dlib.shape_predictor(str(predictor_path()))
        self._rect = dlib.rectangle
        self._lock = threading.Lock()  # one dlib object pair per detector: calls are serialised

    def landmarks(self, frame, box):
        """68 landmarks (68, 2) of the face in ``box`` (x, y, w, h) of an RGB frame."""
        x, y, w, h = (int(round(v)) for v in box)
        with self._lock:
            shape = self._predictor(frame, self._rect(x, y, x + w - 1, y + h - 1))
        return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)

    def boxes(self, frame):
        """``[(box, score, method), ...]`` largest first."""
        H, W = frame.shape[:2]
        f = 1.0
        small = frame
        if W > self.detect_width:
            f = self.detect_width / W
            small = cv2.resize(frame, (self.detect_width, int(round(H * f))),
                               interpolation=cv2.INTER_AREA)
        with self._lock:
            rects, scores, _ = self._hog.run(small, self.upsample, 0.0)
        found = [(np.array([r.left(), r.top(), r.width(), r.height()], float) / f, float(s), "hog")
                 for r, s in zip(rects, scores)]
        if not found and self.haar_fallback:
            found = [(np.asarray(b, float) / f, 0.0, "haar") for b in detect_faces(small)]
        found.sort(key=lambda b: -b[0][2] * b[0][3])
        return found

    def detect(self, frame):
        frame = _check_frame(frame)
        return [Face(box, score, self.landmarks(frame, box), method)
                for box, score, method in self.boxes(frame)]


class HaarDetector(DlibDetector):
    """OpenCV's Haar cascade for the face box, dlib's predictor for the landmarks (score 0)."""

    name = "haar"

    def boxes(self, frame):
        return [(np.asarray(b, float), 0.0, "haar") for b in detect_faces(frame)]


_BUILTIN = {"dlib": DlibDetector, "haar": HaarDetector}
_shared = {}
_shared_lock = threading.RLock()  # a plugin detector may wrap a built-in one


def get_detector(name="dlib", **options):
    """A detector by name: ``"dlib"``, ``"haar"``, an entry point of the group
    ``facegraph.detectors``, or ``"module:attribute"`` (a class or factory). An instance (any
    object with ``detect``) is returned as it is. Built-in detectors with the same options are
    shared within the process (loading the predictor takes about a second)."""
    if hasattr(name, "detect"):
        return name
    key = (name, tuple(sorted(options.items())))
    with _shared_lock:
        if key in _shared:
            return _shared[key]
        factory = _BUILTIN.get(name)
        if factory is None:
            eps = {ep.name: ep for ep in importlib.metadata.entry_points(group="facegraph.detectors")}
            if name in eps:
                factory = eps[name].load()
            elif isinstance(name, str) and ":" in name:
                module, _, attr = name.partition(":")
                try:
                    factory = getattr(importlib.import_module(module), attr)
                except (ImportError, AttributeError) as exc:
                    raise InputError(f"detector {name!r}: cannot load it ({exc})") from None
            else:
                raise InputError(f"unknown detector {name!r}; known: {sorted(_BUILTIN)} and "
                                 f"the entry points {sorted(eps)} (group facegraph.detectors), "
                                 "or 'module:attribute'")
        det = factory(**options)
        if not hasattr(det, "detect"):
            raise InputError(f"detector {name!r}: {det!r} has no detect(frame) method")
        _shared[key] = det
        return det


def _check_frame(frame):
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise InputError(f"frame: expected (H, W, 3) uint8 RGB, got {frame.shape} {frame.dtype}")
    return np.ascontiguousarray(frame)


_MEAN = None


def mean_shape():
    """The mean iBUG-68 shape (68, 2), centred, unit Frobenius norm, of 751 sample-data labels
    (``mean_shape68.json``): the reference of the shape checks."""
    global _MEAN
    if _MEAN is None:
        text = (Path(__file__).with_name("mean_shape68.json")).read_text()
        _MEAN = np.asarray(json.loads(text)["points"], dtype=np.float64)
    return _MEAN


def shape_error(landmarks):
    """How far 68-point shapes are from a face: the RMS point distance after a similarity onto
    the mean shape (unit size). (..., 68, 2) -> (...,). Real labels of the sample data stay
    under 0.045 (99.9% under 0.029); a scrambled or folded shape is far above."""
    L = np.asarray(landmarks, dtype=np.float64)
    mean = mean_shape()
    if L.shape[-2:] != mean.shape:
        return np.full(L.shape[:-2], np.inf)
    flat = L.reshape(-1, *mean.shape)
    sims = fit_similarity(flat, mean[None])
    aligned = apply_similarity(sims, flat)
    err = np.sqrt(((aligned - mean) ** 2).sum(-1).mean(-1))
    return err.reshape(L.shape[:-2])


def check_face(face, frame_size, *, min_score=0.0, max_shape_error=0.05, margin=0.0):
    """Why a detection is not good enough, or ``None`` when it is.

    Parameters
    ----------
    face : Face or None
    frame_size : (H, W)
    min_score : float
        Detections scoring below this are "low confidence" (Haar fallbacks score 0).
    max_shape_error : float
        Shapes further than this from a face (:func:`shape_error`) are "implausible shape".
    margin : float
        Points may lie this fraction of the frame size outside it (0: all must be inside).

    Returns
    -------
    str (one of :data:`REASONS`) or None
    """
    if face is None or face.landmarks is None:
        return "no face"
    if face.score < min_score:
        return "low confidence"
    H, W = frame_size
    L = face.landmarks
    mx, my = margin * W, margin * H
    if (L[:, 0].min() < -mx or L[:, 1].min() < -my or L[:, 0].max() > W - 1 + mx
            or L[:, 1].max() > H - 1 + my):
        return "outside the frame"
    if not np.all(np.isfinite(L)) or float(shape_error(L)) > max_shape_error:
        return "implausible shape"
    return None


def largest_face(faces, frame_size, n_points=68, **checks):
    """``(landmarks (n, 2), score, box (4,), reason)`` of the largest of ``faces`` (NaN arrays
    and score when there is none); ``reason`` is :func:`check_face`'s verdict (``None``: ok)."""
    face = faces[0] if faces else None
    why = check_face(face, frame_size, **checks)
    if face is None:
        return np.full((n_points, 2), np.nan), np.nan, np.full(4, np.nan), why
    L = face.landmarks if face.landmarks is not None else np.full((n_points, 2), np.nan)
    return np.asarray(L, float), float(face.score), np.asarray(face.box, float), why


def detect_landmarks(frames, detector="dlib", *, min_score=0.0, max_shape_error=0.05,
                     progress=None):
    """Landmarks of the largest face of every frame, with confidences and checks.

    Parameters
    ----------
    frames : np.ndarray [shape=(T, H, W, 3), dtype=uint8] or iterable of (H, W, 3)
    detector : str or LandmarkDetector
    min_score, max_shape_error : float
        See :func:`check_face`.
    progress : callable or None
        ``progress(done, total, what)``.

    Returns
    -------
    dict
        ``landmarks`` (T, n, 2) float64 (NaN where no face was found), ``confidence`` (T,)
        float64 (the detector's score; NaN where no face), ``ok`` (T,) bool (passed every
        check), ``reason`` list of T str or None, ``n_faces`` (T,) int, ``boxes`` (T, 4).
    """
    det = get_detector(detector)
    n = getattr(det, "n_points", 68)
    out = {"landmarks": [], "confidence": [], "ok": [], "reason": [], "n_faces": [], "boxes": []}
    total = len(frames) if hasattr(frames, "__len__") else None
    for t, frame in enumerate(frames):
        frame = _check_frame(frame)
        faces = det.detect(frame)
        L, score, box, why = largest_face(faces, frame.shape[:2], n, min_score=min_score,
                                          max_shape_error=max_shape_error)
        for k, v in zip(("landmarks", "confidence", "boxes", "reason", "n_faces"),
                        (L, score, box, why, len(faces))):
            out[k].append(v)
        out["ok"].append(why is None)
        if progress is not None:
            progress(t + 1, total, "detecting landmarks")
    return {"landmarks": np.array(out["landmarks"], dtype=np.float64).reshape(-1, n, 2),
            "confidence": np.array(out["confidence"], dtype=np.float64),
            "ok": np.array(out["ok"], dtype=bool), "reason": out["reason"],
            "n_faces": np.array(out["n_faces"], dtype=np.int64),
            "boxes": np.array(out["boxes"], dtype=np.float64).reshape(-1, 4)}

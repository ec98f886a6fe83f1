"""The ``detect`` family's nodes: thin adapters over :mod:`facegraph.nodes.detect.landmarks`.

``detect.faces``      Frames -> the largest face's box and confidence per frame (stream).
``detect.landmarks``  Frames -> 68 landmarks per frame, confidence, ``ok`` (stream).

Both take ``detector`` (``dlib``, ``haar``, an entry point of ``facegraph.detectors`` or
``module:attribute``). dlib's 68-point model is for non-commercial use only (its training data,
iBUG 300-W, restricts it); install it with ``pip install "facegraph[landmarks]"``.
"""

from __future__ import annotations

import numpy as np

from facegraph.runtime import Chunk, Node, Param, Port

from .landmarks import get_detector, largest_face

_DETECTOR_PARAMS = {
    "detector": Param(str, "dlib", doc="dlib (HOG + 68-point predictor, Haar fallback), haar, "
                      "an entry point of facegraph.detectors, or module:attribute"),
    "min_score": Param(float, 0.0, range=(-10.0, 10.0),
                       doc="detections scoring below this are not ok (Haar fallbacks score 0)"),
}


class _DetectNode(Node):
    def setup(self, values):
        self.values = values
        # the predictor loads in about a second: here, not on a live stream's first frame
        self.detector = get_detector(self.p["detector"])

    def _faces(self, chunk):
        return [self.detector.detect(f) for f in chunk.data]


class DetectFaces(_DetectNode):
    """The largest face of every frame: its box (NaN when there is none) and the detector's
    confidence."""

    type_name = "detect.faces"
    version = "1"
    inputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB")}
    outputs = {"boxes": Port("Boxes", doc="float64 (T, 4) x, y, w, h (NaN: no face)"),
               "confidence": Port("Confidence", doc="float64 (T,) detector score (NaN: no face)"),
               "count": Port("Array", doc="int64 (T,) faces found")}
    params = dict(_DETECTOR_PARAMS)

    def process(self, chunks):
        fr = chunks["frames"].core
        found = self._faces(fr)
        boxes = np.array([f[0].box if f else np.full(4, np.nan) for f in found], float)
        score = np.array([f[0].score if f else np.nan for f in found], float)
        count = np.array([len(f) for f in found], np.int64)
        return {"boxes": Chunk(boxes.reshape(-1, 4), fr.t_us, fr.meta),
                "confidence": Chunk(score, fr.t_us, fr.meta),
                "count": Chunk(count, fr.t_us, fr.meta)}


class DetectLandmarks(_DetectNode):
    """68 landmarks of the largest face of every frame (NaN where no face was found), the
    detector's confidence, and ``ok``: the detection passed the checks (confident enough,
    inside the frame, a plausible face shape)."""

    type_name = "detect.landmarks"
    version = "1"
    inputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB")}
    outputs = {"landmarks": Port("Landmarks", doc="float64 (T, 68, 2) 0-based pixels (NaN: none)"),
               "confidence": Port("Confidence", doc="float64 (T,) detector score (NaN: no face)"),
               "ok": Port("Flags", doc="bool (T,): a usable detection")}
    params = {**_DETECTOR_PARAMS,
              "max_shape_error": Param(float, 0.05, range=(0.0, 1.0),
                                       doc="shapes further than this from a face are not ok")}

    def process(self, chunks):
        fr = chunks["frames"].core
        n = getattr(self.detector, "n_points", 68)
        L, C, ok = [], [], []
        for frame, faces in zip(fr.data, self._faces(fr)):
            lm, score, _, why = largest_face(faces, np.asarray(frame).shape[:2], n,
                                             min_score=self.p["min_score"],
                                             max_shape_error=self.p["max_shape_error"])
            L.append(lm)
            C.append(score)
            ok.append(why is None)
        H, W = np.asarray(fr.data[0]).shape[:2] if len(fr) else (0, 0)
        meta = {**fr.meta, "frame_size": (H, W)}
        return {"landmarks": Chunk(np.array(L, float).reshape(-1, n, 2), fr.t_us, meta),
                "confidence": Chunk(np.array(C, float), fr.t_us, meta),
                "ok": Chunk(np.array(ok, bool), fr.t_us, meta)}

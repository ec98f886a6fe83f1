"""Image helpers the model and its fitter share: grey pyramids and OpenCV's Haar face detector."""

from __future__ import annotations

import cv2
import numpy as np

from facegraph.runtime import InputError

__all__ = ["grey_pyramid", "load_detector", "detect_faces"]


def grey_pyramid(frame, levels):
    """float32 grey images of an RGB frame (H, W, 3) uint8: ``[full, half, quarter, ...]``
    (``levels + 1`` images, ``cv2.pyrDown``)."""
    g = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY).astype(np.float32)
    out = [g]
    for _ in range(levels):
        out.append(cv2.pyrDown(out[-1]))
    return out


_CASCADE = None


def load_detector():
    """OpenCV's frontal Haar cascade, loaded once per process (about 15 ms: trackers load it
    in their setup, so a live stream's first frame does not pay for it)."""
    global _CASCADE
    if _CASCADE is None:
        path = cv2.data.haarcascades + "haarcascade_frontalface_default.xml"
        cascade = cv2.CascadeClassifier(path)
        if cascade.empty():
            raise InputError(f"{path}: cannot load OpenCV's Haar cascade")
        _CASCADE = cascade
    return _CASCADE


def detect_faces(frame):
    """Face boxes (k, 4) ``x, y, w, h`` in an RGB frame (H, W, 3), OpenCV's frontal Haar
    cascade, largest first."""
    load_detector()
    g = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
    boxes = _CASCADE.detectMultiScale(g, scaleFactor=1.1, minNeighbors=4, minSize=(40, 40))
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return boxes[np.argsort(-boxes[:, 2] * boxes[:, 3])]

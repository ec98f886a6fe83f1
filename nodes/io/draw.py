"""Drawing for looking at results: landmarks and mesh over frames, side-by-side composition.

All functions take and return RGB uint8 frames, (H, W, 3) or (T, H, W, 3), and never modify
their input. Drawing uses OpenCV (anti-aliased, sub-pixel positions through ``shift``).
"""

from __future__ import annotations

import cv2
import numpy as np

from facegraph.runtime import InputError

_SHIFT = 4  # cv2 fixed-point fraction bits: points are drawn at 1/16 pixel precision


def _as_batch(frames, what="frames"):
    frames = np.asarray(frames)
    single = frames.ndim == 3
    if single:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise InputError(f"{what} must be uint8 RGB (T, H, W, 3), got {frames.dtype} "
                         f"{frames.shape}")
    return frames, single


def mesh_edges(triangles):
    """The unique undirected edges of a triangle list (n_tri, 3) -> int (n_edges, 2)."""
    tri = np.asarray(triangles, dtype=np.int64)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise InputError(f"triangles must have shape (n_tri, 3), got {tri.shape}")
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def draw_landmarks(frames, landmarks, triangles=None, *, color=(0, 255, 0),
                   edge_color=(255, 255, 0), radius=2, thickness=1):
    """Draw points (and mesh edges) over frames.

    Parameters
    ----------
    frames : np.ndarray [shape=(T, H, W, 3) or (H, W, 3), dtype=uint8]
    landmarks : np.ndarray [shape=(T, n, 2) or (n, 2)]
        x, y in 0-based pixels. Points with NaN coordinates are skipped (and their edges).
    triangles : np.ndarray [shape=(n_tri, 3), dtype=int] or None
        Indices into the points; their edges are drawn under the points.
    color, edge_color : (r, g, b)
    radius, thickness : int
        Dot radius and edge line width in pixels.

    Returns
    -------
    np.ndarray
        A copy of ``frames`` with the drawing, same shape.
    """
    frames, single = _as_batch(frames)
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim == 2:
        lm = lm[None]
    if lm.ndim != 3 or lm.shape[2] != 2 or len(lm) != len(frames):
        raise InputError(f"landmarks must have shape (T, n, 2) with T = {len(frames)} frames, "
                         f"got {lm.shape}")
    edges = mesh_edges(triangles) if triangles is not None else None
    if edges is not None and len(edges) and edges.max() >= lm.shape[1]:
        raise InputError(f"triangles refer to point {edges.max()} but there are only "
                         f"{lm.shape[1]} points")
    out = frames.copy()
    scale = 1 << _SHIFT
    for img, pts in zip(out, lm):
        ok = np.all(np.isfinite(pts), axis=1)
        # clip far-away points so cv2's fixed-point arithmetic cannot overflow
        fixed = np.round(np.clip(np.where(ok[:, None], pts, 0), -1e5, 1e5) * scale).astype(np.int32)
        if edges is not None:
            good = ok[edges[:, 0]] & ok[edges[:, 1]]
            lines = fixed[edges[good]].reshape(-1, 2, 1, 2)
            cv2.polylines(img, list(lines), False, edge_color, thickness, cv2.LINE_AA, _SHIFT)
        for (x, y) in fixed[ok]:
            cv2.circle(img, (int(x), int(y)), radius * scale, color, -1, cv2.LINE_AA, _SHIFT)
    return out[0] if single else out


def resize_to_height(frames, height):
    """Scale frames (T, H, W, 3) to ``height`` keeping the aspect ratio (area interpolation
    when shrinking, linear when enlarging)."""
    frames, single = _as_batch(frames)
    h, w = frames.shape[1:3]
    if h == height:
        return frames[0] if single else frames
    new_w = max(1, int(round(w * height / h)))
    interp = cv2.INTER_AREA if height < h else cv2.INTER_LINEAR
    out = np.stack([cv2.resize(f, (new_w, height), interpolation=interp) for f in frames])
    return out[0] if single else out


def side_by_side(left, right, height=None, gap=0):
    """Compose two frame sequences left and right, both scaled to the same height.

    Parameters
    ----------
    left, right : np.ndarray [shape=(T, H, W, 3) or (H, W, 3), dtype=uint8]
        Same number of frames T; sizes may differ.
    height : int or None
        Output height; ``None``: the left frames' height.
    gap : int
        Black columns between the two.

    Returns
    -------
    np.ndarray [shape=(T, height, W_left' + gap + W_right', 3), dtype=uint8]
    """
    left, single = _as_batch(left, "left frames")
    right, _ = _as_batch(right, "right frames")
    if len(left) != len(right):
        raise InputError(f"side_by_side: {len(left)} left frames but {len(right)} right frames")
    height = int(height or left.shape[1])
    if height < 1:
        raise InputError(f"side_by_side: height must be positive, got {height}")
    a, b = resize_to_height(left, height), resize_to_height(right, height)
    parts = [a, np.zeros((len(a), height, gap, 3), np.uint8), b] if gap else [a, b]
    out = np.concatenate(parts, axis=2)
    return out[0] if single else out

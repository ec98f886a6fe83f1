"""Drawing a moving face over a still without seams.

A face rendered over a still photograph of the person shows two faces wherever they disagree:
the still's brows above the rendered ones when the head moves, its chin under an opening jaw. A
:class:`StillFollower` warps the still, every frame, so that its face lands where the rendered
face is: piecewise-affine over a mesh of the still's own landmarks (fitted once by the model),
a ring around the head that moves rigidly with the face (hair, ears, neck) and fixed points on
the frame's edge, so the edge stays still and the background in between stretches smoothly.
:func:`~facegraph.nodes.geometry.colour_offset` measures the colour step between a rendered face
and the picture around it, so the face can be shifted to match.
"""

from __future__ import annotations

import cv2
import numpy as np

from facegraph.runtime import InputError

from ..geometry import apply_similarity, colour_offset, delaunay, fit_similarity, triangle_affines

__all__ = ["StillFollower", "colour_offset", "face_ssim"]


class StillFollower:
    """Warps a still so its face follows a moving face.

    Parameters
    ----------
    still : np.ndarray [shape=(H, W, 3), dtype=uint8]
    landmarks : np.ndarray [shape=(n_points, 2)]   the still's face, 0-based pixels
    ring : (float, float)
        Semi-axes of the rigid ring around the face centre, in face half-widths and
        half-heights (the hair reaches above the brows, the neck below the chin).
    n_ring : int          points on the ring
    edge : int            fixed points along each side of the frame
    map_scale : float     the warp's map is computed at this fraction of the frame size and
                          interpolated up (the displacement is smooth: piecewise affine, and
                          the face itself is drawn over it); 0.5 makes a frame about 4x faster

    Attributes
    ----------
    points_ : np.ndarray [shape=(n_points + n_ring + n_edge, 2)]   the still's mesh points
    triangles_ : np.ndarray [shape=(n_tri, 3)]
    """

    def __init__(self, still, landmarks, *, ring=(1.6, 1.9), n_ring=16, edge=5, map_scale=0.5):
        still = np.asarray(still)
        if still.ndim != 3 or still.shape[2] != 3 or still.dtype != np.uint8:
            raise InputError(f"still: expected a uint8 (H, W, 3) RGB image, got {still.dtype} "
                             f"{still.shape}")
        L = np.asarray(landmarks, float)
        if L.ndim != 2 or L.shape[1] != 2 or not np.all(np.isfinite(L)):
            raise InputError(f"still landmarks: expected finite (n, 2) points, got {L.shape}")
        self.still = still
        self.landmarks = L
        H, W = still.shape[:2]
        centre = (L.min(0) + L.max(0)) / 2
        half = np.maximum((L.max(0) - L.min(0)) / 2, 1.0)
        ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
        ringp = centre + np.column_stack([np.cos(ang) * half[0] * ring[0],
                                          np.sin(ang) * half[1] * ring[1]])
        margin = 0.06 * min(H, W)  # ring points stay inside the fixed frame edge
        ringp = np.clip(ringp, margin, [W - 1 - margin, H - 1 - margin])
        t = np.linspace(0, 1, edge + 1)[:-1]
        x1, y1 = W - 1.0, H - 1.0
        border = np.concatenate([np.column_stack([t * x1, 0 * t]),
                                 np.column_stack([x1 + 0 * t, t * y1]),
                                 np.column_stack([x1 - t * x1, y1 + 0 * t]),
                                 np.column_stack([0 * t, y1 - t * y1])])
        self._n, self._nr = len(L), n_ring
        self.ring_ = ringp
        self.border_ = border
        self.points_ = np.concatenate([L, ringp, border])
        self.triangles_ = delaunay(self.points_)
        self.map_scale = float(map_scale)

    def target_points(self, landmarks):
        """Where the still's mesh points go for a face at ``landmarks`` (n_points, 2)."""
        L = np.asarray(landmarks, float)
        sim = fit_similarity(self.landmarks, L[None])[0]   # the head's rigid motion
        ring = apply_similarity(sim[None], self.ring_[None])[0]
        return np.concatenate([L, ring, self.border_])

    def warp(self, landmarks):
        """The still with its face moved to ``landmarks`` (n_points, 2): (H, W, 3) uint8."""
        H, W = self.still.shape[:2]
        s = self.map_scale
        h, w = int(np.ceil(H * s)), int(np.ceil(W * s))
        target = self.target_points(landmarks)
        # which triangle covers each map pixel (OpenCV rasterises), then its affine back into
        # the still: one remap, no per-pixel tests
        index = np.zeros((h, w), np.uint16)
        pts = np.round(target * s * 16).astype(np.int32)[self.triangles_]
        for t, tri in enumerate(pts):
            cv2.fillConvexPoly(index, tri, t + 1, lineType=cv2.LINE_8, shift=4)
        coef = np.empty((len(self.triangles_) + 1, 6), np.float32)
        coef[0] = (1, 0, 0, 0, 1, 0)                       # uncovered (edge rounding): identity
        coef[1:] = triangle_affines(target, self.points_, self.triangles_).reshape(-1, 6)
        c = coef[index]                                    # (h, w, 6)
        xs = ((np.arange(w) + 0.5) / s - 0.5).astype(np.float32)[None, :]   # full-frame x, y
        ys = ((np.arange(h) + 0.5) / s - 0.5).astype(np.float32)[:, None]   # of map pixels
        mx = c[..., 0] * xs + c[..., 1] * ys + c[..., 2]
        my = c[..., 3] * xs + c[..., 4] * ys + c[..., 5]
        if (h, w) != (H, W):
            mx = cv2.resize(mx, (W, H), interpolation=cv2.INTER_LINEAR)
            my = cv2.resize(my, (W, H), interpolation=cv2.INTER_LINEAR)
        out = cv2.remap(self.still, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        e = int(np.ceil(1 / s))   # the interpolated map is half a map pixel off at the edge,
        out[:e], out[-e:] = self.still[:e], self.still[-e:]    # which does not move anyway
        out[:, :e], out[:, -e:] = self.still[:, :e], self.still[:, -e:]
        return out

    def warp_many(self, landmarks):
        """:meth:`warp` per frame: (T, n_points, 2) -> (T, H, W, 3) uint8."""
        return np.stack([self.warp(L) for L in np.asarray(landmarks, float)])


def face_ssim(original, rendered, landmarks):
    """Structural similarity (grey, OpenCV's ``quality`` module) of a rendered frame against the
    original, averaged over the face: the convex hull of the landmarks.

    Parameters
    ----------
    original, rendered : np.ndarray [shape=(H, W, 3), dtype=uint8]   RGB frames
    landmarks : np.ndarray [shape=(n_points, 2)]                      the face, 0-based pixels

    Returns
    -------
    float : mean SSIM over the face's pixels, in [-1, 1] (1: identical).
    """
    L = np.asarray(landmarks, float)
    H, W = original.shape[:2]
    x0, y0 = (int(max(v - 8, 0)) for v in L.min(0))
    x1, y1 = (int(min(v + 8, m)) for v, m in zip(L.max(0), (W, H)))
    if x1 - x0 < 16 or y1 - y0 < 16:
        raise InputError(f"face_ssim: the face box {x0},{y0}-{x1},{y1} is too small")
    a = cv2.cvtColor(np.ascontiguousarray(original[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(np.ascontiguousarray(rendered[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY)
    _, smap = cv2.quality.QualitySSIM_compute(a, b)
    hull = np.zeros(a.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(L - (x0, y0)).astype(np.int32)), 1)
    smap = np.asarray(smap)
    smap = smap[..., 0] if smap.ndim == 3 else smap
    return float(smap[hull > 0].mean())

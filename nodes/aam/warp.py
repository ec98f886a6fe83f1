"""Piecewise-affine warps between a reference frame and images, each one ``cv2.remap``.

Sampling an image into the reference frame (:class:`ReferenceFrame`): every pixel of the
reference rectangle is assigned, once, a triangle of the reference shape and its barycentric
coordinates (pixels outside the shape get the nearest triangle, extrapolated affinely, so the
warped rectangle has sensible values for gradients at the border). The map for a target shape
is then one sparse product ``B @ shape`` and the warp one ``cv2.remap``.

Drawing the reference frame into an image (:func:`render_into`): the target triangles are
rasterised by OpenCV (``cv2.fillConvexPoly``) into a triangle-index image, each pixel's
reference coordinates come from its triangle's inverse affine, and one ``cv2.remap`` samples.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import sparse

__all__ = ["ReferenceFrame", "render_into", "triangle_affines"]


def _barycentric(points, corners):
    """Barycentric coordinates (P, n_tri, 3) of ``points`` (P, 2) in triangles ``corners``
    (n_tri, 3, 2)."""
    a = corners[:, 0]
    v0 = corners[:, 1] - a
    v1 = corners[:, 2] - a
    det = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    d = points[:, None, :] - a[None]
    l1 = (d[..., 0] * v1[None, :, 1] - v1[None, :, 0] * d[..., 1]) / det
    l2 = (v0[None, :, 0] * d[..., 1] - d[..., 0] * v0[None, :, 1]) / det
    return np.stack([1 - l1 - l2, l1, l2], axis=-1)


class ReferenceFrame:
    """A rectangle ``size = (h, w)`` holding a reference shape, with the per-pixel triangle and
    barycentric coordinates precomputed.

    Parameters
    ----------
    points : np.ndarray [shape=(n_points, 2)]
        The reference shape, x, y in pixels of the rectangle.
    triangles : np.ndarray [shape=(n_tri, 3)]
    size : (int, int)
        ``(h, w)``.
    dilate : int
        Grow the mask by this many pixels outside the shape (fitting levels use it so the
        face's outline, e.g. the jaw against the neck, is seen from both sides).

    Attributes
    ----------
    mask : np.ndarray [shape=(h, w), dtype=bool]   pixels inside the shape
    pixels : np.ndarray [shape=(n_pixels, 2)]      (row, col) of the mask, in vector order
    tri_of_pixel : np.ndarray [shape=(h*w,)]       triangle of each rectangle pixel (row-major)
    bary : np.ndarray [shape=(h*w, 3)]
    B : scipy.sparse.csr_matrix [shape=(h*w, n_points)]
        ``B @ shape`` gives the image position of every rectangle pixel.
    """

    def __init__(self, points, triangles, size, dilate=0):
        self.points = np.asarray(points, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.size = (int(size[0]), int(size[1]))
        h, w = self.size
        yy, xx = np.mgrid[0:h, 0:w]
        grid = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
        corners = self.points[self.triangles]
        tri = np.empty(h * w, dtype=np.int64)
        bary = np.empty((h * w, 3))
        inside = np.zeros(h * w, dtype=bool)
        for s in range(0, h * w, 4096):  # bounded memory: 4096 x n_tri x 3 at a time
            lam = _barycentric(grid[s:s + 4096], corners)
            score = lam.min(-1)
            best = score.argmax(1)
            tri[s:s + 4096] = best
            bary[s:s + 4096] = lam[np.arange(len(best)), best]
            inside[s:s + 4096] = score[np.arange(len(best)), best] >= -1e-9
        self.tri_of_pixel, self.bary = tri, bary
        if dilate > 0:
            import cv2 as _cv2
            k = 2 * int(dilate) + 1
            grown = _cv2.dilate(inside.reshape(h, w).astype(np.uint8),
                                _cv2.getStructuringElement(_cv2.MORPH_ELLIPSE, (k, k)))
            grown[[0, -1], :] = 0  # keep a one-pixel border for gradients
            grown[:, [0, -1]] = 0
            inside = grown.ravel().astype(bool) | inside
        self.dilate = int(dilate)
        self.mask = inside.reshape(h, w)
        self.flat_index = np.flatnonzero(inside)
        self.pixels = np.stack(np.divmod(self.flat_index, w), axis=1)
        rows = np.repeat(np.arange(h * w), 3)
        self.B = sparse.csr_matrix((bary.ravel(), (rows, self.triangles[tri].ravel())),
                                   shape=(h * w, len(self.points)))
        self.B_masked = self.B[self.flat_index].tocsr()  # rows of the masked pixels only
        # nearest masked pixel of every rectangle pixel: fills the outside before a remap
        from scipy import ndimage
        _, (ri, ci) = ndimage.distance_transform_edt(~self.mask, return_indices=True)
        pos = np.full(h * w, -1, dtype=np.int64)
        pos[self.flat_index] = np.arange(len(self.flat_index))
        self.fill_index = pos[(ri * w + ci).ravel()]

    @property
    def n_pixels(self):
        return len(self.flat_index)

    def maps(self, shape, scale=1.0):
        """``cv2.remap`` maps (h, w) float32 x and y: where each reference pixel lies in an image
        whose shape is ``shape`` (n_points, 2), times ``scale`` (for a pyramid level)."""
        xy = self.B @ np.asarray(shape, dtype=np.float64)
        if scale != 1.0:
            xy *= scale
        h, w = self.size
        xy = xy.astype(np.float32)
        return xy[:, 0].reshape(h, w), xy[:, 1].reshape(h, w)

    def warp(self, image, shape, scale=1.0, border=cv2.BORDER_REPLICATE):
        """Sample ``image`` (H, W[, C]) over the rectangle, ``image``'s face having ``shape``.

        Returns the (h, w[, C]) warped image (same dtype as ``image``, bilinear).
        """
        mx, my = self.maps(shape, scale)
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=border)

    def sample(self, image, shape, scale=1.0):
        """The warped image's masked pixels as a float32 (n_pixels[, C]) vector (one remap over
        a (1, n_pixels) map: only the masked pixels are computed)."""
        xy = self.B_masked @ np.asarray(shape, dtype=np.float64)
        if scale != 1.0:
            xy *= scale
        xy = xy.astype(np.float32)
        out = cv2.remap(image, xy[:, 0].reshape(1, -1), xy[:, 1].reshape(1, -1),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape((self.n_pixels,) + out.shape[2:]).astype(np.float32, copy=False)

    def image_from_pixels(self, values):
        """Values at the masked pixels (n_pixels[, C]) -> a full (h, w[, C]) rectangle, the
        outside filled with the nearest inside value (safe for bilinear sampling)."""
        values = np.asarray(values)
        h, w = self.size
        return values[self.fill_index].reshape((h, w) + values.shape[1:])


def triangle_affines(src, dst, triangles):
    """Per-triangle affine maps (..., n_tri, 2, 3) taking ``src`` triangles onto ``dst``
    triangles (both (n, 2) or batches (..., n, 2)); closed form (2 x 2 inverses), since it runs
    once per rendered frame."""
    s = np.asarray(src, dtype=np.float64)[..., triangles, :]  # (..., n_tri, 3, 2)
    d = np.asarray(dst, dtype=np.float64)[..., triangles, :]
    e1, e2 = s[..., 1, :] - s[..., 0, :], s[..., 2, :] - s[..., 0, :]
    f1, f2 = d[..., 1, :] - d[..., 0, :], d[..., 2, :] - d[..., 0, :]
    det = e1[..., 0] * e2[..., 1] - e2[..., 0] * e1[..., 1]
    det = np.where(np.abs(det) < 1e-9, np.inf, det)  # a flat triangle maps to its first corner
    # inverse of the source edge matrix [e1 e2] (columns)
    i00, i01 = e2[..., 1] / det, -e2[..., 0] / det
    i10, i11 = -e1[..., 1] / det, e1[..., 0] / det
    out = np.empty(s.shape[:-2] + (2, 3))
    for r in range(2):  # linear part: [f1 f2] @ inv([e1 e2])
        out[..., r, 0] = f1[..., r] * i00 + f2[..., r] * i10
        out[..., r, 1] = f1[..., r] * i01 + f2[..., r] * i11
    out[..., :, 2] = d[..., 0, :] - np.einsum("...ij,...j->...i", out[..., :, :2], s[..., 0, :])
    return out


def render_into(canvas, ref_image, ref_points, shape, triangles, alpha=1.0, feather=0):
    """Draw ``ref_image`` (h, w, C), whose face has ``ref_points``, into ``canvas`` (H, W, C)
    so that the face has ``shape`` (both (n, 2)), in place.

    Parameters
    ----------
    alpha : float in [0, 1]
        Opacity of the drawn face over the canvas.
    feather : int
        Width in pixels of a soft edge (0: hard edge).

    Returns
    -------
    canvas : the same array.
    """
    H, W = canvas.shape[:2]
    shape = np.asarray(shape, dtype=np.float64)
    x0 = int(max(np.floor(shape[:, 0].min()) - 1, 0))
    y0 = int(max(np.floor(shape[:, 1].min()) - 1, 0))
    x1 = int(min(np.ceil(shape[:, 0].max()) + 2, W))
    y1 = int(min(np.ceil(shape[:, 1].max()) + 2, H))
    if x1 <= x0 or y1 <= y0:
        return canvas
    local = shape - (x0, y0)
    n_tri = len(triangles)
    dtype = np.uint8 if n_tri < 255 else np.uint16
    index = np.zeros((y1 - y0, x1 - x0), dtype=dtype)
    pts = np.round(local * 16).astype(np.int32)[triangles]  # 4 bits of sub-pixel precision
    for t in range(n_tri):  # OpenCV rasterises; one call per triangle, no per-pixel tests
        cv2.fillConvexPoly(index, pts[t], t + 1, lineType=cv2.LINE_8, shift=4)
    inv = triangle_affines(local, ref_points, triangles)  # frame -> reference, (n_tri, 2, 3)
    coef = np.empty((n_tri + 1, 6), np.float32)
    coef[0] = (0, 0, -1e4, 0, 0, -1e4)  # outside every triangle: sample nothing
    coef[1:] = inv.reshape(n_tri, 6)
    coef = np.ascontiguousarray(coef.T)  # (6, n_tri + 1): contiguous gathers below
    h, w = index.shape
    xs = np.arange(w, dtype=np.float32)[None, :]
    ys = np.arange(h, dtype=np.float32)[:, None]
    flat = index.ravel()
    c = [np.take(coef[k], flat).reshape(h, w) for k in range(6)]  # each pixel's affine
    mapx = c[0] * xs
    mapx += c[1] * ys
    mapx += c[2]
    mapy = c[3] * xs
    mapy += c[4] * ys
    mapy += c[5]
    patch = cv2.remap(ref_image, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    region = canvas[y0:y1, x0:x1]
    if feather <= 0 and alpha >= 1.0:
        cv2.copyTo(patch, index, region)  # region[index > 0] = patch[index > 0]
        return canvas
    m = (index > 0).astype(np.float32)
    if feather > 0:
        m = cv2.erode(m, np.ones((3, 3), np.uint8), iterations=int(feather) // 2 + 1)
        m = cv2.GaussianBlur(m, (0, 0), max(feather / 2.0, 0.5)) * (index > 0)
    m *= float(alpha)
    m = m[..., None] if region.ndim == 3 else m
    region[:] = (m * patch + (1 - m) * region).astype(canvas.dtype)
    return canvas

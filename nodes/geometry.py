"""Geometry shared by the face families: similarity transforms, Procrustes, triangulation and
piecewise-affine warps (aam, retarget, the dense 2D+3D model and 2D rendering all use these).

**Similarities.** Two forms, one :func:`apply_similarity`:

- the 2-D 4-vector ``(a, b, tx, ty)`` mapping a point ``u`` to ``[[a, -b], [b, a]] @ u + (tx, ty)``
  (``a = s cos(theta)``, ``b = s sin(theta)``), the AAMParams layout's first four entries; batched
  over leading axes (:func:`fit_similarity`, :func:`invert_similarity`, :func:`similarity_matrix`);
- :class:`Similarity` ``(scale, rotation, shift)`` in any dimension d (:func:`umeyama`), for
  3-D shapes and where the rotation matrix itself is wanted.

Shapes are arrays of points ``(..., n_points, d)`` holding ``x, y[, z]`` in pixels (x right,
y down).

**Piecewise-affine warps**, each one ``cv2.remap``. Sampling an image into a reference frame
(:class:`ReferenceFrame`): every pixel of the reference rectangle is assigned, once, a triangle of
the reference shape and its barycentric coordinates (pixels outside the shape get the nearest
triangle, extrapolated affinely, so the warped rectangle has sensible values for gradients at the
border). The map for a target shape is then one sparse product ``B @ shape`` and the warp one
``cv2.remap``; :func:`reference_warp_matrix` turns it into a sparse matrix between two sampled
reference frames. Drawing the reference frame into an image (:func:`render_into`): the target
triangles are rasterised by OpenCV (``cv2.fillConvexPoly``) into a triangle-index image, each
pixel's reference coordinates come from its triangle's inverse affine, and one ``cv2.remap``
samples.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import cv2
import numpy as np

from facegraph.runtime import InputError

__all__ = [
    "check_shapes", "Similarity", "apply_similarity", "fit_similarity", "invert_similarity",
    "similarity_matrix", "umeyama", "generalized_procrustes", "procrustes_error",
    "similarity_basis", "delaunay", "signed_areas", "ReferenceFrame", "render_into",
    "colour_offset", "masked_map", "triangle_affines", "reference_warp_matrix", "bilinear_matrix",
]


# --------------------------------------------------------------------------------------------
# similarities and Procrustes
# --------------------------------------------------------------------------------------------
def check_shapes(shapes, name="landmarks", n_points=None):
    """``shapes`` as float64 ``(N, n_points, 2)``; :class:`InputError` naming ``name`` when the
    shape is wrong or a value is not finite."""
    arr = np.asarray(shapes, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 2:
        raise InputError(f"{name}: expected shape (N, n_points, 2), got {np.shape(shapes)}")
    if n_points is not None and arr.shape[1] != n_points:
        raise InputError(f"{name}: expected {n_points} points, got {arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return arr


class Similarity(NamedTuple):
    """A similarity in d dimensions: ``x -> scale * rotation @ x + shift``.

    Attributes
    ----------
    scale : float
    rotation : np.ndarray [shape=(d, d)]   orthogonal (det +1 unless a reflection was allowed)
    shift : np.ndarray [shape=(d,)]
    """

    scale: float
    rotation: np.ndarray
    shift: np.ndarray

    @property
    def angle_deg(self):
        """The 2-D rotation angle in degrees (counter-clockwise in x-right, y-up axes)."""
        return float(np.degrees(np.arctan2(self.rotation[1, 0], self.rotation[0, 0])))

    def as_vector(self):
        """The 2-D 4-vector ``(a, b, tx, ty)`` of this similarity."""
        a, b = self.scale * self.rotation[0, 0], self.scale * self.rotation[1, 0]
        return np.array([a, b, self.shift[0], self.shift[1]], dtype=np.float64)


def apply_similarity(sim, points):
    """Map ``points`` by a similarity.

    Parameters
    ----------
    sim : np.ndarray [shape=(..., 4)] or Similarity
        2-D 4-vectors ``(a, b, tx, ty)`` (broadcasting over the leading axes with ``points``), or a
        :class:`Similarity` of any dimension d.
    points : np.ndarray [shape=(..., n, 2) or (..., n, d)]

    Returns
    -------
    np.ndarray [shape=points.shape], float64
    """
    if isinstance(sim, Similarity):
        return sim.scale * np.asarray(points, dtype=np.float64) @ np.asarray(sim.rotation).T \
            + sim.shift
    sim = np.asarray(sim, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    a, b, tx, ty = (sim[..., i, None] for i in range(4))
    x, y = points[..., 0], points[..., 1]
    return np.stack([a * x - b * y + tx, b * x + a * y + ty], axis=-1)


def invert_similarity(sim):
    """The inverse of 2-D similarities (..., 4)."""
    sim = np.asarray(sim, dtype=np.float64)
    a, b, tx, ty = (sim[..., i] for i in range(4))
    d = a * a + b * b
    ia, ib = a / d, -b / d
    return np.stack([ia, ib, -(ia * tx - ib * ty), -(ib * tx + ia * ty)], axis=-1)


def similarity_matrix(sim):
    """Homogeneous (..., 3, 3) matrices of 2-D similarities (..., 4), for composing them."""
    sim = np.asarray(sim, dtype=np.float64)
    m = np.zeros(sim.shape[:-1] + (3, 3))
    m[..., 0, 0] = m[..., 1, 1] = sim[..., 0]
    m[..., 0, 1], m[..., 1, 0] = -sim[..., 1], sim[..., 1]
    m[..., 0, 2], m[..., 1, 2], m[..., 2, 2] = sim[..., 2], sim[..., 3], 1.0
    return m


def fit_similarity(src, dst):
    """Least-squares 2-D similarity mapping ``src`` onto ``dst``.

    Parameters
    ----------
    src : np.ndarray [shape=(n, 2) or (T, n, 2)]
    dst : np.ndarray [shape=(T, n, 2) or (n, 2)]

    Returns
    -------
    sim : np.ndarray [shape=(T, 4) or (4,)]
        ``(a, b, tx, ty)`` minimising ``||A src + t - dst||^2``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    single = src.ndim == 2 and dst.ndim == 2
    # Complex numbers make the 2-D similarity fit a 1-D linear regression: dst = c src + t.
    zs = src[..., 0] + 1j * src[..., 1]
    zd = dst[..., 0] + 1j * dst[..., 1]
    ms, md = zs.mean(-1, keepdims=True), zd.mean(-1, keepdims=True)
    cs, cd = zs - ms, zd - md
    c = (np.conj(cs) * cd).sum(-1) / np.maximum((np.abs(cs) ** 2).sum(-1), 1e-12)
    t = md[..., 0] - c * ms[..., 0]
    out = np.stack(np.broadcast_arrays(c.real, c.imag, t.real, t.imag), axis=-1)
    return out if not single else out.reshape(4)


def umeyama(src, dst, *, reflection=False):
    """Least-squares similarity ``dst ~ scale * src @ rotation.T + shift`` in any dimension d
    (Umeyama 1991, closed form).

    scipy.linalg.orthogonal_procrustes gives the rotation but neither the scale nor a guard
    against reflections, which faces never need. In 2-D it equals :func:`fit_similarity`.

    Parameters
    ----------
    src, dst : np.ndarray [shape=(n, d)]
        Corresponding points.
    reflection : bool
        Allow ``det(rotation) = -1``.

    Returns
    -------
    Similarity
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var = (a * a).sum()
    if var <= 0:
        raise InputError("similarity fit: the source points all coincide")
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.ones(len(S))
    if not reflection and np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[-1] = -1
    R = (U * D) @ Vt
    s = float((S * D).sum() / var)
    return Similarity(s, R, mu_d - s * mu_s @ R.T)


def procrustes_error(estimate, truth):
    """Relative shape error after similarity alignment.

    Parameters
    ----------
    estimate, truth : np.ndarray [shape=(n, d) or (T, n, d)]

    Returns
    -------
    float
        ``||align(estimate) - truth|| / ||truth - centroid(truth)||`` (Frobenius norms), averaged
        over the T shapes when given a stack.
    """
    est, tru = np.asarray(estimate, float), np.asarray(truth, float)
    if est.ndim == 2:
        est, tru = est[None], tru[None]
    errs = [np.linalg.norm(apply_similarity(umeyama(e, g), e) - g) / np.linalg.norm(g - g.mean(0))
            for e, g in zip(est, tru)]
    return float(np.mean(errs))


def generalized_procrustes(shapes, n_iter=20, tol=1e-9):
    """Generalised Procrustes alignment.

    Parameters
    ----------
    shapes : np.ndarray [shape=(N, n, 2)]

    Returns
    -------
    aligned : np.ndarray [shape=(N, n, 2)]
        Every shape mapped by a similarity onto the mean (centred at 0, unit Frobenius norm).
    mean : np.ndarray [shape=(n, 2)]
    sims : np.ndarray [shape=(N, 4)]
        The similarity taking each *original* shape onto its aligned version.
    """
    shapes = check_shapes(shapes, "shapes")
    mean = shapes[0] - shapes[0].mean(0)
    mean /= np.linalg.norm(mean)
    for _ in range(n_iter):
        sims = fit_similarity(shapes, mean[None])
        aligned = apply_similarity(sims, shapes)
        new = aligned.mean(0)
        new -= new.mean(0)
        new /= np.linalg.norm(new)
        # keep the mean's orientation fixed (the first shape's), so it cannot drift
        new = apply_similarity(fit_similarity(new, mean), new)
        new /= np.linalg.norm(new - new.mean(0))
        done = np.linalg.norm(new - mean) < tol
        mean = new
        if done:
            break
    sims = fit_similarity(shapes, mean[None])
    return apply_similarity(sims, shapes), mean, sims


def similarity_basis(mean):
    """Orthonormal basis (4, 2n) of the similarity transforms' tangent space at ``mean`` (n, 2):
    scale, rotation, x and y translation (Matthews & Baker 2004, section 4.3)."""
    mean = np.asarray(mean, dtype=np.float64)
    n = len(mean)
    rot = np.stack([-mean[:, 1], mean[:, 0]], axis=1)
    tx = np.tile([1.0, 0.0], n)
    ty = np.tile([0.0, 1.0], n)
    q, _ = np.linalg.qr(np.stack([mean.ravel(), rot.ravel(), tx, ty], axis=1))
    return q.T


# --------------------------------------------------------------------------------------------
# triangulations and piecewise-affine warps
# --------------------------------------------------------------------------------------------
def signed_areas(points, triangles):
    """Twice the signed area (n_tri,) of each triangle of ``points`` (n, 2); positive when
    counter-clockwise in x-right, y-down image coordinates."""
    p = np.asarray(points, dtype=np.float64)[triangles]
    return ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
            - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))


def delaunay(points):
    """Delaunay triangles (n_tri, 3) int of ``points`` (n, 2), counter-clockwise in x-right,
    y-down image coordinates dropped of degenerate (zero-area) triangles."""
    from scipy.spatial import Delaunay  # deferred: heavy (CONTRIBUTING.md, "Imports")
    tri = Delaunay(np.asarray(points, dtype=np.float64)).simplices.astype(np.int64)
    area = signed_areas(points, tri)
    tri = tri[np.abs(area) > 1e-9]
    flip = area[np.abs(area) > 1e-9] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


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
            k = 2 * int(dilate) + 1
            grown = cv2.dilate(inside.reshape(h, w).astype(np.uint8),
                               cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
            grown[[0, -1], :] = 0  # keep a one-pixel border for gradients
            grown[:, [0, -1]] = 0
            inside = grown.ravel().astype(bool) | inside
        self.dilate = int(dilate)
        self.mask = inside.reshape(h, w)
        self.flat_index = np.flatnonzero(inside)
        self.pixels = np.stack(np.divmod(self.flat_index, w), axis=1)
        rows = np.repeat(np.arange(h * w), 3)
        import scipy.sparse as sparse  # deferred: heavy (CONTRIBUTING.md, "Imports")
        self.B = sparse.csr_matrix((bary.ravel(), (rows, self.triangles[tri].ravel())),
                                   shape=(h * w, len(self.points)))
        self.B_masked = self.B[self.flat_index].tocsr()  # rows of the masked pixels only
        # nearest masked pixel of every rectangle pixel: fills the outside before a remap
        import scipy.ndimage as ndimage  # deferred: heavy (CONTRIBUTING.md, "Imports")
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
        out = cv2.remap(image, masked_map(self.B_masked_complex, shape, scale), None,
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape((self.n_pixels,) + out.shape[2:]).astype(np.float32, copy=False)

    @functools.cached_property
    def B_masked_complex(self):
        """``B_masked`` as complex numbers, for :func:`masked_map` (made once)."""
        return self.B_masked.astype(np.complex128)

    def image_from_pixels(self, values):
        """Values at the masked pixels (n_pixels[, C]) -> a full (h, w[, C]) rectangle, the
        outside filled with the nearest inside value (safe for bilinear sampling)."""
        values = np.asarray(values)
        h, w = self.size
        return values[self.fill_index].reshape((h, w) + values.shape[1:])


def masked_map(B_complex, shape, scale=1.0):
    """The ``cv2.remap`` map (1, n_pixels, 2) float32 of the pixels whose barycentric rows are
    ``B_complex`` (a ``ReferenceFrame.B_masked`` as complex numbers), in an image whose face
    has ``shape`` (n_points, 2), times ``scale``.

    The shape's rows read as complex x + iy make the two coordinates one sparse product, and
    the result's memory is already remap's two-channel map: the same numbers as ``B @ shape``
    with two one-channel maps (a complex product by a real weight adds exact zeros) in 80% of
    the time; fitting makes one an iteration."""
    z = B_complex @ np.ascontiguousarray(shape, dtype=np.float64).view(np.complex128)[:, 0]
    if scale != 1.0:
        z *= scale
    return z.view(np.float64).astype(np.float32).reshape(1, -1, 2)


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


def render_into(canvas, ref_image, ref_points, shape, triangles, alpha=1.0, feather=0,
                match_colour=False):
    """Draw ``ref_image`` (h, w, C), whose face has ``ref_points``, into ``canvas`` (H, W, C)
    so that the face has ``shape`` (both (n, 2)), in place.

    Parameters
    ----------
    alpha : float in [0, 1]
        Opacity of the drawn face over the canvas.
    feather : int
        Width in pixels of a soft edge (0: hard edge).
    match_colour : bool
        Shift the drawn face's colour by the median step between it and the canvas along its
        edge (:func:`colour_offset`), so no colour seam shows.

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
    if match_colour:
        shift = colour_offset(patch, region, index > 0, band=max(int(feather), 2) + 2)
        patch = np.clip(patch.astype(np.float32) + shift, 0, 255).astype(patch.dtype)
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


def colour_offset(face, picture, mask, *, band=4):
    """Mean colour step (3,) float32 from a rendered face to the picture around its edge.

    Parameters
    ----------
    face, picture : np.ndarray [shape=(h, w, 3)]   the rendered face and what it is drawn over
    mask : np.ndarray [shape=(h, w), dtype=bool]   the face's pixels
    band : int     width (pixels) of the edge band just inside the mask that is compared

    Returns
    -------
    np.ndarray [shape=(3,)] : ``picture - face`` averaged over the band (0 when it is empty).
    """
    m = mask.astype(np.uint8)
    inner = cv2.erode(m, np.ones((3, 3), np.uint8), iterations=int(band))
    ring = (m > 0) & (inner == 0)
    if not ring.any():
        return np.zeros(3, np.float32)
    d = picture[ring].astype(np.float32) - face[ring].astype(np.float32)
    return np.median(d, axis=0).astype(np.float32)


def bilinear_matrix(xy, pixels, size):
    """The sparse matrix that samples, bilinearly, an image known only at ``pixels``.

    Neighbours that fall outside the known pixels are replaced by the nearest known pixel (edge
    extension), so the weights of every row sum to 1.

    Parameters
    ----------
    xy : np.ndarray [shape=(m, 2)]
        Positions x, y to sample (pixels of the image).
    pixels : np.ndarray [shape=(n, 2), dtype=int]
        (row, col) of the known pixels, in vector order.
    size : (h, w)
        The image's size.

    Returns
    -------
    W : scipy.sparse.csr_matrix [shape=(m, n)]
        ``W @ values`` samples values (n[, ...]) given at ``pixels``.
    """
    pixels = np.asarray(pixels, int)
    h, w = int(size[0]), int(size[1])
    index = np.full((h, w), -1, np.int64)
    index[pixels[:, 0], pixels[:, 1]] = np.arange(len(pixels))
    import scipy.ndimage as ndimage  # deferred: heavy (CONTRIBUTING.md, "Imports")
    import scipy.sparse as sparse  # deferred: heavy (CONTRIBUTING.md, "Imports")
    _, (nr, nc) = ndimage.distance_transform_edt(index < 0, return_indices=True)
    nearest = index[nr, nc]
    x = np.clip(xy[:, 0], 0, w - 1)
    y = np.clip(xy[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), w - 2)
    y0 = np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = x - x0, y - y0
    rows, cols, vals = [], [], []
    for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)),
                        (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        rows.append(np.arange(len(x)))
        cols.append(nearest[y0 + dy, x0 + dx])
        vals.append(wgt)
    out = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                            shape=(len(xy), len(pixels)))
    out.sum_duplicates()
    return out


def reference_warp_matrix(src_shape, src_pixels, src_size, dst_shape, dst_pixels, triangles,
                          dst_reference=None):
    """The sparse matrix that warps an image sampled at ``src_pixels`` onto ``dst_pixels``.

    A piecewise-affine warp over ``triangles`` (the same vertex indices in both shapes): each
    destination pixel's triangle and barycentric coordinates in ``dst_shape`` (a
    :class:`ReferenceFrame`) give the same barycentric point in ``src_shape``, sampled
    bilinearly (:func:`bilinear_matrix`, edge-extended, so the weights of every row sum to 1).

    Built once; applying it is one sparse product per image (``W @ values``). cv2.warpAffine per
    triangle would do the same per image; a matrix does all of an appearance basis at once.

    Parameters
    ----------
    src_shape, dst_shape : np.ndarray [shape=(n_points, 2)]
        x, y of the vertices in each reference frame (pixels).
    src_pixels, dst_pixels : np.ndarray [shape=(n_src, 2), (n_dst, 2), dtype=int]
        (row, col) of the sampled pixels, in vector order.
    src_size : (h, w)
        The source reference frame's size.
    triangles : np.ndarray [shape=(n_tri, 3), dtype=int]
    dst_reference : ReferenceFrame, optional
        The destination's reference frame when already built (an AAM's ``reference``); otherwise
        one is built over ``dst_shape``.

    Returns
    -------
    W : scipy.sparse.csr_matrix [shape=(n_dst, n_src)]
    """
    dst_pixels = np.asarray(dst_pixels, int)
    if dst_reference is None:
        size = (int(dst_pixels[:, 0].max()) + 2, int(dst_pixels[:, 1].max()) + 2)
        dst_reference = ReferenceFrame(dst_shape, triangles, size)
    mx, my = dst_reference.maps(np.asarray(src_shape, float))
    src_xy = np.column_stack([mx[dst_pixels[:, 0], dst_pixels[:, 1]],
                              my[dst_pixels[:, 0], dst_pixels[:, 1]]]).astype(float)
    return bilinear_matrix(src_xy, src_pixels, src_size)

"""The generic dense face mesh, Gaussian RBF scattered-data interpolation, and the dense 2D+3D AAM.

The generic mesh is MediaPipe's 468-vertex canonical face (``mesh/canonical_face_model.obj`` in
the data root) with the 68-to-468 index map ``mesh/ibug68_to_mediapipe468.json``. Following
Pighin et al. (1998), a sparse shape (68 landmarks, 2D or 3D) is made dense by

1. aligning the generic mesh to the sparse shape with a similarity transform (least squares over
   the 68 mapped vertices), then
2. interpolating the residual displacement of the mapped vertices over the whole mesh with
   Gaussian radial basis functions: solve ``(Phi + reg I) c = u`` over the constrained vertices
   and displace every vertex by ``f(x) = sum_i c_i phi(||x - x_i||)``.

The RBF system depends only on the generic mesh, so it is factorised once
(:meth:`RBFMeshFitter.fit`); making one shape dense is then a similarity estimate and one
(468 x 68) @ (68 x d) product.

Coordinates. Everything here uses image-like axes: x to the right, y **down**, z towards the
camera (the OBJ's y axis is flipped on loading), so a sparse 2D shape in pixels and the x, y of
a 3D shape live in the same frame.

:class:`DenseAAM` is the dense 2D+3D model: a fixed mesh topology, dense 2D shape modes (one per
AAM shape parameter), a dense 3D mean and modes (from non-rigid structure from motion), a linear
map from the AAM shape parameters to the 3D coefficients, and texture coordinates of every
dense vertex in the AAM's reference (appearance) frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facegraph.runtime import InputError
from facegraph.runtime.models import ModelFolder, read_model, write_model
from facegraph.runtime.paths import data_root as _data_root

from ..constraints import Interval, validate_params
from ..geometry import apply_similarity, umeyama

MESH_OBJ = "mesh/canonical_face_model.obj"
MESH_MAP = "mesh/ibug68_to_mediapipe468.json"
FORMAT_VERSION = 3  # 3: uv_pad (the texture atlas reaches past the frame); 2: the model layer


# --------------------------------------------------------------------------------------------
# The generic mesh
# --------------------------------------------------------------------------------------------
@dataclass
class FaceMesh:
    """A triangle mesh with per-vertex texture coordinates and a landmark map.

    Attributes
    ----------
    vertices : np.ndarray [shape=(n_vertices, 3)]
        x right, y down, z towards the camera (OBJ units: cm for the canonical face).
    uv : np.ndarray [shape=(n_vertices, 2)]
        The OBJ's texture coordinates (u right, v up, 0..1).
    triangles : np.ndarray [shape=(n_triangles, 3), dtype=int]
        0-based vertex indices.
    landmark_index : np.ndarray [shape=(n_landmarks,), dtype=int]
        For each sparse landmark, its mesh vertex.
    source : str
    """

    vertices: np.ndarray
    uv: np.ndarray
    triangles: np.ndarray
    landmark_index: np.ndarray
    source: str = ""

    @property
    def n_vertices(self):
        return len(self.vertices)

    @property
    def landmarks(self):
        """(n_landmarks, 3) the mapped vertices."""
        return self.vertices[self.landmark_index]


def read_obj(path):
    """Vertices, texture coordinates (per vertex) and triangles of a Wavefront OBJ.

    Written by hand because the file is tiny and every vertex keeps one texture coordinate
    (checked): pyvista's reader would split or reorder vertices by texture seams.

    Returns
    -------
    vertices : (n, 3) float, as in the file (y up)
    uv : (n, 2) float or None
    triangles : (m, 3) int, 0-based
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"cannot read mesh {path}: {exc}") from exc
    verts, tex, faces, face_uv = [], [], [], []
    for no, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "vt":
                tex.append([float(x) for x in parts[1:3]])
            elif parts[0] == "f":
                corners = [p.split("/") for p in parts[1:]]
                idx = [int(c[0]) - 1 for c in corners]
                uvi = [int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in corners]
                for k in range(1, len(idx) - 1):  # fan-triangulate polygons
                    faces.append([idx[0], idx[k], idx[k + 1]])
                    face_uv.append([uvi[0], uvi[k], uvi[k + 1]])
        except (ValueError, IndexError) as exc:
            raise InputError(f"{path}:{no}: cannot parse {line!r}") from exc
    vertices = np.asarray(verts, float)
    triangles = np.asarray(faces, int)
    if len(vertices) == 0 or len(triangles) == 0:
        raise InputError(f"{path}: no vertices or no faces")
    if triangles.max() >= len(vertices) or triangles.min() < 0:
        raise InputError(f"{path}: a face refers to a vertex that does not exist")
    uv = None
    if tex:
        tex = np.asarray(tex, float)
        face_uv = np.asarray(face_uv, int)
        uv = np.full((len(vertices), 2), np.nan)
        ok = face_uv >= 0
        uv[triangles[ok]] = tex[face_uv[ok]]
        if np.isnan(uv).any():
            uv = None
    return vertices, uv, triangles


def load_face_mesh(data_root=None, *, n_landmarks=68):
    """The generic dense face: MediaPipe's canonical mesh with the iBUG-68 landmark map.

    Parameters
    ----------
    data_root : path or None
        The sample-data root (default: :func:`facegraph.runtime.paths.data_root`).
    n_landmarks : int
        The sparse scheme's landmark count; a map of another length is an :class:`InputError`.

    Returns
    -------
    FaceMesh
    """
    root = Path(data_root) if data_root else _data_root()
    obj, mp = root / MESH_OBJ, root / MESH_MAP
    vertices, uv, triangles = read_obj(obj)
    try:
        index = np.asarray(json.loads(mp.read_text())["ibug68_to_mesh468"], int)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"cannot read the landmark map {mp}: {exc}") from exc
    vertices = vertices * [1.0, -1.0, 1.0]
    if n_landmarks == 68 and len(index) == 68:
        index = _mirror_entries(vertices, index)
    mesh = FaceMesh(vertices, uv, triangles, index, str(obj))
    check_landmark_map(mesh, n_landmarks, where=str(mp))
    return mesh


# (landmark, its mirror image): the shipped map's entry for the first is replaced by the mirror of
# the second's vertex (see _mirror_entries)
MIRRORED = ((64, 60), (1, 15), (4, 12))


def _mirror_entries(vertices, index, pairs=MIRRORED):
    """The map with each pair's first landmark on the mirror image of the second's vertex.

    The shipped map is matched from detections and approximate, and not left-right symmetric
    although the canonical mesh and the iBUG scheme are. It put 64 (inner right mouth corner)
    on the upper lip (vertex 407) while 60 sits on the inner corner (78), so the fitted mesh's
    mouth line ran on past the right corner into the cheek: the crease of the textured 3D
    face; the mirror of 60's vertex is the inner corner (308). Jaw points 1 and 4 sat 1.8 cm
    and 1 cm below the mirror images of 15 and 12: the RBF folded triangles over along the
    jaw, and on the mirrors the folds left after untangling the mean shape fall from 2, 2, 7,
    4 to 1, 1, 3, 2 (GRID s1, FGNET, the woman, the man; no other mirrored pair lowered it).
    """
    index = np.array(index, int)
    for moved, kept in pairs:
        target = vertices[index[kept]] * [-1.0, 1.0, 1.0]
        mirror = int(np.argmin(((vertices - target) ** 2).sum(1)))
        if mirror not in set(index.tolist()):
            index[moved] = mirror
    return index


def check_landmark_map(mesh, n_landmarks, where="landmark map"):
    """Raise :class:`InputError` unless ``mesh.landmark_index`` has one valid vertex per landmark."""
    idx = np.asarray(mesh.landmark_index)
    if idx.ndim != 1 or len(idx) != n_landmarks:
        raise InputError(
            f"{where}: the mesh map has {idx.size} entries but the shapes have {n_landmarks} "
            f"landmarks; a 68-to-468 map needs 68-point (iBUG) shapes")
    if idx.min() < 0 or idx.max() >= mesh.n_vertices:
        raise InputError(f"{where}: the mesh map refers to vertices outside 0..{mesh.n_vertices - 1}")


# --------------------------------------------------------------------------------------------
# RBF fitting
# --------------------------------------------------------------------------------------------
class RBFMeshFitter:
    """Fits a generic mesh to sparse shapes: similarity alignment + Gaussian RBF of the residual.

    ``RBFMeshFitter(width=..., reg=...).fit(mesh)`` factorises the RBF system of the mesh's
    constrained vertices once; :meth:`transform` then makes one sparse shape dense.

    Parameters
    ----------
    width : float > 0
        Gaussian kernel width ``sigma`` relative to the mesh size (RMS radius of the mapped
        vertices): ``phi(r) = exp(-(r / (width * size))**2)``.
    reg : float >= 0
        Tikhonov regularisation added to the kernel matrix's diagonal (its diagonal is 1), which
        keeps the solve stable when constrained vertices are close together. 0 interpolates
        exactly (when the kernel matrix is invertible).
    depth_reg : float >= 0
        The same for the depth (z) of 3D shapes. Exact interpolation rings where constrained
        vertices close together are displaced apart: NRSfM's depths of the outer and inner
        mouth corners (0.3 cm apart on the mesh) differ by ~2.6 cm, and the cheek vertex beside
        the corner sank 5 cm behind them, a groove from the mouth corner into the cheek. A
        smoothing fit (0.3) leaves the depth a fraction off at the landmarks and no pit; x and y
        stay exact (the texture coordinates and the 2D shape need them).

    Attributes
    ----------
    mesh_ : FaceMesh
        The generic mesh fitted.
    interp_ : np.ndarray [shape=(n_vertices, n_landmarks)]
        ``Phi_all @ (Phi + reg I)^-1``: dense displacement = ``interp_ @ sparse displacement``.
    depth_interp_ : np.ndarray [shape=(n_vertices, n_landmarks)]
        ``Phi_all @ (Phi + depth_reg I)^-1``, for the z displacement of 3D shapes.
    rest_ : np.ndarray [shape=(n_vertices, 3)]
        The rest positions the displacements are added to: the mesh's vertices, with the free
        vertices of folds :meth:`untangle` could not remove moved.
    size_ : float
        The mesh size used to scale ``width``.
    condition_ : float
        Condition number of the regularised kernel matrix.
    """

    _parameter_constraints = {"width": [Interval(float, 0, None, closed="neither")],
                              "reg": [Interval(float, 0, None)],
                              "depth_reg": [Interval(float, 0, None)]}

    def __init__(self, *, width=0.35, reg=1e-6, depth_reg=0.3):
        self.width = width
        self.reg = reg
        self.depth_reg = depth_reg

    def fit(self, mesh):
        """Factorise the RBF system of ``mesh`` (a :class:`FaceMesh`); returns self."""
        validate_params(self)
        self.mesh_ = mesh
        V = mesh.vertices
        C = mesh.landmarks
        self.size_ = float(np.sqrt(((C - C.mean(0)) ** 2).sum(1).mean()))
        sigma = self.width * self.size_
        import scipy.linalg  # deferred: heavy (CONTRIBUTING.md, "Imports")
        import scipy.spatial.distance  # deferred: heavy (CONTRIBUTING.md, "Imports")
        K = np.exp(-scipy.spatial.distance.cdist(C, C, "sqeuclidean") / sigma ** 2)
        K[np.diag_indices_from(K)] += self.reg
        self.condition_ = float(np.linalg.cond(K))
        A = np.exp(-scipy.spatial.distance.cdist(V, C, "sqeuclidean") / sigma ** 2)
        # One-off: interp_ = A K^-1 via a Cholesky (K is SPD for a Gaussian kernel + reg).
        try:
            cf = scipy.linalg.cho_factor(K)
            self.interp_ = scipy.linalg.cho_solve(cf, A.T).T
        except np.linalg.LinAlgError:  # singular without reg (duplicate constraints)
            self.interp_ = A @ np.linalg.pinv(K)
        # depth: a smoothing RBF (depth_reg), not the exact one
        Kz = K + (self.depth_reg - self.reg) * np.eye(len(K))
        self.depth_interp_ = np.linalg.solve(Kz, A.T).T
        mu2 = C[:, :2].mean(0)
        self._A2 = np.ascontiguousarray(C[:, :2] - mu2)                 # centred constraints
        self._A2perp = np.ascontiguousarray(np.column_stack([-self._A2[:, 1], self._A2[:, 0]]))
        self._var2 = float((self._A2 ** 2).sum())
        self.rest_ = V.copy()
        self._V2c = V[:, :2] - mu2
        return self

    def _check_fitted(self):
        if not hasattr(self, "interp_"):
            raise InputError("RBFMeshFitter: not fitted yet (call fit(mesh))")

    def transform(self, shape):
        """Dense vertices for one sparse shape.

        Parameters
        ----------
        shape : np.ndarray [shape=(n_landmarks, 2) or (n_landmarks, 3)]
            A 2D shape (pixels, y down) or a 3D shape (x, y down, z towards the camera).

        Returns
        -------
        np.ndarray [shape=(n_vertices, 3)]
            In the shape's frame. For a 2D shape, z is the generic mesh's depth scaled by the
            alignment (the RBF displaces x and y only).
        """
        self._check_fitted()
        X = np.asarray(shape, float)
        idx = self.mesh_.landmark_index
        if X.ndim != 2 or X.shape[0] != len(idx) or X.shape[1] not in (2, 3):
            raise InputError(f"RBF fit: expected a ({len(idx)}, 2|3) shape, got {X.shape}")
        d = X.shape[1]
        if d == 2:
            return self._transform2d(X)
        C = self.mesh_.vertices[idx]
        sim = umeyama(C, X)
        s, R, t = sim
        # Interpolate in the generic mesh's frame (where the kernel was factorised): map the
        # target into it, displace, map back.
        Xm = (X - t) @ R / s
        return apply_similarity(sim, self.rest_ + self.displace(Xm - C))

    def _transform2d(self, X):
        """:meth:`transform` of a 2D shape, with the similarity in closed form around the precomputed
        centred constraints (the per-shape cost is a few small products)."""
        mu = X.mean(0)
        B = X - mu
        ca = float(np.vdot(self._A2, B)) / self._var2       # s cos(theta)
        sa = float(np.vdot(self._A2perp, B)) / self._var2   # s sin(theta)
        s2 = ca * ca + sa * sa
        # target in the mesh frame, minus the constraints: B R / s - A
        resid = B @ (np.array([[ca, -sa], [sa, ca]]) / s2) - self._A2
        xy = (self._V2c + self.interp_ @ resid) @ np.array([[ca, sa], [-sa, ca]]) + mu
        return np.column_stack([xy, self.rest_[:, 2] * np.sqrt(s2)])

    def untangle(self, shape, *, relax=True, max_iter=100):
        """Remove the folds the interpolation makes for ``shape``; returns (folds before, after).

        Where the landmark map and the sparse shape disagree on the order of nearby points
        (the cheek between the nose wing and the mouth corner), the RBF folds triangles over:
        their texture shows mirrored, a crease from the mouth corner into the cheek. First the
        rows of :attr:`interp_` of the free vertices of the folded triangles and their
        neighbours are replaced by the harmonic interpolation of the rows around them (the
        displacement of each vertex the mean of its neighbours'), which removes most folds
        away from the constraints and stays linear, so every shape made dense (modes, 3D)
        gets the same fix. Harmonic *displacements* do not keep the generic mesh's small
        triangles the right way round where the displacement changes fast (the nose wing
        beside iBUG 34 and 35, squeezed by a map that puts them nearer the centre than 31 and
        32; a woman's lower lip): there the *positions* of the free vertices of what is still
        folded (and their neighbours) are relaxed towards their neighbours' mean until no
        triangle is folded (Laplacian smoothing, 1-3 steps on the faces we have, at most a
        few pixels), and kept as rest positions (:attr:`rest_`, in the mesh's frame), so the
        mean shape is fold-free and the modes' displacements are unchanged. Triangles nearly
        edge-on in the mesh's frontal view (area under a tenth of the median) have no
        reliable orientation and are not counted. ``relax=False``: the harmonic rows only
        (what was done before; the contact sheet's "before").
        """
        self._check_fitted()
        tri = self.mesh_.triangles
        a0 = _signed_area(self.mesh_.vertices, tri)
        reliable = np.abs(a0) > 0.1 * np.median(np.abs(a0))

        def folds(V):
            return np.flatnonzero(reliable & (np.sign(_signed_area(V, tri)) != np.sign(a0)))

        def zone_of(bad):   # the free vertices of triangles ``bad`` and their neighbours
            zone = np.zeros(n, bool)
            zone[tri[bad].ravel()] = True
            zone |= adj @ zone > 0
            zone[self.mesh_.landmark_index] = False
            return zone

        before = folds(self.transform(shape))
        if not len(before):
            return 0, 0
        n = self.mesh_.n_vertices   # a few hundred: dense matrices are fine
        adj = np.zeros((n, n))
        for i, j in ((0, 1), (1, 2), (2, 0)):
            adj[tri[:, i], tri[:, j]] = adj[tri[:, j], tri[:, i]] = 1.0
        lap = np.diag(adj.sum(1)) - adj
        zone = zone_of(before)
        fi, bi = np.flatnonzero(zone), np.flatnonzero(~zone)
        self.interp_ = self.interp_.copy()
        self.interp_[fi] = np.linalg.solve(lap[np.ix_(fi, fi)],
                                           -lap[np.ix_(fi, bi)] @ self.interp_[bi])
        X = self.transform(shape)
        fitted = X.copy()
        bad = folds(X)
        for _ in range(max_iter if len(bad) and relax else 0):
            zone = zone_of(bad)
            X[zone, :2] = 0.5 * X[zone, :2] + 0.5 * (adj @ X[:, :2])[zone] / adj.sum(1)[zone, None]
            bad = folds(X)
            if not len(bad):
                break
        if not np.array_equal(X, fitted):   # the moves, back in the mesh's frame
            s, R, _ = umeyama(self.mesh_.landmarks[:, :2], np.asarray(shape, float)[:, :2])
            self.rest_ = self.rest_.copy()
            self.rest_[:, :2] += (X - fitted)[:, :2] @ R / s
            self._V2c = self._V2c + (X - fitted)[:, :2] @ R / s
        return len(before), len(folds(self.transform(shape)))

    def displace(self, displacement):
        """The dense displacement field of sparse displacements in the mesh frame (the depth of
        3D ones through ``depth_interp_``).

        Parameters
        ----------
        displacement : np.ndarray [shape=(..., n_landmarks, d)]

        Returns
        -------
        np.ndarray [shape=(..., n_vertices, d)]
        """
        displacement = np.asarray(displacement, float)
        out = np.einsum("vl,...ld->...vd", self.interp_, displacement)
        if displacement.shape[-1] == 3:
            out[..., 2] = np.einsum("vl,...l->...v", self.depth_interp_, displacement[..., 2])
        return out


def _signed_area(vertices, triangles):
    """Signed area of each triangle's x, y projection (positive: counter-clockwise)."""
    a, b, c = (vertices[triangles[:, i], :2] for i in range(3))
    return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])


def _p_to_c_map(S, modes3, shape_params=None, coefs=None):
    """The affine map (n_shape + 1, K) from AAM shape parameters to 3D coefficients, and how it
    was found: least squares on the training frames' ``(shape_params, coefs)`` when given,
    else the projection of the 2D shape modes ``S`` (n_shape, n, 2) on the 2D images of the 3D
    modes ``modes3`` (K, n, 3)."""
    K = len(modes3)
    if K == 0:
        return np.zeros((len(S) + 1, 0)), "no 3D modes"
    if shape_params is not None and coefs is not None and len(shape_params) > len(S) + 1:
        P = np.column_stack([np.asarray(shape_params, float), np.ones(len(shape_params))])
        return (np.linalg.lstsq(P, np.asarray(coefs, float), rcond=None)[0],
                f"least squares over {len(P)} training frames")
    M2 = modes3[:, :, :2].reshape(K, -1)              # 2D image of each 3D mode
    Sf = S.reshape(len(S), -1)
    return (np.vstack([(Sf @ M2.T) @ np.linalg.pinv(M2 @ M2.T), np.zeros((1, K))]),
            "projection of the 2D modes on the 3D modes' images")


# --------------------------------------------------------------------------------------------
# The dense 2D+3D AAM
# --------------------------------------------------------------------------------------------
class DenseAAM(ModelFolder):
    """A dense 2D+3D shape model on the generic mesh, textured by an AAM's appearance frame.

    Built with :meth:`build`; saved and loaded as a model folder (``manifest.json`` +
    ``arrays.npz``).

    Attributes
    ----------
    triangles : (n_tri, 3) int
    mean2d : (n_vertices, 2) dense mean shape in the AAM reference frame (pixels)
    modes2d : (n_shape, n_vertices, 2) dense image of each AAM shape mode (not orthonormal:
        ``mean2d + sum_i p_i modes2d[i]`` is the dense shape for AAM shape parameters p)
    mean3d : (n_vertices, 3) dense 3D mean, reference-frame units (x, y down, z to the camera)
    modes3d : (n_modes, n_vertices, 3) dense 3D modes (from NRSfM)
    p_to_c : (n_shape + 1, n_modes) least-squares map ``c = [p, 1] @ p_to_c`` from the AAM
        shape parameters to the 3D coefficients (fitted on the tracked training frames)
    uv : (n_vertices, 2) texture coordinates, 0..1, in the reference frame padded by
        ``uv_pad`` (u = (col + left) / (W - 1), v = 1 - (row + top) / (H - 1) with
        H = h + top + bottom, W = w + left + right): the forehead and temples, which reach past
        the frame, get texels of their own instead of the frame's clamped edge
    uv_pad : (4,) int, texels (top, bottom, left, right) the atlas adds around the frame
        (:class:`~facegraph.nodes.render.mesh3d.AppearanceTexture` ``pad``)
    landmark_index : (n_points,) int, the mesh vertex of each sparse landmark
    ref_size : (h, w)
    info : dict, JSON-able facts (what built it, errors, fallbacks)
    """

    model_kind = "dense_aam"
    format_version = FORMAT_VERSION
    ARRAYS = ("triangles", "mean2d", "modes2d", "mean3d", "modes3d", "p_to_c", "uv",
              "landmark_index", "uv_pad")

    def __init__(self, triangles, mean2d, modes2d, mean3d, modes3d, p_to_c, uv, ref_size,
                 info=None, landmark_index=None, uv_pad=(0, 0, 0, 0)):
        self.triangles = np.asarray(triangles, np.int64)
        self.landmark_index = np.asarray(
            landmark_index if landmark_index is not None else load_face_mesh().landmark_index,
            np.int64)
        self.mean2d = np.asarray(mean2d, float)
        self.modes2d = np.asarray(modes2d, float)
        self.mean3d = np.asarray(mean3d, float)
        self.modes3d = np.asarray(modes3d, float)
        self.p_to_c = np.asarray(p_to_c, float)
        self.uv = np.asarray(uv, float)
        self.uv_pad = np.asarray(uv_pad, np.int64).reshape(4)
        self.ref_size = tuple(int(x) for x in ref_size)
        self.info = dict(info or {})

    # -- properties ----------------------------------------------------------------------
    @property
    def n_vertices(self):
        return len(self.mean2d)

    @property
    def n_shape(self):
        return len(self.modes2d)

    @property
    def n_modes3d(self):
        return len(self.modes3d)

    # -- building ------------------------------------------------------------------------
    @classmethod
    def build(cls, aam, basis, *, shape_params=None, coefs=None, mesh=None, width=0.35,
              reg=1e-6, depth_reg=0.3, data_root=None):
        """Make an AAM dense and 3D.

        Parameters
        ----------
        aam : facegraph.nodes.aam.AAM
            Uses ``shape_mean``, ``shape_modes``, ``ref_size``, ``n_points``.
        basis : NRSfM
            A fitted :class:`facegraph.nodes.aam.nrsfm.NRSfM` (``NRSfM.from_dict`` reads its
            ``to_dict()``): ``mean_`` (n_points, 3), ``modes_`` (K, n_points, 3).
        shape_params : np.ndarray [shape=(T, n_shape)] or None
            The AAM shape parameters of the frames NRSfM was fitted on, with ``coefs``
            (T, K) their 3D coefficients: used to fit the p -> c map. Without them, the map
            projects the 2D image of each 3D mode on the AAM's shape modes.
        mesh : FaceMesh or None
            Default: :func:`load_face_mesh`.
        width, reg, depth_reg : float
            RBF kernel width and regularisations (:class:`RBFMeshFitter`).
        """
        n = int(aam.n_points)
        mesh = mesh or load_face_mesh(data_root, n_landmarks=n)
        check_landmark_map(mesh, n, where="dense model")
        if basis.mean_.shape != (n, 3):
            raise InputError(f"dense model: the 3D basis has {basis.mean_.shape[0]} points, the "
                             f"AAM {n}")
        fitter = RBFMeshFitter(width=width, reg=reg, depth_reg=depth_reg).fit(mesh)
        s0 = np.asarray(aam.shape_mean, float)
        folds = fitter.untangle(s0)   # the crease from the mouth corner (see untangle)
        S = np.asarray(aam.shape_modes, float).reshape(-1, n, 2)
        h, w = (int(x) for x in aam.ref_size)

        # Dense 2D: the fit with the alignment held at the mean shape is linear, so the dense
        # image of every training shape s0 + S p is mean2d + sum p_i modes2d[i]: fitting every
        # training shape and running PCA would span the same space.
        dense0 = fitter.transform(s0)
        sc, R, _ = umeyama(mesh.landmarks[:, :2], s0)
        modes2d = np.stack([sc * fitter.displace(m @ R / sc) @ R.T for m in S]) if len(S) else \
            np.zeros((0, mesh.n_vertices, 2))
        mean2d = dense0[:, :2]

        # Texture coordinates: the dense mean's pixel positions (extrapolated outside the
        # sparse hull by the RBF) in the reference frame padded to hold them all (2 texels
        # spare, so no vertex sits on the atlas edge). Clamped to the frame instead, the
        # forehead's vertices all shared its top row: a stretched, streaked band.
        top, left = (int(np.ceil(max(0.0, -mean2d[:, i].min()))) + 2 for i in (1, 0))
        bottom = int(np.ceil(max(0.0, mean2d[:, 1].max() - (h - 1)))) + 2
        right = int(np.ceil(max(0.0, mean2d[:, 0].max() - (w - 1)))) + 2
        H, W = h + top + bottom, w + left + right
        uv = np.stack([(mean2d[:, 0] + left) / (W - 1), 1.0 - (mean2d[:, 1] + top) / (H - 1)],
                      axis=1)

        # Dense 3D: the NRSfM mean aligned to the AAM mean (x, y), fitted; modes mapped alike.
        m3 = basis.mean_
        s3, R2, t2 = umeyama(m3[:, :2], s0)
        R3 = np.eye(3)
        R3[:2, :2] = R2
        mean3 = s3 * m3 @ R3.T
        mean3[:, :2] += t2
        mean3[:, 2] -= mean3[:, 2].mean()
        modes3 = s3 * np.asarray(basis.modes_, float) @ R3.T
        dense3 = fitter.transform(mean3)
        sm, Rm, _ = umeyama(mesh.landmarks, mean3)
        modes3d = np.stack([sm * fitter.displace(m @ Rm / sm) @ Rm.T for m in modes3]) \
            if len(modes3) else np.zeros((0, mesh.n_vertices, 3))

        p_to_c, how = _p_to_c_map(S, modes3, shape_params, coefs)
        info = {"rbf_width": width, "rbf_reg": reg, "rbf_depth_reg": depth_reg,
                "rbf_condition": fitter.condition_,
                "folds_untangled": list(folds),
                "p_to_c": how, "n_points": n, "mesh": mesh.source,
                "nrsfm": dict(getattr(basis, "info_", {}) or {})}
        return cls(mesh.triangles, mean2d, modes2d, dense3, modes3d, p_to_c, uv,
                   (h, w), info, landmark_index=mesh.landmark_index,
                   uv_pad=(top, bottom, left, right))

    # -- instances -----------------------------------------------------------------------
    def coefs3d(self, p):
        """3D coefficients (T, n_modes) for AAM shape parameters p (T, n_shape)."""
        p = np.atleast_2d(np.asarray(p, float))
        return np.column_stack([p, np.ones(len(p))]) @ self.p_to_c

    def vertices2d(self, p):
        """Dense 2D shapes (T, n_vertices, 2) in the reference frame for p (T, n_shape)."""
        p = np.atleast_2d(np.asarray(p, float))
        return self.mean2d + np.einsum("tk,kvd->tvd", p, self.modes2d)

    def vertices3d(self, p=None, *, coefs=None):
        """Dense 3D shapes (T, n_vertices, 3), reference-frame units, for AAM shape parameters
        p (T, n_shape) through the p -> c map, or for 3D coefficients ``coefs`` (T, n_modes)."""
        if coefs is None:
            coefs = self.coefs3d(p)
        coefs = np.atleast_2d(np.asarray(coefs, float))
        return self.mean3d + np.einsum("tk,kvd->tvd", coefs, self.modes3d)

    # -- persistence ---------------------------------------------------------------------
    def to_dict(self):
        """JSON-able facts and numpy arrays (the form graph values take)."""
        d = {k: getattr(self, k) for k in self.ARRAYS}
        d["ref_size"] = np.asarray(self.ref_size, np.int64)
        d["info"] = json.dumps(self.info)
        return d

    @classmethod
    def from_dict(cls, d):
        if isinstance(d, DenseAAM):
            return d
        try:
            arrays = {k: np.asarray(d[k]) for k in cls.ARRAYS}
            info = d.get("info", "{}")
            info = json.loads(str(info)) if not isinstance(info, dict) else info
            return cls(ref_size=tuple(np.asarray(d["ref_size"]).tolist()), info=info, **arrays)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a dense model: {exc}") from exc

    def save(self, folder):
        """Write ``folder`` (manifest.json + arrays.npz) atomically (runtime model layer)."""
        return write_model(folder, self.model_kind, self.format_version,
                           arrays={k: getattr(self, k) for k in self.ARRAYS},
                           fields={"ref_size": list(self.ref_size), "n_vertices": self.n_vertices,
                                   "n_shape": self.n_shape, "n_modes3d": self.n_modes3d,
                                   "info": self.info}, built_by={"module": __name__})

    @classmethod
    def load(cls, folder):
        """Read a folder written by :meth:`save` (:class:`InputError` naming the file and the
        field or array for anything missing, malformed, changed or from another format)."""
        m = read_model(folder, cls.model_kind, cls.format_version,
                       min_version=cls.format_version)
        size = m.field("ref_size", list)
        if len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size):
            raise InputError(f"{m.folder / 'manifest.json'}: field 'fields.ref_size' must be "
                             f"two positive integers, got {size!r}")
        arrays = {k: m.array(k) for k in cls.ARRAYS}
        return cls(ref_size=tuple(size), info=m.field("info", dict, default={}), **arrays)


def save_dense_model(model, folder):
    """Value codec: save a :class:`DenseAAM` (or its dict) to ``folder``."""
    DenseAAM.from_dict(model).save(folder)


def load_dense_model(folder):
    """Value codec: load a :class:`DenseAAM` from ``folder``."""
    return DenseAAM.load(folder)

"""3D rendering of a textured face mesh with pyvista (VTK), offscreen (EGL) or in a window.

:class:`MeshRenderer` builds one plotter, one mesh actor and one texture, and per frame only
writes new vertex positions, normals and texture pixels into the existing VTK arrays (no
rebuild), then renders and reads the frame back.

Shading styles (the seed's range of face models, from photoreal to cartoon):

``"textured"``  the appearance image as texture, smooth (Gouraud) shading from per-vertex normals,
                a key light near the camera, a little specular.
``"flat"``      untextured, one skin colour (the texture's mean), flat shading per triangle.
``"toon"``      quantised diffuse shading in ``levels`` bands of the skin colour (the intensity
                is mapped through a discrete colour table after interpolation, so band edges are
                crisp), no specular, black silhouette outlines.

Coordinates in: x right, y down, z towards the camera (the dense model's frame); the camera
looks at the face from the front, turned by ``yaw``/``pitch`` degrees.
"""

from __future__ import annotations

import contextlib
import os

import cv2
import numpy as np

from facegraph.nodes.aam.nrsfm import _poses
from facegraph.runtime import InputError

STYLES = ("textured", "flat", "toon")
_EGL = "vtkEGLRenderWindow"


@contextlib.contextmanager
def offscreen_backend(off_screen=True):
    """Select VTK's EGL render window for the plotters created inside (VTK reads
    ``VTK_DEFAULT_OPENGL_WINDOW`` when it creates a window), unless the user chose one."""
    if not off_screen or "VTK_DEFAULT_OPENGL_WINDOW" in os.environ:
        yield
        return
    os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = _EGL
    try:
        yield
    finally:
        os.environ.pop("VTK_DEFAULT_OPENGL_WINDOW", None)


def vertex_normals_operator(triangles, n_vertices):
    """A sparse (n_vertices, n_triangles) incidence matrix: vertex normals = ``op @ face_normals``
    (area-weighted when the face normals are unnormalised cross products)."""
    tri = np.asarray(triangles)
    rows = tri.reshape(-1)
    cols = np.repeat(np.arange(len(tri)), 3)
    import scipy.sparse  # deferred: heavy (CONTRIBUTING.md, "Imports")
    return scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)),
                                   shape=(n_vertices, len(tri)))


def vertex_normals(vertices, triangles, op=None):
    """Unit per-vertex normals (n, 3) of a triangle mesh (area-weighted face normals)."""
    v = np.asarray(vertices, float)
    tri = np.asarray(triangles)
    fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    op = op if op is not None else vertex_normals_operator(tri, len(v))
    n = op @ fn
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _to_vtk(vertices):
    """x right, y down, z to the camera -> VTK's y up (the generic mesh's own frame, where its
    triangle winding points the normals out of the face)."""
    v = np.asarray(vertices, np.float32)
    return np.column_stack([v[:, 0], -v[:, 1], v[:, 2]])


def _colour(c):
    c = np.asarray(c, float).reshape(-1)[:3]
    return tuple((c / 255.0 if c.max() > 1 else c).tolist())


class MeshRenderer:
    """Render a deforming, re-textured triangle mesh to RGB frames.

    Parameters
    ----------
    triangles : np.ndarray [shape=(n_tri, 3), dtype=int]
    uv : np.ndarray [shape=(n_vertices, 2)]
        Texture coordinates, 0..1 (u right, v up).
    size : (H, W)
        Output frame size in pixels.
    style : {"textured", "flat", "toon"}
    yaw, pitch : float
        Camera pose around the face, degrees (positive yaw: camera to the face's left).
    zoom : float
        > 1 moves closer (after the camera is fitted to the first frame's bounds).
    background : (3,) colour, 0..255
    levels : int
        Toon shading bands.
    outline_width : float
        Toon silhouette width in pixels.
    parallel : bool
        Orthographic projection (True) or perspective.
    antialias : bool
        FXAA edge smoothing (a post-process; multisampling is off for speed).
    off_screen : bool
        Render without a window (EGL); False opens a window (needs a display).
    cull_back : bool
        Skip triangles facing away from the camera. The face mesh is an open surface (a
        mask): seen from behind, its inside showed as a hollow, mirrored face; culled, the back
        of a spun head shows the background instead.
    """

    def __init__(self, triangles, uv, *, size=(480, 640), style="textured", yaw=0.0, pitch=0.0,
                 zoom=1.0, background=(30, 30, 36), levels=4, outline_width=3.0, parallel=False,
                 antialias=False, off_screen=True, cull_back=True):
        if style not in STYLES:
            raise InputError(f"render style must be one of {STYLES}, got {style!r}")
        self.triangles = np.asarray(triangles, np.int64)
        self.uv = np.asarray(uv, np.float32)
        self.size = (int(size[0]), int(size[1]))
        if min(self.size) < 16:
            raise InputError(f"render size {self.size} is too small")
        self.style = style
        self.yaw, self.pitch, self.zoom = float(yaw), float(pitch), float(zoom)
        self.background = background
        self.levels = int(levels)
        self.outline_width = float(outline_width)
        self.parallel = parallel
        self.antialias = bool(antialias)
        self.off_screen = off_screen
        self.cull_back = bool(cull_back)
        self._nop = vertex_normals_operator(self.triangles, len(self.uv))
        self._light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
        self.plotter = None
        self._grabber = None
        self._tex_shape = None

    # -- lifecycle -----------------------------------------------------------------------
    def _build(self, vertices, texture):
        with offscreen_backend(self.off_screen):
            import pyvista as pv  # deferred: heavy (CONTRIBUTING.md, "Imports")

            H, W = self.size
            pl = pv.Plotter(off_screen=self.off_screen, window_size=(W, H), lighting="none")
        # No multisampling: 4x MSAA costs ~7x per frame in Mesa's software rasteriser; FXAA
        # (a cheap post-process) smooths edges instead when ``antialias`` is set.
        pl.ren_win.SetMultiSamples(0)
        if self.antialias:
            pl.enable_anti_aliasing("fxaa")
        pl.set_background(_colour(self.background))
        faces = np.column_stack([np.full(len(self.triangles), 3),
                                 self.triangles]).reshape(-1)
        mesh = pv.PolyData(_to_vtk(vertices), faces)
        mesh.active_texture_coordinates = self.uv
        self.mesh = mesh
        light = pv.Light(position=(0.3, 0.4, 1.0), focal_point=(0, 0, 0), light_type="camera light",
                         intensity=1.0)
        pl.add_light(light)
        self._skin = (np.asarray(texture, float).reshape(-1, 3).mean(0)
                      if texture is not None else np.array([205.0, 160, 135]))
        if self.style == "textured":
            mesh.point_data["Normals"] = vertex_normals(mesh.points, faces.reshape(-1, 4)[:, 1:],
                                                        self._nop)
            mesh.point_data.active_normals_name = "Normals"
            self._texture = pv.Texture(np.ascontiguousarray(texture, np.uint8))
            self._texture.repeat = False   # wrapping mixed the atlas's top and bottom rows
            self._tex_shape = np.asarray(texture).shape
            self._tex_array = self._texture_array()
            self.actor = pl.add_mesh(mesh, texture=self._texture, smooth_shading=True,
                                     ambient=0.35, diffuse=0.65, specular=0.08,
                                     specular_power=20, show_scalar_bar=False)
        elif self.style == "flat":
            self.actor = pl.add_mesh(mesh, color=_colour(self._skin), smooth_shading=False,
                                     ambient=0.3, diffuse=0.7, specular=0.0, show_scalar_bar=False)
        else:  # toon
            from matplotlib.colors import ListedColormap  # deferred: heavy

            shades = np.linspace(0.45, 1.0, self.levels)[:, None] * _colour(self._skin)
            mesh.point_data["shade"] = self._toon_intensity(mesh.points)
            self.actor = pl.add_mesh(mesh, scalars="shade", cmap=ListedColormap(shades),
                                     clim=(0.0, 1.0), n_colors=self.levels,
                                     interpolate_before_map=True, lighting=False,
                                     show_scalar_bar=False)
            sil = pl.add_silhouette(mesh, color="black", line_width=self.outline_width)
            # the open mesh's rim is a border, not a silhouette edge: draw it too
            sil.GetMapper().GetInputAlgorithm().BorderEdgesOn()
        if self.parallel:
            pl.enable_parallel_projection()
        pl.camera_position = "xy"
        pl.reset_camera()
        cam = pl.camera
        cam.azimuth = self.yaw
        cam.elevation = self.pitch
        cam.zoom(self.zoom)
        pl.reset_camera_clipping_range()
        if self.style == "toon":  # light from the camera's upper right, as the camera light
            d = np.subtract(cam.position, cam.focal_point)
            d /= np.linalg.norm(d)
            up = np.asarray(cam.up, float)
            up = up - (up @ d) * d
            up /= np.linalg.norm(up)
            light = 0.3 * np.cross(up, d) + 0.4 * up + d
            self._light = light / np.linalg.norm(light)
            mesh.point_data["shade"][:] = self._toon_intensity(mesh.points)
        if self.cull_back:
            self.actor.GetProperty().BackfaceCullingOn()
        self.plotter = pl
        return pl

    def _texture_array(self):
        """The numpy view of the texture's pixels (VTK order: bottom row first)."""
        from vtkmodules.util.numpy_support import vtk_to_numpy  # deferred: heavy

        img = self._texture.GetInput()
        return vtk_to_numpy(img.GetPointData().GetScalars())

    def _toon_intensity(self, points_vtk):
        n = vertex_normals(points_vtk, self.triangles, self._nop)
        return np.clip(n @ self._light, 0.0, 1.0)

    def close(self):
        if self.plotter is not None:
            self._grabber = None
            self.plotter.close()
            self.plotter = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- per frame -----------------------------------------------------------------------
    def update(self, vertices, texture=None):
        """Write new vertices (n, 3) and optionally a new texture (h, w, 3) uint8 into the
        scene, without rendering (builds the scene on the first call)."""
        v = np.asarray(vertices, float)
        if v.shape != (len(self.uv), 3) or not np.isfinite(v).all():
            raise InputError(f"render: expected finite vertices ({len(self.uv)}, 3), got "
                             f"{v.shape}")
        if texture is not None:
            texture = np.asarray(texture)
            if texture.ndim != 3 or texture.shape[2] != 3:
                raise InputError(f"render: texture must be (h, w, 3), got {texture.shape}")
        if self.plotter is None:
            if self.style == "textured" and texture is None:
                raise InputError("render: the textured style needs a texture on the first frame")
            self._build(v, texture)
            return
        pts = _to_vtk(v)
        self.mesh.points[:] = pts
        if self.style == "textured":
            self.mesh.point_data["Normals"][:] = vertex_normals(pts, self.triangles,
                                                               self._nop)
            if texture is not None:
                if texture.shape != self._tex_shape:
                    raise InputError(f"render: texture size changed from {self._tex_shape} "
                                     f"to {texture.shape}")
                self._tex_array[:] = np.ascontiguousarray(texture[::-1]).reshape(-1, 3)
                self._texture.GetInput().Modified()
                self._texture.Modified()
        elif self.style == "toon":
            self.mesh.point_data["shade"][:] = self._toon_intensity(pts)
        self.mesh.Modified()

    def render(self, vertices, texture=None):
        """One frame: (H, W, 3) uint8 RGB."""
        self.update(vertices, texture)
        # The window's own Render: pyvista's Plotter.render() does nothing before show().
        self.plotter.ren_win.Render()
        return self.grab()

    def grab(self):
        """The current frame buffer as (H, W, 3) uint8 RGB."""
        from vtkmodules.util.numpy_support import vtk_to_numpy  # deferred: heavy

        if self._grabber is None:
            from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter  # deferred: heavy

            self._grabber = vtkWindowToImageFilter()
            self._grabber.SetInput(self.plotter.ren_win)
            self._grabber.SetInputBufferTypeToRGB()
            self._grabber.ReadFrontBufferOff()
            self._grabber.ShouldRerenderOff()  # render() has just rendered
        self._grabber.Modified()
        self._grabber.Update()
        img = self._grabber.GetOutput()
        w, h, _ = img.GetDimensions()
        return vtk_to_numpy(img.GetPointData().GetScalars()).reshape(h, w, 3)[::-1].copy()

    def render_many(self, vertices, textures=None, progress=None):
        """Frames (T, H, W, 3) for vertices (T, n, 3) and textures (T, h, w, 3) or None."""
        out = np.zeros((len(vertices),) + self.size + (3,), np.uint8)
        for i, v in enumerate(vertices):
            out[i] = self.render(v, None if textures is None else textures[i])
            if progress is not None:
                progress(i + 1, len(vertices))
        return out

    def project(self, vertices):
        """Pixel (col, row) positions (n, 2) of vertices (n, 3) in the current view."""
        ren = self.plotter.renderer
        H, W = self.size
        out = np.zeros((len(vertices), 2))
        for i, p in enumerate(_to_vtk(vertices)):
            ren.SetWorldPoint(float(p[0]), float(p[1]), float(p[2]), 1.0)
            ren.WorldToDisplay()
            x, y, _ = ren.GetDisplayPoint()
            out[i] = (x, H - 1 - y)
        return out


# --------------------------------------------------------------------------------------------
# A dense 2D+3D AAM rendered from AAM parameters
# --------------------------------------------------------------------------------------------
def head_poses(dense, aam, params, vertices=None):
    """Per-frame head rotations (T, 3, 3) from AAM parameters: the dense 3D shape's landmark
    vertices posed on the frame's landmarks (``aam.landmarks(params)``) by scaled-orthographic
    least squares, as NRSfM poses its shapes.

    Parameters
    ----------
    vertices : (T, n_vertices, 3) or None
        The dense 3D shapes (default: :func:`dense_vertices`).
    """

    params = np.atleast_2d(np.asarray(params, float))
    if vertices is None:
        vertices = dense_vertices(dense, aam, params)
    S = vertices[:, dense.landmark_index]
    L = np.asarray(aam.landmarks(params), float)
    rots, _ = _poses(S - S.mean(1, keepdims=True), L - L.mean(1, keepdims=True))
    return rots


def posed(vertices, rotation):
    """Vertices (n, 3) rotated by ``rotation`` (3, 3) about their centroid."""
    c = vertices.mean(0)
    return (vertices - c) @ rotation.T + c


def dense_vertices(dense, aam, params, *, use_3d=True):
    """Dense 3D vertices (T, n_vertices, 3) for AAM parameters (T, n_params).

    The shape parameters p drive the dense 3D model (through ``dense.p_to_c``) when it has 3D
    modes and ``use_3d``; otherwise the dense 2D shape is lifted with the mean depth. The global
    similarity is left out: the 3D camera places the face.
    """
    params = np.atleast_2d(np.asarray(params, float))
    ns = int(aam.n_shape)
    p = params[:, 4:4 + ns]
    if use_3d and dense.n_modes3d:
        return dense.vertices3d(p)
    xy = dense.vertices2d(p)
    z = np.broadcast_to(dense.mean3d[:, 2], xy.shape[:2])
    return np.concatenate([xy, z[..., None]], axis=2)


def _grid_laplacian(h, w):
    """The 4-neighbour graph Laplacian (h w, h w) of an h x w pixel grid (scipy CSR); the grid's
    edge has fewer neighbours, a zero-flux (Neumann) border."""
    import scipy.sparse  # deferred: heavy (CONTRIBUTING.md, "Imports")
    idx = np.arange(h * w).reshape(h, w)
    a = np.concatenate([idx[:, :-1].ravel(), idx[:-1].ravel()])
    b = np.concatenate([idx[:, 1:].ravel(), idx[1:].ravel()])
    adj = scipy.sparse.csr_matrix((np.ones(2 * len(a)), (np.r_[a, b], np.r_[b, a])),
                                  shape=(h * w, h * w))
    return (scipy.sparse.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()


def face_texels(reference, mask, *, band=0.1, z=3.0):
    """The texels of an appearance image that show the face, and those the fill may start from.

    The AAM's mask reaches the landmarks' hull, and along the jaw and the temples its pixels see
    the backdrop (GRID's and FGNET's are blue): those texels have the backdrop's colour in the
    mean appearance. Within ``band`` (a fraction of the mask's width) of the mask's edge, a texel
    whose chromaticity (R and B over R + G + B: brightness left out) is more than ``z`` robust
    deviations less red or more blue than the inner face's is backdrop (skin is the reddest thing
    in the picture; brows and beard, dark but redder, are not caught). The edge band's dark
    texels (under 0.85 of the face's median brightness: the brows) stay in the texture but are
    no source of the fill: drawn upwards, they made a second pair of brows.

    Parameters
    ----------
    reference : np.ndarray [shape=(h, w, 3), dtype=uint8]
        RGB, the mean appearance (with any colour outside ``mask``).
    mask : np.ndarray [shape=(h, w), dtype=bool]

    Returns
    -------
    face, source : np.ndarray [shape=(h, w), dtype=bool]
        ``source`` is a subset of ``face``, which is a subset of ``mask``.
    """
    import scipy.ndimage  # deferred: heavy (CONTRIBUTING.md, "Imports")
    mask = np.asarray(mask, bool)
    cols = np.flatnonzero(mask.any(0))
    width = int(round(band * (cols[-1] - cols[0] + 1))) if len(cols) else 0
    inner = scipy.ndimage.binary_erosion(mask, iterations=width) if width else mask
    if not inner.any():
        return mask, mask
    rgb = np.asarray(reference, np.float32) + 1.0
    total = rgb.sum(2)
    chroma = np.stack([rgb[..., 0] / total, rgb[..., 2] / total], axis=-1)
    med = np.median(chroma[inner], axis=0)
    mad = 1.4826 * np.median(np.abs(chroma[inner] - med), axis=0) + 1e-3
    dev = (chroma - med) / mad
    edge = mask & ~inner
    backdrop = edge & ((dev[..., 0] < -z) | (dev[..., 1] > z))
    dark = edge & (total < 0.85 * np.median(total[inner]))
    # a texel next to the backdrop is a blend of the two: shave two more
    face = mask & ~scipy.ndimage.binary_dilation(backdrop, iterations=2)
    # a rim texel clearly darker than its neighbours just inside is the warp blending in a
    # dark backdrop (FGNET's temple: a dark line when the head turns); a brow on the rim is
    # as dark inside and stays
    cross = scipy.ndimage.generate_binary_structure(2, 1).astype(np.float32)
    cross[1, 1] = 0
    for _ in range(2):
        inside = scipy.ndimage.binary_erosion(face)
        n = scipy.ndimage.convolve(inside.astype(np.float32), cross, mode="constant")
        near = scipy.ndimage.convolve(np.where(inside, total, 0).astype(np.float32), cross,
                                      mode="constant")
        face &= ~(face & ~inside & (n > 0) & (total < 0.92 * near / np.maximum(n, 1)))
    return face, face & ~dark


class TextureFill:
    """Fill the pixels of a reference-frame image outside its face texels.

    The dense mesh reaches beyond the sparse landmarks' hull (forehead, temples), where the AAM
    has no appearance. By default (``fill="harmonic"``) those texels are the harmonic (Laplace,
    membrane) interpolation of the face texels around them: the skin's colours and their
    gradients carried smoothly outwards (the left temple's shade on the left, the brow ridge's
    above the nose), neither one flat colour nor streaks. It is a sparse linear solve whose
    matrix depends only on the mask, so it is factorised once (``scipy.sparse.linalg.splu``)
    and each image costs one triangular solve for its three channels. ``fill="nearest"`` is the
    first texture's fill: each texel the colour of the nearest face texel (streaks extruded from
    the edge), kept for before/after figures.

    Parameters
    ----------
    mask : np.ndarray [shape=(h, w), dtype=bool]
        Pixels with appearance (``aam.ref_mask``).
    erode : int
        Pixels to shave off the mask's edge first: the warp's edge pixels blend in background.
    reference : np.ndarray [shape=(h, w, 3)] or None
        The mean appearance: its backdrop-coloured edge texels are dropped from the face and
        its dark edge texels (brows) are no source of the fill (:func:`face_texels`). None:
        every (eroded) mask texel is face and source.
    fill : {"harmonic", "nearest"}
    """

    def __init__(self, mask, erode=3, *, reference=None, fill="harmonic"):
        mask = np.asarray(mask, bool)
        if not mask.any():
            raise InputError("texture fill: the mask is empty")
        if fill not in ("harmonic", "nearest"):
            raise InputError(f"texture fill: fill must be 'harmonic' or 'nearest', got {fill!r}")
        import scipy.ndimage  # deferred: heavy (CONTRIBUTING.md, "Imports")
        face = scipy.ndimage.binary_erosion(mask, iterations=erode) if erode else mask
        if not face.any():
            face = mask
        source = face
        if reference is not None:
            face, source = face_texels(reference, face)
            if not source.any():
                face = source = mask
        # the nearest face texel of every texel: a fill by one gather, and AppearanceTexture's
        # index into the appearance vector
        _, (self._rows, self._cols) = scipy.ndimage.distance_transform_edt(
            ~face, return_indices=True)
        self.face = face
        self.fill = fill
        self._outside_idx = np.flatnonzero(~face)
        if fill == "harmonic" and len(self._outside_idx):
            import scipy.sparse.linalg  # deferred: heavy (CONTRIBUTING.md, "Imports")
            lap = _grid_laplacian(*mask.shape)
            known = source.reshape(-1)
            unknown = np.flatnonzero(~known)
            self._unknown = unknown
            self._known = np.flatnonzero(known)
            # symmetric ordering, single precision: ~2x faster solves than the defaults
            self._lu = scipy.sparse.linalg.splu(
                lap[unknown][:, unknown].astype(np.float32).tocsc(),
                permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
            self._rhs = (-lap[unknown][:, self._known]).astype(np.float32)
            # where each outside texel sits among the unknowns
            self._pick = np.searchsorted(unknown, self._outside_idx)

    def filled_columns(self, columns):
        """Columns of texel values (h w, C) float32, set on the face texels, with the rest filled.

        The fill is linear in the face texels, so any number of images (or of an appearance
        model's modes) are filled by one solve, and the fill of a linear combination is the
        combination of the fills."""
        columns = np.asarray(columns, np.float32)
        if self.fill == "nearest" or not len(self._outside_idx):
            return columns
        # Fortran order: SuperLU solves column by column, and C order makes it ~8x slower
        x = self._lu.solve(np.asfortranarray(self._rhs @ columns[self._known]))
        out = columns.copy()
        out[self._outside_idx] = x[self._pick]
        return out

    def smoothed(self, filled):
        """``filled`` (h, w, 3), whose face texels are set, with the rest filled."""
        if self.fill == "nearest" or not len(self._outside_idx):
            return filled
        flat = np.ascontiguousarray(filled).reshape(-1, filled.shape[-1])
        out = self.filled_columns(flat)
        return np.clip(out + 0.5, 0, 255).astype(filled.dtype).reshape(filled.shape)

    def __call__(self, image):
        """(h, w, 3) -> (h, w, 3) filled copy."""
        return self.smoothed(np.asarray(image)[self._rows, self._cols])


class AppearanceTexture:
    """The AAM appearance for lambda as a texture: ``aam.appearance_image`` followed by
    :class:`TextureFill`, fused: the mean and the modes are gathered and filled once, so a
    texture is one product (every face texel reads the appearance-vector pixel it shows).

    Parameters
    ----------
    aam : facegraph.nodes.aam.AAM
        Uses ``app_mean``, ``app_modes``, ``ref_pixels``, ``ref_mask``, ``ref_size``.
    erode : int
        As :class:`TextureFill`.
    fill : {"harmonic", "nearest"}
        As :class:`TextureFill`.
    backdrop : bool
        Find the texels that show the backdrop in the mean appearance and fill them too
        (:func:`face_texels`).
    pad : (top, bottom, left, right)
        Texels added around the reference frame (a dense model's ``uv_pad``: its forehead
        and temples reach past the frame), filled like the rest of the outside.
    """

    def __init__(self, aam, erode=3, fill="harmonic", backdrop=True, pad=(0, 0, 0, 0)):
        top, bottom, left, right = (int(x) for x in pad)
        h0, w0 = (int(x) for x in aam.ref_size)
        h, w = h0 + top + bottom, w0 + left + right
        rp = np.asarray(aam.ref_pixels, int) + [top, left]
        index = np.full((h, w), -1, np.int64)
        index[rp[:, 0], rp[:, 1]] = np.arange(len(rp))
        mask = np.zeros((h, w), bool)
        mask[top:top + h0, left:left + w0] = aam.ref_mask
        mean = np.asarray(aam.app_mean, np.float32).reshape(-1)
        modes = np.asarray(aam.app_modes, np.float32)
        reference = None
        if backdrop:
            reference = np.zeros((h, w, 3), np.uint8)
            reference[rp[:, 0], rp[:, 1]] = np.clip(mean, 0, 255).reshape(-1, 3)
        fill = TextureFill(mask, erode=erode, reference=reference, fill=fill)
        gather = index[fill._rows, fill._cols].reshape(-1)
        # The texture is linear in lambda (the fill is linear too), so the mean and every mode
        # are gathered and filled once here: a frame is then one product over the texture, not
        # a product, a gather and a sparse solve (4.6 ms a frame at 3 colours).
        basis = np.concatenate([mean[None], modes]).reshape(len(modes) + 1, -1, 3)[:, gather]
        n = basis.shape[0]
        filled = fill.filled_columns(basis.transpose(1, 0, 2).reshape(h * w, n * 3))
        basis = filled.reshape(h * w, n, 3).transpose(1, 0, 2).reshape(n, -1)
        self.face = fill.face       # (h, w) bool: the texels that show the face, not the fill
        self._tex_mean = np.ascontiguousarray(basis[0])
        self._tex_modes = np.ascontiguousarray(basis[1:])
        self.shape = (h, w, 3)

    def __call__(self, lam):
        """lambda (n_app,) -> (h, w, 3) uint8."""
        # einsum, not @: a (n_app,) x (n_app, 3 n_pixels) product through BLAS spins up its
        # threads and is ~20x slower on a busy 2-core machine.
        v = self._tex_mean + np.einsum("k,kn->n", np.asarray(lam, np.float32), self._tex_modes)
        return np.clip(v + 0.5, 0, 255).astype(np.uint8).reshape(self.shape)


def appearance_textures(aam, params, texture=None, *, pad=(0, 0, 0, 0)):
    """Reference-frame appearance images (T, h, w, 3) uint8 for AAM parameters (T, n_params),
    filled outside the AAM's mask (:class:`AppearanceTexture`; ``pad``: a dense model's
    ``uv_pad``)."""
    params = np.atleast_2d(np.asarray(params, float))
    lam = params[:, 4 + int(aam.n_shape):]
    texture = texture or AppearanceTexture(aam, pad=pad)
    return np.stack([texture(l) for l in lam])


def render_dense(dense, aam, params, *, size=(480, 640), style="textured", **options):
    """Render AAM parameters (T, n_params) through a dense model: (T, H, W, 3) uint8."""
    with MeshRenderer(dense.triangles, dense.uv, size=size, style=style, **options) as r:
        verts = dense_vertices(dense, aam, params)
        tex = appearance_textures(aam, params, pad=dense.uv_pad)
        return r.render_many(verts, tex)

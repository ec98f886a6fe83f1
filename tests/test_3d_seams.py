"""No seams in 3D (issue 14): the back of the open face mesh is culled, and the texture carries
no background colour on its edge and no nearest-pixel streaks; the dense model of a real GRID s1
AAM, rendered offscreen (EGL)."""

from __future__ import annotations

import numpy as np
import pytest

from facegraph.nodes.render.mesh3d import (AppearanceTexture, MeshRenderer, TextureFill,
                                           dense_vertices)

BG = (30, 30, 36)


@pytest.fixture(scope="module")
def grid(grid_aam):
    from test_3d_support import dense_for
    return grid_aam, dense_for(grid_aam)


def _drawn(img):
    return (np.abs(img.astype(int) - BG).sum(2) > 12).mean()


def test_back_of_the_head_is_culled(grid):
    from test_3d_support import mean_params
    aam, dense = grid
    P = mean_params(aam)
    verts = dense_vertices(dense, aam, P)[0]
    tex = AppearanceTexture(aam, pad=dense.uv_pad)(P[0, 4 + aam.n_shape:])
    seen = {}
    for cull in (True, False):
        for yaw in (0.0, 180.0):
            with MeshRenderer(dense.triangles, dense.uv, size=(120, 160), yaw=yaw,
                              background=BG, cull_back=cull) as r:
                seen[cull, yaw] = _drawn(r.render(verts, tex))
    print("drawn fraction (cull, yaw):", seen)
    assert seen[True, 0.0] > 0.1 and abs(seen[True, 0.0] - seen[False, 0.0]) < 0.02
    assert seen[False, 180.0] > 0.1            # without culling: the hollow inside of the mask
    assert seen[True, 180.0] < 0.02            # culled: the background


def test_texture_has_no_background_on_its_edge(grid):
    """GRID s1 stands before a blue backdrop; the AAM's edge pixels along the jaw see it. The
    texture of the mean face keeps skin colours (red over blue) on nearly every texel."""
    aam, _ = grid
    lam = np.zeros(aam.n_app)
    old = AppearanceTexture(aam, erode=2, fill="nearest", backdrop=False)(lam).astype(int)
    new = AppearanceTexture(aam)(lam).astype(int)
    blue_old = (old[..., 2] > old[..., 0]).mean()
    blue_new = (new[..., 2] > new[..., 0]).mean()
    print(f"blue texels: {blue_old:.3f} before, {blue_new:.3f} now")
    assert blue_new < 0.005 and blue_new < blue_old


def test_filled_texels_are_smooth():
    """Outside the mask the fill is smooth (no streaks extruded from the edge pixels); inside
    the texels are untouched."""
    rng = np.random.default_rng(0)
    mask = np.zeros((60, 60), bool)
    mask[20:40, 20:40] = True
    img = np.zeros((60, 60, 3), np.uint8)
    img[mask] = rng.integers(0, 255, (mask.sum(), 3))     # a high-contrast edge to extrude
    streaky = TextureFill(mask, erode=0, fill="nearest")(img).astype(float)
    smooth = TextureFill(mask, erode=0)(img).astype(float)
    np.testing.assert_array_equal(smooth[mask], img[mask])
    assert np.abs(np.diff(smooth, axis=1))[~mask[:, 1:]].mean() < \
        0.5 * np.abs(np.diff(streaky, axis=1))[~mask[:, 1:]].mean()


def _texels(tex, uv):
    h, w = tex.shape[:2]
    return tex[np.round((1 - uv[:, 1]) * (h - 1)).astype(int),
               np.round(uv[:, 0] * (w - 1)).astype(int)].astype(float)


def test_forehead_is_filled_not_stretched(grid):
    """The forehead reaches past the AAM's reference frame. Its texture coordinates used to be
    clamped onto the frame's top row (one row of texels stretched over the forehead, which the
    texture's wrap-around mixed with the bottom row: a mottled band); now they lie in a padded
    atlas whose fill fades to the skin colour."""
    from test_3d_support import mean_params
    aam, dense = grid
    P = mean_params(aam)
    lam = P[0, 4 + aam.n_shape:]
    h, w = aam.ref_size
    above = dense.mean2d[:, 1] < -3                     # forehead vertices above the frame
    assert above.sum() >= 10
    top, bottom, left, right = dense.uv_pad
    rows = np.round((1 - dense.uv[above, 1]) * (h + top + bottom - 1)).astype(int)
    assert len(np.unique(rows)) >= 6                    # spread over the atlas, not one row
    new = _texels(AppearanceTexture(aam, pad=dense.uv_pad)(lam), dense.uv[above])
    clamped = np.column_stack([np.clip(dense.mean2d[:, 0], 0, w - 1) / (w - 1),
                               1 - np.clip(dense.mean2d[:, 1], 0, h - 1) / (h - 1)])
    inside = AppearanceTexture(aam)(lam)
    old = _texels(AppearanceTexture(aam, erode=2, fill="nearest", backdrop=False)(lam), clamped[above])
    skin = np.median(inside[np.asarray(aam.ref_mask)].reshape(-1, 3), axis=0)
    print("forehead texel spread old/new:", old.std(0).mean(), new.std(0).mean(),
          "distance to skin old/new:", np.abs(old.mean(0) - skin).mean(),
          np.abs(new.mean(0) - skin).mean())
    assert new.std(0).mean() < old.std(0).mean()
    assert np.abs(new.mean(0) - skin).mean() < 15
    assert np.abs(new.mean(0) - skin).mean() < np.abs(old.mean(0) - skin).mean()


def _corner_roughness(aam, dense, centre, rings=3):
    """Mean angle (degrees) between the normals of neighbouring triangles within ``rings``
    of a vertex of the mean face: a crease raises it."""
    from test_3d_support import mean_params
    V = dense_vertices(dense, aam, mean_params(aam))[0]
    T = dense.triangles
    n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    zone = {centre}
    for _ in range(rings):
        zone |= set(T[np.isin(T, list(zone)).any(1)].ravel().tolist())
    sel = np.flatnonzero(np.isin(T, list(zone)).all(1))
    edges = {}
    for i in sel:
        for a, b in ((0, 1), (1, 2), (2, 0)):
            edges.setdefault(tuple(sorted((T[i, a], T[i, b]))), []).append(i)
    pairs = np.array([v for v in edges.values() if len(v) == 2])
    return float(np.degrees(np.arccos(np.clip((n[pairs[:, 0]] * n[pairs[:, 1]]).sum(1),
                                              -1, 1))).mean())


def test_no_crease_from_the_right_mouth_corner(grid):
    """The shipped landmark map put iBUG 64 (inner right mouth corner) on the upper lip, so
    the fitted mesh creased from the right corner into the cheek (the left one, mapped onto
    the inner corner, did not). With 64 on the mirror of 60's vertex the two corners are about
    as smooth as each other; with the shipped entry the right one is far rougher."""
    import dataclasses

    from test_3d_support import small_basis

    from facegraph.nodes.aam.dense import DenseAAM, load_face_mesh
    aam, dense = grid
    mesh = load_face_mesh()
    assert mesh.landmark_index[64] == 308 and mesh.landmark_index[60] == 78
    left, right = (_corner_roughness(aam, dense, mesh.landmark_index[i]) for i in (48, 54))
    shipped = mesh.landmark_index.copy()
    shipped[64] = 407
    basis = small_basis()
    old = DenseAAM.build(aam, basis, mesh=dataclasses.replace(mesh, landmark_index=shipped),
                         shape_params=aam.params_from_landmarks(basis.x2d_)[:, 4:4 + aam.n_shape],
                         coefs=basis.coefs_)
    old_right = _corner_roughness(aam, old, mesh.landmark_index[54])
    print(f"mouth-corner roughness: left {left:.1f}, right {right:.1f}, shipped map {old_right:.1f}")
    # (the smoothing fit of the depth, test_no_pit_beside_the_mouth_corners, evens the two)
    assert right < 1.15 * left and old_right > 1.15 * max(left, right)


def test_fgnet_texture_has_no_backdrop_on_its_jaw():
    """FGNET's talking face sits before a pale blue wall, which his AAM's warp sees along the
    right jaw and the temples: a bluish band 6 px of erosion did not remove. The edge texels
    less red or bluer than his face (chromaticity) are found on the mean appearance and
    filled; his brows, dark but redder, stay."""
    from facegraph.nodes.face import resolve_face
    from facegraph.nodes.render.mesh3d import face_texels
    aam = resolve_face("fgnet").aam
    lam = np.zeros(aam.n_app)

    def bluish(tex):
        t = tex.astype(float) + 1
        return float((t[..., 2] / t.sum(2) > 0.31).mean())

    old = bluish(AppearanceTexture(aam, erode=6, fill="nearest", backdrop=False)(lam))
    new = bluish(AppearanceTexture(aam)(lam))
    print(f"bluish texels: {old:.4f} before, {new:.4f} now")
    assert new < 0.002 and new < 0.1 * old
    mask = np.asarray(aam.ref_mask, bool)
    ref = np.zeros(mask.shape + (3,), np.uint8)
    rp = np.asarray(aam.ref_pixels, int)
    ref[rp[:, 0], rp[:, 1]] = np.clip(aam.app_mean, 0, 255).reshape(-1, 3)
    face, source = face_texels(ref, mask)
    L = np.asarray(aam.shape_mean, float).reshape(-1, 2)
    brows = np.round(L[17:27]).astype(int)
    on = mask[brows[:, 1], brows[:, 0]]       # brow points inside the mask (a few sit on its edge)
    assert on.sum() >= 7 and face[brows[on, 1], brows[on, 0]].all()      # the brows are kept
    assert source.sum() < face.sum() < mask.sum()


def test_fgnet_face_rim_has_no_dark_line():
    """FGNET's 3D face turned 35 degrees showed a short dark line at his left temple: a column
    of edge texels (the warp blending in the dark backdrop beside his temple) darker than the
    face inside it, kept as "dark, like a brow". No texel on the rim of the face texels is now
    8% darker than its neighbours just inside (0.86 of them before), and a brow on the rim, as
    dark inside, is kept (test above)."""
    import scipy.ndimage
    from facegraph.nodes.face import resolve_face
    aam = resolve_face("fgnet").aam
    at = AppearanceTexture(aam)
    tex = at(np.zeros(aam.n_app)).astype(np.float32).sum(2)
    face = at.face
    inside = scipy.ndimage.binary_erosion(face)
    cross = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.float32)
    n = scipy.ndimage.convolve(inside.astype(np.float32), cross, mode="constant")
    near = scipy.ndimage.convolve(np.where(inside, tex, 0), cross, mode="constant")
    rim = face & ~inside & (n > 0)
    ratio = tex[rim] / (near[rim] / n[rim])
    print(f"darkest rim texel: {ratio.min():.3f} of the face inside it")
    assert ratio.min() > 0.92 - 0.01      # texture rounding


def test_fill_continues_the_skin(grid):
    """The forehead and temples are filled by the harmonic interpolation of the skin around
    them, so the fill meets the face without a step (a flat skin colour, the face's median,
    steps by the skin's own variation) and varies smoothly over the forehead."""
    from test_3d_support import mean_params
    aam, dense = grid
    P = mean_params(aam)
    texture = AppearanceTexture(aam, pad=dense.uv_pad)
    tex = texture(P[0, 4 + aam.n_shape:]).astype(float)
    face = texture.face
    flat = tex.copy()
    flat[~face] = np.median(tex[face], axis=0)

    def step(img):      # mean colour step between a face texel and a filled neighbour
        a, b = face[:, :-1] != face[:, 1:], face[:-1] != face[1:]
        return np.mean(np.r_[np.abs(img[:, :-1] - img[:, 1:])[a].ravel(),
                             np.abs(img[:-1] - img[1:])[b].ravel()])
    print(f"step at the fill's edge: harmonic {step(tex):.2f}, flat {step(flat):.2f}")
    assert step(tex) < 0.5 * step(flat)
    top = int(dense.uv_pad[0])
    forehead = tex[:top, face.shape[1] // 4:3 * face.shape[1] // 4]
    assert forehead.std(axis=(0, 1)).mean() > 1.0                          # not one colour
    assert np.abs(np.diff(forehead, axis=1)).mean() < 1.5                 # and smooth


def _corner_pit(aam, dense, rings=2):
    """How far (reference-frame pixels) the depth displacement (dense 3D mean - the generic
    mesh aligned to it) of a free vertex near a mouth corner leaves the range of the
    landmarks' displacements around it: a pit (or bump) the landmarks do not ask for."""
    from facegraph.nodes.aam.dense import load_face_mesh
    from facegraph.nodes.geometry import umeyama
    mesh = load_face_mesh()
    V = dense.mean3d
    s, R, t = umeyama(mesh.vertices, V)
    disp = V[:, 2] - (s * mesh.vertices @ R.T + t)[:, 2]
    T = dense.triangles
    worst = 0.0
    for corner in (48, 54):
        zone = {int(dense.landmark_index[corner])}
        for _ in range(rings):
            zone |= set(T[np.isin(T, list(zone)).any(1)].ravel().tolist())
        zone = np.array(sorted(zone))
        fixed = np.isin(zone, dense.landmark_index)
        lo, hi = disp[zone[fixed]].min(), disp[zone[fixed]].max()
        free = disp[zone[~fixed]]
        worst = max(worst, float(np.max(np.maximum(lo - free, free - hi), initial=0.0)))
    return worst


def test_no_pit_beside_the_mouth_corners(grid):
    """NRSfM puts the outer and inner mouth corners (0.3 cm apart on the generic mesh) at
    depths ~2.6 px apart; fitted exactly, the Gaussian RBF rang and sank the cheek vertex
    beside the left corner ~4 px behind both: the groove from the left mouth corner into the
    cheek. The smoothing fit of the depth (depth_reg) leaves no such pit."""
    from test_3d_support import small_basis

    from facegraph.nodes.aam.dense import DenseAAM
    aam, dense = grid
    basis = small_basis()
    exact = DenseAAM.build(aam, basis, depth_reg=1e-6, coefs=basis.coefs_,
                           shape_params=aam.params_from_landmarks(basis.x2d_)[:, 4:4 + aam.n_shape])
    before, now = _corner_pit(aam, exact), _corner_pit(aam, dense)
    print(f"deepest pit beside the mouth corners: {before:.2f} px exact, {now:.2f} px now")
    assert before > 3.0 and now < 0.2 * before
    # x and y still pass through the landmarks (the texture and the 2D shape need them)
    lm = dense.landmark_index
    np.testing.assert_allclose(dense.mean2d[lm], np.asarray(aam.shape_mean).reshape(-1, 2),
                               atol=0.05)

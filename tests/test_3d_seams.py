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
    tex = AppearanceTexture(aam)(P[0, 4 + aam.n_shape:])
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
    old = AppearanceTexture(aam, erode=2, smooth=0)(lam).astype(int)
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
    streaky = TextureFill(mask, erode=0, smooth=0)(img).astype(float)
    smooth = TextureFill(mask, erode=0, smooth=4)(img).astype(float)
    np.testing.assert_array_equal(smooth[mask], img[mask])
    assert np.abs(np.diff(smooth, axis=1))[~mask[:, 1:]].mean() < \
        0.5 * np.abs(np.diff(streaky, axis=1))[~mask[:, 1:]].mean()

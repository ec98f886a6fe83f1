"""Offscreen (EGL) 3D rendering of the dense model of a real GRID s1 AAM, and the render nodes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from facegraph.nodes.render.mesh3d import (MeshRenderer, TextureFill, appearance_textures,
                                           dense_vertices, vertex_normals, _to_vtk)
from facegraph.runtime import Chunk, InputError, run_node

BG = (30, 30, 36)


@pytest.fixture(scope="module")
def grid(grid_aam):
    from test_3d_support import dense_for
    return grid_aam, dense_for(grid_aam)


def _hull_mask(points, size):
    mask = np.zeros(size, np.uint8)
    hull = cv2.convexHull(np.round(points).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


def _not_background(img):
    return np.abs(img.astype(int) - BG).sum(2) > 12


def test_textured_render_is_the_face(grid):
    from test_3d_support import mean_params

    aam, dense = grid
    P = mean_params(aam)
    verts = dense_vertices(dense, aam, P)[0]
    tex = appearance_textures(aam, P, pad=dense.uv_pad)[0]
    with MeshRenderer(dense.triangles, dense.uv, size=(480, 640), background=BG) as r:
        img = r.render(verts, tex)
        xy = r.project(verts)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    hull = _hull_mask(xy, img.shape[:2])
    face = _not_background(img)
    assert hull.mean() > 0.1                       # the face fills a good part of the frame
    assert face[hull].mean() > 0.9                 # the projected mesh is covered
    far = ~cv2.dilate(hull.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert face[far].mean() < 0.01                 # and nothing is drawn elsewhere
    # the colours are the appearance image's: compare each front-facing vertex's pixel with
    # its texel (lighting scales brightness a little, so allow for it)
    n = vertex_normals(_to_vtk(verts), dense.triangles)
    h, w = tex.shape[:2]
    front = np.where(n[:, 2] > 0.8)[0]
    px = np.round(xy[front]).astype(int)
    seen = img[px[:, 1], px[:, 0]].astype(float)
    texel = tex[np.round((1 - dense.uv[front, 1]) * (h - 1)).astype(int),
                np.round(dense.uv[front, 0] * (w - 1)).astype(int)].astype(float)
    assert len(front) > 100
    assert np.median(np.abs(seen - texel)) < 20, np.median(np.abs(seen - texel))  # shuffled: ~29
    assert np.corrcoef(seen.sum(1), texel.sum(1))[0, 1] > 0.6  # shuffled: ~0
    # skin: red above blue on most of the face
    assert (img[hull][:, 0] > img[hull][:, 2]).mean() > 0.7


def test_styles_and_in_place_updates(grid):
    from test_3d_support import mean_params

    aam, dense = grid
    P = mean_params(aam)
    verts = dense_vertices(dense, aam, P)[0]
    tex = appearance_textures(aam, P, pad=dense.uv_pad)[0]
    images = {}
    for style in ("flat", "toon"):
        with MeshRenderer(dense.triangles, dense.uv, size=(240, 320), style=style,
                          background=BG) as r:
            images[style] = r.render(verts, tex)
            plotter, mesh = r.plotter, r.mesh
            moved = verts.copy()
            moved[:, 0] += 10.0
            second = r.render(moved, tex)
            assert r.plotter is plotter and r.mesh is mesh       # updated, not rebuilt
            assert not np.array_equal(second, images[style])
    toon = images["toon"]
    inside = _not_background(toon)
    colours = np.unique(toon[inside].reshape(-1, 3), axis=0)
    dark = (toon[inside].astype(int).sum(1) < 60).mean()
    assert len(colours) < 40, len(colours)     # a few bands, outline, edge blends
    assert dark > 0.005                        # black outlines
    flat = images["flat"]
    assert _not_background(flat).mean() > 0.1
    assert len(np.unique(flat[_not_background(flat)].reshape(-1, 3), axis=0)) > 20


def test_renderer_bad_input(grid):
    aam, dense = grid
    with pytest.raises(InputError, match="style must be one of"):
        MeshRenderer(dense.triangles, dense.uv, style="oil")
    r = MeshRenderer(dense.triangles, dense.uv, size=(64, 64))
    try:
        with pytest.raises(InputError, match="needs a texture"):
            r.render(dense.mean3d)
        with pytest.raises(InputError, match="finite vertices"):
            r.render(dense.mean3d[:100], np.zeros((8, 8, 3), np.uint8))
        r.render(dense.mean3d, np.zeros((8, 8, 3), np.uint8))
        with pytest.raises(InputError, match="texture size changed"):
            r.render(dense.mean3d, np.zeros((9, 9, 3), np.uint8))
    finally:
        r.close()


def test_texture_fill():
    mask = np.zeros((10, 10), bool)
    mask[3:7, 3:7] = True
    img = np.zeros((10, 10, 3), np.uint8)
    img[mask] = 200
    out = TextureFill(mask, erode=0)(img)
    assert (out == 200).all()
    with pytest.raises(InputError, match="mask is empty"):
        TextureFill(np.zeros((4, 4), bool))


def test_mesh3d_node(grid):
    from facegraph.nodes.render.nodes_3d import Mesh3D
    from test_3d_support import train_shapes

    aam, dense = grid
    params = aam.params_from_landmarks(train_shapes()[:4])
    out = run_node(Mesh3D, {"width": 200, "height": 160, "spin": 90.0},
                   {"params": Chunk(params, np.arange(4) * 40000, {"fps": 25.0}),
                    "model": aam, "dense": dense.to_dict()})
    frames = out["frames"]
    assert frames.data.shape == (4, 160, 200, 3) and frames.meta["fps"] == 25.0
    assert all(not np.array_equal(frames.data[0], f) for f in frames.data[1:])
    with pytest.raises(InputError, match="params must be"):
        run_node(Mesh3D, {}, {"params": Chunk(params[:, :10], np.arange(4)), "model": aam,
                              "dense": dense.to_dict()})


def test_preview_node_offscreen_writes_mp4(grid, tmp_path, monkeypatch):
    from facegraph.nodes.io.media import read_video
    from facegraph.nodes.render.nodes_3d import Preview
    from test_3d_support import train_shapes

    aam, dense = grid
    params = aam.params_from_landmarks(train_shapes()[:6])
    path = tmp_path / "p.mp4"
    out = run_node(Preview, {"offscreen": True, "out": str(path), "width": 160, "height": 120,
                             "style": "toon"},
                   {"params": Chunk(params, np.arange(6) * 40000), "model": aam,
                    "dense": dense.to_dict()})
    assert out["path"] == str(path)
    frames, _, _ = read_video(str(path))
    assert frames.shape == (6, 120, 160, 3) and frames.std() > 5
    # without a display, the window mode says how to run offscreen
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(InputError, match="--set offscreen=true"):
        run_node(Preview, {}, {"params": Chunk(params, np.arange(6) * 40000), "model": aam,
                               "dense": dense.to_dict()})


def test_dense_model_for_another_aam_is_refused(grid):
    from facegraph.nodes.render.nodes_3d import Mesh3D

    aam, dense = grid
    d = dense.to_dict()
    d["modes2d"] = d["modes2d"][:2]
    with pytest.raises(InputError, match="built for another AAM"):
        run_node(Mesh3D, {}, {"params": Chunk(np.zeros((1, aam.n_params)), [0]), "model": aam,
                              "dense": d})


def test_head_pose_follows_the_landmarks(grid):
    """Landmarks of the dense 3D face turned by a known yaw give that yaw back; the node's
    ``pose: follow`` turns the rendered face."""
    from facegraph.nodes.render.mesh3d import head_poses
    from facegraph.nodes.render.nodes_3d import Mesh3D

    aam, dense = grid
    S = dense.vertices3d(np.zeros((1, aam.n_shape)))[0][dense.landmark_index]
    params = []
    for deg in (0.0, 20.0):
        y = np.radians(deg)
        R = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
        L = ((S - S.mean(0)) @ R.T)[:, :2] * 1.5 + [180, 140]
        params.append(aam.params_from_landmarks(L[None])[0])
    params = np.stack(params)
    yaw = np.degrees(np.arcsin(head_poses(dense, aam, params)[:, 0, 2]))
    assert abs(yaw[0]) < 2 and abs(yaw[1] - 20) < 3, yaw
    chunk = Chunk(params, [0, 40000])
    front = run_node(Mesh3D, {"width": 160, "height": 120},
                     {"params": chunk, "model": aam, "dense": dense})["frames"].data
    follow = run_node(Mesh3D, {"width": 160, "height": 120, "pose": "follow"},
                      {"params": chunk, "model": aam, "dense": dense})["frames"].data
    assert np.abs(front[0].astype(int) - follow[0]).mean() < 2      # frontal either way
    assert np.abs(front[1].astype(int) - follow[1]).mean() > 3      # turned when following

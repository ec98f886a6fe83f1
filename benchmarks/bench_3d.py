"""3D figures: NRSfM accuracy on synthetic ground truth, RBF mesh fitting speed, 3D render speed,
folded triangles of the dense mesh.

    python benchmarks/run.py 3d [--quick]

Synthetic ground truth (``facegraph.nodes.aam.nrsfm.make_synthetic``): the generic mesh's 68
mapped vertices deformed by K known smooth modes, 200 frames under random yaw/pitch within
+-30 degrees (roll +-10), orthographic, Gaussian image noise relative to the shape radius. The
error is the mean over frames of ||aligned estimate - truth|| / ||truth - centroid|| after a
per-frame similarity (Procrustes) alignment.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

FIGURES = ["nrsfm_rel_error", "nrsfm_error_table", "nrsfm_rel_error_dai",
           "nrsfm_rel_error_big_deformation_rigid", "nrsfm_rel_error_big_deformation_dai",
           "nrsfm_rel_error_rot10_none",
           "nrsfm_rel_error_rot10_regularise", "rbf_fit_ms", "render3d_fps",
           "render3d_pipeline_fps", "dense_mesh_folds", "dense_mesh_folds_per_frame"]


def _nrsfm(quick):
    from facegraph.nodes.aam.nrsfm import NRSfM, NRSfMWarning, make_synthetic, nrsfm_error

    seeds = [0] if quick else [0, 1, 2]

    def err(K, noise, rot=30.0, prior="none", synth=None, **kw):
        out = []
        for s in seeds:
            g = make_synthetic(200, K, noise=noise, max_rotation_deg=rot, seed=s,
                               **(synth or {}))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NRSfMWarning)
                m = NRSfM(n_modes=K, prior=prior, **kw).fit(g["x2d"])
            out.append(nrsfm_error(m, g))
        return float(np.mean(out))

    t0 = time.perf_counter()
    main = err(5, 0.02)
    secs = (time.perf_counter() - t0) / len(seeds)
    figs = {"nrsfm_rel_error": {
        "value": main, "unit": "ratio", "aim": "<= 0.05",
        "note": f"synthetic, 200 frames, 5 modes, 2% noise, +-30 deg; {len(seeds)} seeds; "
                f"{secs:.1f} s per fit"}}
    table = []
    for K in ((1, 5) if quick else (1, 3, 5)):
        for noise in ((0.0, 0.05) if quick else (0.0, 0.01, 0.02, 0.05)):
            table.append(f"K={K} noise={noise:.0%}: {err(K, noise):.4f}")
    figs["nrsfm_error_table"] = {"value": len(table), "unit": "cells",
                                 "note": "; ".join(table)}
    figs["nrsfm_rel_error_dai"] = {
        "value": err(5, 0.02, init="dai"), "unit": "ratio",
        "note": "as nrsfm_rel_error, started from Dai, Li & He's rotations"}
    big = {"deformation": 0.3}
    figs["nrsfm_rel_error_big_deformation_rigid"] = {
        "value": err(3, 0.02, synth=big), "unit": "ratio",
        "note": "3 modes, deformation sd 30% of the radius (3x the default), rigid start "
                "(falls back when the rigid upgrade degenerates)"}
    figs["nrsfm_rel_error_big_deformation_dai"] = {
        "value": err(3, 0.02, synth=big, init="dai"), "unit": "ratio",
        "note": "the same, started from Dai, Li & He's rotations"}
    figs["nrsfm_rel_error_rot10_none"] = {
        "value": err(5, 0.02, rot=10.0, min_rotation_deg=0.0), "unit": "ratio",
        "note": "5 modes, 2% noise, only +-10 deg of head rotation, prior-free"}
    figs["nrsfm_rel_error_rot10_regularise"] = {
        "value": err(5, 0.02, rot=10.0, prior="regularise"), "unit": "ratio",
        "note": "+-10 deg, generic-face prior (note: the synthetic truth is built on the same "
                "generic face, so this flatters the prior)"}
    return figs


def _rbf(quick):
    from facegraph.nodes.aam.dense import RBFMeshFitter, load_face_mesh

    mesh = load_face_mesh()
    f = RBFMeshFitter().fit(mesh)
    rng = np.random.default_rng(0)
    shapes = mesh.landmarks[:, :2] * 12 + 150 + rng.normal(0, 2, (200, 68, 2))
    f.transform(shapes[0])
    n = 500 if quick else 3000
    t0 = time.perf_counter()
    for i in range(n):
        f.transform(shapes[i % len(shapes)])
    ms = (time.perf_counter() - t0) / n * 1e3
    return {"rbf_fit_ms": {"value": ms, "unit": "ms", "aim": "<= 0.2",
                           "note": "one 68-point 2D shape -> 468 vertices (similarity + one "
                                   "468x68 product), after the one-off factorisation"}}


def _sample_dense():
    """The sample AAM, its tracks and a dense model from 300 of its tracked shapes."""
    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.aam.dense import DenseAAM
    from facegraph.nodes.aam.nodes_3d import shapes_from_tracks
    from facegraph.nodes.aam.nrsfm import NRSfM

    aam, tracks = sample_model()
    X = shapes_from_tracks(tracks)
    X = X[np.linspace(0, len(X) - 1, 300).round().astype(int)]
    basis = NRSfM(n_modes=5, prior="regularise").fit(X)
    p = aam.params_from_landmarks(X)
    dense = DenseAAM.build(aam, basis, shape_params=p[:, 4:4 + aam.n_shape], coefs=basis.coefs_)
    return aam, tracks, dense


def _render(quick):
    from facegraph.nodes.render.mesh3d import (AppearanceTexture, MeshRenderer,
                                               appearance_textures, dense_vertices)

    aam, tracks, dense = _sample_dense()
    held = sorted(tracks)[9::10]
    params = np.concatenate([tracks[c]["params"] for c in held[:2]])          # 150 frames
    n = 60 if quick else len(params)
    params = params[:n]
    verts = dense_vertices(dense, aam, params)
    texture = AppearanceTexture(aam, pad=dense.uv_pad)
    tex = appearance_textures(aam, params, texture)
    with MeshRenderer(dense.triangles, dense.uv, size=(480, 640)) as r:
        for i in range(min(10, n)):  # warm up (shader compilation, texture upload paths)
            r.render(verts[i], tex[i])
        t0 = time.perf_counter()
        for i in range(n):
            r.render(verts[i], tex[i])
        fps = n / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        lam = params[:, 4 + aam.n_shape:]
        for i in range(n):
            v = dense_vertices(dense, aam, params[i:i + 1])[0]
            r.render(v, texture(lam[i]))
        pipe = n / (time.perf_counter() - t0)
    return {"render3d_fps": {"value": fps, "unit": "frames/s", "aim": ">= 30",
                             "note": f"640x480 offscreen EGL (Mesa), textured, new vertices + "
                                     f"texture per frame, read back; {n} frames of held-out "
                                     f"GRID s1 tracks"},
            "render3d_pipeline_fps": {"value": pipe, "unit": "frames/s",
                                      "note": "the same including the per-frame AAM appearance "
                                              "image and dense vertices from the parameters"}}


def _folds(quick):
    """Triangles of the dense mesh turned over (projected orientation against the generic
    mesh's, nearly edge-on ones left out, as ``RBFMeshFitter.untangle`` counts): on the mean
    shape of every face we ship, and on the dense 2D shapes of GRID s1's held-out tracked
    frames."""
    from facegraph.nodes.aam.dense import RBFMeshFitter, _signed_area, load_face_mesh
    from facegraph.nodes.face import resolve_face
    mesh = load_face_mesh()
    a0 = _signed_area(mesh.vertices, mesh.triangles)
    reliable = np.abs(a0) > 0.1 * np.median(np.abs(a0))

    def folds(V):
        return int((reliable & (np.sign(_signed_area(V, mesh.triangles)) != np.sign(a0))).sum())

    per = {}
    for name in ("grid_s1", "fgnet", "woman", "man"):
        s0 = np.asarray(resolve_face(name).aam.shape_mean, float).reshape(-1, 2)
        raw, harmonic = RBFMeshFitter().fit(mesh).untangle(s0, relax=False)
        per[name] = (raw, harmonic, RBFMeshFitter().fit(mesh).untangle(s0)[1])
    aam, tracks, dense = _sample_dense()
    held = sorted(tracks)[9::10][:3 if quick else None]
    P = np.concatenate([np.asarray(tracks[c]["params"])[:, 4:4 + aam.n_shape] for c in held])
    n = [folds(V) for V in dense.vertices2d(P)]
    return {"dense_mesh_folds": {
                "value": sum(v[-1] for v in per.values()), "unit": "triangles", "aim": "0",
                "note": "folded triangles of each face's dense mean shape, summed over GRID s1, "
                        "FGNET, the woman and the man; per face (RBF alone, after the harmonic "
                        "rows, after relaxing): " + ", ".join(
                            f"{k} {a}/{b}/{c}" for k, (a, b, c) in per.items())},
            "dense_mesh_folds_per_frame": {
                "value": float(np.mean(n)), "unit": "triangles",
                "note": f"the dense 2D shapes of {len(n)} tracked frames of {len(held)} held-out "
                        f"GRID s1 clips (a dense model from 300 tracked shapes): mean folded "
                        f"triangles a frame (max {max(n)}, frames without any "
                        f"{np.mean(np.array(n) == 0):.2f})"}}


def run(quick=False):
    figs = {}
    figs.update(_folds(quick))
    figs.update(_rbf(quick))
    figs.update(_nrsfm(quick))
    figs.update(_render(quick))
    return figs


if __name__ == "__main__":
    for k, v in run(quick=True).items():
        print(k, v)

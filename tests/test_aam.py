"""The AAM core on real GRID s1 frames: warps, PCA, the model folder, fitting, tracking, nodes.

Models come from the session fixtures ``grid_aam`` (sparse labels of 40 training clips) and
``grid_tracks`` (its tracks of 24 training and 6 held-out clips); see tests/conftest.py.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from facegraph.nodes.aam import (AAM, Fitter, ReferenceFrame, Tracker, apply_similarity,
                                 build_aam, fit_similarity, generalized_procrustes,
                                 invert_similarity, load_tracks,
                                 pca, render_into, save_tracks)
from facegraph.nodes.common import split_clips
from facegraph.nodes.io.corpus import read_clip_landmarks
from facegraph.nodes.io.media import read_video
from facegraph.nodes.io.pts import read_pts
from facegraph.runtime import Chunk, InputError, run_node
from facegraph.runtime.models import manifest_checksum


def iod_error(found, truth):
    """Mean point-to-point error over inter-ocular distance (outer eye corners 36, 45)."""
    found, truth = np.asarray(found), np.asarray(truth)
    iod = np.linalg.norm(truth[..., 36, :] - truth[..., 45, :], axis=-1)
    return np.linalg.norm(found - truth, axis=-1).mean(-1) / iod


@pytest.fixture(scope="module")
def heldout(grid_corpus):
    """Two held-out clips: name -> (frames, labels)."""
    _, held = split_clips(grid_corpus.names())
    by = {c.name: c for c in grid_corpus.clips}
    out = {}
    for name in held[:2]:
        frames, _, _ = read_video(by[name].video)
        out[name] = (frames, read_clip_landmarks(by[name]))
    return out


@pytest.fixture(scope="module")
def labelled(heldout):
    """(frame, landmarks) pairs of the held-out clips' labelled frames."""
    return [(fr[k], L) for fr, labels in heldout.values() for k, L in labels.items()]


# --- geometry -------------------------------------------------------------------------------
def test_similarity_fit_inverts_a_known_transform(labelled):
    L = labelled[0][1]
    sim = np.array([0.9 * np.cos(0.2), 0.9 * np.sin(0.2), 12.0, -7.0])
    moved = apply_similarity(sim, L)
    assert np.allclose(fit_similarity(L, moved), sim)
    aligned, mean, sims = generalized_procrustes(np.stack([L, moved, L + 3]))
    assert np.allclose(aligned[0], aligned[1], atol=1e-9) and np.allclose(aligned[0], aligned[2])
    assert np.isclose(np.linalg.norm(mean), 1.0)


def test_warp_round_trip_on_a_real_frame(grid_aam, labelled):
    """Frame -> reference frame (remap) -> back into the frame (rasterised triangles): the
    face comes back within interpolation error, and the identity warp is exact."""
    frame, L = labelled[1]
    ref = grid_aam.reference
    warped = ref.warp(frame, L)
    assert warped.shape == grid_aam.ref_size + (3,)
    canvas = np.zeros_like(frame)
    render_into(canvas, warped, grid_aam.shape_mean, L, grid_aam.triangles)
    drawn = canvas.sum(-1) > 0
    assert drawn.sum() > 0.8 * ref.n_pixels
    diff = np.abs(canvas.astype(float) - frame)[drawn]
    assert diff.mean() < 6.0, diff.mean()
    # identity: warping the warped image with the reference shape changes nothing
    again = ref.warp(warped, grid_aam.shape_mean)
    assert np.abs(again.astype(int) - warped)[ref.mask].max() <= 1
    # the masked sample equals the full warp at the mask
    assert np.allclose(ref.sample(frame, L), warped[ref.mask], atol=1.0)


def test_reference_frame_covers_the_mean_shape(grid_aam):
    ref = grid_aam.reference
    assert ref.mask.sum() == ref.n_pixels == len(grid_aam.ref_pixels) == len(grid_aam.app_mean)
    rows = np.asarray(ref.B.sum(1)).ravel()
    assert np.allclose(rows, 1.0)  # barycentric weights sum to 1 everywhere
    assert grid_aam.triangles.max() < grid_aam.n_points


# --- PCA ------------------------------------------------------------------------------------
def test_pca_reconstruction_error_falls_with_modes(grid_aam, labelled):
    """Held-out frames: shape and appearance reconstruction errors fall as modes are added."""
    L = np.stack([x[1] for x in labelled])
    sim, p = grid_aam.project_shape(L)
    ref_L = apply_similarity(invert_similarity(sim), L)
    shape_err, app_err = [], []
    for k in (1, 3, 8, grid_aam.n_shape):
        rec = grid_aam.shape_mean.ravel() + p[:, :k] @ grid_aam.shape_modes[:k]
        shape_err.append(np.abs(rec.reshape(L.shape) - ref_L).mean())
    v = np.stack([grid_aam.reference.sample(f, s).ravel() for f, s in labelled])
    v -= grid_aam.app_mean.ravel()
    lam = v @ grid_aam.app_modes.T
    for k in (1, 5, 15, grid_aam.n_app):
        app_err.append(np.abs(v - lam[:, :k] @ grid_aam.app_modes[:k]).mean())
    assert all(a > b for a, b in zip(shape_err, shape_err[1:])), shape_err
    assert all(a > b for a, b in zip(app_err, app_err[1:])), app_err
    assert shape_err[-1] < 0.6 * shape_err[0] and app_err[-1] < 0.8 * app_err[0]


@pytest.mark.parametrize("n", [30, 200])  # N < D: the Gram route; N > D: the covariance
def test_pca_matches_an_svd(n):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(n, 8)) @ rng.normal(size=(8, 50)) + rng.normal(size=(n, 50)) * 0.01
    mean, modes, ev, total = pca(X, variance=1.0, max_modes=5, dtype=np.float64)
    Xc = X - X.mean(0)
    _, s, Vt = np.linalg.svd(Xc, full_matrices=False)
    assert np.allclose(mean, X.mean(0))
    assert np.allclose(ev, s[:5] ** 2 / (n - 1))
    assert np.allclose(np.abs(np.sum(modes * Vt[:5], axis=1)), 1.0, atol=1e-6)
    assert np.isclose(total, (s ** 2).sum() / (n - 1))
    k = len(pca(X, variance=0.9)[1])
    assert np.cumsum(s ** 2)[k - 1] / (s ** 2).sum() >= 0.9 > np.cumsum(s ** 2)[k - 2] / (s ** 2).sum()


def test_model_contract_shapes(grid_aam):
    a = grid_aam
    assert a.shape_modes.shape == (a.n_shape, 2 * a.n_points)
    assert np.allclose(a.shape_modes @ a.shape_modes.T, np.eye(a.n_shape), atol=1e-8)
    assert np.allclose(a.shape_modes @ a.sim_basis.T, 0, atol=1e-8)  # similarity-free modes
    assert a.app_mean.shape == (len(a.ref_pixels), 3) and a.app_mean.dtype == np.float32
    assert a.app_modes.shape == (a.n_app, 3 * len(a.ref_pixels))
    assert np.allclose(a.app_modes @ a.app_modes.T, np.eye(a.n_app), atol=1e-4)
    assert a.n_params == 4 + a.n_shape + a.n_app and a.frame_size == (288, 360)
    img = a.appearance_image(np.zeros(a.n_app))
    assert img.shape == a.ref_size + (3,) and img.dtype == np.uint8 and img[a.ref_mask].mean() > 40


# --- the model folder -------------------------------------------------------------------------
def test_model_folder_round_trip_and_rejections(grid_aam, labelled, tmp_path):
    frame, L = labelled[2]
    params = grid_aam.params_from_landmarks(L[None], frame[None])
    folder = tmp_path / "m"
    grid_aam.save(folder)
    grid_aam.save(folder)  # overwriting an existing model folder works (atomic replace)
    assert sorted(p.name for p in folder.iterdir()) == ["arrays.npz", "manifest.json"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no leftovers
    b = AAM.load(folder)
    assert np.array_equal(b.app_modes, grid_aam.app_modes)
    assert np.array_equal(b.render(params), grid_aam.render(params))
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["kind"] == "aam" and manifest["format_version"] == 2
    assert len(manifest["fields"]["shape_variance"]) == b.n_shape
    assert len(manifest["files"]["arrays.npz"]["sha256"]) == 64

    def edited(name, edit, rechecksum=True):
        """A copy of the folder with its manifest edited (and, as a newer facegraph or a
        careful hand would, its checksum made to match again)."""
        out = tmp_path / name
        shutil.copytree(folder, out)
        m = json.loads((folder / "manifest.json").read_text())
        edit(m)
        if rechecksum:
            m["checksum"] = manifest_checksum(m)
        (out / "manifest.json").write_text(json.dumps(m))
        return out

    # newer format
    with pytest.raises(InputError, match="format_version.*newer"):
        AAM.load(edited("newer", lambda m: m.__setitem__("format_version", 99)))
    with pytest.raises(InputError, match="'format_version' must be an integer, got a string"):
        AAM.load(edited("string", lambda m: m.__setitem__("format_version", "2")))
    # a hand edit of a field that changes tracking is caught by the manifest checksum
    with pytest.raises(InputError, match="manifest.json: checksum mismatch"):
        AAM.load(edited("scale", lambda m: m["fields"]["levels"][2].__setitem__("scale", 0.3),
                        rechecksum=False))
    # malformed levels name the manifest and the field, not arrays.npz
    with pytest.raises(InputError, match=r"manifest.json: field 'fields.levels' is missing"):
        AAM.load(edited("nolevels", lambda m: m["fields"].pop("levels")))
    with pytest.raises(InputError, match=r"field 'fields.levels\[1\].scale' must be a number"):
        AAM.load(edited("badscale", lambda m: m["fields"]["levels"][1].__setitem__("scale", "x")))
    with pytest.raises(InputError, match=r"field 'fields.levels\[0\].size' must be two"):
        AAM.load(edited("badsize", lambda m: m["fields"]["levels"][0].__setitem__("size", [3])))
    # checksum mismatch: one byte changed
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad)
    data = bytearray((bad / "arrays.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "arrays.npz").write_bytes(bytes(data))
    with pytest.raises(InputError, match="arrays.npz: checksum mismatch"):
        AAM.load(bad)
    with pytest.raises(InputError, match="nothing: no model folder"):
        AAM.load(tmp_path / "nothing")


# --- landmarks, params, rendering -------------------------------------------------------------
def test_params_from_landmarks_and_rendering(grid_aam, labelled):
    frames = np.stack([f for f, _ in labelled[:4]])
    L = np.stack([x for _, x in labelled[:4]])
    params = grid_aam.params_from_landmarks(L, frames)
    assert params.shape == (4, grid_aam.n_params)
    back = grid_aam.landmarks(params)
    assert iod_error(back, L).max() < 0.03  # within the shape model's truncation
    out = grid_aam.render(params)
    assert out.shape == (4, 288, 360, 3) and out.dtype == np.uint8
    import cv2
    hull = np.zeros((288, 360), np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(back[0]).astype(np.int32)), 1)
    inside = cv2.erode(hull, np.ones((5, 5), np.uint8)).astype(bool)
    outside = ~cv2.dilate(hull, np.ones((5, 5), np.uint8)).astype(bool)
    diff = np.abs(out[0].astype(float) - frames[0])[inside].mean()
    assert diff < 20, diff  # the synthesised face looks like the real one
    assert out[0][outside].max() == 0  # nothing drawn outside the face
    over = grid_aam.render(params[:1], background=frames[0])
    assert np.array_equal(over[0][outside], frames[0][outside])
    with pytest.raises(InputError, match="params"):
        grid_aam.render(params[:, :10])
    with pytest.raises(InputError, match="NaN"):
        grid_aam.render(np.full_like(params, np.nan))


def test_bad_landmarks_are_clear_errors(grid_aam, labelled, tmp_path):
    frames = np.stack([f for f, _ in labelled[:4]])
    L = np.stack([x for _, x in labelled[:4]])
    bad = L.copy()
    bad[1, 5, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        build_aam(bad, frames)
    with pytest.raises(InputError, match="points"):
        grid_aam.params_from_landmarks(L[:, :60])
    with pytest.raises(InputError, match="4 landmark sets"):
        build_aam(L, frames[:3])
    with pytest.raises(InputError, match=r"landmarks\[2\]: points lie outside"):
        build_aam(np.concatenate([L[:2], L[2:] + 500]), frames)
    pts = tmp_path / "0000.pts"
    pts.write_text("version: 1\nn_points: 3\n{\n1 2\n3 4\n5 6\n}\n")
    with pytest.raises(InputError, match="0000.pts"):
        read_pts(pts)
    pts.write_text("version: 1\nn_points: 68\n{\n" + "nan 1\n" * 68 + "}\n")
    with pytest.raises(InputError, match="NaN"):
        read_pts(pts)


# --- fitting --------------------------------------------------------------------------------
def test_fitting_converges_from_perturbed_starts(grid_aam, labelled):
    """Labelled held-out frames, starts moved by ~4 px, scaled by ~5% and rotated: the fit
    comes back to the labels."""
    fitter = Fitter(grid_aam)
    rng = np.random.default_rng(1)
    start_err, end_err, conv = [], [], []
    for frame, L in labelled:
        c = L.mean(0)
        a = rng.normal(0, 0.04)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        init = (L - c) @ R.T * (1 + rng.normal(0, 0.05)) + c + rng.normal(0, 4, 2)
        res = fitter.fit(frame, init, warm=False)
        start_err.append(iod_error(init, L))
        end_err.append(iod_error(res["landmarks"], L))
        conv.append(res["converged"])
    start_err, end_err = np.array(start_err), np.array(end_err)
    assert np.median(end_err) < 0.02 and np.mean(end_err < start_err) > 0.9, (start_err, end_err)
    assert np.mean(conv) >= 0.8


def test_fit_from_detection(grid_aam, labelled):
    frame, L = labelled[0]
    res = Fitter(grid_aam).fit(frame)  # no start: Haar cascade
    assert res["detected"] and res["converged"]
    assert iod_error(res["landmarks"], L) < 0.03


def test_tracking_follows_heldout_clips(grid_tracks, grid_corpus):
    _, held = split_clips(grid_corpus.names())
    by = {c.name: c for c in grid_corpus.clips}
    errs = []
    for name in held[:6]:
        tr = grid_tracks[name]
        assert tr["params"].shape[0] == tr["landmarks"].shape[0] == len(tr["timestamps_us"]) == 75
        assert tr["converged"].mean() > 0.9
        assert np.all(np.diff(tr["timestamps_us"]) > 0)
        for k, L in read_clip_landmarks(by[name]).items():
            errs.append(iod_error(tr["landmarks"][k], L))
    errs = np.array(errs)
    assert errs.mean() < 0.02 and errs.max() < 0.05, errs


def test_frame_with_no_face_is_flagged_and_the_track_recovers(grid_aam, heldout):
    frames, labels = next(iter(heldout.values()))
    seq = frames[:12].copy()
    # frames 5 and 6: the face painted over with the backdrop's colour
    backdrop = np.median(frames[0, :40, :40].reshape(-1, 3), axis=0).astype(np.uint8)
    seq[5:7] = backdrop
    tracker = Tracker(Fitter(grid_aam))
    tracker.reset(labels[0])
    flags = [tracker.step(f)["converged"] for f in seq]
    assert flags[5] is False and flags[6] is False
    assert all(flags[:5]) and all(flags[8:]), flags


def test_tracking_solves_appearance_in_blocks_as_frame_by_frame(grid_aam, heldout):
    """track() solves lambda for blocks of frames in one product: the same numbers (up to
    float32 rounding) as one frame at a time, the same landmarks, and a blank frame (no face
    found) keeps lambda = 0 as a single fit gives it."""
    from facegraph.nodes.aam import track
    from facegraph.nodes.aam.fit import _APP_BLOCK
    frames, labels = next(iter(heldout.values()))
    seq = np.concatenate([frames, frames[:_APP_BLOCK - 5]])   # more than one block
    seq[3:5] = 0   # 3: lost from a warm start; 4: no previous face and nothing to detect
    tr = track(grid_aam, seq, init=labels[0])
    n = grid_aam.n_shape
    one = np.stack([grid_aam.appearance_params(f, L) for f, L in zip(seq, tr["landmarks"])])
    lam = tr["params"][:, 4 + n:]
    ok = np.isfinite(tr["residual"])
    assert ok[3] and not ok[4] and np.all(lam[4] == 0) and not tr["converged"][3:5].any()
    np.testing.assert_allclose(lam[ok], one[ok], rtol=1e-4, atol=1e-3 * np.abs(one).max())
    single = Fitter(grid_aam).fit(seq[10], tr["landmarks"][9])
    np.testing.assert_allclose(single["params"][4 + n:], lam[10], rtol=1e-4,
                               atol=1e-3 * np.abs(one).max())


def test_corpus_tracks_codec(grid_tracks, tmp_path):
    two = dict(list(grid_tracks.items())[:2])
    save_tracks(two, tmp_path / "t")
    back = load_tracks(tmp_path / "t")
    assert sorted(back) == sorted(two)
    for k in two:
        for key in ("params", "landmarks", "converged", "timestamps_us"):
            assert np.array_equal(back[k][key], two[k][key])
    f = next((tmp_path / "t").glob("*.npz"))
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.raises(InputError, match="checksum"):
        load_tracks(tmp_path / "t")


# --- nodes ------------------------------------------------------------------------------------
def test_fit_and_render_nodes(grid_aam, heldout, tmp_path):
    from facegraph.nodes.aam.nodes_aam import Fit, Load, Render, Save
    frames, labels = next(iter(heldout.values()))
    t = np.arange(20, dtype=np.int64) * 40000
    chunk = Chunk(frames[:20], t, {"fps": 25.0})
    out = run_node(Fit, {}, {"frames": chunk, "model": grid_aam})
    assert out["params"].data.shape == (20, grid_aam.n_params)
    assert out["converged"].data.all()
    assert iod_error(out["landmarks"].data[15], labels[15]) < 0.03
    frames_out = run_node(Render, {"feather": 2}, {"params": out["params"], "model": grid_aam,
                                                   "background": chunk})["frames"]
    assert frames_out.data.shape == (20, 288, 360, 3)
    assert np.abs(frames_out.data.astype(float) - frames[:20]).mean() < 4
    path = run_node(Save, {"path": str(tmp_path / "m")}, {"aam": grid_aam})["path"]
    loaded = run_node(Load, {"path": path}, {})["aam"]
    assert loaded.n_params == grid_aam.n_params
    with pytest.raises(InputError, match="manifest"):
        run_node(Load, {"path": str(tmp_path)}, {})


def test_build_node_from_streams(labelled):
    from facegraph.nodes.aam.nodes_aam import Build
    frames = np.stack([f for f, _ in labelled])
    L = np.stack([x for _, x in labelled])
    t = np.arange(len(L), dtype=np.int64) * 40000
    out = run_node(Build, {"max_app": 5, "scales": [0.5, 1.0]},
                   {"landmarks": Chunk(L, t), "frames": Chunk(frames, t, {"period_us": 40000})})
    aam = out["aam"]
    assert aam.n_app <= 5 and [lv.scale for lv in aam.levels] == [0.5, 1.0]
    assert aam.manifest["n_training_frames"] == len(L)

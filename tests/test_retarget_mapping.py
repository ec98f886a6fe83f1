"""The expression-cloning mathematics (nodes/retarget/mapping.py) on stand-in bases.

The stand-in models carry the attribute names of ``facegraph.nodes.aam.AAM`` (docs/CONTRACTS.md)
around a real GRID s1 mean shape (a labelled frame), with random orthonormal bases: enough for
the linear algebra, which does not care where the bases came from. Real models: test_retarget_real.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.spatial import Delaunay

from facegraph.nodes.io.pts import read_pts
from facegraph.nodes.geometry import reference_warp_matrix, umeyama
from facegraph.nodes.retarget.mapping import Retargeting, shape_params_from_landmarks
from facegraph.runtime import InputError
from facegraph.runtime.models import write_model


def _orthonormal(rng, k, d):
    q, _ = np.linalg.qr(rng.standard_normal((d, k)))
    return q.T.copy()


def stand_in(points, n_shape=6, n_app=5, seed=0, shape_modes=None, app_modes=None, name="m"):
    """An AAM-like object over ``points`` (the mean shape, reference-frame pixels)."""
    rng = np.random.default_rng(seed)
    s0 = np.asarray(points, float)
    s0 = s0 - s0.min(0) + 3.0
    h, w = int(np.ceil(s0[:, 1].max())) + 4, int(np.ceil(s0[:, 0].max())) + 4
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(s0).astype(np.int32)), 1)
    pix = np.argwhere(mask > 0)
    if shape_modes is None:  # random modes orthogonal to the mean's similarity directions
        c = s0 - s0.mean(0)
        sim = np.column_stack([c.ravel(), (c[:, ::-1] * [-1, 1]).ravel(),
                               np.tile([1.0, 0], len(s0)), np.tile([0, 1.0], len(s0))])
        q, _ = np.linalg.qr(np.hstack([sim, rng.standard_normal((s0.size, n_shape))]))
        shape_modes = q[:, 4:].T.copy()
    S = shape_modes
    A = _orthonormal(rng, n_app, 3 * len(pix)) if app_modes is None else app_modes
    m = SimpleNamespace(
        name=name, shape_mean=s0, shape_modes=S, shape_sd=np.linspace(8, 2, len(S)),
        app_mean=rng.uniform(60, 200, (len(pix), 3)).astype(np.float32), app_modes=A,
        app_sd=np.linspace(900, 100, len(A)), ref_size=(h, w), ref_mask=mask > 0,
        ref_pixels=pix, triangles=Delaunay(s0).simplices, frame_size=(288, 360),
        default_similarity=np.array([0.1, 0.0, 150.0, 120.0]))
    m.n_points, m.n_shape, m.n_app = len(s0), len(S), len(A)
    m.shape_instance = lambda p: s0 + (np.asarray(p) @ S).reshape(*np.shape(p)[:-1], -1, 2)
    return m


@pytest.fixture(scope="module")
def mean_shape(grid_s1):
    return read_pts(grid_s1 / "landmarks" / "bbaf2n" / "0000.pts")


def test_identical_models_give_the_identity(mean_shape):
    m = stand_in(mean_shape)
    r = Retargeting().fit(m, m)
    np.testing.assert_allclose(r.shape_inner_, np.eye(m.n_shape), atol=1e-9)
    np.testing.assert_allclose(r.app_inner_, np.eye(m.n_app), atol=1e-6)
    np.testing.assert_allclose(r.shape_matrix_, np.eye(m.n_shape), atol=1e-9)
    rng = np.random.default_rng(1)
    params = np.hstack([np.tile(m.default_similarity, (10, 1)),
                        rng.standard_normal((10, m.n_shape)) * m.shape_sd,
                        rng.standard_normal((10, m.n_app)) * m.app_sd])
    np.testing.assert_allclose(r.transform(params), params, atol=1e-5)
    assert r.report_["shape_captured_variance"] == pytest.approx(1.0)
    assert not r.report_["target_fewer_modes"]


def test_sign_flipped_basis_flips_r_and_reproduces_the_shape(mean_shape):
    src = stand_in(mean_shape, seed=2)
    flip = np.array([1, -1, 1, -1, -1, 1.0])
    # The target is the same face placed elsewhere: scaled, rotated and shifted mean, its modes
    # rotated with it and some of them pointing the other way.
    ang = np.radians(12)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    s0_t = 1.3 * src.shape_mean @ rot.T + 20
    modes_t = (src.shape_modes.reshape(6, -1, 2) @ rot.T).reshape(6, -1) * flip[:, None]
    tgt = stand_in(s0_t, shape_modes=modes_t, seed=3)
    tgt.shape_sd = 1.3 * src.shape_sd
    r = Retargeting(scaling="geometric", appearance=False).fit(src, tgt)
    np.testing.assert_allclose(r.shape_inner_, np.diag(flip), atol=1e-9)
    p_s = np.array([5.0, -3.0, 2.0, 1.0, -4.0, 0.5])
    full = np.concatenate([src.default_similarity, p_s, np.zeros(src.n_app)])
    p_t = r.transform(full)[4:4 + tgt.n_shape]
    assert np.all(np.sign(p_t) == np.sign(p_s * flip))
    # The target's deformation is the source's, moved by the same similarity.
    np.testing.assert_allclose(tgt.shape_instance(p_t) - tgt.shape_mean,
                               1.3 * (src.shape_instance(p_s) - src.shape_mean) @ rot.T,
                               atol=1e-8)
    # "sd" scaling keeps the signs too and, for the same person, the same numbers.
    r_sd = Retargeting(appearance=False).fit(src, tgt)
    np.testing.assert_allclose(r_sd.transform(full), r.transform(full), atol=1e-8)


def test_clamp_holds_at_three_sigma(mean_shape):
    src, tgt = stand_in(mean_shape, seed=4), stand_in(mean_shape, seed=5)
    r = Retargeting(gain=1.0).fit(src, tgt)
    rng = np.random.default_rng(0)
    params = np.hstack([np.zeros((200, 4)), rng.standard_normal((200, src.n_shape)) * 50,
                        rng.standard_normal((200, src.n_app)) * 1e5])
    out = r.transform(params)
    shape, app = out[:, 4:4 + tgt.n_shape], out[:, 4 + tgt.n_shape:]
    assert np.all(np.abs(shape) <= 3 * tgt.shape_sd + 1e-9)
    assert np.all(np.abs(app) <= 3 * tgt.app_sd + 1e-9)
    assert np.isclose(np.abs(shape).max(0), 3 * tgt.shape_sd).any()  # the clamp was reached
    loose = Retargeting(clamp=5).fit(src, tgt).transform(params)
    assert np.abs(loose[:, 4:4 + tgt.n_shape]).max() > 3 * tgt.shape_sd.max()
    assert np.all(np.abs(loose[:, 4:4 + tgt.n_shape]) <= 5 * tgt.shape_sd + 1e-9)


def test_gain_scales_the_deviation(mean_shape):
    src, tgt = stand_in(mean_shape, seed=6), stand_in(mean_shape, seed=7)
    p = np.concatenate([np.zeros(4), 0.3 * src.shape_sd, np.zeros(src.n_app)])
    one = Retargeting(clamp=None).fit(src, tgt).transform(p)
    two = Retargeting(clamp=None, gain=2.0).fit(src, tgt).transform(p)
    np.testing.assert_allclose(two[4:], 2 * one[4:], atol=1e-9)


def test_neutral_alignment_maps_deviations_from_neutral(mean_shape):
    src = stand_in(mean_shape, seed=8)
    tgt = stand_in(mean_shape, seed=8, name="t")
    p_neutral = np.array([3.0, -2, 1, 0, 0, 1])
    neutral_lm = src.shape_instance(p_neutral) * 1.7 + 40   # a .pts in some frame
    t_neutral = np.array([-1.0, 1, 0, 2, 0, 0])
    r = Retargeting(clamp=None, source_neutral=neutral_lm, target_neutral=t_neutral).fit(src, tgt)
    np.testing.assert_allclose(shape_params_from_landmarks(src, neutral_lm), p_neutral, atol=1e-8)
    full = np.concatenate([np.zeros(4), p_neutral, np.zeros(src.n_app)])
    np.testing.assert_allclose(r.transform(full)[4:10], t_neutral, atol=1e-8)
    full[4] += 2.0
    np.testing.assert_allclose(r.transform(full)[4:10], t_neutral + [2, 0, 0, 0, 0, 0], atol=1e-8)


def test_fewer_target_modes_and_appended_directions(mean_shape):
    src = stand_in(mean_shape, seed=9)
    tgt = stand_in(mean_shape, seed=9, shape_modes=None)
    tgt.shape_modes, tgt.shape_sd = src.shape_modes[:4].copy(), src.shape_sd[:4].copy()
    tgt.app_modes, tgt.app_sd = src.app_modes[:3].copy(), src.app_sd[:3].copy()
    tgt.app_mean = src.app_mean
    plain = Retargeting(scaling="geometric").fit(src, tgt)
    assert plain.report_["target_fewer_modes"]
    np.testing.assert_allclose(plain.report_["shape_captured"], [1, 1, 1, 1, 0, 0], atol=1e-9)
    assert plain.transform(np.zeros(4 + 6 + 5)).shape == (4 + 4 + 3,)
    full = Retargeting(scaling="geometric", append_missing=True, clamp=None).fit(src, tgt)
    assert full.report_["n_shape"]["extra"] == 2 and full.report_["n_app"]["extra"] == 2
    aug = full.augment_target(tgt)
    assert aug.shape_modes.shape == (6, src.shape_modes.shape[1])
    np.testing.assert_allclose(aug.shape_modes @ aug.shape_modes.T, np.eye(6), atol=1e-9)
    p = np.concatenate([np.zeros(4), [1, 2, 3, 4, 5, 6.0], np.zeros(5)])
    q = full.transform(p)[4:10]
    np.testing.assert_allclose(q @ aug.shape_modes, p[4:10] @ src.shape_modes, atol=1e-9)


def test_bad_input_is_named(mean_shape):
    src = stand_in(mean_shape, name="grid_s1")
    other = stand_in(mean_shape[:60], name="fgnet")
    with pytest.raises(InputError, match="grid_s1.*68.*fgnet.*60"):
        Retargeting().fit(src, other)
    mirrored = stand_in(mean_shape * [-1, 1], name="mirror")
    with pytest.raises(InputError, match="no common triangulation"):
        Retargeting().fit(src, mirrored)
    with pytest.raises(InputError, match="clamp"):
        Retargeting(clamp=-1).fit(src, src)
    r = Retargeting().fit(src, src)
    with pytest.raises(InputError, match="expected parameters of length 15"):
        r.transform(np.zeros(7))
    with pytest.raises(InputError, match="not fitted"):
        Retargeting().transform(np.zeros(15))


def test_save_and_load_round_trip(tmp_path, mean_shape):
    src, tgt = stand_in(mean_shape, seed=10), stand_in(mean_shape, seed=11)
    r = Retargeting(gain=1.5, append_missing=True).fit(src, tgt)
    r.save(tmp_path / "r")
    r.save(tmp_path / "r")  # overwriting is atomic too
    back = Retargeting.load(tmp_path / "r")
    x = np.random.default_rng(0).standard_normal((5, 15)) * 3
    np.testing.assert_array_equal(back.transform(x), r.transform(x))
    assert back.report_ == r.report_ and back.gain == 1.5
    (tmp_path / "bad").mkdir()
    with pytest.raises(InputError, match=r"bad.manifest\.json: missing \(not a model folder\)"):
        Retargeting.load(tmp_path / "bad")
    write_model(tmp_path / "aam", "aam", 2)  # another kind of model folder
    with pytest.raises(InputError, match="field 'kind' is 'aam', expected a 'retargeting'"):
        Retargeting.load(tmp_path / "aam")


def test_reference_warp_moves_an_image_between_frames(mean_shape):
    """A linear ramp image warped between two similar-shaped frames stays the same function of
    the landmarks (piecewise-affine warps reproduce affine functions exactly)."""
    src = stand_in(mean_shape)
    tgt = stand_in(1.4 * mean_shape + 5)
    w = reference_warp_matrix(src.shape_mean, src.ref_pixels, src.ref_size, tgt.shape_mean,
                              tgt.ref_pixels, tgt.triangles)
    np.testing.assert_allclose(np.asarray(w.sum(1)).ravel(), 1.0)
    ramp = src.ref_pixels[:, 1] * 0.5 + src.ref_pixels[:, 0] * 0.25       # 0.5 x + 0.25 y
    out = w @ ramp
    a, rot, t = umeyama(tgt.shape_mean, src.shape_mean)
    back = a * tgt.ref_pixels[:, ::-1] @ rot.T + t                        # target px in src
    expect = back[:, 0] * 0.5 + back[:, 1] * 0.25
    inside = cv2.erode(tgt.ref_mask.astype(np.uint8), np.ones((5, 5)))[tuple(tgt.ref_pixels.T)] > 0
    np.testing.assert_allclose(out[inside], expect[inside], atol=1e-6)


def test_follow_pose_copies_head_motion(mean_shape):
    src = stand_in(mean_shape, seed=12)
    tgt = stand_in(mean_shape, seed=12)
    tgt.default_similarity = np.array([1.2, 0.05, 100.0, 80.0])
    src.default_similarity = np.array([1.0, 0.0, 150.0, 120.0])
    r = Retargeting(pose="follow", appearance=False).fit(src, tgt)
    neutral = np.concatenate([src.default_similarity, np.zeros(src.n_shape + src.n_app)])
    np.testing.assert_allclose(r.transform(neutral)[:4], tgt.default_similarity, atol=1e-9)
    moved = neutral.copy()
    moved[2] += 10.0                                   # the source moves 10 px to the right
    out = r.transform(moved)[:4]
    # The target moves too, by 10 px times the ratio of the two faces' scales.
    np.testing.assert_allclose(out[:2], tgt.default_similarity[:2], atol=1e-9)
    shift = out[2:] - tgt.default_similarity[2:]
    np.testing.assert_allclose(np.linalg.norm(shift), 10.0 * np.hypot(1.2, 0.05), rtol=1e-9)
    fixed = Retargeting(appearance=False).fit(src, tgt).transform(moved)[:4]
    np.testing.assert_allclose(fixed, tgt.default_similarity)

"""NRSfM on synthetic ground truth (the generic face's landmarks deformed by known modes, seen
under known rotations, orthographic, noisy), its fallbacks, and on real GRID s1 labels."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from facegraph.nodes.geometry import procrustes_error
from facegraph.nodes.aam.nrsfm import NRSfM, NRSfMWarning, make_synthetic, nrsfm_error
from facegraph.runtime import InputError


def _fit(truth, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error", NRSfMWarning)  # these fits must not fall back
        return NRSfM(**kw).fit(truth["x2d"])


def test_rigid_shape_recovered_exactly_without_noise():
    g = make_synthetic(60, 0, noise=0.0, seed=3)
    m = _fit(g, n_modes=0)
    assert nrsfm_error(m, g) < 1e-4  # (a tiny ridge term keeps it from 0)
    assert m.rms_px_ < 1e-3
    # the recovered rotations are the true ones (up to the one global rotation fixed by the
    # world frame): relative rotations between frames agree
    rel_est = np.einsum("ij,kj->ik", m.rotations_[0], m.rotations_[1])
    rel_true = np.einsum("ij,kj->ik", g["rotations"][0], g["rotations"][1])
    assert np.allclose(np.linalg.eigvals(rel_est).real.sum(),
                       np.linalg.eigvals(rel_true).real.sum(), atol=1e-4)


def test_nonrigid_recovery_with_noise_beats_the_rigid_mean():
    g = make_synthetic(120, 3, noise=0.02, seed=1)
    m = _fit(g, n_modes=3)
    err = nrsfm_error(m, g)
    rigid = procrustes_error(np.repeat(g["mean"][None], len(g["shapes"]), 0), g["shapes"])
    assert err < 0.05, err
    assert err < 0.5 * rigid, (err, rigid)
    assert m.modes_.shape == (3, 68, 3) and m.coefs_.shape == (120, 3)
    # orthonormal modes, zero-mean coefficients (the gauge is fixed)
    M = m.modes_.reshape(3, -1)
    assert np.allclose(M @ M.T, np.eye(3), atol=1e-8)
    assert np.abs(m.coefs_.mean(0)).max() < 1e-6 * np.abs(m.coefs_).max()
    # the model explains the images to the noise level (2% of a 100 px radius = 2 px)
    assert m.rms_px_ < 2.2


def test_error_grows_with_noise():
    errs = [nrsfm_error(_fit(g, n_modes=2), g)
            for g in (make_synthetic(100, 2, noise=n, seed=5) for n in (0.0, 0.02, 0.05))]
    assert errs[0] < 0.01
    assert errs[0] < errs[1] < errs[2]


def test_too_few_frames_falls_back_with_a_warning():
    g = make_synthetic(8, 2, noise=0.01, seed=2)
    with pytest.warns(NRSfMWarning, match="too few frames"):
        m = NRSfM(n_modes=2).fit(g["x2d"])
    assert m.fallback_.startswith("too few frames")
    assert m.mean_.shape == (68, 3) and np.ptp(m.mean_[:, 2]) > 0  # depth from the generic face


def test_frontal_video_falls_back_or_uses_the_prior():
    g = make_synthetic(80, 2, noise=0.01, max_rotation_deg=1.0, seed=4)
    with pytest.warns(NRSfMWarning, match="too little head rotation"):
        m = NRSfM(n_modes=2).fit(g["x2d"])
    assert "rotation" in m.fallback_
    # the rigid prior reproduces the in-plane shapes
    assert m.rms_px_ < 3.0
    # regularise: no fallback, the generic face initialises the poses
    with warnings.catch_warnings():
        warnings.simplefilter("error", NRSfMWarning)
        r = NRSfM(n_modes=2, prior="regularise").fit(g["x2d"])
    assert r.fallback_ is None and r.info_["init"].startswith("generic face")
    assert nrsfm_error(r, g) < 0.08


def test_regularise_helps_with_little_rotation():
    g = make_synthetic(100, 3, noise=0.02, max_rotation_deg=10.0, seed=2)
    free = nrsfm_error(NRSfM(n_modes=3, min_rotation_deg=0).fit(g["x2d"]), g)
    reg = nrsfm_error(NRSfM(n_modes=3, prior="regularise").fit(g["x2d"]), g)
    assert reg < 0.06 and reg < free


def test_round_trip_dict():
    g = make_synthetic(40, 1, noise=0.01, seed=0)
    m = NRSfM(n_modes=1).fit(g["x2d"])
    d = m.to_dict()
    assert all(isinstance(v, (np.ndarray, str)) for v in d.values())
    m2 = NRSfM.from_dict(d)
    assert np.allclose(m2.shapes_, m.shapes_) and np.allclose(m2.reproject(), m.reproject())
    assert m2.info_ == m.info_


@pytest.mark.parametrize("bad, match", [
    (np.zeros((20, 68, 3)), "expected 2D shapes"),
    (np.full((20, 68, 2), np.nan), "NaN"),
])
def test_bad_shapes(bad, match):
    with pytest.raises(InputError, match=match):
        NRSfM(n_modes=1).fit(bad)


def test_bad_options():
    X = make_synthetic(20, 0, seed=0)["x2d"]
    with pytest.raises(InputError, match="prior must be one of"):
        NRSfM(prior="strong").fit(X)
    with pytest.raises(InputError, match="prior_shape"):
        NRSfM(prior_shape=np.zeros((10, 3))).fit(X)
    with pytest.raises(InputError, match="mesh map has 68 entries but the shapes have 49"):
        NRSfM().fit(X[:, :49])


def test_real_grid_labels():
    """GRID s1 is nearly frontal: prior-free NRSfM falls back; the regularised fit explains the
    sparse labels to below a pixel and has depth of the face's proportions."""
    from test_3d_support import small_basis, train_shapes

    X = train_shapes()[:200]
    with pytest.warns(NRSfMWarning, match="rotation"):
        NRSfM(n_modes=3).fit(X)
    b = small_basis()
    assert b.fallback_ is None and b.rms_px_ < 1.0
    w, h, d = np.ptp(b.mean_, axis=0)
    assert 0.3 < d / w < 1.2, (w, h, d)
    nose, ear = b.mean_[30, 2], b.mean_[0, 2]  # nose tip in front of the jaw's end
    assert nose > ear


def test_dai_rotations_where_the_rigid_start_fails():
    """Large deformations make the rigid metric upgrade degenerate (the rigid start falls back);
    Dai, Li & He's rotations from the rank-3K factorisation recover the shapes."""
    g = make_synthetic(120, 3, noise=0.02, deformation=0.3, seed=1)
    with pytest.warns(NRSfMWarning, match="rigid metric upgrade is degenerate"):
        NRSfM(n_modes=3).fit(g["x2d"])
    m = _fit(g, n_modes=3, init="dai")
    assert m.info_["init"] == "Dai, Li & He rotations"
    assert nrsfm_error(m, g) < 0.05
    with pytest.raises(InputError, match="init must be one of"):
        NRSfM(init="xiao").fit(g["x2d"])

"""The one geometry module (facegraph.nodes.geometry): both similarity forms agree, Procrustes
and the piecewise-affine warps, on the real GRID s1 landmarks."""

from __future__ import annotations

import numpy as np
import pytest

from facegraph.nodes import geometry as g
from facegraph.runtime import InputError


def test_umeyama_recovers_a_transform_in_2d_and_3d():
    rng = np.random.default_rng(1)
    for d in (2, 3):
        X = rng.normal(size=(30, d))
        q, _ = np.linalg.qr(rng.normal(size=(d, d)))
        R = q.copy()
        R[:, 0] *= np.sign(np.linalg.det(q))  # a proper rotation
        shift = rng.normal(size=d)
        sim = g.umeyama(X, 2.5 * X @ R.T + shift)
        assert np.isclose(sim.scale, 2.5) and np.allclose(sim.rotation, R)
        assert np.allclose(sim.shift, shift)
        assert np.allclose(g.apply_similarity(sim, X), 2.5 * X @ R.T + shift)
    with pytest.raises(InputError, match="coincide"):
        g.umeyama(np.ones((5, 2)), rng.normal(size=(5, 2)))


def test_the_two_similarity_forms_agree_on_real_landmarks(grid_aam):
    """In 2-D the Umeyama fit and the 4-vector least-squares fit are the same similarity, and
    apply_similarity maps points identically in both forms."""
    rng = np.random.default_rng(2)
    s0 = grid_aam.shape_mean
    target = grid_aam.landmarks(np.concatenate([[1.3, 0.2, 40.0, 25.0], rng.normal(
        size=grid_aam.n_params - 4) * 0.5])[None])[0]
    vec = g.fit_similarity(s0, target)
    sim = g.umeyama(s0, target)
    np.testing.assert_allclose(sim.as_vector(), vec, atol=1e-9)
    np.testing.assert_allclose(g.apply_similarity(sim, s0), g.apply_similarity(vec, s0),
                               atol=1e-9)
    np.testing.assert_allclose(g.similarity_matrix(vec)[:2] @ np.r_[s0[3], 1.0],
                               g.apply_similarity(vec, s0[3:4])[0], atol=1e-9)
    back = g.apply_similarity(g.invert_similarity(vec), g.apply_similarity(vec, s0))
    np.testing.assert_allclose(back, s0, atol=1e-9)
    assert g.procrustes_error(g.apply_similarity(vec, s0), s0) < 1e-9
    assert g.procrustes_error(target, s0) > 1e-3  # the shape modes moved the points


def test_reference_warp_matrix_built_with_or_without_the_model_frame(grid_aam):
    """The reference-to-reference warp is the same matrix whether the destination's
    ReferenceFrame is passed in (an AAM's) or built from its shape."""
    src_shape = 0.8 * grid_aam.shape_mean + 3
    src = g.ReferenceFrame(src_shape, grid_aam.triangles,
                           (int(src_shape[:, 1].max()) + 6, int(src_shape[:, 0].max()) + 6))
    args = (src_shape, src.pixels, src.size, grid_aam.shape_mean, grid_aam.ref_pixels,
            grid_aam.triangles)
    with_frame = g.reference_warp_matrix(*args, grid_aam.reference)
    built = g.reference_warp_matrix(*args)
    assert with_frame.shape == (len(grid_aam.ref_pixels), len(src.pixels))
    np.testing.assert_allclose(np.asarray(built.sum(1)).ravel(), 1.0)
    assert abs(with_frame - built).max() < 1e-5


def test_delaunay_triangles_are_counter_clockwise(grid_aam):
    tri = g.delaunay(grid_aam.shape_mean)
    assert len(tri) > 60 and (g.signed_areas(grid_aam.shape_mean, tri) > 0).all()

"""The generic mesh, Gaussian RBF fitting, and the dense 2D+3D model of a real GRID s1 AAM."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facegraph.nodes.aam.dense import (DenseAAM, FaceMesh, RBFMeshFitter, check_landmark_map,
                                       load_face_mesh, read_obj)
from facegraph.nodes.geometry import Similarity, apply_similarity
from facegraph.runtime import InputError


@pytest.fixture(scope="module")
def mesh():
    return load_face_mesh()


def test_generic_mesh(mesh):
    assert mesh.vertices.shape == (468, 3) and mesh.triangles.shape == (898, 3)
    assert mesh.uv.shape == (468, 2) and (mesh.uv >= 0).all() and (mesh.uv <= 1).all()
    assert len(set(mesh.landmark_index.tolist())) == 68
    L = mesh.landmarks
    # image-like axes: the chin (landmark 8) is below (larger y than) the brows (19, 24); the
    # nose tip (30) is the point closest to the camera among the landmarks
    assert L[8, 1] > L[19, 1] and L[8, 1] > L[24, 1]
    assert np.argmax(L[:, 2]) in (30, 31, 32, 33, 34, 35, 29)


def test_rbf_passes_through_the_constraints(mesh):
    f = RBFMeshFitter(reg=0.0, depth_reg=0.0).fit(mesh)
    rng = np.random.default_rng(0)
    base2 = mesh.landmarks[:, :2] * 12 + [180, 140]
    for target in (base2 + rng.normal(0, 2.0, base2.shape),                 # 2D, pixels
                   mesh.landmarks * 0.8 + rng.normal(0, 0.3, (68, 3))):      # 3D
        dense = f.transform(target)
        d = target.shape[1]
        err = np.abs(dense[mesh.landmark_index, :d] - target).max()
        assert err < 1e-6 * np.ptp(target), err
    # with the default regularisation it stays within a few hundredths of a pixel
    g = RBFMeshFitter().fit(mesh)
    t = base2 + rng.normal(0, 2.0, base2.shape)
    assert np.abs(g.transform(t)[mesh.landmark_index, :2] - t).max() < 0.05


def test_similar_shapes_move_the_whole_mesh_rigidly(mesh):
    """A similarity-transformed generic face is fitted by the similarity alone: every vertex
    (not only the constrained ones) lands on the transformed mesh."""
    f = RBFMeshFitter().fit(mesh)
    a = np.radians(20)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = apply_similarity(Similarity(1.7, R, np.array([5.0, -3.0, 2.0])), mesh.vertices)
    dense = f.transform(moved[mesh.landmark_index])
    assert np.abs(dense - moved).max() < 1e-6


def test_rbf_is_smooth_between_the_constraints(mesh):
    """Constraints displaced by a smooth field: the free vertices follow the same field (an
    interpolant of a smooth function, not wild oscillation), far better than no displacement."""
    f = RBFMeshFitter().fit(mesh)
    V = mesh.vertices
    size = f.size_

    def field(x):
        return 0.08 * size * np.stack([np.sin(x[:, 1] / size), np.cos(x[:, 0] / size),
                                       np.sin((x[:, 0] + x[:, 1]) / size)], axis=1)

    target = V[mesh.landmark_index] + field(V[mesh.landmark_index])
    dense = f.transform(target)
    free = np.setdiff1d(np.arange(len(V)), mesh.landmark_index)
    # compare on the vertices inside the landmarks' extent (outside is extrapolation)
    lo, hi = V[mesh.landmark_index].min(0), V[mesh.landmark_index].max(0)
    inside = free[((V[free, :2] >= lo[:2]) & (V[free, :2] <= hi[:2])).all(1)]
    want = V[inside] + field(V[inside])
    err = np.linalg.norm(dense[inside] - want, axis=1)
    base = np.linalg.norm(V[inside] - want, axis=1)
    assert np.median(err) < 0.25 * np.median(base), (np.median(err), np.median(base))
    # no vertex moves more than the largest constraint displacement (plus the alignment)
    disp = np.linalg.norm(dense - V, axis=1)
    assert disp.max() < 1.5 * np.linalg.norm(field(V[mesh.landmark_index]), axis=1).max()


def test_regularisation_keeps_close_constraints_stable(mesh):
    """Two landmarks on one vertex make the kernel matrix singular; the regularised solve
    stays finite and well conditioned."""
    idx = mesh.landmark_index.copy()
    idx[1] = idx[0]
    m2 = FaceMesh(mesh.vertices, mesh.uv, mesh.triangles, idx)
    f = RBFMeshFitter(reg=1e-3).fit(m2)
    assert f.condition_ < 1e8
    t = mesh.landmarks[:, :2] * 10
    t[1] += 0.5  # conflicting targets for the shared vertex
    out = f.transform(t)
    assert np.isfinite(out).all()
    assert np.abs(out[idx[2:], :2] - t[2:]).max() < 0.05 * np.ptp(t)


def test_mesh_map_must_match_the_landmark_count(mesh):
    with pytest.raises(InputError, match="mesh map has 68 entries but the shapes have 49"):
        check_landmark_map(mesh, 49)
    with pytest.raises(InputError, match=r"expected a \(68, 2\|3\) shape"):
        RBFMeshFitter().fit(mesh).transform(np.zeros((49, 2)))
    with pytest.raises(InputError, match="width must be > 0"):
        RBFMeshFitter(width=0).fit(mesh)


def test_bad_obj(tmp_path):
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nf 1 2 x\n")
    with pytest.raises(InputError, match="bad.obj:3"):
        read_obj(p)
    with pytest.raises(InputError, match="cannot read mesh"):
        read_obj(tmp_path / "missing.obj")


# --- the dense 2D+3D model of a real AAM --------------------------------------------------

@pytest.fixture(scope="module")
def grid(grid_aam):
    from test_3d_support import dense_for
    return grid_aam, dense_for(grid_aam)


def test_dense_model_follows_the_sparse_aam(grid, mesh):
    aam, dense = grid
    assert dense.n_vertices == 468 and dense.n_shape == aam.n_shape
    assert dense.modes3d.shape == (3, 468, 3)
    rng = np.random.default_rng(2)
    p = rng.normal(size=(5, aam.n_shape)) * aam.shape_sd
    sparse = aam.shape_instance(p)
    d2 = dense.vertices2d(p)
    # the dense mesh passes through the sparse shape (pixels of the reference frame)
    assert np.abs(d2[:, mesh.landmark_index] - sparse).max() < 0.05
    # and matches the (untangled) RBF fit of each shape to a fraction of a pixel (the linear
    # shortcut holds the alignment at the mean shape's; the full fit re-aligns per shape)
    f = RBFMeshFitter().fit(mesh)
    f.untangle(np.asarray(aam.shape_mean, float).reshape(-1, 2))
    direct = f.transform(dense.mean2d[mesh.landmark_index] + (sparse[0] - aam.shape_instance(
        np.zeros(aam.n_shape))))[:, :2]
    assert np.abs(direct - d2[0]).max() < 0.25
    # texture coordinates inside the atlas (the frame padded by uv_pad), none on its edge;
    # every vertex at its own reference pixel, the forehead's above the frame (not clamped)
    assert (dense.uv > 0).all() and (dense.uv < 1).all()
    h, w = aam.ref_size
    top, bottom, left, right = dense.uv_pad
    col = dense.uv[:, 0] * (w + left + right - 1) - left
    row = (1 - dense.uv[:, 1]) * (h + top + bottom - 1) - top
    assert np.abs(np.column_stack([col, row]) - dense.mean2d).max() < 1e-6
    s0 = np.asarray(aam.shape_mean).reshape(-1, 2)
    assert np.abs(np.column_stack([col, row])[mesh.landmark_index] - s0).max() < 0.05
    assert row.min() < -5 and top >= -row.min()     # the forehead reaches past the frame


def test_dense_3d_shapes_project_onto_the_2d_ones(grid, mesh):
    """The 3D shape for p (through the p -> c map) seen from the front is close to the 2D
    shape for p: the two halves of the 2D+3D model agree."""
    aam, dense = grid
    rng = np.random.default_rng(3)
    p = rng.normal(size=(20, aam.n_shape)) * aam.shape_sd
    xy3 = dense.vertices3d(p)[:, mesh.landmark_index, :2]
    xy2 = dense.vertices2d(p)[:, mesh.landmark_index]
    err = np.linalg.norm((xy3 - xy3.mean(1, keepdims=True)) - (xy2 - xy2.mean(1, keepdims=True)),
                         axis=2).mean()
    size = np.ptp(xy2[0], axis=0).max()
    assert err < 0.05 * size, (err, size)
    depth = np.ptp(dense.mean3d[:, 2])
    assert 0.3 * size < depth < 1.2 * size


def test_save_load_round_trip(grid, tmp_path):
    _, dense = grid
    folder = dense.save(tmp_path / "dense")
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["kind"] == "dense_aam" and manifest["fields"]["n_vertices"] == 468
    with np.load(folder / "arrays.npz", allow_pickle=False) as z:
        assert not any(z[k].dtype.hasobject for k in z.files)
    back = DenseAAM.load(folder)
    for k in DenseAAM.ARRAYS:
        assert np.array_equal(getattr(back, k), getattr(dense, k))
    assert back.ref_size == dense.ref_size and back.info == dense.info
    # saving over an existing folder replaces it; no temp folders left behind
    dense.save(folder)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["dense"]
    # the dict form (graph values) round-trips too
    again = DenseAAM.from_dict(dense.to_dict())
    assert np.array_equal(again.modes3d, dense.modes3d)
    # a corrupted array file is refused
    (folder / "arrays.npz").write_bytes(b"junk")
    with pytest.raises(InputError, match="checksum"):
        DenseAAM.load(folder)
    with pytest.raises(InputError, match="nothing: no model folder"):
        DenseAAM.load(tmp_path / "nothing")


def test_nodes_build_a_dense_model(grid, tmp_path):
    """aam.nrsfm (Landmarks stream) -> aam.dense_model (with a model folder) -> aam.load_dense."""
    from facegraph.nodes.aam.nodes_3d import DenseModel, LoadDense, NRSfMNode
    from facegraph.runtime import Chunk, run_node
    from test_3d_support import train_shapes

    aam, _ = grid
    X = train_shapes()[:120]
    out = run_node(NRSfMNode, {"n_modes": 2, "prior": "regularise"},
                   {"landmarks": Chunk(X, np.arange(len(X)) * 40000)})
    basis = out["basis"]
    assert basis["mean"].shape == (68, 3) and basis["modes"].shape == (2, 68, 3)
    assert json.loads(basis["info"])["fallback"] is None
    folder = tmp_path / "m"
    dense = run_node(DenseModel, {"path": str(folder)}, {"model": aam, "basis": basis})["dense"]
    assert dense["modes3d"].shape == (2, 468, 3)
    assert json.loads(dense["info"])["p_to_c"].startswith("least squares over 120")
    loaded = run_node(LoadDense, {"path": str(folder)}, {})["dense"]
    assert np.array_equal(loaded["mean3d"], dense["mean3d"])
    with pytest.raises(InputError, match="connect tracks, corpus or landmarks"):
        run_node(NRSfMNode, {}, {})


def test_nrsfm_node_from_corpus_and_tracks():
    """aam.nrsfm reads a Corpus's sparse labels (training split) or CorpusTracks' converged
    frames; a track without converged frames is a clear error."""
    from facegraph.nodes.aam.nodes_3d import NRSfMNode, shapes_from_tracks
    from facegraph.runtime import run_node
    from test_3d_support import grid_corpus

    out = run_node(NRSfMNode, {"n_modes": 1, "prior": "regularise", "max_frames": 60},
                          {"corpus": grid_corpus()})
    assert out["basis"]["x2d"].shape == (60, 68, 2)
    L = np.random.default_rng(0).normal(100, 5, (75, 68, 2))
    conv = np.zeros(75, bool)
    conv[::3] = True
    tracks = {f"c{i:02d}": {"landmarks": L, "converged": conv} for i in range(12)}
    X = shapes_from_tracks(tracks, "train")          # 11 training clips of 12, 25 frames each
    assert X.shape == (11 * 25, 68, 2)
    with pytest.raises(InputError, match="no converged frames"):
        shapes_from_tracks({"a": {"landmarks": L, "converged": np.zeros(75, bool)}}, "all")
    with pytest.raises(InputError, match="no clips named"):
        shapes_from_tracks(tracks, ["zz"])


def test_untangle_removes_the_folds_at_the_mouth_corners(grid, mesh):
    """On GRID s1's mean shape the RBF folds triangles over in the cheek between the nose wing
    and the mouth corner (their texture showed mirrored: a crease); untangling the operator
    and relaxing what is left leaves none, keeps the landmarks exact, and the dense model records
    both counts."""
    from facegraph.nodes.aam.dense import _signed_area
    aam, dense = grid
    assert dense.info["folds_untangled"][1] == 0
    for V in (dense.mean2d, dense.mean3d):     # the texture's frame and the 3D face alike
        a = _signed_area(V, dense.triangles)
        ref = _signed_area(load_face_mesh().vertices, dense.triangles)
        assert not np.any((np.abs(ref) > 0.1 * np.median(np.abs(ref))) & (np.sign(a) != np.sign(ref)))
    s0 = np.asarray(aam.shape_mean, float).reshape(-1, 2)
    f = RBFMeshFitter().fit(mesh)
    a0 = _signed_area(mesh.vertices, mesh.triangles)
    reliable = np.abs(a0) > 0.1 * np.median(np.abs(a0))

    def folds(fitter):
        V = fitter.transform(s0)
        return int((reliable & (np.sign(_signed_area(V, mesh.triangles)) != np.sign(a0))).sum())

    n0 = folds(f)
    before, after = f.untangle(s0)
    assert before == n0 >= 5 and after == folds(f) == 0
    np.testing.assert_allclose(f.transform(s0)[mesh.landmark_index, :2], s0, atol=0.05)
    assert f.untangle(s0)[0] == after          # idempotent on what is left


@pytest.mark.parametrize("name", ["grid_s1", "fgnet", "woman", "man"])
def test_no_folded_triangle_on_any_face_we_have(name, mesh):
    """The dense mesh of every face we ship (GRID s1's sample model, FGNET's face built from
    his recording, the GRID woman brbk7n and man swiz3n) has no triangle the wrong way round
    for its mean shape: the harmonic rows leave some (the nose wing beside iBUG 34/35, the
    woman's lower lip) and relaxing their free vertices removes them, by a few pixels at most,
    without moving a landmark or changing the modes' displacements."""
    from facegraph.nodes.aam.dense import _signed_area
    from facegraph.nodes.face import resolve_face
    s0 = np.asarray(resolve_face(name).aam.shape_mean, float).reshape(-1, 2)
    a0 = _signed_area(mesh.vertices, mesh.triangles)
    reliable = np.abs(a0) > 0.1 * np.median(np.abs(a0))

    def folds(V):
        return int((reliable & (np.sign(_signed_area(V, mesh.triangles)) != np.sign(a0))).sum())

    f = RBFMeshFitter().fit(mesh)
    raw = f.transform(s0)
    before, after = f.untangle(s0)
    V = f.transform(s0)
    assert before == folds(raw) > 0 and after == folds(V) == 0
    np.testing.assert_allclose(V[mesh.landmark_index, :2], s0, atol=0.05)
    harmonic = RBFMeshFitter().fit(mesh)    # the harmonic rows alone, on the generic's rest
    harmonic.interp_ = f.interp_
    iod = np.linalg.norm(s0[36:42].mean(0) - s0[42:48].mean(0))
    moved = np.linalg.norm((V - harmonic.transform(s0))[:, :2], axis=1)
    assert 0 < moved.max() < 0.1 * iod and (moved > 0).sum() < 50   # a local fix
    d = np.random.default_rng(0).normal(0, 1, (68, 2))
    np.testing.assert_allclose(f.displace(d), harmonic.displace(d))   # modes: same operator

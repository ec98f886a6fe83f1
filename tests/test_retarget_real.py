"""Expression cloning with real AAMs built from GRID frames and their sparse labels.

Small models (about 20 training clips each, built once per session) keep this under a minute.
"""

from __future__ import annotations

import numpy as np
import pytest

from facegraph.nodes.io.corpus import read_clip_landmarks, read_grid_corpus, stack_landmarks
from facegraph.nodes.io.media import read_video
from facegraph.nodes.io.writers import read_track
from facegraph.nodes.retarget.mapping import Retargeting
from facegraph.nodes.retarget.measures import inter_ocular, mouth_opening, pearson
from facegraph.nodes.retarget.nodes_retarget import RetargetBuild, RetargetMap
from facegraph.nodes.retarget.targets import build_target, labelled_frames, model_from_clips
from facegraph.runtime import Chunk, InputError, run_node


@pytest.fixture(scope="session")
def grid_train(grid_s1):
    return read_grid_corpus(grid_s1, split="train").clips


@pytest.fixture(scope="session")
def source(grid_train):
    """GRID s1 from the labels of 18 training clips."""
    return model_from_clips(grid_train[0::15][:18])


@pytest.fixture(scope="session")
def heldout_labels(grid_s1):
    clips = read_grid_corpus(grid_s1, split="heldout").clips
    return np.concatenate([stack_landmarks(read_clip_landmarks(c, image_size=None))[1]
                           for c in clips])


@pytest.fixture(scope="session")
def woman(source, tmp_path_factory):
    return build_target("woman", source=source, cache=tmp_path_factory.mktemp("targets"))


def test_cross_person_mapping_keeps_mouth_opening_correlated(source, woman, heldout_labels):
    """GRID s1's held-out labelled frames cloned onto the GRID woman (brbk7n)."""
    assert woman.manifest["target"]["augmented"] and woman.n_shape > 4
    r = Retargeting().fit(source, woman, source_name="grid_s1", target_name="woman")
    src = source.params_from_landmarks(heldout_labels)
    out = r.transform(src)
    assert out.shape == (len(src), woman.n_params)
    mo_src = mouth_opening(source.shape_instance(src[:, 4:4 + source.n_shape]))
    mo_tgt = mouth_opening(woman.shape_instance(out[:, 4:4 + woman.n_shape]))
    assert pearson(mo_src, mo_tgt) >= 0.8
    # The opening is carried over in size too, not only in correlation.
    assert 0.5 < mo_tgt.std() / mo_src.std() < 2.0
    # A mapping that ignores the source does not correlate: the test can fail.
    shuffled = r.transform(src[np.random.default_rng(0).permutation(len(src))])
    assert abs(pearson(mo_src, mouth_opening(
        woman.shape_instance(shuffled[:, 4:4 + woman.n_shape])))) < 0.4
    rep = r.report_
    assert rep["target_fewer_modes"] == (woman.n_shape < source.n_shape)
    assert 0 < rep["shape_captured_variance"] <= 1
    # Rendering the mapped parameters gives the woman's face where she sits.
    frames = woman.render(out[:2])
    assert frames.shape == (2,) + tuple(woman.frame_size) + (3,) and frames.mean() > 10


def test_follow_carries_the_head_motion_normalised_by_face_size(source, woman, grid_s1):
    """pose="follow" (the clone graphs' default): GRID s1's head motion over a held-out clip
    moves the woman's head the same way, by the same amount in units of each one's face size
    (inter-ocular distance); "fixed" keeps her still."""
    clip = read_grid_corpus(grid_s1, split="heldout").clips[0]
    labels = stack_landmarks(read_clip_landmarks(clip, image_size=None))[1]
    src = source.params_from_landmarks(labels)
    L_src = source.landmarks(src)
    moved = {}
    for pose in ("follow", "fixed"):
        out = Retargeting(pose=pose).fit(source, woman).transform(src)
        L = woman.landmarks(out)
        moved[pose] = L.mean(1) / inter_ocular(L).mean()
    centre = L_src.mean(1) / inter_ocular(L_src).mean()
    d_src, d_tgt = centre - centre.mean(0), moved["follow"] - moved["follow"].mean(0)
    for k in (0, 1):
        assert pearson(d_src[:, k], d_tgt[:, k]) > 0.9
    ratio = np.linalg.norm(d_tgt.std(0)) / np.linalg.norm(d_src.std(0))
    print("head motion, target / source (IOD units):", ratio)
    assert 0.7 < ratio < 1.4
    assert np.linalg.norm(moved["fixed"].std(0)) < 0.3 * np.linalg.norm(d_src.std(0))


def test_same_person_models_from_disjoint_clips(source, grid_train, heldout_labels, grid_s1):
    other = model_from_clips(grid_train[7::15][:18])
    r = Retargeting().fit(source, other)
    assert r.report_["shape_captured_variance"] > 0.8
    mapped = other.shape_instance(
        r.transform(source.params_from_landmarks(heldout_labels))[:, 4:4 + other.n_shape])
    direct = other.shape_instance(
        other.params_from_landmarks(heldout_labels)[:, 4:4 + other.n_shape])
    err = np.linalg.norm(mapped - direct, axis=2).mean() / inter_ocular(other.shape_mean)
    assert err <= 0.03
    # Appearance: the mapped appearance of a held-out frame is close to the one the second
    # model sees in the frame directly.
    clip = read_grid_corpus(grid_s1, split="heldout").clips[0]
    _, lm, fr, _ = labelled_frames(clip.video, clip.landmarks_dir)
    p_src = source.params_from_landmarks(lm, fr)
    lam_map = r.transform(p_src)[:, 4 + other.n_shape:]
    lam_dir = other.params_from_landmarks(lm, fr)[:, 4 + other.n_shape:]
    app_map, app_dir = other.appearance_vector(lam_map), other.appearance_vector(lam_dir)
    dev_map = (app_map - other.app_mean).ravel()
    dev_dir = (app_dir - other.app_mean).ravel()
    assert pearson(dev_map, dev_dir) > 0.7


def test_nodes_hold_unconverged_frames_and_write_the_track(source, woman, heldout_labels,
                                                         tmp_path):
    built = run_node(RetargetBuild, {"source_name": "grid_s1", "target_name": "woman"},
                     {"source": source, "target": woman})
    r, report = built["retargeting"], built["report"]
    assert report["source"] == "grid_s1" and built["target"] is woman
    params = source.params_from_landmarks(heldout_labels[:12])
    params[5, :] = np.nan                      # a frame the fitter lost
    flags = np.ones(12, bool)
    flags[[6, 7]] = False                      # and two it did not converge on
    t = np.arange(12) * 40000
    out = run_node(RetargetMap, {"track": str(tmp_path / "clone.npz")},
                   {"params": Chunk(params, t, {"fps": 25.0}), "converged": Chunk(flags, t),
                    "retargeting": r, "target": woman})
    q = out["params"].data
    assert out["stats"] == {"frames": 12, "held": 3}
    for k in (5, 6, 7):
        np.testing.assert_array_equal(q[k], q[4])
    np.testing.assert_allclose(q[8], r.transform(params[8]))
    assert out["params"].meta["n_shape"] == woman.n_shape
    np.testing.assert_allclose(out["landmarks"].data, woman.landmarks(q))
    track = read_track(tmp_path / "clone.npz")
    np.testing.assert_allclose(track["landmarks"], out["landmarks"].data)
    np.testing.assert_array_equal(track["timestamps_us"], t)
    assert track["converged"].sum() == 9


def test_mismatched_models_are_named(source, woman):
    class Fewer:
        name = "fgnet-60"
        shape_mean = woman.shape_mean[:60]

        def __getattr__(self, item):
            return getattr(woman, item)

    with pytest.raises(InputError, match="grid_s1.*68.*fgnet-60.*60"):
        Retargeting().fit(source, Fewer(), source_name="grid_s1")


def test_neutral_frame_maps_deviations_from_that_frame(source, woman, heldout_labels):
    r = Retargeting().fit(source, woman)
    params = source.params_from_landmarks(heldout_labels[:6])
    t = np.arange(6) * 40000
    out = run_node(RetargetMap, {"neutral_frame": 2},
                   {"params": Chunk(params, t), "retargeting": r})["params"].data
    # frame 2 is the neutral: it maps onto the target's neutral (its mean shape)
    np.testing.assert_allclose(out[2, 4:4 + woman.n_shape], 0.0, atol=1e-9)
    np.testing.assert_allclose(out[4], r.transform(params[4], source_neutral=params[2]))


def test_live_graph_streams_the_same_track_as_batch(source, woman, tmp_path):
    """graphs/clone_live.json on 25 frames of a held-out clip: streamed with the graph's flow
    limit, free-running and paced at 25 fps, and run in batch. Correct at any speed: free-running
    and batch give the same track frame for frame; paced, every frame is either written or
    counted as a drop (a loaded machine drops, none is lost silently). Whether the pipeline keeps
    up with real time is measured by benchmarks/bench_retarget.py (clone_stream_fps,
    clone_latency_ms), not here."""
    from facegraph.runtime import default_environment
    from facegraph.runtime.batch import BatchScheduler
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.paths import project_root
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph

    n = 25
    source.save(tmp_path / "source")
    woman.save(tmp_path / "woman")
    env = default_environment()
    path = project_root() / "graphs" / "clone_live.json"

    def run(name, scheduler, paced):
        sets = [("source_model", str(tmp_path / "source")), ("target.face", str(tmp_path / "woman")),
                ("out", str(tmp_path / f"{name}.mp4")), ("track", str(tmp_path / f"{name}.npz")),
                ("src.stop", n), ("paced", paced)]
        gdoc = load_graph_doc(path, sets)
        res = scheduler.run(build_graph(gdoc, env))
        frames, _, _ = read_video(tmp_path / f"{name}.mp4")
        return gdoc, res, frames, read_track(tmp_path / f"{name}.npz")

    # The flow limit the graph asks for (meta.max_in_flight = 2: a frame may be rendered while
    # the next one is fitted, latency within two frames).
    gdoc = load_graph_doc(path, [])
    mif = gdoc.doc["meta"]["max_in_flight"]
    assert mif == 2
    stream = StreamScheduler(env, cache_dir=tmp_path / "cache", max_in_flight=mif)
    _, res, frames, free = run("free", stream, False)
    assert not any(v["drops"] or v["errors"] for v in res.stats.values()), res.stats
    assert frames.shape == (n, 288, 2 * 360, 3) and free["landmarks"].shape == (n, 68, 2)
    np.testing.assert_array_equal(free["timestamps_us"], np.arange(n) * 40000)
    _, _, _, batch = run("batch", BatchScheduler(env, cache_dir=tmp_path / "cache"), False)
    np.testing.assert_allclose(free["params"], batch["params"], atol=1e-6)
    np.testing.assert_allclose(free["landmarks"], batch["landmarks"], atol=1e-6)
    # paced: written + dropped = all frames, the track and the video agree
    _, res, frames, paced = run("paced", stream, True)
    kept = len(paced["landmarks"])
    assert kept >= 1 and len(frames) == kept, res.stats
    assert kept + sum(v["drops"] for v in res.stats.values()) == n, res.stats
    assert np.isin(paced["timestamps_us"], free["timestamps_us"]).all()


def test_cartoon_target_from_mapped_params(source, woman, heldout_labels):
    """render.cartoon as the stylised target: the same mapped parameters, the palette from the
    woman's mean appearance."""
    from facegraph.nodes.render.cartoon import palette_from_model
    from facegraph.nodes.render.nodes_cartoon import RenderCartoon
    r = Retargeting().fit(source, woman)
    q = r.transform(source.params_from_landmarks(heldout_labels[:3]))
    out = run_node(RenderCartoon, {}, {"params": Chunk(q, np.arange(3) * 40000),
                                       "model": woman})["frames"]
    assert out.data.shape == (3,) + tuple(woman.frame_size) + (3,)
    pal = palette_from_model(woman)
    cheek = 0.5 * (woman.landmarks(q)[0, 2] + woman.landmarks(q)[0, 31])
    px = out.data[0, int(round(cheek[1])), int(round(cheek[0]))].astype(int)
    assert np.abs(px - pal["skin"]).max() <= 2
    # her skin is lighter than the lips drawn for her
    assert sum(pal["skin"]) > sum(pal["lips"])


def test_build_node_reads_neutral_pts_and_performer_reads_the_video(source, woman, grid_s1,
                                                                    tmp_path):
    from facegraph.nodes.io.pts import read_pts
    from facegraph.nodes.retarget.mapping import shape_params_from_landmarks
    from facegraph.nodes.face.nodes_face import LoadFace
    from facegraph.nodes.retarget.nodes_sources import RetargetPerformer
    pts = grid_s1 / "landmarks" / "bbie8n" / "0000.pts"
    her = grid_s1.parent / "grid_others" / "landmarks" / "brbk7n" / "0030.pts"
    built = run_node(RetargetBuild, {"source_neutral": str(pts), "target_neutral": str(her)},
                     {"source": source, "target": woman})
    r = built["retargeting"]
    neutral = np.concatenate([source.default_similarity,
                              shape_params_from_landmarks(source, read_pts(pts)),
                              np.zeros(source.n_app)])
    her_p = shape_params_from_landmarks(woman, read_pts(her))
    assert np.abs(her_p).max() > 0.5                 # her neutral is not her mean
    np.testing.assert_allclose(r.transform(neutral)[4:4 + woman.n_shape], her_p, atol=1e-9)
    # the performer: a file, unpaced, a few frames, with its sound
    out = run_node(RetargetPerformer, {"video": str(grid_s1 / "video" / "bbie8n.mpg"),
                                       "paced": False, "stop": 5})
    assert out["frames"].data.shape == (5, 288, 360, 3) and out["audio"].sr > 0
    with pytest.raises(InputError, match="video or a camera"):
        RetargetPerformer({})
    # a target from a model folder (face.load: the one node for a face a graph names)
    woman.save(tmp_path / "w")
    got = run_node(LoadFace, {"face": str(tmp_path / "w")}, {})
    assert got["aam"].n_shape == woman.n_shape and got["still"] is None

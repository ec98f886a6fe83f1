"""nodes/face: building a face folder from one unlabelled recording (grid_others, FGNET), the
folder's checks, the one face-name convention, and graphs that take a face folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from facegraph.nodes.face import Face, build_face, load_face, resolve_face
from facegraph.nodes.io.corpus import read_clip_landmarks
from facegraph.nodes.io.media import read_video
from facegraph.nodes.io.writers import read_track, write_mp4
from facegraph.runtime import InputError
from facegraph.runtime.models import manifest_checksum, write_model

GRAPHS = Path(__file__).resolve().parent.parent / "graphs"


def _iod_error(found, truth):
    iod = np.linalg.norm(truth[..., 36, :] - truth[..., 45, :], axis=-1)
    return np.linalg.norm(found - truth, axis=-1).mean(-1) / iod


@pytest.fixture(scope="module")
def woman_face(data_root, tmp_path_factory):
    """A face folder built by build_face from GRID brbk7n's video alone (no labels used), with
    its shipped label frames excluded from the detections so they can score it."""
    folder = tmp_path_factory.mktemp("face") / "brbk7n"
    face = build_face(data_root / "grid_others/video/brbk7n.mpg", name="woman")
    face.save(folder)
    return folder, face


def test_build_face_from_an_unlabelled_clip(woman_face, data_root):
    folder, face = woman_face
    r = face.report
    assert r["frames"] == 75 and r["examined"] >= 40 and r["good_detections"] >= 40
    assert r["frames_used"] and r["heldout_frames"]
    assert not set(r["frames_used"]) & set(r["heldout_frames"])
    assert r["label_vs_track_iod"]["mean"] < 0.03 and r["converged_fraction"] > 0.9
    assert r["model"]["n_shape"] >= 3 and r["seconds"]["total"] > 0
    # the neutral still is one of the person's own frames, its landmarks a closed mouth
    frames, _, _ = read_video(data_root / "grid_others/video/brbk7n.mpg")
    assert np.array_equal(face.still, frames[r["still_frame"]])
    from facegraph.nodes.retarget.measures import mouth_opening
    labels = read_clip_landmarks(data_root / "grid_others/landmarks/brbk7n", image_size=None)
    assert mouth_opening(face.neutral) <= np.median([mouth_opening(v) for v in labels.values()])
    # the model tracks the shipped (dlib) labels of the clip
    from facegraph.nodes.aam import track
    idx = sorted(labels)
    res = track(Face.load(folder).aam, frames)
    assert _iod_error(res["landmarks"][idx], np.stack([labels[i] for i in idx])).mean() < 0.03


def test_face_folder_round_trip_and_files(woman_face):
    folder, face = woman_face
    names = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    assert {"manifest.json", "aam/manifest.json", "still.png", "still.pts", "report.json",
            "contact.png"} <= names
    back = Face.load(folder)
    assert back.name == "woman" and np.array_equal(back.still, face.still)
    assert np.allclose(back.neutral, face.neutral, atol=1e-3)
    assert back.report["examined"] == face.report["examined"]
    assert back.aam.n_params == face.aam.n_params
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["kind"] == "face" and "still.png" in manifest["files"]


def _copy(folder, tmp_path):
    import shutil
    dst = tmp_path / "copy"
    shutil.copytree(folder, dst)
    return dst


def test_face_folder_errors_name_the_file(woman_face, tmp_path):
    folder, _ = woman_face
    bad = _copy(folder, tmp_path)
    (bad / "still.png").write_bytes(b"not the still")
    with pytest.raises(InputError, match=r"still\.png: checksum mismatch"):
        load_face(bad)
    (bad / "still.png").unlink()
    with pytest.raises(InputError, match=r"still\.png: listed in manifest.json but missing"):
        load_face(bad)
    newer = _copy(folder, tmp_path / "n")
    m = json.loads((newer / "manifest.json").read_text())
    m["format_version"] = 99
    m["checksum"] = manifest_checksum(m)
    (newer / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InputError, match=r"manifest.json: field 'format_version' is 99, newer"):
        load_face(newer)
    dense = write_model(tmp_path / "dense", "dense", 1, arrays={"x": np.zeros(3)})
    with pytest.raises(InputError, match=r"dense/manifest.json: holds 'dense', not a face"):
        load_face(dense)
    with pytest.raises(InputError, match="neither a built-in face"):
        resolve_face(str(tmp_path / "nowhere"))


def test_builtin_faces_have_their_own_still(data_root):
    """woman and fgnet come with the first frame of their own video and its fitted landmarks
    (grid_s1's, frame 0 of bbaf2n, needs the full sample model: the graphs' default runs)."""
    for name, video in (("woman", "grid_others/video/brbk7n.mpg"),
                        ("fgnet", "talking_face/franck.mp4")):
        face = resolve_face(name)
        assert np.array_equal(face.still, read_video(data_root / video, stop=1)[0][0]), name
        assert face.neutral.shape == (68, 2) and np.isfinite(face.neutral).all()
        H, W = face.still.shape[:2]
        assert (face.neutral >= 0).all() and (face.neutral[:, 0] < W).all() \
            and (face.neutral[:, 1] < H).all()


def _video(path, frames):
    write_mp4(path, frames, 25.0)
    return path


@pytest.mark.parametrize("kind", ["black", "noise"])
def test_no_face_exits_2_and_writes_nothing(kind, cli, tmp_path, capsys):
    rng = np.random.default_rng(0)
    frames = (np.zeros((50, 120, 160, 3), np.uint8) if kind == "black"
              else rng.integers(0, 256, (50, 120, 160, 3), dtype=np.uint8))
    video = _video(tmp_path / f"{kind}.mp4", frames)
    code = cli("run", GRAPHS / "build_face.json", "--set", f"video={video}",
               "--set", "out=out/face")
    err = capsys.readouterr().err
    assert code == 2
    assert "no face found: 50 frames examined of 50" in err
    assert not (tmp_path / "out" / "face").exists()


def test_too_few_detections_says_so(data_root, tmp_path):
    frames, _, _ = read_video(data_root / "grid_others/video/brbk7n.mpg", stop=6)
    black = np.zeros((44,) + frames.shape[1:], np.uint8)
    video = _video(tmp_path / "few.mp4", np.concatenate([frames, black]))
    with pytest.raises(InputError, match=r"too few frames to build a model: 6 good detections "
                                         r"in the 50 frames examined \(rejected: 44 no face\)"):
        build_face(video)


def test_graphs_take_a_face_folder(woman_face, cli, tmp_path):
    """track_video --set model=FACE runs; voice_to_face / text_to_face --set face=FACE wire the
    face's own still under the render (running those needs the full sample model), and
    face.load + aam.render draw the face over that still, not GRID s1's."""
    from facegraph.nodes.aam.nodes_aam import Render
    from facegraph.nodes.face.nodes_face import LoadFace
    from facegraph.runtime import Chunk, default_environment, run_node
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.validate import build_graph
    folder, face = woman_face
    assert cli("run", GRAPHS / "track_video.json", "--set", f"model={folder}",
               "--set", "video=data:grid_others/video/brbk7n.mpg", "--set", "out=out/t") == 0
    track = read_track(tmp_path / "out" / "t.npz")
    assert track["converged"].mean() > 0.9
    env = default_environment()
    for graph in ("voice_to_face.json", "text_to_face.json", "lipsync.json"):
        g = build_graph(load_graph_doc(GRAPHS / graph, sets=[f"face={folder}"]), env)
        assert g.nodes["face"].params["face"] == str(folder)
        assert g.nodes["render"].inputs["still"] == ("face", "still"), graph
        assert g.nodes["render"].params["background_image"] is None
    for graph, key in (("clone_live.json", "target"), ("clone_batch.json", "target")):
        g = build_graph(load_graph_doc(GRAPHS / graph, sets=[f"{key}={folder}",
                                                             f"source_model={folder}"]), env)
        assert g.nodes["render"].inputs["still"] == ("target", "still")
        assert g.nodes["source"].params["face"] == str(folder)
    loaded = run_node(LoadFace, {"face": str(folder)})
    assert np.array_equal(loaded["still"], face.still)
    p = face.aam.params_from_landmarks(face.neutral[None])
    out = run_node(Render, {"follow": False}, {"params": Chunk(p, [0], {}), "model": loaded["aam"],
                                               "still": loaded["still"]})["frames"].data
    corner = (slice(0, 40), slice(0, 40))  # background, away from the face
    assert np.array_equal(out[0][corner], face.still[corner])


def test_speak_as_passes_the_same_face_through_and_clones_another(woman_face, grid_aam,
                                                                   grid_tracks):
    """face.speak_as: GRID s1's parameters unchanged on GRID s1 (text_to_face's default output
    stays what it was), cloned onto a built face otherwise, the mouth moving with the source."""
    from facegraph.nodes.face.nodes_face import SpeakAs
    from facegraph.nodes.retarget.measures import mouth_opening, pearson
    from facegraph.runtime import Chunk, run_node
    _, face = woman_face
    tr = next(iter(grid_tracks.values()))
    chunk = Chunk(tr["params"], tr["timestamps_us"], {"fps": 25.0})
    same = run_node(SpeakAs, {}, {"params": chunk, "source": grid_aam, "face": grid_aam})
    assert np.array_equal(same["params"].data, tr["params"])
    other = run_node(SpeakAs, {}, {"params": chunk, "source": grid_aam, "face": face.aam})
    q = other["params"].data
    assert q.shape == (len(tr["params"]), face.aam.n_params) and np.isfinite(q).all()
    assert pearson(mouth_opening(face.aam.landmarks(q)), mouth_opening(tr["landmarks"])) > 0.6


def test_face_load_keeps_built_in_faces_in_the_runs_cache(tmp_path):
    """face.load (the one node for a face a graph names) builds a built-in target into the
    run's cache (--cache), not the default one, and a second run loads that entry."""
    from facegraph.nodes.face.nodes_face import LoadFace
    from facegraph.nodes.retarget.targets import build_target
    from facegraph.runtime import RunContext, run_node
    cache = tmp_path / "cache"
    out = run_node(LoadFace, {"face": "woman", "augment": False}, {},
                   ctx=RunContext(node_id="face", cache_root=str(cache)))
    entries = list(cache.rglob("key.json"))
    assert len(entries) == 1 and json.loads(entries[0].read_text())["name"] == "woman"
    assert out["still"].shape == (288, 360, 3) and out["neutral"].shape == (68, 2)
    again = build_target("woman", augment=False, cache=cache)   # the same entry, loaded
    assert len(list(cache.rglob("key.json"))) == 1
    np.testing.assert_array_equal(again.shape_modes, out["aam"].shape_modes)

"""The io nodes, one by one (run_node) and wired into a graph run by the batch scheduler."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from facegraph.nodes.io import media
from facegraph.nodes.io.nodes_draw import Overlay, SideBySide
from facegraph.nodes.io.nodes_read import (Camera, ReadAudio, ReadCorpus, ReadLandmarks,
                                           ReadTrack, ReadVideo)
from facegraph.nodes.io.nodes_write import PlotTrack, WritePng, WriteTrack, WriteVideo
from facegraph.nodes.io.writers import read_track
from facegraph.runtime import Chunk, InputError, default_environment, run_node

IO_NODES = ["io.camera", "io.overlay", "io.plot_track", "io.read_audio", "io.read_corpus",
            "io.read_landmarks", "io.read_track", "io.read_video", "io.side_by_side",
            "io.write_png", "io.write_track", "io.write_video"]
VIDEO = "data:grid_s1/video/bbaf2n.mpg"


@pytest.fixture(scope="session")
def video():
    return run_node(ReadVideo, {"path": VIDEO})


@pytest.fixture(scope="session")
def labels():
    return run_node(ReadLandmarks, {"path": "data:grid_s1/landmarks/bbaf2n",
                                    "image_size": [288, 360]})


def test_all_io_nodes_register():
    env = default_environment()
    assert not [p for p in env.nodes.problems if "facegraph.nodes.io" in str(p)]
    assert set(IO_NODES) <= set(env.nodes.names())
    for name in IO_NODES:
        cls = env.nodes[name]
        assert cls.doc() and all(p.doc for p in cls.params.values()), name


def test_read_video(video):
    frames = video["frames"]
    assert frames.data.shape == (75, 288, 360, 3)
    np.testing.assert_array_equal(frames.t_us, np.arange(75) * 40000)
    assert frames.meta["fps"] == 25.0 and frames.meta["frame_size"] == (288, 360)
    assert frames.meta["source"].endswith("bbaf2n.mpg")
    assert video["audio"].sr == 44100 and 2.9 < video["audio"].duration_s < 3.05


def test_read_video_range_cuts_audio_to_match(video):
    part = run_node(ReadVideo, {"path": VIDEO, "start": 25, "stop": 50})
    assert len(part["frames"]) == 25 and part["frames"].t_us[0] == 0
    np.testing.assert_array_equal(part["frames"].data, video["frames"].data[25:50])
    assert part["audio"].duration_s == pytest.approx(1.0, abs=1e-3)
    a = video["audio"].samples[44100:2 * 44100]
    np.testing.assert_array_equal(part["audio"].samples, a)


def test_read_video_without_audio(data_root):
    out = run_node(ReadVideo, {"path": str(data_root / "talking_face" / "franck.mp4"),
                               "stop": 3})
    assert out["audio"] is None and out["frames"].meta["fps"] == 24.0


def test_paced_replay_takes_real_time():
    from facegraph.runtime import RunContext
    t0 = time.monotonic()
    out = run_node(ReadVideo, {"path": VIDEO, "paced": True, "stop": 10, "audio": False},
                   ctx=RunContext(mode="stream"))
    took = time.monotonic() - t0
    assert len(out["frames"]) == 10
    assert took >= 0.36 - 0.01  # frame 9 is released 9 x 40 ms after frame 0
    t0 = time.monotonic()  # in batch mode pacing is moot: one chunk either way
    run_node(ReadVideo, {"path": VIDEO, "paced": True, "stop": 10, "audio": False})
    assert time.monotonic() - t0 < took


def test_read_video_truncated_names_file(tmp_path, grid_s1):
    data = (grid_s1 / "video" / "bbaf2n.mpg").read_bytes()
    (tmp_path / "cut.mpg").write_bytes(data[:len(data) // 2])
    with pytest.raises(InputError, match="cut.mpg.*truncated"):
        run_node(ReadVideo, {"path": str(tmp_path / "cut.mpg")})


def test_read_audio(data_root):
    out = run_node(ReadAudio, {"path": "data:speech/arctic_a0009.wav"})
    assert out["audio"].sr == 16000 and 2.9 < out["audio"].duration_s < 3.4
    out = run_node(ReadAudio, {"path": VIDEO, "sr": 16000, "mono": True})
    assert out["audio"].sr == 16000 and out["audio"].samples.shape[1] == 1
    with pytest.raises(InputError, match="franck.mp4.*no audio"):
        run_node(ReadAudio, {"path": str(data_root / "talking_face" / "franck.mp4")})


def test_read_corpus():
    held = run_node(ReadCorpus, {"split": "heldout"})["corpus"]
    assert len(held.clips) == 30
    few = run_node(ReadCorpus, {"clips": ["bbaf2n", "bbal8p"]})["corpus"]
    assert [c.transcript for c in few.clips] == ["bin blue at f two now",
                                                "bin blue at l eight please"]
    assert len(run_node(ReadCorpus, {"count": 7})["corpus"].clips) == 7


def test_read_landmarks(labels, tmp_path, grid_s1):
    lm = labels["landmarks"]
    assert lm.data.shape == (5, 68, 2)
    np.testing.assert_array_equal(lm.t_us, [0, 600000, 1200000, 1800000, 2400000])
    np.testing.assert_array_equal(labels["frame_index"], [0, 15, 30, 45, 60])
    one = run_node(ReadLandmarks, {"path": str(grid_s1 / "landmarks" / "bbaf2n" / "0030.pts")})
    np.testing.assert_array_equal(one["landmarks"].data[0], lm.data[2])
    bad = tmp_path / "0000.pts"
    bad.write_text((grid_s1 / "landmarks" / "bbaf2n" / "0000.pts").read_text()
                   .replace("n_points: 68", "n_points: 67", 1))
    with pytest.raises(InputError, match="0000.pts"):
        run_node(ReadLandmarks, {"path": str(tmp_path)})


def test_read_landmarks_of_named_files(data_root):
    out = run_node(ReadLandmarks, {"path": str(data_root / "faces68")})  # einstein.pts, ...
    assert out["landmarks"].data.shape == (3, 68, 2)
    np.testing.assert_array_equal(out["frame_index"], [0, 1, 2])  # sorted order, not numbers


def test_camera_without_camera_is_a_clear_error():
    import cv2
    index = 63  # no machine running these tests has 64 cameras
    cap = cv2.VideoCapture(index)
    opened = cap.isOpened()
    cap.release()
    if opened:
        pytest.skip("a camera answered at index 63")
    with pytest.raises(InputError, match="camera 63 cannot be opened"):
        run_node(Camera, {"index": index})


def test_overlay_draws_on_labelled_frames_only(video, labels):
    tri = np.array([[17, 26, 8], [36, 45, 30], [48, 54, 57]])  # a few real triangles
    out = run_node(Overlay, {}, {"frames": video["frames"], "landmarks": labels["landmarks"],
                                 "model": SimpleNamespace(triangles=tri)})["frames"]
    assert out.data.shape == video["frames"].data.shape
    np.testing.assert_array_equal(out.t_us, video["frames"].t_us)
    changed = np.flatnonzero(np.any(out.data != video["frames"].data, axis=(1, 2, 3)))
    np.testing.assert_array_equal(changed, [0, 15, 30, 45, 60])
    with pytest.raises(InputError, match="color"):
        run_node(Overlay, {"color": [0, 300, 0]}, {"frames": video["frames"],
                                                   "landmarks": labels["landmarks"]})


def test_side_by_side_matches_by_time(video):
    f = video["frames"]
    half = Chunk(np.ascontiguousarray(f.data[::2, ::2, ::2]), f.t_us[::2], f.meta)
    out = run_node(SideBySide, {}, {"left": f, "right": half})["frames"]
    assert out.data.shape == (75, 288, 720, 3) and out.meta["frame_size"] == (288, 720)
    assert out.data[1, :, 360:].max() == 0  # frame 1 has no right frame: black
    assert out.data[2, :, 360:].mean() > 20


def test_writers(tmp_path, video, labels):
    clip = run_node(WriteVideo, {"path": str(tmp_path / "v.mp4")},
                    {"frames": video["frames"], "audio": video["audio"]})
    info = media.video_info(clip["path"])
    assert info["has_audio"] and info["n_frames"] == 75
    lm = labels["landmarks"]
    conv = Chunk(np.array([True, False, True, True, True]), lm.t_us)
    out = run_node(WriteTrack, {"path": str(tmp_path / "t.csv")},
                   {"landmarks": lm, "converged": conv})
    assert out["path"].endswith("t.csv")
    for name in ("t.csv", "t.npz"):
        back = read_track(tmp_path / name)
        np.testing.assert_allclose(back["landmarks"], lm.data, atol=1e-6)
        np.testing.assert_array_equal(back["converged"], conv.data)
        np.testing.assert_array_equal(back["timestamps_us"], lm.t_us)
    params = Chunk(np.random.default_rng(2).normal(size=(5, 10)), lm.t_us,
                   {"n_shape": 4, "n_app": 2, "frame_size": (288, 360)})
    run_node(WriteTrack, {"path": str(tmp_path / "p.npz")}, {"params": params})
    pback = read_track(tmp_path / "p.npz")
    assert (int(pback["n_shape"]), int(pback["n_app"])) == (4, 2)
    assert pback["frame_size"].tolist() == [288, 360]
    meta = run_node(ReadTrack, {"path": str(tmp_path / "p.npz")})["params"].meta
    assert (meta["n_shape"], meta["n_app"], meta["frame_size"]) == (4, 2, (288, 360))
    with pytest.raises(InputError, match="different timestamps"):
        run_node(WriteTrack, {"path": str(tmp_path / "u.npz")},
                 {"landmarks": lm, "converged": conv[slice(0, 4)]})
    replay = run_node(ReadTrack, {"path": str(tmp_path / "t.npz")})
    np.testing.assert_array_equal(replay["landmarks"].data, back["landmarks"])
    np.testing.assert_array_equal(replay["converged"].t_us, lm.t_us)
    assert "params" not in replay  # the file holds none
    plot = run_node(PlotTrack, {"path": str(tmp_path / "t.png"), "title": "bbaf2n labels"},
                    {"landmarks": replay["landmarks"], "converged": replay["converged"]})
    assert media.read_image(plot["path"]).shape[2] == 3
    png = run_node(WritePng, {"path": str(tmp_path / "png")},
                   {"frames": video["frames"][slice(0, 3)]})
    names = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert names == ["000000.png", "000001.png", "000002.png"] and png["path"].endswith("png")


def test_write_video_streaming_packets(tmp_path, video):
    """Packet by packet, as the streaming scheduler calls it."""
    node = WriteVideo({"path": str(tmp_path / "s.mp4")})
    node.setup({"audio": video["audio"]})
    for k in range(0, 75):
        node.process({"frames": video["frames"][k]})
        assert not (tmp_path / "s.mp4").exists()
    path = node.finish()["path"]
    node.close()
    back, t_us, _ = media.read_video(path)
    assert len(back) == 75 and media.read_audio(path).duration_s > 2.9


def test_write_video_without_frames_is_an_error(tmp_path):
    node = WriteVideo({"path": str(tmp_path / "none.mp4")})
    node.setup({})
    with pytest.raises(InputError, match="no frames arrived"):
        node.finish()
    node.close()


def test_graph_in_batch_scheduler(tmp_path):
    """read_video + read_landmarks -> overlay -> side_by_side -> write_video, and a track."""
    from facegraph.runtime.batch import BatchScheduler
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.validate import build_graph
    doc = {
        "facegraph": 1, "name": "io_look", "doc": "labels over a GRID clip, beside the clip",
        "params": {"clip": "bbaf2n", "out": str(tmp_path / "look.mp4")},
        "nodes": {
            "src": {"type": "io.read_video", "params": {"path": "data:grid_s1/video/${clip}.mpg"}},
            "lm": {"type": "io.read_landmarks",
                   "params": {"path": "data:grid_s1/landmarks/${clip}"}},
            "draw": {"type": "io.overlay", "in": {"frames": "src.frames",
                                                  "landmarks": "lm.landmarks"}},
            "both": {"type": "io.side_by_side", "in": {"left": "draw.frames",
                                                       "right": "src.frames"}},
            "write": {"type": "io.write_video", "in": {"frames": "both.frames",
                                                       "audio": "src.audio"},
                      "params": {"path": "$out"}},
            "track": {"type": "io.write_track", "in": {"landmarks": "lm.landmarks"},
                      "params": {"path": str(tmp_path / "labels.npz"), "csv": True}},
        },
    }
    env = default_environment()
    graph = build_graph(load_graph_doc(doc), env)
    result = BatchScheduler(env, cache_dir=tmp_path / "cache").run(graph)
    assert set(result.executed) >= {"src", "lm", "draw", "both", "write", "track"}
    info = media.video_info(tmp_path / "look.mp4")
    assert (info["width"], info["height"], info["n_frames"], info["has_audio"]) == (
        720, 288, 75, True)
    assert read_track(tmp_path / "labels.csv")["landmarks"].shape == (5, 68, 2)


def test_graph_in_stream_scheduler(tmp_path):
    """Packet by packet: read_video -> side_by_side -> write_video (+ audio), and a replayed
    track through plot_track."""
    from facegraph.nodes.io.writers import write_track
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph
    t = np.arange(75) * 40000
    write_track(tmp_path / "in.npz", {"params": np.random.default_rng(0).normal(size=(75, 6)),
                                      "timestamps_us": t, "converged": np.ones(75, bool)})
    doc = {
        "facegraph": 1, "name": "io_stream", "mode": "stream",
        "nodes": {
            "src": {"type": "io.read_video", "params": {"path": VIDEO}},
            "both": {"type": "io.side_by_side", "in": {"left": "src.frames",
                                                       "right": "src.frames"}},
            "write": {"type": "io.write_video", "in": {"frames": "both.frames",
                                                       "audio": "src.audio"},
                      "params": {"path": str(tmp_path / "s.mp4")}},
            "track": {"type": "io.read_track", "params": {"path": str(tmp_path / "in.npz")}},
            "plot": {"type": "io.plot_track", "in": {"params": "track.params",
                                                     "converged": "track.converged"},
                     "params": {"path": str(tmp_path / "p.png")}},
        },
    }
    env = default_environment()
    graph = build_graph(load_graph_doc(doc), env)
    result = StreamScheduler(env, cache_dir=tmp_path / "cache").run(graph)
    assert result.stats["both"]["out"] == 75 and result.stats["both"]["drops"] == 0
    info = media.video_info(tmp_path / "s.mp4")
    assert (info["width"], info["n_frames"], info["has_audio"]) == (720, 75, True)
    assert media.read_audio(tmp_path / "s.mp4").duration_s > 2.9
    # two panels: the similarity transform, then the other parameters (issue 15)
    assert media.read_image(tmp_path / "p.png").shape == (500, 800, 3)


def test_write_video_keeps_sound_in_sync_when_first_frames_are_missing(tmp_path, video):
    import av
    late = video["frames"][slice(10, 75)]  # a live stream that lost its first 10 frames
    out = run_node(WriteVideo, {"path": str(tmp_path / "late.mp4")},
                   {"frames": late, "audio": video["audio"]})
    with av.open(out["path"]) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        start_v = float(v.start_time * v.time_base)
        start_a = float(a.start_time * a.time_base)
    assert start_v - start_a == pytest.approx(0.4, abs=0.03)  # the picture starts at 0.4 s
    silent = run_node(WriteVideo, {"path": str(tmp_path / "silent.mp4")}, {"frames": late})
    with av.open(silent["path"]) as c:  # without sound, the file starts at the first frame
        v = c.streams.video[0]
        assert float(v.start_time * v.time_base) == pytest.approx(0, abs=0.03)


def test_read_video_aligns_sound_to_a_late_picture(tmp_path, video):
    """A file whose picture starts 0.4 s after its sound reads back in sync."""
    late = video["frames"][slice(10, 75)]
    path = run_node(WriteVideo, {"path": str(tmp_path / "late.mp4")},
                    {"frames": late, "audio": video["audio"]})["path"]
    back = run_node(ReadVideo, {"path": path})
    assert len(back["frames"]) == 65 and back["frames"].t_us[0] == 0
    got, want = back["audio"].mono(), video["audio"].mono()[int(0.4 * 44100):]
    n = min(len(got), len(want)) - 2000
    lag = max(range(-800, 800, 4), key=lambda k: np.dot(want[1000:1000 + n],
                                                        got[1000 + k:1000 + k + n]))
    corr = np.corrcoef(want[1000:1000 + n], got[1000 + lag:1000 + lag + n])[0, 1]
    assert abs(lag) < 100 and corr > 0.9  # the same sound, within 2.3 ms

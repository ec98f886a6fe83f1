"""nodes/detect: dlib landmarks on real GRID and FGNET frames, the checks that reject bad
detections, the node adapters, and replacing the detector through "module:attribute"."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from facegraph.nodes.detect import (DlibDetector, check_face, detect_landmarks, get_detector,
                                    shape_error)
from facegraph.nodes.io.corpus import read_clip_landmarks
from facegraph.nodes.io.media import read_video
from facegraph.runtime import Chunk, InputError, run_node


def _iod_error(found, truth):
    iod = np.linalg.norm(truth[..., 36, :] - truth[..., 45, :], axis=-1)
    return np.linalg.norm(found - truth, axis=-1).mean(-1) / iod


@pytest.fixture(scope="module")
def woman(data_root):
    """GRID brbk7n (grid_others): its frames and its 5 shipped labels."""
    frames, t_us, _ = read_video(data_root / "grid_others/video/brbk7n.mpg")
    labels = read_clip_landmarks(data_root / "grid_others/landmarks/brbk7n", image_size=None)
    return frames, t_us, labels


def test_dlib_reproduces_the_shipped_labels(woman, grid_s1):
    """The shipped labels were made by the same predictor: ours agree to a pixel."""
    frames, _, labels = woman
    idx = sorted(labels)
    res = detect_landmarks(frames[idx])
    assert res["ok"].all() and (res["n_faces"] == 1).all()
    assert np.all(res["confidence"] > 0.5)
    truth = np.stack([labels[i] for i in idx])
    assert np.abs(res["landmarks"] - truth).max() <= 1.0
    s1_frames, _, _ = read_video(grid_s1 / "video/bbaf2n.mpg", stop=31)
    s1_labels = read_clip_landmarks(grid_s1 / "landmarks/bbaf2n", image_size=None)
    res = detect_landmarks(s1_frames[[0, 15, 30]])
    assert np.abs(res["landmarks"] - np.stack([s1_labels[i] for i in (0, 15, 30)])).max() <= 1.0


def test_fgnet_and_haar_fallback(data_root):
    frames, _, _ = read_video(data_root / "talking_face/franck.mp4", stop=49)
    labels = read_clip_landmarks(data_root / "talking_face/landmarks", image_size=None)
    dl = detect_landmarks(frames[[24, 48]])
    truth = np.stack([labels[24], labels[48]])
    assert dl["ok"].all() and _iod_error(dl["landmarks"], truth).max() < 0.01
    haar = detect_landmarks(frames[[24, 48]], "haar")  # Haar box, dlib predictor: close, not equal
    assert np.all(haar["confidence"] == 0) and _iod_error(haar["landmarks"], truth).max() < 0.08


def test_no_face_is_reported_per_frame():
    rng = np.random.default_rng(0)
    frames = np.stack([np.zeros((288, 360, 3), np.uint8),
                       rng.integers(0, 256, (288, 360, 3), dtype=np.uint8)])
    res = detect_landmarks(frames)
    assert not res["ok"].any() and res["reason"] == ["no face", "no face"]
    assert np.isnan(res["confidence"]).all() and np.isnan(res["landmarks"]).all()
    with pytest.raises(InputError, match="uint8"):
        detect_landmarks(frames.astype(np.float32))


def test_checks_reject_outside_low_and_implausible(woman):
    frames, _, labels = woman
    face = get_detector().detect(frames[0])[0]
    H, W = frames[0].shape[:2]
    assert check_face(face, (H, W)) is None
    assert check_face(face, (H, W), min_score=face.score + 1) == "low confidence"
    face.landmarks = labels[0] + [W * 0.6, 0]
    assert check_face(face, (H, W)) == "outside the frame"
    rng = np.random.default_rng(1)
    face.landmarks = labels[0][rng.permutation(68)]
    assert check_face(face, (H, W)) == "implausible shape"
    assert shape_error(labels[0]) < 0.03 < shape_error(labels[0][rng.permutation(68)])


def test_several_faces_the_largest_first(woman, data_root):
    """Two real faces in one frame: the larger one is reported first and used."""
    import cv2
    frames, _, labels = woman
    other, _, _ = read_video(data_root / "grid_others/video/swiz3n.mpg", stop=1)
    small = cv2.resize(other[0], (240, 192), interpolation=cv2.INTER_AREA)
    canvas = np.zeros((288, 360 + 240, 3), np.uint8)
    canvas[:, :360] = frames[0]
    canvas[48:240, 360:] = small
    res = detect_landmarks(canvas[None])
    assert res["n_faces"][0] == 2 and res["ok"][0]
    assert np.abs(res["landmarks"][0] - labels[0]).max() <= 1.0


def test_landmarks_node_and_faces_node(woman):
    from facegraph.nodes.detect.nodes_detect import DetectFaces, DetectLandmarks
    frames, t_us, labels = woman
    chunk = Chunk(frames[:16], t_us[:16], {"fps": 25.0})
    out = run_node(DetectLandmarks, {}, {"frames": chunk})
    assert out["landmarks"].data.shape == (16, 68, 2) and out["ok"].data.all()
    assert np.array_equal(out["landmarks"].t_us, t_us[:16])
    assert np.abs(out["landmarks"].data[15] - labels[15]).max() <= 1.0
    faces = run_node(DetectFaces, {}, {"frames": chunk})
    assert faces["boxes"].data.shape == (16, 4) and (faces["count"].data == 1).all()
    assert np.all(faces["confidence"].data == out["confidence"].data)


def test_a_plugin_detector_replaces_dlib(tmp_path, monkeypatch, woman):
    """Any object with detect(frame) named as module:attribute drives the same node."""
    (tmp_path / "my_detector.py").write_text(textwrap.dedent("""
        import numpy as np
        from facegraph.nodes.detect import Face, LandmarkDetector, get_detector

        class Shifted(LandmarkDetector):
            name = "shifted"
            def __init__(self):
                self.inner = get_detector("dlib")
            def detect(self, frame):
                return [Face(f.box, 5.0, f.landmarks + 2.0, "shifted")
                        for f in self.inner.detect(frame)]
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    from facegraph.nodes.detect.nodes_detect import DetectLandmarks
    frames, t_us, labels = woman
    out = run_node(DetectLandmarks, {"detector": "my_detector:Shifted"},
                   {"frames": Chunk(frames[:1], t_us[:1], {})})
    assert np.allclose(out["confidence"].data, 5.0)
    assert np.abs(out["landmarks"].data[0] - (labels[0] + 2.0)).max() <= 1.0
    with pytest.raises(InputError, match="unknown detector"):
        get_detector("no-such-detector")
    with pytest.raises(InputError, match="cannot load"):
        get_detector("no_such_module:X")


def test_detector_shrinks_hd_frames_for_detection(woman):
    """A frame wider than detect_width is detected on a shrunk copy, landmarks at full size."""
    import cv2
    frames, _, labels = woman
    big = cv2.resize(frames[0], (1440, 1152), interpolation=cv2.INTER_CUBIC)
    face = DlibDetector(detect_width=640).detect(big)[0]
    assert _iod_error(face.landmarks / 4.0, labels[0]) < 0.03

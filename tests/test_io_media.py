"""Decoding real GRID / talking-face media, and what bad media does (nodes/io/media.py)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from facegraph.nodes.io import media
from facegraph.nodes.io.writers import write_pngs
from facegraph.runtime import InputError


@pytest.fixture(scope="session")
def clip(grid_s1):
    return grid_s1 / "video" / "bbaf2n.mpg"


@pytest.fixture(scope="session")
def decoded(clip):
    return media.read_video(clip)


def test_grid_decode_count_size_timestamps(decoded):
    frames, t_us, fps = decoded
    assert frames.shape == (75, 288, 360, 3) and frames.dtype == np.uint8
    assert fps == 25.0
    np.testing.assert_array_equal(t_us, np.arange(75) * 40000)
    assert 20 < frames.mean() < 235  # a real picture, not black or white


def test_frame_range(clip, decoded):
    frames, t_us, _ = media.read_video(clip, start=10, stop=20)
    assert len(frames) == 10
    np.testing.assert_array_equal(frames, decoded[0][10:20])
    np.testing.assert_array_equal(t_us, np.arange(10, 20) * 40000)


def test_video_info(clip):
    info = media.video_info(clip)
    assert (info["width"], info["height"], info["fps"], info["has_audio"]) == (360, 288, 25.0, True)


def test_grid_audio(clip):
    w = media.read_audio(clip)
    assert w.sr == 44100 and w.samples.shape[1] == 2 and w.samples.dtype == np.float32
    assert 2.9 < w.duration_s < 3.05
    assert 0.001 < np.abs(w.samples).mean() < 0.5 and np.abs(w.samples).max() <= 1.0
    m = media.read_audio(clip, sr=16000, mono=True)
    assert m.sr == 16000 and m.samples.shape[1] == 1
    assert abs(m.duration_s - w.duration_s) < 0.01


def test_mp4_decode(data_root):
    frames, t_us, fps = media.read_video(data_root / "talking_face" / "franck.mp4", stop=30)
    assert frames.shape == (30, 288, 360, 3) and fps == 24.0
    assert np.allclose(np.diff(t_us), 1e6 / 24, atol=1)


def test_image_folder_as_video(tmp_path, decoded):
    write_pngs(tmp_path / "imgs", decoded[0][:12])
    (tmp_path / "imgs" / "notes.txt").write_text("not an image")
    frames, t_us, fps = media.read_video(tmp_path / "imgs", fps=10)
    np.testing.assert_array_equal(frames, decoded[0][:12])  # PNG is lossless
    np.testing.assert_array_equal(t_us, np.arange(12) * 100000)
    assert media.video_info(tmp_path / "imgs")["n_frames"] == 12


def test_image_folder_bad_image(tmp_path, decoded):
    write_pngs(tmp_path, decoded[0][:2])
    (tmp_path / "000002.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="000002.png"):
        media.read_video(tmp_path)


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.55, 0.8, 0.97])
def test_truncated_video(tmp_path, clip, fraction):
    data = clip.read_bytes()
    bad = tmp_path / "cut.mpg"
    bad.write_bytes(data[:int(len(data) * fraction)])
    with pytest.raises(InputError, match="cut.mpg.*truncated"):
        media.read_video(bad)


def test_corrupt_video(tmp_path, clip):
    data = bytearray(clip.read_bytes())
    rng = np.random.default_rng(0)
    for i in range(20000, len(data) - 20000, 3000):
        data[i:i + 50] = rng.integers(0, 256, 50, dtype=np.uint8).tobytes()
    bad = tmp_path / "garbled.mpg"
    bad.write_bytes(bytes(data))
    warned = []
    with pytest.raises(InputError, match="garbled.mpg.*corrupt"):
        media.read_video(bad, warn=warned.append)
    assert warned and all("garbled.mpg" in m for m in warned)


def test_real_clip_with_one_damaged_frame_is_read_with_a_warning(grid_s1):
    # GRID s1 sgib8n really has one damaged frame: usable, but reported
    messages = []
    frames, _, _ = media.read_video(grid_s1 / "video" / "sgib8n.mpg", warn=messages.append)
    assert len(frames) == 75
    assert len(messages) == 1 and "sgib8n.mpg" in messages[0] and "damaged" in messages[0]


def test_not_a_video(tmp_path):
    p = tmp_path / "notes.mpg"
    p.write_text("hello\n" * 100)
    with pytest.raises(InputError, match="notes.mpg"):
        media.read_video(p)
    with pytest.raises(InputError, match="no such file"):
        media.read_video(tmp_path / "missing.mp4")


def test_video_with_no_frames(tmp_path):
    import av
    p = tmp_path / "empty.avi"  # AVI keeps a video stream that never got a frame
    with av.open(str(p), "w") as c:
        s = c.add_stream("mpeg4", rate=25)
        s.width, s.height, s.pix_fmt = 64, 64, "yuv420p"
        c.start_encoding()
    assert media.video_info(p)["width"] == 64
    with pytest.raises(InputError, match="empty.avi.*no frames"):
        media.read_video(p)


def test_file_without_audio_or_video(data_root):
    with pytest.raises(InputError, match="franck.mp4.*no audio"):
        media.read_audio(data_root / "talking_face" / "franck.mp4")
    assert not media.has_audio(data_root / "talking_face" / "franck.mp4")
    with pytest.raises(InputError, match="bobby.wav.*no video"):
        media.read_video(data_root / "speech" / "bobby.wav")
    w = media.read_audio(data_root / "speech" / "bobby.wav")
    assert w.sr == 48000 and 1.0 < w.duration_s < 1.4

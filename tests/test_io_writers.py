"""Writers (MP4 with sound, tracks, PNG) and drawing, on real GRID frames and audio."""

from __future__ import annotations

import os

import numpy as np
import pytest

from facegraph.nodes.common import Waveform, _mapping
from facegraph.nodes.io import draw, media
from facegraph.nodes.io.corpus import read_clip_landmarks, read_grid_corpus
from facegraph.nodes.io import writers as W
from facegraph.nodes.io.writers import (Mp4Writer, plot_track, read_track, write_mp4,
                                        write_png, write_track, write_track_csv)
from facegraph.runtime import InputError


@pytest.fixture(scope="session")
def grid(grid_s1):
    path = grid_s1 / "video" / "bbaf2n.mpg"
    frames, t_us, fps = media.read_video(path)
    return frames, t_us, fps, media.read_audio(path)


@pytest.fixture(scope="session")
def labels(grid_s1):
    clip = read_grid_corpus(grid_s1, clips=["bbaf2n"]).clips[0]
    return read_clip_landmarks(clip)


def _lag_corr(a, b, max_lag=2000):
    """Best correlation of b against a over lags 0..max_lag samples."""
    n = min(len(a), len(b)) - max_lag
    best = max(range(0, max_lag, 8), key=lambda k: np.dot(a[:n], b[k:k + n]))
    return best, np.corrcoef(a[:n], b[best:best + n])[0, 1]


def test_mp4_with_audio_round_trip(tmp_path, grid):
    frames, t_us, fps, audio = grid
    out = write_mp4(tmp_path / "clip.mp4", frames, fps, audio)
    info = media.video_info(out)
    assert (info["width"], info["height"], info["fps"], info["has_audio"]) == (360, 288, 25.0, True)
    back, t_back, _ = media.read_video(out)
    assert back.shape == frames.shape
    np.testing.assert_array_equal(t_back, t_us)
    assert np.abs(back.astype(int) - frames).mean() < 4  # H.264 at crf 18: close to the source
    sound = media.read_audio(out)
    assert sound.sr == 44100 and abs(sound.duration_s - audio.duration_s) < 0.05
    lag, corr = _lag_corr(audio.mono(), sound.mono())
    assert lag < 100 and corr > 0.95  # the same sound, in sync
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []  # no temp file left


def test_truncated_mp4_is_detected(tmp_path, grid):
    data = write_mp4(tmp_path / "whole.mp4", grid[0][:40], 25).read_bytes()
    assert data.find(b"moov") < data.find(b"mdat")  # faststart: the index comes first
    for fraction in (0.3, 0.9):
        (tmp_path / "cut.mp4").write_bytes(data[:int(len(data) * fraction)])
        with pytest.raises(InputError, match="cut.mp4.*truncated"):
            media.read_video(tmp_path / "cut.mp4", warn=lambda m: None)


def test_incremental_writer_streaming_audio(tmp_path, grid):
    frames, t_us, fps, audio = grid
    mono = audio.mono()
    per_frame = audio.sr // 25
    with Mp4Writer(tmp_path / "live.mp4", fps, audio_sr=audio.sr, audio_channels=1) as w:
        for k in range(len(frames)):  # one packet at a time, audio arriving alongside
            w.write(frames[k:k + 1], t_us[k:k + 1])
            w.write_audio(mono[k * per_frame:(k + 1) * per_frame])
        assert not (tmp_path / "live.mp4").exists()  # appears only when complete
    back, _, _ = media.read_video(tmp_path / "live.mp4")
    assert len(back) == 75
    sound = media.read_audio(tmp_path / "live.mp4")
    assert sound.samples.shape[1] == 1 and abs(sound.duration_s - 75 / 25) < 0.05


def test_dropped_frames_keep_time(tmp_path, grid):
    frames, t_us, fps, _ = grid
    keep = np.arange(0, 75, 3)  # a live stream that dropped two frames in three
    write_mp4(tmp_path / "gaps.mp4", frames[keep], fps, t_us=t_us[keep])
    back, t_back, _ = media.read_video(tmp_path / "gaps.mp4")
    assert len(back) == len(keep)
    np.testing.assert_allclose(t_back, t_us[keep], atol=1000)


def test_odd_size_and_resampled_audio(tmp_path, grid):
    frames, _, fps, audio = grid
    odd = np.ascontiguousarray(frames[:10, :201, :301])
    wave = Waveform(audio.mono()[::4].copy(), 11025)
    wave = Waveform(np.interp(np.arange(0, len(wave.samples), 11025 / 11111),
                              np.arange(len(wave.samples)), wave.samples).astype(np.float32), 11111)
    write_mp4(tmp_path / "odd.mp4", odd, fps, wave)  # 11111 Hz is no AAC rate: resampled
    info = media.video_info(tmp_path / "odd.mp4")
    assert (info["width"], info["height"]) == (302, 202)
    back, _, _ = media.read_video(tmp_path / "odd.mp4")
    assert np.abs(back[:, :201, :301].astype(int) - odd).mean() < 5
    assert media.read_audio(tmp_path / "odd.mp4").sr == 48000


def test_mp4_is_atomic(tmp_path, grid):
    frames = grid[0]
    target = tmp_path / "keep.mp4"
    target.write_bytes(b"previous output")
    with pytest.raises(RuntimeError):
        with Mp4Writer(target, 25) as w:
            w.write(frames[:5])
            raise RuntimeError("the run failed half-way")
    assert target.read_bytes() == b"previous output"
    assert sorted(os.listdir(tmp_path)) == ["keep.mp4"]


def test_mp4_bad_input(tmp_path, grid):
    frames = grid[0]
    with pytest.raises(InputError, match="bad.mp4.*uint8"):
        write_mp4(tmp_path / "bad.mp4", frames[:3].astype(np.float32), 25)
    with pytest.raises(InputError, match="bad.mp4.*no frames"):
        write_mp4(tmp_path / "bad.mp4", frames[:0], 25)
    with pytest.raises(InputError, match="bad.mp4.*NaN"):
        write_mp4(tmp_path / "bad.mp4", frames[:3], 25,
                  Waveform(np.full((100, 1), np.nan, np.float32), 16000))
    with Mp4Writer(tmp_path / "size.mp4", 25) as w:
        w.write(frames[:2])
        with pytest.raises(InputError, match="size changed"):
            w.write(frames[:2, :100])


@pytest.fixture
def track(labels):
    frames = sorted(labels)
    rng = np.random.default_rng(0)
    return {"landmarks": np.stack([labels[f] for f in frames]),
            "params": rng.normal(size=(len(frames), 12)),
            "timestamps_us": np.array(frames) * 40000,
            "converged": np.array([True, True, False, True, True])}


def test_track_npz_and_csv_round_trip(tmp_path, track):
    write_track(tmp_path / "t.npz", track)
    write_track_csv(tmp_path / "t.csv", track)
    for name in ("t.npz", "t.csv"):
        back = read_track(tmp_path / name)
        np.testing.assert_allclose(back["landmarks"], track["landmarks"], atol=1e-6)
        np.testing.assert_allclose(back["params"], track["params"], rtol=1e-8, atol=1e-12)
        np.testing.assert_array_equal(back["timestamps_us"], track["timestamps_us"])
        np.testing.assert_array_equal(back["converged"], track["converged"])
        assert back["landmarks"].dtype == np.float64 and back["converged"].dtype == bool
    header = (tmp_path / "t.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == ["frame", "t_us", "converged", "x0", "y0"] and header[-1] == "p11"


def test_npz_written_in_blocks_reads_back_as_np_savez_writes_it(tmp_path, track):
    """savez_blocks (what write_track uses) gives np.load the same arrays, dtypes and shapes as
    np.savez_compressed, from a memmapped float32 track (as the track writers' spill hands
    over) converted to float64 a block at a time; the memmap's pages are released as written."""
    rng = np.random.default_rng(1)
    lm = np.memmap(tmp_path / "lm.f32", np.float32, "w+", shape=(9001, 68, 2))
    lm[:] = rng.normal(200, 50, size=lm.shape)
    lm.flush()
    arrays = {"landmarks": np.asarray(np.memmap(tmp_path / "lm.f32", np.float32, "r",
                                                shape=lm.shape)),
              "converged": rng.random(9001) > 0.1, "timestamps_us": np.arange(9001) * 40000,
              "n_shape": np.int64(7), "frame_size": np.array([360, 288]),
              "empty": np.zeros((0, 3))}
    dtypes = {"landmarks": np.float64}
    with open(tmp_path / "blocks.npz", "wb") as f:
        W.savez_blocks(f, arrays, dtypes, rows=1000)
    np.savez_compressed(tmp_path / "numpy.npz", **{k: np.asarray(v, dtypes.get(k)) for k, v
                                                  in arrays.items()})
    with np.load(tmp_path / "blocks.npz", allow_pickle=False) as a, \
            np.load(tmp_path / "numpy.npz", allow_pickle=False) as b:
        assert a.files == b.files
        for k in b.files:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            np.testing.assert_array_equal(a[k], b[k])
    assert _mapping(arrays["landmarks"]) is not None and _mapping(lm[:5]) is not None
    assert _mapping(np.zeros(3)) is None
    write_track(tmp_path / "t.npz", dict(track, landmarks=track["landmarks"].astype(np.float32)))
    np.testing.assert_array_equal(read_track(tmp_path / "t.npz")["landmarks"],
                                  track["landmarks"].astype(np.float32).astype(np.float64))


def test_track_bad_input(tmp_path, track):
    with pytest.raises(InputError, match="'converged' has 4 frames"):
        write_track(tmp_path / "t.npz", dict(track, converged=track["converged"][:4]))
    with pytest.raises(InputError, match="landmarks.*shape"):
        write_track(tmp_path / "t.npz", dict(track, landmarks=track["landmarks"][:, :, 0]))
    with pytest.raises(InputError, match="needs 'landmarks' or 'params'"):
        write_track(tmp_path / "t.npz", {"converged": track["converged"]})
    np.savez(tmp_path / "evil.npz", landmarks=np.array([{"x": 1}], dtype=object))
    with pytest.raises(InputError, match="evil.npz"):  # pickled objects are refused
        read_track(tmp_path / "evil.npz")
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="x.csv.*not a track"):
        read_track(tmp_path / "x.csv")


def test_plot_track(tmp_path, track):
    def pinkish(path):  # the light red of the not-converged shading
        img = media.read_image(path).astype(int)
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        return int(np.sum((r > 230) & (g < 225) & (g > 180) & (b > 180)))

    p = plot_track(tmp_path / "plot.png", track, title="bbaf2n")
    # three panels: the similarity, the other AAM parameters (no layout given), mouth opening
    assert media.read_image(p).shape == (720, 800, 3)
    # with the layout: similarity, shape, appearance and mouth panels
    laid = plot_track(tmp_path / "laid.png", dict(track, n_shape=np.int64(5)))
    assert media.read_image(laid).shape == (940, 800, 3)
    assert W._param_panels(12, 5) == [
        ("similarity", [(0, "a"), (1, "b"), (2, "tx"), (3, "ty")]),
        ("shape", [(4, "p1"), (5, "p2"), (6, "p3"), (7, "p4"), (8, "p5")]),
        ("appearance", [(9, "lambda1"), (10, "lambda2"), (11, "lambda3")])]
    one = plot_track(tmp_path / "one.png", track, columns=[4, 5])   # chosen columns: one panel
    assert media.read_image(one).shape == (500, 800, 3)
    ok = plot_track(tmp_path / "ok.png", dict(track, converged=np.ones(5, bool)))
    assert pinkish(p) > pinkish(ok) + 200  # the lost frame is shaded
    with pytest.raises(InputError, match="columns \\[40\\]"):
        plot_track(tmp_path / "plot.png", track, columns=[0, 40])


def test_written_files_get_ordinary_permissions(tmp_path, grid, track):
    (tmp_path / "plain").write_text("x")
    plain = os.stat(tmp_path / "plain").st_mode
    write_png(tmp_path / "f.png", grid[0][0])
    write_track(tmp_path / "t.npz", track)
    write_mp4(tmp_path / "v.mp4", grid[0][:2], 25)
    for name in ("f.png", "t.npz", "v.mp4"):
        assert os.stat(tmp_path / name).st_mode == plain, name  # not mkstemp's private 0600


def test_png(tmp_path, grid):
    import cv2
    p = write_png(tmp_path / "f.png", grid[0][7])
    back = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, grid[0][7])


def test_overlay(grid, labels):
    from scipy.spatial import Delaunay
    frames = grid[0][[0, 15]]
    pts = np.stack([labels[0], labels[15]])
    tri = Delaunay(labels[0]).simplices
    before = frames.copy()
    out = draw.draw_landmarks(frames, pts, tri, color=(0, 255, 0), radius=2)
    np.testing.assert_array_equal(frames, before)  # the input is untouched
    assert out.shape == frames.shape
    changed = np.any(out != frames, axis=-1)
    x, y = np.round(pts[0, 30]).astype(int)  # nose tip: a dot centre is pure green
    assert tuple(out[0, y, x]) == (0, 255, 0)
    ys, xs = np.nonzero(changed[0])  # drawing stays on the face
    assert xs.min() >= pts[0, :, 0].min() - 4 and xs.max() <= pts[0, :, 0].max() + 4
    assert changed[0].sum() > 10 * 68  # dots and mesh lines
    nan = pts.copy()
    nan[:, 5] = np.nan  # a lost point is skipped, not drawn at (0, 0)
    assert not np.any(draw.draw_landmarks(frames, nan)[:, :3, :3] != frames[:, :3, :3])
    with pytest.raises(InputError, match="triangles refer to point"):
        draw.draw_landmarks(frames, pts[:, :10], tri)


def test_side_by_side(grid):
    left = grid[0][:3]
    right = np.ascontiguousarray(grid[0][:3, ::2, ::2])  # 180x144
    out = draw.side_by_side(left, right, gap=4)
    assert out.shape == (3, 288, 360 + 4 + 360, 3)
    np.testing.assert_array_equal(out[:, :, :360], left)
    assert np.abs(out[:, :, 364:].astype(int) - left).mean() < 8  # upscaled half-size copy
    small = draw.side_by_side(left, right, height=144)
    assert small.shape == (3, 144, 360, 3)
    with pytest.raises(InputError, match="3 left frames but 2 right"):
        draw.side_by_side(left, right[:2])

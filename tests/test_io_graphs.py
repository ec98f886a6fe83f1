"""The shipped io graphs run end to end on real GRID s1 clips: demo_stream (batch and stream
schedulers) and look_labels (labels drawn, a mouth-opening plot)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from facegraph.nodes.io.corpus import read_clip_landmarks
from facegraph.nodes.io.media import read_audio, read_video

GRAPHS = Path(__file__).resolve().parents[1] / "graphs"
CLIP = "bbaf2n"


@pytest.fixture(scope="module")
def source(grid_s1):
    frames, _, fps = read_video(grid_s1 / "video" / f"{CLIP}.mpg")
    return frames, fps, read_audio(grid_s1 / "video" / f"{CLIP}.mpg")


def halves(frames, gap=0):
    w = (frames.shape[2] - gap) // 2
    return frames[:, :, :w].astype(int), frames[:, :, w + gap:].astype(int)


@pytest.mark.parametrize("mode", ["batch", "stream"])
def test_demo_stream_writes_the_clip_twice_with_its_sound(cli, tmp_path, source, mode):
    frames, fps, audio = source
    out = tmp_path / f"demo_{mode}.mp4"
    assert cli("run", GRAPHS / "demo_stream.json", "--mode", mode, "--set", f"clip={CLIP}",
               "--set", f"out={out}") == 0
    got, _, got_fps = read_video(out)
    assert got.shape == (len(frames), frames.shape[1], 2 * frames.shape[2], 3)
    assert got_fps == pytest.approx(fps)
    left, right = halves(got)
    # both halves are the source frame (H.264 round trip: a few grey levels)
    assert np.abs(left - frames).mean() < 4 and np.abs(right - frames).mean() < 4
    sound = read_audio(out)
    dur, want = len(sound.samples) / sound.sr, len(audio.samples) / audio.sr
    assert abs(dur - want) < 0.1 and np.abs(sound.samples).max() > 0.01


def test_look_labels_draws_the_labels_beside_the_clip(cli, tmp_path, source, grid_s1):
    frames, _, _ = source
    out, png = tmp_path / "look.mp4", tmp_path / "out" / f"{CLIP}_mouth.png"
    assert cli("run", GRAPHS / "look_labels.json", "--set", f"clip={CLIP}",
               "--set", f"out={out}") == 0
    got, _, _ = read_video(out)
    assert got.shape == (len(frames), frames.shape[1], 2 * frames.shape[2] + 4, 3)
    drawn, plain = halves(got, gap=4)
    assert np.abs(plain - frames).mean() < 4
    # the drawn half differs from the clip at the labelled points, and little elsewhere
    labels = read_clip_landmarks(grid_s1 / "landmarks" / CLIP, image_size=None)
    k = sorted(labels)[0]
    x, y = np.round(labels[k]).astype(int).T
    at_points = np.abs(drawn[k, y, x] - frames[k, y, x]).sum(-1)
    assert np.median(at_points) > 60
    assert np.abs(drawn[k] - frames[k]).mean() < 6
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 5000

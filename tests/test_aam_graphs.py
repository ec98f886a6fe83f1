"""The AAM graphs (graphs/build_aam.json, track_video.json, resynthesize.json) run through the
CLI on the sample data, with a small model."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.nodes.aam import AAM
from facegraph.nodes.io.media import read_video
from facegraph.nodes.io.writers import read_track

GRAPHS = Path(__file__).resolve().parents[1] / "graphs"


def test_build_aam_graph(cli, tmp_path):
    assert cli("run", GRAPHS / "build_aam.json", "--set", "count=4",
               "--set", "out=out/model") == 0
    aam = AAM.load(tmp_path / "out" / "model")
    assert aam.manifest["n_training_frames"] == 20 and len(aam.manifest["training_clips"]) == 4


def test_track_video_graph(cli, tmp_path, grid_aam_folder, grid_s1):
    video = grid_s1 / "video" / "bgah2p.mpg"  # a held-out clip
    assert cli("run", GRAPHS / "track_video.json", "--set", f"video={video}",
               "--set", f"model={grid_aam_folder}", "--set", "out=out/t") == 0
    track = read_track(tmp_path / "out" / "t.npz")
    assert track["landmarks"].shape == (75, 68, 2) and track["converged"].all()
    assert (tmp_path / "out" / "t.csv").stat().st_size > 0
    frames, _, _ = read_video(tmp_path / "out" / "t.mp4")
    assert frames.shape == (75, 288, 360, 3)


def test_resynthesize_graph(cli, tmp_path, grid_aam_folder, grid_s1):
    video = grid_s1 / "video" / "bgah2p.mpg"
    assert cli("run", GRAPHS / "resynthesize.json", "--set", f"video={video}",
               "--set", f"model={grid_aam_folder}", "--set", "out=out/r.mp4") == 0
    frames, _, _ = read_video(tmp_path / "out" / "r.mp4")
    assert frames.shape == (75, 288, 720, 3)
    original, rendered = frames[:, :, :360].astype(float), frames[:, :, 360:].astype(float)
    assert np.abs(original - rendered).mean() < 6  # the resynthesised face matches


def test_resynthesis_is_perceptually_faithful(cli, tmp_path, grid_aam_folder, grid_s1):
    """The perceptual check: graphs/resynthesize.json on a held-out clip, scored by SSIM against
    the original frames inside the face (its labelled landmarks), so a rendering change cannot
    silently make faces worse: the mean face (no appearance parameters) or a face misplaced by
    two pixels scores clearly lower."""
    from facegraph.nodes.aam.blend import face_ssim
    from facegraph.nodes.io.corpus import read_clip_landmarks
    clip = "bgig8p"                                # held out (split_clips)
    assert cli("run", GRAPHS / "resynthesize.json", "--set", f"video={grid_s1}/video/{clip}.mpg",
               "--set", f"model={grid_aam_folder}", "--set", "out=out/r.mp4") == 0
    frames, _, _ = read_video(tmp_path / "out" / "r.mp4")
    original, rendered = frames[:, :, :360], frames[:, :, 360:]
    labels = read_clip_landmarks(grid_s1 / "landmarks" / clip)
    scores = [face_ssim(original[f], rendered[f], L) for f, L in labels.items()]
    assert min(scores) > 0.8, scores
    aam = AAM.load(grid_aam_folder)
    src, _, _ = read_video(grid_s1 / "video" / f"{clip}.mpg")
    fitted = aam.params_from_landmarks(np.stack(list(labels.values())), src[list(labels)])
    flat = fitted.copy()
    flat[:, 4 + aam.n_shape:] = 0                  # appearance 0: the mean face
    moved = fitted.copy()
    moved[:, 2:4] += 2.0                           # two pixels off
    for bad, margin in ((flat, 0.006), (moved, 0.1)):   # measured: 0.012 and 0.18 lower
        worse = aam.render(bad, background=src[list(labels)], feather=2)
        low = [face_ssim(src[f], w, L) for (f, L), w in zip(labels.items(), worse)]
        assert np.mean(low) < np.mean(scores) - margin, (low, scores)

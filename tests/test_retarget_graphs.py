"""graphs/clone_batch.json runs end to end on a real GRID s1 clip: fitted, mapped onto a target,
rendered beside the source with its sound, the mapped track written."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.nodes.geometry import procrustes_error
from facegraph.nodes.io.corpus import read_clip_landmarks
from facegraph.nodes.io.media import read_audio, read_video
from facegraph.nodes.io.writers import read_track

GRAPHS = Path(__file__).resolve().parents[1] / "graphs"


def test_clone_batch_onto_the_same_face_keeps_the_labelled_shapes(cli, tmp_path, grid_aam_folder,
                                                                  grid_s1):
    """Cloning GRID s1 onto its own model maps every shape parameter onto itself, so the
    written track has the shapes of the clip's hand labels and, as the target follows the
    performer's head (pose=follow, the default), their place in the frame too; the rendered
    half moves with the source."""
    clip, n = "bbie8n", 16
    assert cli("run", GRAPHS / "clone_batch.json", "--map", f"clip={clip}",
               "--set", f"source_model={grid_aam_folder}", "--set", f"target.face={grid_aam_folder}",
               "--set", f"src.stop={n}", "--set", f"out={tmp_path}/clone_${{clip}}.mp4",
               "--set", f"track={tmp_path}/clone_${{clip}}.npz") == 0
    frames, _, _ = read_video(tmp_path / f"clone_{clip}.mp4")
    src, _, _ = read_video(grid_s1 / "video" / f"{clip}.mpg", 0, n)
    w = src.shape[2]
    assert frames.shape == (n, src.shape[1], 2 * w, 3)
    assert np.abs(frames[:, :, :w].astype(int) - src).mean() < 4    # the source, left
    face = frames[:, :, w:].astype(float)
    assert face.std() > 20 and np.abs(np.diff(face, axis=0)).mean() > 0.05  # a moving face
    assert read_audio(tmp_path / f"clone_{clip}.mp4").sr > 0
    track = read_track(tmp_path / f"clone_{clip}.npz")
    assert track["landmarks"].shape == (n, 68, 2)
    labels = read_clip_landmarks(grid_s1 / "landmarks" / clip, image_size=None)
    keys = [k for k in sorted(labels) if k < n]
    assert len(keys) >= 2
    err = procrustes_error(track["landmarks"][keys], np.stack([labels[k] for k in keys]))
    # 0.015 measured; the mean shape of 30 clips scores 0.031 on these frames
    assert err < 0.022, f"mapped shapes differ from the labels by {err:.3f} (relative)"
    place = np.abs(track["landmarks"][keys].mean(1) - np.stack([labels[k] for k in keys]).mean(1))
    print("head centre, track vs labels (px):", place.max())
    assert place.max() < 4.0

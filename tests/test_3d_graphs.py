"""The 3D graphs (graphs/build_3d.json, graphs/preview.json) run through the CLI on the sample
data with the session's small AAM."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.nodes.aam.dense import DenseAAM
from facegraph.nodes.io.media import read_audio, read_video

GRAPHS = Path(__file__).resolve().parents[1] / "graphs"


def test_build_3d_graph(cli, tmp_path, grid_aam_folder, grid_aam, capsys):
    import json
    assert json.loads((GRAPHS / "build_3d.json").read_text())["params"]["out"].startswith("out/")
    assert cli("run", GRAPHS / "build_3d.json", "--set", f"model={grid_aam_folder}",
               "--set", "n_modes=3", "--set", "max_frames=120", "--set", "out=out/dense") == 0
    assert f"dense.path = {tmp_path / 'out' / 'dense'}" in capsys.readouterr().out  # says where
    dense = DenseAAM.load(tmp_path / "out" / "dense")
    assert dense.n_shape == grid_aam.n_shape and dense.modes3d.shape == (3, 468, 3)
    assert dense.info["nrsfm"]["fallback"] is None
    assert dense.info["p_to_c"] == "least squares over 120 training frames"


def test_build_3d_from_the_fgnet_conversation(cli, tmp_path):
    """The FGNET talking face turns his head while he talks: NRSfM on his 199 labelled frames
    recovers depth from those rotations (rigid factorisation, no generic-face start and no
    rigid fallback), and the dense model of his own face has a 3D shape of its own, not the
    generic mesh's: nose in front of the eyes, cheeks behind."""
    from facegraph.nodes.aam.dense import load_face_mesh
    from facegraph.nodes.render.mesh3d import AppearanceTexture, MeshRenderer, dense_vertices
    assert cli("run", GRAPHS / "build_3d.json", "--set", "model=fgnet",
               "--set", "corpus=data:talking_face", "--set", "out=out/fgnet_dense") == 0
    dense = DenseAAM.load(tmp_path / "out" / "fgnet_dense")
    nr = dense.info["nrsfm"]
    assert nr["fallback"] is None and nr["init"] == "rigid factorisation", nr
    assert nr["n_frames"] == 199 and nr["rotation_spread_deg_p90"] > 5
    mesh = load_face_mesh()
    z = dense.mean3d[mesh.landmark_index, 2]
    assert z[30] > z[[36, 45]].max() and z[30] > z[[0, 16]].max()      # nose tip in front
    generic = mesh.landmarks[:, 2]
    zc, gc = z - z.mean(), generic - generic.mean()
    scale = (zc @ gc) / (gc @ gc)
    assert np.sqrt(np.mean((zc - scale * gc) ** 2)) > 0.05 * zc.std()   # his own depth
    from facegraph.nodes.face import resolve_face
    aam = resolve_face("fgnet").aam
    P = np.zeros((1, aam.n_params))
    P[0, :4] = aam.default_similarity
    tex = AppearanceTexture(aam, pad=dense.uv_pad)(P[0, 4 + aam.n_shape:])
    with MeshRenderer(dense.triangles, dense.uv, size=(120, 120), yaw=40) as r:
        img = r.render(dense_vertices(dense, aam, P)[0], tex)
    assert (np.abs(img.astype(int) - (30, 30, 36)).sum(2) > 12).mean() > 0.2   # a face, turned


def test_preview_graph_offscreen_streaming(cli, tmp_path, grid_aam_folder, grid_s1):
    video = grid_s1 / "video" / "bgah2p.mpg"  # a held-out clip
    assert cli("run", GRAPHS / "preview.json", "--mode", "stream", "--set", f"video={video}",
               "--set", f"model={grid_aam_folder}", "--set", "offscreen=true",
               "--set", "out=out/p.mp4", "--set", "preview.width=320",
               "--set", "preview.height=240") == 0
    frames, _, _ = read_video(tmp_path / "out" / "p.mp4")
    assert frames.shape == (75, 240, 320, 3)
    sound = read_audio(tmp_path / "out" / "p.mp4")   # the clip's sound is in the MP4 too
    assert abs(sound.duration_s - 3.0) < 0.1 and np.abs(sound.mono()).max() > 0.05
    # a face in the middle of every frame, moving (the mouth speaks)
    centre = frames[:, 60:180, 100:220].astype(float)
    assert (centre.mean(axis=(1, 2, 3)) > 60).all()
    assert np.abs(np.diff(centre, axis=0)).mean() > 0.2


def test_preview_graph_window(cli, grid_aam_folder, grid_s1):
    from test_3d_support import Xvfb

    video = grid_s1 / "video" / "bgah2p.mpg"
    with Xvfb():
        assert cli("run", GRAPHS / "preview.json", "--set", f"video={video}",
                   "--set", f"model={grid_aam_folder}", "--set", "wait=false") == 0

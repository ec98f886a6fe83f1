"""Head motion, brows and blinks from the corpus (nodes/speech/motion.py), and the still that
follows the face (nodes/aam/blend.py), on real GRID s1 clips and their AAM tracks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facegraph.nodes.io.media import read_audio, read_video
from facegraph.nodes.speech import motion as M
from facegraph.runtime import InputError


def test_prosody_follows_the_recording(grid_s1):
    y = read_audio(grid_s1 / "video" / "bbaf2n.mpg", mono=True)
    p = M.prosody(y.mono(), y.sr, 75)
    assert p.shape == (75, 3) and p.dtype == np.float32
    words = np.loadtxt(grid_s1 / "align" / "bbaf2n.align", dtype=str)
    sil_end = int(words[0, 1]) // 1000            # the leading silence, in frames
    assert p[:sil_end - 1, 1].mean() < 0.1        # unvoiced before the first word (a breath)
    assert p[sil_end + 2:60, 1].mean() > 0.5      # mostly voiced while speaking
    assert p[:sil_end - 1, 0].mean() < p[sil_end + 2:60, 0].mean() - 1.0  # quieter
    # the same voice 20 dB quieter and resampled: the same normalised prosody
    q = M.prosody(librosa_resample(0.1 * y.mono(), y.sr, 22050), 22050, 75)
    assert np.corrcoef(p[:, 0], q[:, 0])[0, 1] > 0.97


def test_prosody_in_blocks_is_the_whole_call(grid_s1, monkeypatch):
    """prosody works a block of frames at a time (an hour at once held 2 GB of yin spectra):
    blocks of 7 frames give the numbers of one block, bit for bit, at any n_frames."""
    y = read_audio(grid_s1 / "video" / "bbaf2n.mpg")
    whole = [M.prosody(y.mono(), y.sr, n) for n in (None, 60, 90)]
    monkeypatch.setattr(M, "_PROSODY_BLOCK", 7)
    for n, ref in zip((None, 60, 90), whole):
        np.testing.assert_array_equal(M.prosody(y.mono(), y.sr, n), ref)


def librosa_resample(y, sr, to):
    import librosa
    return librosa.resample(y, orig_sr=sr, target_sr=to)


def test_blinks_are_found_in_the_tracks(grid_tracks):
    counts = [M.detect_blinks(M.eye_opening(np.asarray(tr["landmarks"])))[1]
              for tr in grid_tracks.values()]
    # GRID s1 blinks about every other second while reading; a clip is 3 s
    assert 0.3 < np.mean(counts) < 4
    flat = np.full(75, 0.3)
    flat[30:33] = 0.1
    flags, n = M.detect_blinks(flat)
    assert n == 1 and flags[29:34].all() and not flags[:28].any()
    flat[10:40] = 0.1  # a long closure is not a blink
    assert M.detect_blinks(flat)[1] == 0


def test_motion_moves_the_head_like_the_speaker(grid_aam, grid_tracks, motion_setup):
    index, audio, train, held = motion_setup
    proj = M.region_weights(grid_aam)
    rest = np.concatenate([grid_aam.default_similarity, np.zeros(grid_aam.n_params - 4)])
    ratios, eye = [], []
    for c in held:
        real = np.asarray(grid_tracks[c]["landmarks"])
        mot = index.synthesize(M.prosody(*audio[c], len(real)), seed=3)
        out = M.apply_motion(np.tile(rest, (len(real), 1)), mot, proj, n_shape=grid_aam.n_shape)
        L = grid_aam.landmarks(out)
        ratios.append(np.linalg.norm(M.head_centre(L).std(0))
                      / np.linalg.norm(M.head_centre(real).std(0)))
        eye.append(M.eye_opening(L).std() / M.eye_opening(real).std())
        assert {s[0] for s in mot["sources"]} <= set(train)        # never a held-out clip
    assert 0.4 < np.median(ratios) < 2.5
    assert np.median(eye) > 0.5
    # without motion the rest pose does not move at all
    still = M.apply_motion(np.tile(rest, (75, 1)), mot, proj, gain=0.0, n_shape=grid_aam.n_shape)
    np.testing.assert_allclose(still[:, :4], np.tile(rest[:4], (75, 1)), atol=1e-9)


def test_seeds_blinks_and_roundtrip(motion_setup, tmp_path):
    index, audio, _, held = motion_setup
    target = M.prosody(*audio[held[0]], 150)   # longer than any one recording
    a = index.synthesize(target, seed=0)
    b = index.synthesize(target, seed=1)
    assert a["pose"].shape == (150, 4) and len(a["sources"]) >= 5
    assert [s[:2] for s in a["sources"]] != [s[:2] for s in b["sources"]]   # not a fixed loop
    clips = [s[0] for s in a["sources"]]
    assert all(x != y for x, y in zip(clips, clips[1:]))    # never one recording twice in a row
    assert not index.synthesize(target, seed=0, blinks=False)["blink"].any()
    index.save(tmp_path / "m")
    again = M.MotionIndex.load(tmp_path / "m").synthesize(target, seed=0)
    np.testing.assert_allclose(again["shape"], a["shape"], atol=1e-5)
    with pytest.raises(InputError, match=r"manifest\.json: missing \(not a model folder\)"):
        M.MotionIndex.load(tmp_path)


def test_apply_motion_keeps_the_mouth(grid_aam, grid_tracks, motion_setup):
    """The upper face and pose come from the motion, the mouth from the input."""
    from facegraph.nodes.retarget.measures import mouth_opening
    index, audio, _, held = motion_setup
    c = held[0]
    speech = np.asarray(grid_tracks[c]["params"]).copy()
    speech[:, :4] = grid_aam.default_similarity
    mot = index.synthesize(M.prosody(*audio[c], len(speech)), seed=0)
    out = M.apply_motion(speech, mot, M.region_weights(grid_aam), n_shape=grid_aam.n_shape)
    before, after = grid_aam.landmarks(speech), grid_aam.landmarks(out)
    assert np.corrcoef(mouth_opening(before), mouth_opening(after))[0, 1] > 0.9
    lid_in = np.corrcoef(M.eye_opening(before), M.eye_opening(after))[0, 1]
    lid_mot = np.corrcoef(M.eye_opening(grid_aam.landmarks(
        M.apply_motion(np.tile(speech.mean(0), (len(speech), 1)), mot, M.region_weights(
            grid_aam), n_shape=grid_aam.n_shape))), M.eye_opening(after))[0, 1]
    assert lid_mot > lid_in     # the eyes now follow the recorded motion, not the input


def test_still_follows_the_face(grid_aam, grid_s1):
    from facegraph.nodes.aam.blend import StillFollower
    frames, _, _ = read_video(grid_s1 / "video" / "bbaf2n.mpg", stop=1)
    still = frames[0]
    fit = grid_aam.fit_frame(still)
    assert fit["converged"]
    f = StillFollower(still, fit["landmarks"])
    same = f.warp(fit["landmarks"])
    assert np.abs(same.astype(float) - still).mean() < 1.0           # identity where it rests
    moved = f.warp(fit["landmarks"] + (6.0, 3.0))
    box = fit["landmarks"].astype(int)
    x0, y0 = box.min(0)
    x1, y1 = box.max(0)
    # the face region now shows the still's face shifted by (6, 3) pixels ...
    a = moved[y0 + 3:y1 + 3, x0 + 6:x1 + 6].astype(float)
    b = still[y0:y1, x0:x1].astype(float)
    assert np.abs(a - b).mean() < 4 < np.abs(moved[y0:y1, x0:x1].astype(float) - b).mean()
    # ... and the frame's edge has not moved
    edge = np.ones(still.shape[:2], bool)
    edge[4:-4, 4:-4] = False
    assert np.abs(moved[edge].astype(float) - still[edge]).mean() < 1.0


def test_render_node_follows_the_still_and_matches_colour(grid_aam, grid_s1, grid_tracks):
    """Over a still, aam.render moves the still's head with the face (no doubled brows or
    chin) and keeps the frame edge; follow=false draws over the unmoved still."""
    from facegraph.nodes.aam.nodes_aam import Render
    from facegraph.runtime import Chunk, run_node
    frames, _, _ = read_video(grid_s1 / "video" / "bbaf2n.mpg", stop=1)
    params = np.asarray(grid_tracks[sorted(grid_tracks)[0]]["params"])[:20].copy()
    params[:, 2] += np.linspace(-8, 8, 20)       # the head sweeps 16 pixels sideways
    chunk = Chunk(params, (np.arange(20) * 40000).astype(np.int64), {"fps": 25.0})
    out = {}
    for follow in (True, False):
        out[follow] = run_node(Render, {"feather": 6, "follow": follow},
                               {"params": chunk, "model": grid_aam, "still": frames[0]})[
            "frames"].data
    L = grid_aam.landmarks(params)
    hair = (slice(int(L[0, :, 1].min()) - 40, int(L[0, :, 1].min()) - 5),
            slice(int(L[0, :, 0].min()), int(L[0, :, 0].max())))   # above the brows
    moving = np.abs(out[True][-1][hair].astype(float) - out[True][0][hair]).mean()
    fixed = np.abs(out[False][-1][hair].astype(float) - out[False][0][hair]).mean()
    assert moving > 3 * fixed + 2          # the hair moves with the head only when following
    edge = np.ones(frames[0].shape[:2], bool)
    edge[4:-4, 4:-4] = False
    assert np.abs(out[True][:, edge].astype(float) - frames[0][edge]).mean() < 1.0


def test_add_motion_node(grid_aam, motion_setup, grid_s1):
    from facegraph.nodes.common import Waveform
    from facegraph.nodes.speech.nodes_motion import AddMotion
    from facegraph.runtime import Chunk, InputError, run_node
    index, audio, _, held = motion_setup
    y, sr = audio[held[0]]
    rest = np.concatenate([grid_aam.default_similarity, np.zeros(grid_aam.n_params - 4)])
    chunk = Chunk(np.tile(rest, (75, 1)), (np.arange(75) * 40000).astype(np.int64), {"fps": 25})
    values = {"params": chunk, "motion": index, "audio": Waveform(y[:, None], sr),
              "model": grid_aam}
    out = run_node(AddMotion, {"seed": 2}, values)
    p = out["params"].data
    assert p.shape == (75, grid_aam.n_params) and np.ptp(p[:, 2]) > 0.5
    assert out["report"]["sources"]
    calm = run_node(AddMotion, {"seed": 2, "motion": 0.5}, values)["params"].data
    assert 0.3 < np.std(calm[:, 2]) / np.std(p[:, 2]) < 0.7
    with pytest.raises(InputError, match="connect"):
        run_node(AddMotion, {}, dict(values, motion=None))


@pytest.mark.parametrize("graph,node,kind", [
    ("text_to_face", "select", "text.unit_select"), ("lipsync", "move", "speech.add_motion"),
    ("voice_to_face", "move", "speech.add_motion"),
    ("voice_to_face_linear", "move", "speech.add_motion")])
def test_graphs_wire_the_motion_controls(graph, node, kind):
    """Every speaking-face graph passes motion, blinks and seed to the node that makes the
    motion (unit selection itself for text, speech.add_motion for a recorded voice), whose
    output is what is rendered; an out-of-range gain is a validation problem."""
    from pathlib import Path

    from facegraph.runtime import default_environment
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.validate import build_graph
    path = Path(__file__).resolve().parents[1] / "graphs" / f"{graph}.json"
    g = build_graph(load_graph_doc(path, sets=["motion=0.5", "blinks=false", "seed=7"]),
                    default_environment())
    move = g.nodes[node]
    assert move.cls.type_name == kind
    assert (move.params["motion"], move.params["blinks"], move.params["seed"]) == (0.5, False, 7)
    raw = json.loads(path.read_text())["nodes"]
    assert f"{node}.params" in [v for n in raw.values() for v in (n.get("in") or {}).values()]
    if graph == "lipsync":   # the recorded sound's prosody moves the head, not unit selection
        assert g.nodes["select"].params["whole_face"] is False
    with pytest.raises(Exception, match="motion"):
        build_graph(load_graph_doc(path, sets=["motion=9"]), default_environment())

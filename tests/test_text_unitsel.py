"""Text family, face side: visual similarity, unit selection, nodes, on real GRID s1 tracks.

The shared small AAM and its tracks of training and held-out clips (tests/conftest.py); the
clips are forced-aligned here; the index is built on the training clips only.
"""

from __future__ import annotations

import numpy as np
import pytest

from facegraph.nodes.common import split_clips
from facegraph.nodes.text import align as A
from facegraph.nodes.text import espeak as E
from facegraph.nodes.text.nodes_text import BuildUnits, TrackOut, UnitSelect
from facegraph.nodes.text.phones import PHONE_INDEX, PHONES
from facegraph.nodes.text.unitsel import UnitIndex, build_units
from facegraph.runtime import InputError, RunContext, run_node

@pytest.fixture(scope="session")
def text_corpus(grid_s1, grid_aam, grid_tracks):
    """(aam, tracks, alignment, train clips, held-out clips) on real GRID s1 data: the shared
    small model and its tracks (conftest), the clips forced-aligned here."""
    train = [c for c in sorted(grid_tracks) if c not in set(split_clips(
        A.grid_clips(grid_s1))[1])]
    held = [c for c in sorted(grid_tracks) if c not in set(train)]
    alignment = A.align_corpus(grid_s1, train + held)
    return grid_aam, grid_tracks, alignment, train, held


@pytest.fixture(scope="session")
def units(text_corpus):
    aam, tracks, alignment, train, _ = text_corpus
    return build_units(aam, tracks, alignment, train)


def test_similarity_matrix_table_and_visemes(units):
    s = units.similarity_
    rep = units.similarity_report(n_visemes=8)
    # every phone with at least 3 instances has a row
    assert set(rep["phones"]) == {p for p in PHONES if units.counts_[PHONE_INDEX[p]] >= 3}
    present = [PHONE_INDEX[p] for p in rep["phones"]]
    sub = s[np.ix_(present, present)]
    assert np.all(np.isfinite(sub)) and sub.min() >= 0 and sub.max() <= 1
    assert np.allclose(np.diag(sub), 1) and np.allclose(sub, sub.T)
    assert len(rep["table"]) == len(present)
    assert all(len(row["similar"]) == 3 for row in rep["table"])
    assert sorted(p for g in rep["visemes"] for p in g) == sorted(rep["phones"])
    assert len(rep["visemes"]) == 8
    assert isinstance(rep["pbm_together"], bool)
    # phones GRID never says have no row
    assert not units.present("ZH") and "ZH" not in rep["phones"]


def test_heldout_synthesis_follows_the_tracked_mouth(text_corpus, units):
    aam, tracks, alignment, _, held = text_corpus
    # the shape mode that moves the lips most (iBUG points 48-67): the mouth opening
    modes = aam.shape_modes.reshape(aam.n_shape, -1, 2)
    j = 4 + int(np.argmax((modes[:, 48:68] ** 2).sum(axis=(1, 2))))
    rs = []
    for c in [c for c in held if c in alignment["clips"]]:
        synth, rep = units.synthesize(alignment["clips"][c], k=3, context=1)
        real = np.asarray(tracks[c]["params"])
        T = min(len(real), len(synth))
        assert abs(len(synth) - len(real)) <= 2
        assert np.allclose(synth[:, :4], aam.default_similarity)
        rs.append(np.corrcoef(real[:T, j], synth[:T, j])[0, 1])
    # the synthesised mouth opening follows the tracked one of clips the index never saw
    assert np.mean(rs) > 0.4, rs


def test_unit_selection_carries_the_whole_face_of_its_recordings(text_corpus, units):
    """Head pose, brows, eyes and blinks run on from the recordings of selected instances,
    carried over several phones: the head moves (about as much as the speaker's on unseen
    clips, in steps like his), the eyes too, the mouth stays the k-instance average, the
    pieces of a long track join up, seeds give other performances and the controls work."""
    from facegraph.nodes.retarget.measures import mouth_opening
    from facegraph.nodes.speech import motion as M
    aam, tracks, alignment, _, held = text_corpus
    head, eye, step, run_s = [], [], [], []
    for i, c in enumerate(c for c in held if c in alignment["clips"]):
        tr = alignment["clips"][c]
        path = units.motion_path(tr, seed=i)
        sel = units.select(np.array([PHONE_INDEX[units.backoff(p)] for p in tr["phone"]]),
                           np.subtract(tr["end_s"], tr["start_s"]), k=12)
        first = units.runs(tr, path)
        starts = np.unique(first)
        assert all(path[f] in sel[f] for f in starts)   # each run starts on a selected one
        ends = [np.flatnonzero(first == f).max() for f in starts]
        run_s.append(np.mean(np.take(tr["end_s"], ends) - np.take(tr["start_s"], starts)))
        moving, _ = units.synthesize(tr, path=path)
        plain, _ = units.synthesize(tr)
        L, real = aam.landmarks(moving), np.asarray(tracks[c]["landmarks"])
        head.append(np.linalg.norm(M.head_centre(L).std(0))
                    / np.linalg.norm(M.head_centre(real).std(0)))
        eye.append(M.eye_opening(L).std() / M.eye_opening(real).std())
        step.append(np.linalg.norm(np.diff(M.head_centre(L), axis=0), axis=1).mean()
                    / np.linalg.norm(np.diff(M.head_centre(real), axis=0), axis=1).mean())
        assert np.corrcoef(mouth_opening(L), mouth_opening(aam.landmarks(plain)))[0, 1] > 0.9
    assert 0.4 < np.median(head) < 2.5, head
    assert np.median(eye) > 0.6, eye
    assert np.mean(run_s) > 0.5, run_s    # recordings run on over several phones
    assert 0.6 < np.median(step) < 1.6, step     # not jittery
    _, tr = E.synthesize("place green with q nine soon please")
    path = units.motion_path(tr, seed=0)
    whole, _ = units.synthesize(tr, path=path)
    pieces = np.vstack([units.synthesize(tr, path=path, frame_range=(f, f + 17))[0]
                        for f in range(0, len(whole), 17)])
    np.testing.assert_allclose(pieces, whole, atol=1e-9)
    assert not np.array_equal(path, units.motion_path(tr, seed=1))
    still, _ = units.synthesize(tr, path=path, motion=0.0)
    np.testing.assert_allclose(still[:, :4], np.tile(aam.default_similarity, (len(still), 1)),
                               atol=1e-9)
    assert np.std(whole[:, 2]) > 1e-3
    calm = units.motion_path(tr, seed=0, blinks=False)
    cum = np.r_[0, np.cumsum(units.blink_)]
    g = units.clip_start_[units.inst_clip_[calm]]
    f0 = g + np.round(units.inst_t0_[calm] * units.fps).astype(int)
    f1 = g + np.ceil(units.inst_t1_[calm] * units.fps).astype(int)
    assert np.mean(cum[f1] > cum[f0]) < 0.2    # instances without a blink where there are
    with pytest.raises(InputError, match="motion path"):
        units.synthesize(tr, path=path[:-1])


def test_whole_face_runs_play_the_recorded_frames(grid_s1, text_corpus, units):
    """Inside a run the head pose is the recording's own at a whole frame (not resampled
    between frames, which half-closed blinks of a frame or two), and the blinks that the
    runs play come out in the face: on the held-out transcripts spoken by espeak-ng, the
    synthesised faces blink at least half as often as the recordings they play do."""
    from facegraph.nodes.io.corpus import read_grid_corpus
    from facegraph.nodes.speech import motion as M
    aam, _, _, _, held = text_corpus
    said = {c.name: c.transcript for c in read_grid_corpus(grid_s1).clips}
    played = shown = 0
    for i, c in enumerate(held):
        _, tr = E.synthesize(said[c])
        path = units.motion_path(tr, seed=i)
        out, _ = units.synthesize(tr, path=path, smoothing=0.1)
        ts, te = np.asarray(tr["start_s"]), np.asarray(tr["end_s"])
        first = units.runs(tr, path)
        t = np.arange(len(out)) / units.fps
        ph = np.clip(np.searchsorted(te, t, side="right"), 0, len(te) - 1)
        f = first[ph]
        # frames of one run, more than the cross-fade away from its joins
        start_t = ts[f]
        end_t = np.array([te[np.flatnonzero(first == r).max()] for r in f])
        inner = (t > start_t + 0.15) & (t < end_t - 0.15)
        rec = units.inst_clip_[path[f]]
        pos = (units.inst_t0_[path[f]] - start_t + t) * units.fps
        g = units.clip_start_[rec] + np.round(pos).astype(int)
        want = M.compose_pose(units.default_similarity_, units.pose_[g])
        np.testing.assert_allclose(out[inner, :4], want[inner], atol=1e-6)
        # the recorded blinks these frames play, against the blinks of the face shown
        b = units.blink_[g]
        played += int(np.sum(np.diff(np.r_[0, b.astype(int)]) == 1))
        shown += M.detect_blinks(M.eye_opening(aam.landmarks(out)))[1]
    assert played > 0 and shown >= 0.5 * played, (shown, played)


def test_missing_phone_backs_off_and_is_reported(units):
    track = {"phone": ["SIL", "ZH", "OY", "SIL"], "start_s": [0, 0.2, 0.3, 0.5],
             "end_s": [0.2, 0.3, 0.5, 0.8]}
    params, rep = units.synthesize(track)
    assert set(rep["backoff"]) == {"ZH", "OY"}
    assert all(units.present(q) for q in rep["backoff"].values())
    assert params.shape == (20, 4 + units.n_shape_ + units.n_app_)
    assert np.all(np.isfinite(params))


def test_smoothing_reduces_jumps_at_joins(units):
    _, tr = E.synthesize("place green with q nine soon")
    hard, _ = units.synthesize(tr, smoothing=0.0)
    soft, _ = units.synthesize(tr, smoothing=0.1)
    jump = lambda x: np.abs(np.diff(x[:, 4:4 + units.n_shape_], axis=0)).max(axis=1).mean()
    assert jump(soft) < jump(hard)
    k1, _ = units.synthesize(tr, k=1)
    assert not np.allclose(k1, soft)


def _other_kind(folder):
    from facegraph.runtime.models import write_model
    return write_model(folder, "voice_network", 2, fields={})


def test_save_load_roundtrip(units, tmp_path):
    _, tr = E.synthesize("bin red")
    units.save(tmp_path / "u")
    again = UnitIndex.load(tmp_path / "u")
    assert np.allclose(units.synthesize(tr)[0], again.synthesize(tr)[0])
    path = units.motion_path(tr, seed=3)
    assert np.array_equal(path, again.motion_path(tr, seed=3))
    assert np.allclose(units.synthesize(tr, path=path)[0], again.synthesize(tr, path=path)[0])
    with pytest.raises(InputError, match=r"manifest\.json: missing \(not a model folder\)"):
        UnitIndex.load(tmp_path)
    with pytest.raises(InputError, match="field 'kind' is 'voice_network', expected a "
                                         "'unit_index' model"):
        UnitIndex.load(_other_kind(tmp_path / "other"))


def test_nodes_build_select_and_track(text_corpus, tmp_path):
    aam, tracks, alignment, train, held = text_corpus
    out = run_node(BuildUnits, {"split": "all", "n_visemes": 6},
                   {"model": aam, "tracks": {c: tracks[c] for c in train},
                    "alignment": alignment})
    units, simrep = out["units"], out["similarity"]
    assert len(simrep["visemes"]) == 6
    # a long text in pieces: same frames as one piece, progress reported
    _, tr = E.synthesize("Set white by a one again. " * 6, piece_chars=60)
    events = []
    ctx = RunContext(node_id="sel", emit=lambda n, **kw: events.append((n, kw)))
    a = run_node(UnitSelect, {"piece_s": 2.0}, {"phones": tr, "units": units, "model": aam},
                 ctx=ctx)
    b = run_node(UnitSelect, {"piece_s": 100.0}, {"phones": tr, "units": units})
    assert np.allclose(a["params"].data, b["params"].data)
    assert sum(n == "progress" for n, _ in events) >= 5
    assert a["params"].meta["frame_size"] == tuple(aam.frame_size)
    assert np.all(np.diff(a["params"].t_us) == 40000)
    # the track NPZ, read back
    from facegraph.nodes.io.writers import read_track
    chunk = a["params"]
    run_node(TrackOut, {"path": str(tmp_path / "t.npz")}, {"params": chunk, "model": aam})
    got = read_track(tmp_path / "t.npz")
    assert got["landmarks"].shape == (len(chunk), aam.n_points, 2)
    assert np.allclose(got["params"], chunk.data)
    assert run_node(TrackOut, {"path": None}, {"params": chunk, "model": aam})["path"] is None
    with pytest.raises(InputError, match="empty"):
        run_node(UnitSelect, {}, {"phones": {"phone": [], "start_s": [], "end_s": []},
                                  "units": units})
    with pytest.raises(InputError, match="ARPAbet"):
        units.synthesize({"phone": ["XX"], "start_s": [0.0], "end_s": [0.1]})


def test_lipsync_path_and_data_visemes(text_corpus, units, data_root, tmp_path):
    """A user's recording (CMU ARCTIC, not GRID) + transcript -> phones -> trajectory as long
    as the recording; its timeline with the learned visemes."""
    import json

    from facegraph.nodes.io.media import read_audio
    from facegraph.nodes.text.nodes_text import Align, ExportTimeline
    aam = text_corpus[0]
    wav = read_audio(data_root / "speech" / "arctic_a0009.wav")
    ph = run_node(Align, {"transcript": "He turned sharply, and faced Gregson across the "
                                        "table."}, {"audio": wav})["phones"]
    # the ARCTIC label file puts HH at 0.13 s
    assert ph["phone"][1] == "HH" and abs(ph["start_s"][1] - 0.13) < 0.05
    out = run_node(UnitSelect, {}, {"phones": ph, "units": units, "model": aam})
    assert abs(len(out["params"]) / 25.0 - wav.duration_s) < 0.1
    rep = units.similarity_report(n_visemes=6)
    paths = run_node(ExportTimeline, {"path": str(tmp_path / "lip"), "visemes": "data"},
                     {"phones": ph, "similarity": rep})["paths"]
    cues = json.loads(open(paths[0]).read())["mouthCues"]
    assert {c["value"] for c in cues} <= {f"V{i}" for i in range(1, 7)} | set(PHONES)
    assert cues[-1]["end"] == pytest.approx(ph["end_s"][-1], abs=1e-3)


def test_articulation_gain_restores_the_mouth_range(text_corpus, units, tmp_path):
    """Averaging k instances shrinks the mouth's movement; the gain fitted on the index's own
    clips (each synthesised without its own instances) brings held-out clips' inner-lip range
    back towards the tracked one without changing the correlation."""
    from facegraph.nodes.retarget.measures import mouth_opening, pearson
    aam, tracks, alignment, _, held = text_corpus
    assert 1.0 < float(units.articulation_) <= 2.0
    ratio, corr = {}, {}
    for g in (1.0, None):
        sd, r = [], []
        for c in [c for c in held if c in alignment["clips"]]:
            synth, _ = units.synthesize(alignment["clips"][c], articulation=g)
            m = mouth_opening(aam.landmarks(synth))
            real = mouth_opening(np.asarray(tracks[c]["landmarks"]))
            n = min(len(m), len(real))
            sd.append((m[:n].std(), real[:n].std()))
            r.append(pearson(m[:n], real[:n]))
        sd = np.asarray(sd)
        ratio[g], corr[g] = sd[:, 0].mean() / sd[:, 1].mean(), np.mean(r)
    assert abs(ratio[None] - 1) < abs(ratio[1.0] - 1), ratio
    assert abs(corr[None] - corr[1.0]) < 0.02, corr
    units.save(tmp_path / "u")
    assert float(UnitIndex.load(tmp_path / "u").articulation_) == float(units.articulation_)

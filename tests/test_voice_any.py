"""Voice maps for any voice (issue 14): vocal-tract-length warped MFCCs as training
augmentation, validation by recording, and the silence floor; on real GRID s1 audio and tracks."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from facegraph.nodes.audio import features as F
from facegraph.nodes.common import split_clips
from facegraph.nodes.io.media import read_audio
from facegraph.nodes.speech.common import SilenceFloor, corpus_features, warped_features
from facegraph.nodes.speech.linear import train_linear_map
from facegraph.nodes.speech.network import train_voice_network
from facegraph.nodes.speech.nodes_network import TrainNetwork
from facegraph.runtime import InputError, run_node

SR = 16000


def _vowel(f0=120.0, formants=(700.0, 1200.0, 2600.0), sr=SR, seconds=1.0):
    """A steady vowel (impulse train through resonators): the source-filter model."""
    src = np.zeros(int(sr * seconds))
    src[::int(sr / f0)] = 1.0
    y = src
    for f in formants:
        r, th = np.exp(-np.pi * 80.0 / sr), 2 * np.pi * f / sr
        y = scipy.signal.lfilter([1 - r], [1.0, -2 * r * np.cos(th), r * r], y)
    return (0.5 * y / np.abs(y).max()).astype(np.float32)


def test_mfcc_warp_is_a_shorter_vocal_tract():
    """MFCCs with ``warp=w`` of a vowel match the plain MFCCs of the same vowel with every
    frequency (formants and pitch) really scaled by w, and not the original's."""
    y = _vowel()
    frames = F.frame_audio(y, SR, n_frames=20)[5:15]
    np.testing.assert_array_equal(F.mfcc(frames, SR, warp=1.0), F.mfcc(frames, SR))
    w = 1.2
    higher = _vowel(f0=120.0 * w, formants=(700.0 * w, 1200.0 * w, 2600.0 * w))
    real = F.mfcc(F.frame_audio(higher, SR, n_frames=20)[5:15], SR)[:, 1:].mean(0)
    warped = F.mfcc(frames, SR, warp=w)[:, 1:].mean(0)
    plain = F.mfcc(frames, SR)[:, 1:].mean(0)
    assert np.linalg.norm(warped - real) < 0.5 * np.linalg.norm(plain - real)
    with pytest.raises(InputError, match="warp"):
        F.mfcc(frames, SR, warp=0)


def test_silence_floor_on_real_features(grid_corpus):
    clip = grid_corpus.clips[0]
    f = F.clip_features(clip.video, "mfcc", n_frames=75).astype(np.float64)
    floor = SilenceFloor(0, quantile=0.1).fit(f)
    quiet = f[:, 0] < floor.floor_
    assert 0 < quiet.sum() < 20
    out = floor.transform(f)
    np.testing.assert_array_equal(out[~quiet], f[~quiet])
    np.testing.assert_allclose(out[quiet], np.broadcast_to(floor.row_, out[quiet].shape))
    # digital silence reads as the recording's own quietest frames
    silent = F.clip_features((np.zeros(3 * SR, np.float32), SR), "mfcc")
    assert silent[0, 0] < f[:, 0].min()
    np.testing.assert_allclose(floor.transform(silent)[0], floor.row_)
    # context-stacked rows: each frame floored on its own
    stacked = np.concatenate([f, silent[:75].astype(np.float64)], axis=1)
    both = floor.transform(stacked)
    np.testing.assert_array_equal(both[:, :13], out)
    np.testing.assert_allclose(both[:, 13:], np.broadcast_to(floor.row_, (75, 13)))
    assert SilenceFloor(None).fit(f).transform(silent) is not None
    with pytest.raises(InputError, match="13 features"):
        floor.transform(f[:, :5])


def _opening(aam, params):
    lm = aam.landmarks(params)
    return np.linalg.norm(lm[:, 66] - lm[:, 62], axis=1)


def test_linear_map_rests_in_digital_silence(grid_aam, grid_tracks, grid_corpus):
    """Digital silence after real speech (quieter than anything in GRID) rests the mouth as
    the speaker's own trailing silence does, instead of extrapolating the regression."""
    names = sorted(set(grid_tracks) & set(grid_corpus.names()))
    train, held = split_clips(names)
    feats = corpus_features(grid_corpus, "mfcc", clips=names,
                            n_frames={c: len(grid_tracks[c]["params"]) for c in names})
    lin = train_linear_map(feats, grid_tracks, train, aam=grid_aam, context=4, n_components=5)
    off = train_linear_map(feats, grid_tracks, train, aam=grid_aam, context=4, n_components=5)
    off.silence_column = None
    del off.silence_
    by = {c.name: c for c in grid_corpus.clips}
    excess, excess_off = [], []
    for c in held:
        y = read_audio(by[c].video).mono()
        y = F.to_mono((np.concatenate([y, np.zeros(44100 * 1, np.float32)]), 44100), SR)
        T = len(grid_tracks[c]["params"])
        f = F.frame_features(F.frame_audio(y, SR, n_frames=T + 25), "mfcc", sr=SR)
        real = _opening(grid_aam, grid_tracks[c]["params"])
        for model, out in ((lin, excess), (off, excess_off)):
            p = _opening(grid_aam, model.predict_params(f))
            out.append((p[T + 6:].mean() - real[-5:].mean()) / real.std())
    print("digital silence: opening minus trailing-silence opening (sd):",
          np.round(excess, 2), "without the floor:", np.round(excess_off, 2))
    assert np.abs(excess).mean() < 0.5
    assert np.abs(excess).mean() < np.abs(excess_off).mean()


def test_warped_copies_train_together(grid_aam, grid_tracks, grid_corpus):
    names = sorted(set(grid_tracks) & set(grid_corpus.names()))
    train = split_clips(names)[0]
    n_frames = {c: len(grid_tracks[c]["params"]) for c in train}
    feats = corpus_features(grid_corpus, "mfcc", clips=train, n_frames=n_frames)
    aug = warped_features(grid_corpus, "mfcc", [1.0, 1.1], clips=train, n_frames=n_frames)
    assert list(aug) == ["warp1.1"]
    c0 = train[0]
    assert aug["warp1.1"][c0].shape == feats[c0].shape
    assert not np.allclose(aug["warp1.1"][c0], feats[c0])
    assert warped_features(grid_corpus, "lpc", [1.1], clips=train) == {}
    with pytest.raises(InputError, match="warps"):
        warped_features(grid_corpus, "mfcc", [0], clips=train)
    net = train_voice_network(feats, grid_tracks, train, aam=grid_aam, augmented=aug,
                              hidden=3, context=1, max_iter=30, validation_fraction=0.2)
    # clip i and its warped copy are rows 2i and 2i + 1: held back (or fitted) together
    val = set(net.val_clips_)
    assert val and all((i ^ 1) in val for i in val)
    assert len(val) == 2 * round(0.2 * len(train))
    assert net.meta["augmented"] == ["warp1.1"]
    assert net.silence_column == 0 and np.isfinite(net.silence_.floor_)


def test_train_node_warps(grid_aam, grid_tracks, grid_corpus, tmp_path):
    out = run_node(TrainNetwork, {"hidden": 3, "context": 1, "max_iter": 20,
                                  "warps": [0.9, 1.0], "out": str(tmp_path / "net")},
                   {"corpus": grid_corpus, "tracks": grid_tracks, "model": grid_aam})
    net = out["network"]
    assert net.meta["augmented"] == ["warp0.9"]
    from facegraph.nodes.speech.network import VoiceNetwork
    back = VoiceNetwork.load(tmp_path / "net")
    silent = F.clip_features((np.zeros(SR, np.float32), SR), "mfcc")
    np.testing.assert_array_equal(back.predict(silent), net.predict(silent))
    assert back.silence_.floor_ == net.silence_.floor_


# ------------------------------------------------------------------------------------------
# recognised phones as speaker-independent inputs
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def heard(grid_tracks, grid_corpus):
    """The phones recognised in the tracked training clips (text.recognise_corpus), and in one
    held-out clip through text.align without a transcript, as voice_to_face wires them."""
    from facegraph.nodes.text.nodes_text import Align, RecogniseCorpus
    train, held = split_clips(sorted(set(grid_tracks) & set(grid_corpus.names())))
    out = run_node(RecogniseCorpus, {"clips": train, "split": "all"},
                   {"corpus": grid_corpus})["alignment"]
    clip = next(c for c in grid_corpus.clips if c.name == held[0])
    track = run_node(Align, {"transcript": None}, {"audio": read_audio(clip.video)})["phones"]
    return {"alignment": out, "train": train, "clip": clip, "track": track}


def test_phone_features_of_recognised_phones(heard):
    from facegraph.nodes.speech.common import PHONE_CLASSES, phone_features, with_phones
    al = heard["alignment"]
    assert sorted(al["clips"]) == sorted(heard["train"]) and al["failed"] == []
    track = heard["track"]
    assert track["recognised"] and len(track["phone"]) > 5
    t = np.arange(75) / 25.0
    f = phone_features(track, t)
    assert f.shape == (75, len(PHONE_CLASSES)) and f.dtype == np.float32
    np.testing.assert_allclose(f.sum(1), 1.0, atol=1e-6)   # the track covers the whole clip
    # the rest class in the clip's leading silence, some speech class in its middle
    rest = PHONE_CLASSES.index("X")
    assert f[0, rest] == 1.0 and f[30:45, rest].mean() < 0.5
    # a frame's window straddling two phones splits between their classes
    assert ((f > 0).sum(1) > 1).any()
    # instants past the ends read the first and last phones (a stream's edge padding)
    np.testing.assert_array_equal(phone_features(track, [-0.2, 99.0]), f[[0, -1]])
    feats = F.clip_features(heard["clip"].video, "mfcc", n_frames=75)
    both = with_phones(feats, track)
    assert both.shape == (75, 13 + len(PHONE_CLASSES))
    np.testing.assert_array_equal(both[:, :13], feats)


def test_network_with_phones_through_its_nodes(heard, grid_aam, grid_tracks, grid_corpus,
                                               tmp_path):
    """speech.train_network with recognised phones; speech.map_network needs the recording's
    phones, gives what the library gives, and the same in a stream as in batch."""
    from facegraph.nodes.speech.network import VoiceNetwork, predict_params
    from facegraph.nodes.speech.nodes_network import MapNetwork
    from facegraph.runtime import Chunk, default_environment
    from facegraph.runtime.batch import BatchScheduler
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph

    folder = tmp_path / "net"
    net = run_node(TrainNetwork, {"hidden": 3, "context": 2, "max_iter": 30, "warps": [],
                                  "out": str(folder)},
                   {"corpus": grid_corpus, "tracks": grid_tracks, "model": grid_aam,
                    "phones": heard["alignment"]})["network"]
    assert net.meta["phone_classes"] == list("ABCDEFGHX")
    assert net.n_features_in_ == 13 + 9
    assert VoiceNetwork.load(folder).meta["phone_classes"] == net.meta["phone_classes"]
    clip, track = heard["clip"], heard["track"]
    feats = F.clip_features(clip.video, "mfcc", n_frames=75)
    chunk = Chunk(feats, np.arange(75) * 40000, {"kind": "mfcc"})
    with pytest.raises(InputError, match="speech.map_network: .*recognised phones"):
        run_node(MapNetwork, {"context": 2}, {"features": chunk, "network": net})
    with pytest.raises(InputError, match="recognised phones"):
        predict_params(net, feats)
    out = run_node(MapNetwork, {"context": 2},
                   {"features": chunk, "network": net, "phones": track})["params"].data
    np.testing.assert_allclose(out, predict_params(net, feats, phones=track), atol=1e-9)
    # the phones matter: another clip's phones move the face differently
    other = heard["alignment"]["clips"][heard["train"][0]]
    assert not np.allclose(predict_params(net, feats, phones=other), out)
    # a stream in small chunks (phones at each row's instant, edge padding) = batch
    def doc(out):
        return {"facegraph": 1, "name": "voice_phones", "nodes": {
        "audio": {"type": "io.read_audio", "params": {"path": str(clip.video)}},
        "net": {"type": "speech.load_network", "params": {"path": str(folder)}},
        "phones": {"type": "text.align", "in": {"audio": "audio.audio"},
                   "params": {"transcript": None}},
        "frames": {"type": "audio.frames", "in": {"audio": "audio.audio"}},
        "mfcc": {"type": "audio.mfcc", "in": {"blocks": "frames.blocks"}},
        "map": {"type": "speech.map_network", "params": {"context": 2},
                "in": {"features": "mfcc.features", "network": "net.network",
                       "phones": "phones.phones"}},
        "track": {"type": "io.write_track", "in": {"params": "map.params"},
                  "params": {"path": str(out)}}}}
    env = default_environment()
    got = {}
    for mode, sched in (("batch", BatchScheduler(env, use_cache=False)),
                        ("stream", StreamScheduler(env, use_cache=False, max_in_flight=2))):
        path = tmp_path / f"{mode}.npz"
        sched.run(build_graph(load_graph_doc(doc(path)), env))
        with np.load(path, allow_pickle=False) as z:
            got[mode] = z["params"]
    np.testing.assert_allclose(got["stream"], got["batch"], atol=1e-9)
    np.testing.assert_allclose(got["batch"], predict_params(net, feats, phones=track),
                               atol=1e-9)

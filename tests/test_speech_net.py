"""The voice network (issue 7) on real GRID s1 audio and AAM tracks.

Small sizes so it runs in CI: the ``grid_aam`` / ``grid_tracks`` fixtures (a model from 40
training clips, its tracks of 24 training and 6 held-out clips), extended with that model's
tracks of the first 80 training clips and all 30 held-out clips (about 40 s), and issue 7's
network (10 hidden units, 6 frames of context, no warped copies: the node's default of 20 units
over 5 warped copies trains 10x longer; tests/test_voice_any.py covers the copies).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io.wavfile

from facegraph.nodes.audio import clip_features
from facegraph.nodes.common import Waveform, split_clips
from facegraph.nodes.io.corpus import read_grid_corpus
from facegraph.nodes.io.media import read_audio
from facegraph.nodes.speech.common import corpus_features, evaluate_clips
from facegraph.nodes.speech.linear import train_linear_map
from facegraph.nodes.speech.nodes_linear import DEFAULT_COMPONENTS as LINEAR_COMPONENTS
from facegraph.nodes.speech.nodes_linear import DEFAULT_CONTEXT as LINEAR_CONTEXT
from facegraph.nodes.speech.network import VoiceNetwork, predict_params, train_voice_network
from facegraph.nodes.speech.nodes_network import LoadNetwork, MapNetwork, TrainNetwork
from facegraph.runtime import Chunk, InputError, default_environment, run_node

H, C = 10, 6   # issue 7's defaults (docs/speech_network.md)
N_TRAIN = 80   # training clips: the study shows the network needs about this many to beat
#                the linear map (below 40 the linear map is better); grid_tracks has 24


@pytest.fixture(scope="session")
def voice(grid_aam, grid_tracks, grid_corpus, tmp_path_factory):
    """Features, tracks, train/held-out clip lists for the tests: grid_tracks, plus grid_aam's
    tracks of more training clips (up to N_TRAIN) and of all 30 held-out clips."""
    from facegraph.nodes.aam import track_corpus
    corpus = grid_corpus
    train_all, heldout = split_clips(corpus.names())
    extra = [c for c in train_all[:N_TRAIN] + heldout if c not in grid_tracks]
    tracks = dict(grid_tracks)
    tracks.update(track_corpus(grid_aam, corpus, extra))
    heldout_all = set(heldout)
    names = sorted(set(tracks) & set(corpus.names()))
    train = [n for n in names if n not in heldout_all]
    held = [n for n in names if n in heldout_all]
    assert len(train) == N_TRAIN and len(held) == 30, (len(train), len(held))
    feats = corpus_features(corpus, "mfcc", clips=names,
                            n_frames={c: len(tracks[c]["params"]) for c in names},
                            cache_dir=tmp_path_factory.mktemp("features"))
    return {"aam": grid_aam, "tracks": tracks, "feats": feats, "train": train,
            "held": held, "corpus": corpus}


@pytest.fixture(scope="session")
def net(voice):
    return train_voice_network(voice["feats"], voice["tracks"], voice["train"],
                               aam=voice["aam"], hidden=H, context=C, random_state=0)


@pytest.fixture(scope="session")
def net_folder(net, tmp_path_factory):
    folder = tmp_path_factory.mktemp("models") / "voice_net"
    net.save(folder)
    return folder


def _predict(model, feats, clips):
    f = getattr(model, "predict_clip", None) or model.predict
    return {c: f(feats[c]) for c in clips}


def test_network_beats_linear_map_on_heldout(voice, net):
    """A real measured comparison on held-out clips never used for training."""
    feats, tracks, held = voice["feats"], voice["tracks"], voice["held"]
    lin = train_linear_map(feats, tracks, voice["train"], aam=voice["aam"],
                           context=LINEAR_CONTEXT, n_components=LINEAR_COMPONENTS)
    r_net = evaluate_clips(_predict(net, feats, held), tracks, held)
    r_lin = evaluate_clips(_predict(lin, feats, held), tracks, held)
    print(f"held-out corr: network {r_net['corr']:.3f}, linear {r_lin['corr']:.3f}; "
          f"articulation: network {r_net['articulation']:.3f}, "
          f"linear {r_lin['articulation']:.3f}")
    assert r_net["corr"] > r_lin["corr"]
    assert r_net["corr"] > 0.3
    # the articulation gain (from validation clips) moves the face more, same correlation
    gain = net.gain_.copy()
    try:
        net.gain_ = np.ones_like(gain)
        r_raw = evaluate_clips(_predict(net, feats, held), tracks, held)
    finally:
        net.gain_ = gain
    assert gain.min() >= 1 and gain.max() > 1
    assert r_net["articulation"] > r_raw["articulation"]
    assert abs(r_net["corr"] - r_raw["corr"]) < 0.02
    # without the gain (the least-squares output) it beats predicting the training mean
    train_mean = np.concatenate([tracks[c]["params"][:, 4:] for c in voice["train"]]).mean(0)
    net.gain_ = np.ones_like(gain)
    try:
        r_base = evaluate_clips(_predict(net, feats, held), tracks, held,
                                baseline_mean=train_mean)
    finally:
        net.gain_ = gain
    assert r_base["rmse"] < r_base["baseline_rmse"]


def test_training_is_reproducible_with_a_seed(voice, net):
    again = train_voice_network(voice["feats"], voice["tracks"], voice["train"],
                                aam=voice["aam"], hidden=H, context=C, random_state=0)
    for k in ("W1_", "b1_", "W2_", "b2_", "gain_"):
        np.testing.assert_array_equal(getattr(net, k), getattr(again, k))
    other = train_voice_network(voice["feats"], voice["tracks"], voice["train"],
                                aam=voice["aam"], hidden=H, context=C, random_state=1)
    assert not np.allclose(net.W1_, other.W1_)
    assert net.val_clips_ and set(net.val_clips_).isdisjoint(net.train_clips_)
    assert 1 <= net.best_iter_ <= net.n_iter_


def test_members_are_averaged_in_one_network(voice, net, tmp_path):
    """members=2: member 0 is the single network of the same seed, member 1 another optimum;
    the model is one network with both hidden layers side by side averaging them, its gain
    measured on the average, and it saves and loads like any network."""
    two = train_voice_network(voice["feats"], voice["tracks"], voice["train"], aam=voice["aam"],
                              hidden=H, context=C, random_state=0, members=2)
    assert two.W1_.shape == (net.W1_.shape[0], 2 * H) and two.W2_.shape[0] == 2 * H
    np.testing.assert_array_equal(two.W1_[:, :H], net.W1_)
    np.testing.assert_array_equal(two.W2_[:H] * 2, net.W2_)
    assert not np.allclose(two.W1_[:, H:], net.W1_)
    assert two.n_iter_ > net.n_iter_ and len(two.member_best_iters_) == 2
    # the prediction is the mean of the two members' (ungained) outputs, times the gain
    x = voice["feats"][voice["held"][0]]
    Z = two._standardise(x)
    from facegraph.nodes.speech.common import stack_context
    Z = stack_context(Z, C, C)
    members = [np.tanh(Z @ two.W1_[:, k] + two.b1_[k]) @ (two.W2_[k] * 2)
               for k in (slice(0, H), slice(H, 2 * H))]
    raw = (np.mean(members, 0) + two.b2_) * two.gain_ * two.y_scale_ + two.y_mean_
    np.testing.assert_allclose(two.predict(x), np.clip(raw, two.y_lo_, two.y_hi_), atol=1e-9)
    assert two.gain_.min() >= 1
    two.save(tmp_path / "two")
    back = VoiceNetwork.load(tmp_path / "two")
    assert back.members == 2
    np.testing.assert_array_equal(back.predict(x), two.predict(x))
    # averaging does not lose accuracy on held-out clips
    r1 = evaluate_clips(_predict(net, voice["feats"], voice["held"]), voice["tracks"],
                        voice["held"])["corr"]
    r2 = evaluate_clips(_predict(two, voice["feats"], voice["held"]), voice["tracks"],
                        voice["held"])["corr"]
    assert r2 > r1 - 0.01, (r1, r2)


def test_model_folder_round_trip(voice, net, net_folder):
    manifest = json.loads((net_folder / "manifest.json").read_text())
    assert manifest["kind"] == "voice_network" and manifest["fields"]["params"]["context"] == C
    with np.load(net_folder / "arrays.npz", allow_pickle=False) as z:
        assert "W1" in z.files
    back = VoiceNetwork.load(net_folder)
    x = voice["feats"][voice["held"][0]]
    np.testing.assert_array_equal(back.predict(x), net.predict(x))
    assert back.meta["n_shape"] == voice["aam"].n_shape
    np.testing.assert_allclose(predict_params(back, x)[:, :4],
                               np.broadcast_to(voice["aam"].default_similarity, (len(x), 4)))
    # overwriting is atomic and leaves no temporary folders behind
    net.save(net_folder)
    assert sorted(p.name for p in net_folder.parent.iterdir()) == [net_folder.name]
    # a damaged model is refused with a clear error
    bad = net_folder.parent / "damaged"
    net.save(bad)
    blob = bytearray((bad / "arrays.npz").read_bytes())
    blob[-200] ^= 0xFF
    (bad / "arrays.npz").write_bytes(bytes(blob))
    with pytest.raises(InputError, match="damaged"):
        VoiceNetwork.load(bad)


def _write_track_graph(net_folder, audio, track, paced):
    return {"facegraph": 1, "name": "test_voice_live", "nodes": {
        "audio": {"type": "io.read_audio", "params": {"path": str(audio)}},
        "net": {"type": "speech.load_network", "params": {"path": str(net_folder)}},
        "frames": {"type": "audio.frames", "in": {"audio": "audio.audio"},
                   "params": {"paced": paced}},
        "mfcc": {"type": "audio.mfcc", "in": {"blocks": "frames.blocks"}},
        "map": {"type": "speech.map_network",
                "in": {"features": "mfcc.features", "network": "net.network"},
                "params": {"context": C}},
        "track": {"type": "io.write_track", "in": {"params": "map.params"},
                  "params": {"path": str(track)}}}}


def test_streaming_equals_batch(voice, net_folder, tmp_path):
    """Live mode: a file replayed in real time through the streaming scheduler gives the same
    face parameters as the whole clip in batch, frame for frame, in real time."""
    from facegraph.runtime.batch import BatchScheduler
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph

    env = default_environment()
    clip = next(c for c in voice["corpus"].clips if c.name == voice["held"][0])
    tracks = {}
    for mode in ("batch", "stream"):
        path = tmp_path / f"{mode}.npz"
        graph = build_graph(load_graph_doc(_write_track_graph(
            net_folder, clip.video, path, paced=(mode == "stream"))), env)
        if mode == "batch":
            BatchScheduler(env, use_cache=False).run(graph)
        else:
            sched = StreamScheduler(env, use_cache=False, max_in_flight=4)
            result = sched.run(graph)
            assert result.stats["frames"]["drops"] == 0
            # paced: the 3 s clip takes about 3 s, not much more (holds real time)
            assert result.seconds["frames"] < 3.0 + 1.5
        with np.load(path, allow_pickle=False) as z:
            tracks[mode] = {k: z[k] for k in z.files}
    b, s = tracks["batch"], tracks["stream"]
    assert b["params"].shape == s["params"].shape
    assert b["params"].shape[0] == len(voice["tracks"][clip.name]["params"])
    np.testing.assert_array_equal(b["timestamps_us"], s["timestamps_us"])
    np.testing.assert_allclose(s["params"], b["params"], rtol=0, atol=1e-9)
    # and the node agrees with the library on the same features
    feats = clip_features(read_audio(clip.video), "mfcc")
    np.testing.assert_allclose(b["params"], predict_params(VoiceNetwork.load(net_folder), feats),
                               atol=1e-9)


def test_map_node_context_and_errors(voice, net):
    x = voice["feats"][voice["held"][0]]
    chunk = Chunk(x, np.arange(len(x)) * 40000, {"kind": "mfcc"})
    out = run_node(MapNetwork, {"context": C}, {"features": chunk, "network": net})["params"]
    assert out.data.shape == (len(x), 4 + voice["aam"].n_shape + voice["aam"].n_app)
    np.testing.assert_array_equal(out.t_us, chunk.t_us)
    # a node declaring more context than the network needs gives the same numbers
    wider = run_node(MapNetwork, {"context": C + 2}, {"features": chunk, "network": net})
    np.testing.assert_allclose(wider["params"].data, out.data, atol=1e-12)
    assert MapNetwork({"context": 5}).context == (5, 5)
    with pytest.raises(InputError, match=f"context={C}"):
        run_node(MapNetwork, {"context": 1}, {"features": chunk, "network": net})
    with pytest.raises(InputError, match="expects"):
        run_node(MapNetwork, {"context": C},
                 {"features": Chunk(x[:, :5], chunk.t_us, {}), "network": net})
    with pytest.raises(InputError, match="lpc"):
        run_node(MapNetwork, {"context": C},
                 {"features": Chunk(x, chunk.t_us, {"kind": "lpc"}), "network": net})


def test_train_node_and_load_node(voice, tmp_path):
    # every tracked clip offered: the node takes the training ones of the corpus's split only
    out = run_node(TrainNetwork, {"hidden": 4, "context": 1, "out": str(tmp_path / "m")},
                   {"corpus": voice["corpus"], "tracks": voice["tracks"], "model": voice["aam"]})
    net = out["network"]
    assert isinstance(net, VoiceNetwork)
    assert sorted(net.meta["train_clip_names"]) == sorted(voice["train"])
    assert set(net.meta["train_clip_names"]).isdisjoint(voice["held"])
    loaded = run_node(LoadNetwork, {"path": str(tmp_path / "m")})["network"]
    np.testing.assert_array_equal(loaded.W1_, net.W1_)


def test_cancel_stops_training_within_an_iteration(voice, tmp_path):
    """Ctrl-C's flag (ctx.cancelled) reaches the L-BFGS loop: training stops at the iteration
    it is set in, raises Cancelled and writes no model folder (issue 12)."""
    from facegraph.runtime import RunContext
    from facegraph.runtime.cancel import Cancellation
    from facegraph.runtime.errors import Cancelled
    cancellation, seen = Cancellation(), []

    def emit(event, **fields):
        if event == "progress" and fields.get("what") == "training":
            seen.append(fields["done"])
            if fields["done"] == 3:
                cancellation.cancel.set()  # as the scheduler's SIGINT handler does
    ctx = RunContext(node_id="train", emit=emit, cancellation=cancellation,
                     cache_root=str(tmp_path / "cache"))
    with pytest.raises(Cancelled):
        run_node(TrainNetwork, {"hidden": 4, "context": 1, "max_iter": 400,
                                "out": str(tmp_path / "m")},
                 {"corpus": voice["corpus"], "tracks": voice["tracks"], "model": voice["aam"]},
                 ctx=ctx)
    assert seen == [1, 2, 3]  # not one iteration more
    assert not (tmp_path / "m").exists()


def test_too_little_training_data_is_a_clear_error(voice):
    with pytest.raises(InputError, match=r"needs at least \d+ training frames.*about \d+ clips"):
        train_voice_network(voice["feats"], voice["tracks"], voice["train"][:3],
                            aam=voice["aam"], hidden=50, context=7)
    with pytest.raises(InputError, match="at least 2 clips"):
        VoiceNetwork().fit([np.zeros((75, 13))], [np.zeros((75, 4))])


def test_other_rates_and_channels_are_resampled(voice, net, tmp_path):
    """The same speech as a 22.05 kHz mono WAV drives the face as the 44.1 kHz stereo GRID
    video does; telephone-band 8 kHz still works (finite, the same movement, less exactly: the
    band above 4 kHz is gone)."""
    import librosa
    clip = next(c for c in voice["corpus"].clips if c.name == voice["held"][1])
    w = read_audio(clip.video)
    assert w.sr == 44100 and w.samples.shape[1] == 2
    T = len(voice["tracks"][clip.name]["params"])
    a = net.predict(clip_features(w, "mfcc", n_frames=T))
    for sr, r_min in ((22050, 0.95), (8000, 0.6)):
        y = librosa.resample(w.mono(), orig_sr=w.sr, target_sr=sr)
        path = tmp_path / f"speech_{sr}.wav"
        scipy.io.wavfile.write(path, sr, (y * 32767).astype(np.int16))
        b = net.predict(clip_features(read_audio(path), "mfcc", n_frames=T))
        assert np.isfinite(b).all() and b.shape == a.shape
        r = [np.corrcoef(a[:, k], b[:, k])[0, 1] for k in range(3)]
        assert min(r) > r_min, (sr, r)


def test_silence_rests_near_neutral(voice, net):
    """Digital silence (never seen in training) puts the face near its resting pose: the mean
    tracked shape over the silent frames at the start of the training clips."""
    tracks, aam = voice["tracks"], voice["aam"]
    rest = np.mean([tracks[c]["params"][:8, 4:4 + aam.n_shape] for c in voice["train"]],
                   axis=(0, 1))
    speech = np.concatenate([tracks[c]["params"][20:55, 4:4 + aam.n_shape]
                             for c in voice["train"]])
    sd = speech.std(0) + 1e-9
    silent = Waveform(np.zeros((16000 * 2, 1), np.float32), 16000, "silence")
    p = net.predict(clip_features(silent, "mfcc"))[:, :aam.n_shape]
    assert np.isfinite(p).all()
    assert np.ptp(p, axis=0).max() < 1e-6   # constant: a resting face
    dist_rest = np.abs(p[0] - rest) / sd
    dist_speech = np.abs(speech - rest).mean(0) / sd
    print("silence distance from rest (sd units):", dist_rest[:3], "speech:", dist_speech[:3])
    assert dist_rest[:3].mean() < dist_speech[:3].mean()


@pytest.mark.parametrize("sets", [
    [], ["map=linear"], ["track=out/t.npz", "audio=data:speech/bobby.wav"],
    ["face=data:grid_s1", "context=4", "map=network"]])
def test_graphs_validate(sets):
    """The shipped graphs load and validate with the documented --set overrides (running them
    needs the full sample model: see docs/speech_network.md)."""
    from pathlib import Path

    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.validate import build_graph
    env = default_environment()
    graphs = Path(__file__).resolve().parents[1] / "graphs"
    g = build_graph(load_graph_doc(graphs / "voice_to_face.json", sets=sets), env)
    assert g.nodes["map"].cls is not None and g.nodes["map"].params["context"] >= 4
    build_graph(load_graph_doc(graphs / "train_voice_net.json", sets=["hidden=5"]), env)
    with pytest.raises(Exception, match="map"):
        build_graph(load_graph_doc(graphs / "voice_to_face.json", sets=["map=cubic"]), env)

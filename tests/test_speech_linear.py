"""The CCA-linear voice-to-face map (issue 6) on real GRID s1 audio and AAM tracks.

Uses the session fixtures ``grid_aam`` / ``grid_tracks`` (a small model from the sparse labels
of training clips; its tracks of some training clips and of held-out clips).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from facegraph.nodes.audio.nodes_cca import CCAAnalysis, pooled_frames
from facegraph.nodes.audio.nodes_features import MFCC, AudioFrames
from facegraph.nodes.common import split_clips
from facegraph.nodes.io.corpus import read_grid_corpus
from facegraph.nodes.io.media import read_audio
from facegraph.nodes.speech.common import (corpus_features, evaluate_clips, stack_context,
                                           training_pairs, visual_params)
from facegraph.nodes.speech.linear import LinearVoiceMap, plot_trajectories, train_linear_map
from facegraph.nodes.speech.nodes_linear import MapLinear, TrainLinear
from facegraph.runtime import Chunk, InputError, RunContext, pad_edges, run_node
from facegraph.runtime.models import manifest_checksum


@pytest.fixture(scope="session")
def lin(grid_aam, grid_tracks, data_root, tmp_path_factory):
    corpus = read_grid_corpus(data_root / "grid_s1")
    held_all = set(split_clips(corpus.names())[1])
    names = sorted(set(grid_tracks) & set(corpus.names()))
    train = [n for n in names if n not in held_all]
    held = [n for n in names if n in held_all]
    assert len(train) >= 10 and len(held) >= 3, (len(train), len(held))
    feats = corpus_features(corpus, "mfcc", clips=names,
                            n_frames={c: len(grid_tracks[c]["params"]) for c in names},
                            cache_dir=tmp_path_factory.mktemp("features"))
    # the node defaults (context 4, 5 canonical factors)
    model = train_linear_map(feats, grid_tracks, train, context=4, n_components=5, aam=grid_aam)
    return {"aam": grid_aam, "tracks": grid_tracks, "feats": feats, "train": train,
            "held": held, "corpus": corpus, "model": model}


def test_linear_map_beats_the_mean_on_heldout_clips(lin):
    tracks, held, model = lin["tracks"], lin["held"], lin["model"]
    pred = {c: model.predict_clip(lin["feats"][c]) for c in held}
    train_mean = np.concatenate([visual_params(tracks[c]["params"]) for c in lin["train"]]).mean(0)
    ev = evaluate_clips(pred, tracks, held, baseline_mean=train_mean)
    print(f"held-out: corr {ev['corr']:.3f}, articulation {ev['articulation']:.3f}, "
          f"rmse {ev['rmse']:.3f} vs mean {ev['baseline_rmse']:.3f}")
    assert ev["rmse"] < ev["baseline_rmse"]
    assert ev["corr"] > 0.2
    assert 0.05 < ev["articulation"] < 1.0        # moves, but less than the real face
    assert len(model.correlations_) == 5
    assert model.correlations_[0] > model.correlations_[-1]
    assert 0 < model.correlations_[0] < 1


def test_predict_params_layout_and_renderable(lin):
    model, aam = lin["model"], lin["aam"]
    clip = lin["held"][0]
    params = model.predict_params(lin["feats"][clip])
    assert params.shape == (len(lin["feats"][clip]), aam.n_params)
    np.testing.assert_allclose(params[:, :4], np.broadcast_to(aam.default_similarity,
                                                              (len(params), 4)))
    frames = aam.render(params[:3])
    assert frames.shape[1:] == (*aam.frame_size, 3) and frames.dtype == np.uint8


def test_model_folder_round_trip_without_pickle(lin, tmp_path):
    model = lin["model"]
    folder = model.save(tmp_path / "linear")
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["kind"] == "speech.linear"
    assert manifest["fields"]["params"]["context"] == [4, 4]
    with np.load(folder / "arrays.npz", allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    back = LinearVoiceMap.load(folder)
    clip = lin["held"][0]
    np.testing.assert_array_equal(back.predict_clip(lin["feats"][clip]),
                                  model.predict_clip(lin["feats"][clip]))
    np.testing.assert_array_equal(back.meta_["default_similarity"],
                                  model.meta_["default_similarity"])
    # a damaged array is refused, and so is another kind of model folder
    with np.load(folder / "arrays.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["coef"] = arrays["coef"] + 1.0
    np.savez(folder / "arrays.npz", **arrays)
    with pytest.raises(InputError, match="checksum"):
        LinearVoiceMap.load(folder)
    manifest["kind"] = "speech.network"
    manifest["checksum"] = manifest_checksum(manifest)  # a consistent folder of another kind
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="expected a 'speech.linear' model"):
        LinearVoiceMap.load(folder)
    with pytest.raises(InputError, match="no model folder"):
        LinearVoiceMap.load(tmp_path / "nothing_here")


def test_nodes_train_then_map_stream_equals_batch(lin, tmp_path):
    out = run_node(TrainLinear, {"n_clips": 12, "context": 2, "out": str(tmp_path / "m")},
                   {"corpus": lin["corpus"], "tracks": lin["tracks"], "model": lin["aam"]},
                   ctx=RunContext(node_id="train", cache_dir=str(tmp_path / "cache")))
    model = out["linear"]
    assert model.meta_["n_train_clips"] == 12 and (tmp_path / "m" / "manifest.json").exists()
    clip = lin["held"][0]
    wave = read_audio(lin["corpus"].clips[lin["corpus"].names().index(clip)].video)
    blocks = run_node(AudioFrames, {"n_frames": len(lin["tracks"][clip]["params"])},
                      {"audio": wave})["blocks"]
    feats = run_node(MFCC, {}, {"blocks": blocks})["features"]
    batch = run_node(MapLinear, {"context": 3},
                     {"features": feats, "linear": model, "model": lin["aam"]})
    assert batch["params"].data.shape == (len(feats), lin["aam"].n_params)
    np.testing.assert_array_equal(batch["params"].t_us, blocks.t_us)
    assert batch["landmarks"].data.shape == (len(feats), lin["aam"].n_points, 2)
    # the library's prediction of the same clip
    np.testing.assert_allclose(batch["params"].data, model.predict_params(feats.data),
                               rtol=1e-9, atol=1e-9)
    # streaming: one packet at a time with (3, 3) context windows, as the scheduler feeds it
    node = MapLinear({"context": 3}, RunContext(mode="stream"))
    node.setup({"linear": model, "model": None})
    padded = pad_edges(feats, 3, 3)
    stream = Chunk.concat([node.process({"features": padded[i:i + 7].replace(pad=(3, 3))})
                           ["params"] for i in range(len(feats))])
    np.testing.assert_allclose(stream.data, batch["params"].data, rtol=1e-9, atol=1e-9)


def test_map_node_errors_are_clear(lin):
    model, clip = lin["model"], lin["held"][0]
    feats = Chunk(lin["feats"][clip], np.arange(len(lin["feats"][clip])) * 40000,
                  {"kind": "mfcc"})
    with pytest.raises(InputError, match="context"):
        run_node(MapLinear, {"context": 1}, {"features": feats, "linear": model})
    with pytest.raises(InputError, match="not connected"):
        run_node(MapLinear, {}, {"features": feats, "linear": None})
    wrong = Chunk(feats.data, feats.t_us, {"kind": "lsf"})
    with pytest.raises(InputError, match="trained on 'mfcc'"):
        run_node(MapLinear, {}, {"features": wrong, "linear": model})
    narrow = Chunk(feats.data[:, :5], feats.t_us, {"kind": "mfcc"})
    with pytest.raises(InputError, match="expected audio rows"):
        run_node(MapLinear, {}, {"features": narrow, "linear": model})
    with pytest.raises(InputError, match="context"):
        LinearVoiceMap(context=9).fit(np.zeros((5, 2)), np.zeros((5, 2)))


def test_training_pairs_respect_clip_boundaries(lin):
    c1, c2 = lin["train"][:2]
    X, Y = training_pairs(lin["feats"], lin["tracks"], [c1, c2], context=(1, 1),
                          converged_only=False)
    T1 = len(lin["feats"][c1])
    assert X.shape == (T1 + len(lin["feats"][c2]), 3 * lin["feats"][c1].shape[1])
    # the first row of the second clip repeats its own first frame, not the first clip's last
    np.testing.assert_array_equal(X[T1], stack_context(lin["feats"][c2], 1, 1)[0])


def test_cca_of_features_and_tracks_and_the_figure5_node(lin, tmp_path):
    kinds = ["mfcc", "lsf", "lpc", "formants"]
    names = lin["train"][:15]
    feats, Y = pooled_frames(lin["corpus"], lin["tracks"], kinds, clips=names)
    assert all(len(f) == len(Y) for f in feats.values())
    out = run_node(CCAAnalysis, {"kinds": kinds, "sizes": [50, 400], "draws": 5,
                                 "csv": str(tmp_path / "f5.csv"), "png": str(tmp_path / "f5.png")},
                   {"corpus": lin["corpus"], "tracks": {c: lin["tracks"][c] for c in names}})
    table = out["table"]
    assert len(table["kind"]) == 2 * len(kinds)
    r = np.asarray(table["mean_corr"])
    assert np.all((r > 0) & (r <= 1))
    # fewer frames over-fit: the correlation at 50 frames is above the one at 400
    for k in kinds:
        rk = r[[i for i, kk in enumerate(table["kind"]) if kk == k]]
        assert rk[0] > rk[1]
    assert (tmp_path / "f5.csv").read_text().startswith("n_frames,kind")
    assert (tmp_path / "f5.png").read_bytes()[:4] == b"\x89PNG"


def test_figure6_trajectory_plot(lin, tmp_path):
    clip = lin["held"][0]
    real = visual_params(lin["tracks"][clip]["params"])
    pred = lin["model"].predict_clip(lin["feats"][clip])
    path = plot_trajectories(real, pred, tmp_path / "fig6.png", index=0, title=clip)
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 5000


@pytest.mark.parametrize("name", ["cca_analysis", "voice_to_face_linear"])
def test_graphs_validate(name, tmp_path):
    """The shipped graphs load and validate against the installed node types (running them
    needs the full GRID s1 sample model: see benchmarks/bench_audio.py and the README)."""
    from pathlib import Path

    from facegraph.runtime import default_environment
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.validate import build_graph
    import soundfile
    path = Path(__file__).resolve().parents[1] / "graphs" / f"{name}.json"
    soundfile.write(str(tmp_path / "x.wav"), np.zeros(1600), 16000)
    sets = ["audio=" + str(tmp_path / "x.wav"), "track=" + str(tmp_path / "t.npz")] \
        if name == "voice_to_face_linear" else ["draws=3"]
    graph = build_graph(load_graph_doc(path, sets=sets), default_environment())
    # every node of the file, of its type, wired as written, in an order that respects the wiring
    doc = json.loads(path.read_text())
    assert set(graph.nodes) == set(doc["nodes"])
    order = graph.order()
    for nid, spec in doc["nodes"].items():
        assert graph.nodes[nid].type == spec["type"]
        wired = {port: tuple(src.split(".")) for port, src in spec.get("in", {}).items()}
        assert graph.nodes[nid].inputs == wired, nid
        assert all(order.index(src) < order.index(nid) for src, _ in wired.values())
    # the --set values reached the node parameters that refer to them
    if name == "voice_to_face_linear":
        assert graph.nodes["track"].params["path"] == str(tmp_path / "t.npz")
        assert graph.nodes["map"].params["context"] == graph.nodes["train"].params["context"] == 4
    else:
        assert graph.nodes["cca"].params["draws"] == 3


def test_corpus_features_cache_is_keyed_by_options_and_source(data_root, tmp_path):
    from facegraph.nodes.audio.features import clip_features
    from facegraph.nodes.speech.common import corpus_features_many
    corpus = read_grid_corpus(data_root / "grid_s1", count=2)
    names = corpus.names()
    def entries():  # memo entries in the cache (one per clip and feature set)
        return sorted((tmp_path / "memo").rglob("key.json"))

    first = corpus_features_many(corpus, {"lsf": {"order": 10}, "mfcc": {}}, cache_dir=tmp_path)
    files = entries()
    assert len(files) == 4
    stamps = [f.stat().st_mtime_ns for f in files]
    again = corpus_features(corpus, "lsf", cache_dir=tmp_path, options={"order": 10})
    np.testing.assert_array_equal(again[names[0]], first["lsf"][names[0]])
    assert [f.stat().st_mtime_ns for f in entries()] == stamps           # read, not recomputed
    np.testing.assert_array_equal(
        again[names[1]], clip_features(corpus.clips[1].video, "lsf", order=10))
    other = corpus_features(corpus, "lsf", cache_dir=tmp_path, options={"order": 12})
    assert other[names[0]].shape[1] == 12
    assert len(entries()) == 6
    with pytest.raises(InputError, match="not in the corpus"):
        corpus_features(corpus, "lsf", clips=["nosuchclip"])


def test_graph_batch_and_stream_give_the_same_track(lin, tmp_path, monkeypatch, data_root):
    """audio -> frames -> MFCC -> map_linear -> write_track through the CLI, batch and
    streaming schedulers: the same parameters, frame for frame."""
    from facegraph.runtime.cli import main
    from facegraph.nodes.io.writers import read_track
    model_dir = lin["model"].save(tmp_path / "linear")
    clip = lin["held"][0]
    graph = {
        "facegraph": 1, "name": "lin_test",
        "params": {"audio": str(data_root / "grid_s1" / "video" / f"{clip}.mpg"),
                   "model": str(model_dir), "track": "t.npz"},
        "nodes": {
            "sound": {"type": "io.read_audio", "params": {"path": "$audio"}},
            "frames": {"type": "audio.frames", "in": {"audio": "sound.audio"}},
            "mfcc": {"type": "audio.mfcc", "in": {"blocks": "frames.blocks"}},
            "linear": {"type": "speech.load_linear", "params": {"path": "$model"}},
            "map": {"type": "speech.map_linear", "params": {"context": 4},
                    "in": {"features": "mfcc.features", "linear": "linear.linear"}},
            "track": {"type": "io.write_track", "in": {"params": "map.params"},
                      "params": {"path": "$track"}}}}
    path = tmp_path / "g.json"
    path.write_text(json.dumps(graph))
    monkeypatch.setenv("FACEGRAPH_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(path), "--set", "track=b.npz", "--quiet"]) == 0
    assert main(["run", str(path), "--mode", "stream", "--set", "track=s.npz", "--quiet"]) == 0
    b, s = read_track(tmp_path / "b.npz"), read_track(tmp_path / "s.npz")
    assert b["params"].shape == (75, lin["aam"].n_params)
    np.testing.assert_array_equal(b["timestamps_us"], s["timestamps_us"])
    np.testing.assert_allclose(s["params"], b["params"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(b["params"], lin["model"].predict_params(lin["feats"][clip]),
                               rtol=1e-6, atol=1e-6)

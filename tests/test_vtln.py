"""Test-time vocal-tract-length normalisation (issue 14, any voice): the warp chosen from a
recording alone, on real GRID s1 and grid_others audio."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facegraph.nodes.audio import features as F
from facegraph.nodes.audio.nodes_features import MFCC
from facegraph.nodes.common import split_clips
from facegraph.nodes.io.media import read_audio
from facegraph.nodes.speech.common import corpus_features
from facegraph.nodes.speech.nodes_vtln import TrainVTLN, VTLNWarp
from facegraph.nodes.speech.vtln import VTLN_WARPS, WarpEstimator
from facegraph.runtime import Chunk, InputError, run_node

SR = 16000


@pytest.fixture(scope="module")
def estimator(grid_corpus):
    """The VTLN model of 60 GRID s1 training clips, and four held-out clips."""
    train, held = split_clips(grid_corpus.names())
    feats = corpus_features(grid_corpus, "mfcc", clips=train[:60])
    by_name = {c.name: c.video for c in grid_corpus.clips}
    return WarpEstimator().fit(list(feats.values())), [by_name[c] for c in held[:4]]


def test_vtln_finds_a_simulated_vocal_tract(estimator):
    """Held-out clips of the training speaker keep their warp (about 1); the same clips with
    their spectrum scaled by 1.25 (a vocal tract 1.25 times shorter, exact as a frequency-axis
    scaling) get about 1 / 1.25, which scales it back."""
    est, videos = estimator
    picks = {}
    for s in (1.0, 1.25):
        picks[s] = [est.choose({v: F.clip_features(p, "mfcc", warp=s * v) for v in est.warps})
                    for p in videos]
    assert abs(np.median(picks[1.0]) - 1.0) <= 0.05, picks
    assert abs(np.median(picks[1.25]) - 0.8) <= 0.05, picks
    # the model is plain JSON and chooses the same after a round trip
    back = WarpEstimator.from_json(json.loads(json.dumps(est.to_json())))
    by_warp = {v: F.clip_features(videos[0], "mfcc", warp=1.25 * v) for v in est.warps}
    assert back.choose(by_warp) == est.choose(by_warp) == picks[1.25][0]
    # silence has nothing to score: no warp
    silent = F.clip_features((np.zeros(2 * SR, np.float32), SR), "mfcc")
    assert est.choose({0.8: silent, 1.2: silent}) == 1.0
    with pytest.raises(InputError, match="my vtln: not a VTLN model"):
        WarpEstimator.from_json({"warps": [1.0]}, "my vtln")
    with pytest.raises(InputError, match="13 or more"):
        WarpEstimator().fit([np.zeros((50, 5))])


def test_vtln_nodes_and_a_warped_mfcc_stream(grid_corpus, grid_tracks, data_root):
    """speech.train_vtln on the tracked training clips; speech.vtln_warp moves a woman's voice
    (grid_others lbbc2a, F0 ~200 Hz) down and leaves GRID s1's own voice about as it is;
    audio.mfcc's warp input gives the library's warped MFCCs."""
    model = run_node(TrainVTLN, {}, {"corpus": grid_corpus, "tracks": grid_tracks})["vtln"]
    assert list(model["warps"]) == list(VTLN_WARPS)
    json.dumps(model)
    woman = read_audio(data_root / "grid_others" / "video" / "lbbc2a.mpg")
    out = run_node(VTLNWarp, {}, {"audio": woman, "vtln": model})
    assert out["warp"] < 0.95, out["report"]
    assert json.loads(json.dumps(out["report"]))["warp"] == out["warp"]
    _, held = split_clips(grid_corpus.names())
    own = next(c for c in grid_corpus.clips if c.name == held[0])
    assert 0.9 <= run_node(VTLNWarp, {}, {"audio": read_audio(own.video),
                                          "vtln": model})["warp"] <= 1.1
    with pytest.raises(InputError, match="speech.vtln_warp: input 'vtln'"):
        run_node(VTLNWarp, {}, {"audio": woman, "vtln": None})
    # the warped MFCC stream = the library's warped MFCCs of the same windows
    frames = F.frame_audio(F.to_mono(woman, SR), SR, n_frames=75)
    blocks = Chunk(frames, np.arange(75) * 40000, {"sr": SR, "fps": 25.0})
    got = run_node(MFCC, {}, {"blocks": blocks, "warp": out["warp"]})["features"].data
    np.testing.assert_allclose(got, F.mfcc(frames, SR, warp=out["warp"]), atol=1e-5)
    plain = run_node(MFCC, {}, {"blocks": blocks})["features"].data
    np.testing.assert_allclose(plain, F.mfcc(frames, SR), atol=1e-5)
    assert not np.allclose(got, plain)
    with pytest.raises(InputError, match="audio.mfcc: input 'warp' must be a number > 0"):
        run_node(MFCC, {}, {"blocks": blocks, "warp": -1.0})

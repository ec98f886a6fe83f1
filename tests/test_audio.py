"""Audio framing, features, their stream nodes, CCA: on real GRID audio and files written here."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from facegraph.nodes.audio import features as F
from facegraph.nodes.audio.cca import CCA, correlation_vs_frames, first_canonical_correlation, \
    write_figure5
from facegraph.nodes.audio.nodes_features import (LPC, LSF, MFCC, AudioFrames, Deltas, Energy,
                                                  Formants)
from facegraph.nodes.common import Waveform
from facegraph.nodes.io.media import read_audio, read_video
from facegraph.runtime import Chunk, InputError, RunContext, pad_edges, run_node

CLIPS = ("bbaf2n", "swwv6n")
FEATURE_NODES = (MFCC, LPC, LSF, Formants, Energy)


@pytest.fixture(scope="session")
def grid_wave(grid_s1):
    return read_audio(grid_s1 / "video" / f"{CLIPS[0]}.mpg")


@pytest.fixture(scope="session")
def grid_blocks(grid_wave):
    return run_node(AudioFrames, {}, {"audio": grid_wave})["blocks"]


def synthetic_vowel(formants, bandwidths, sr=16000, f0=120.0, seconds=0.6):
    """An impulse train through a glottal low-pass, known second-order resonators in cascade,
    and lip radiation (the source-filter model)."""
    src = np.zeros(int(sr * seconds))
    src[::int(sr / f0)] = 1.0
    y = scipy.signal.lfilter([1.0], [1.0, -1.94, 0.9409], src)
    for f, b in zip(formants, bandwidths):
        r, th = np.exp(-np.pi * b / sr), 2 * np.pi * f / sr
        y = scipy.signal.lfilter([1 - r], [1.0, -2 * r * np.cos(th), r * r], y)
    y = scipy.signal.lfilter([1.0, -1.0], [1.0], y)
    return (0.5 * y / np.abs(y).max()).astype(np.float32)


# --- framing ------------------------------------------------------------------------------
@pytest.mark.parametrize("clip", CLIPS)
def test_audio_frame_times_match_video_frames(grid_s1, clip):
    path = grid_s1 / "video" / f"{clip}.mpg"
    _, t_video, fps = read_video(path)
    wave = read_audio(path)
    # the frame count the audio's duration implies is the video's
    assert F.n_video_frames(len(wave.samples), wave.sr, fps) == len(t_video)
    blocks = run_node(AudioFrames, {"fps": fps}, {"audio": wave})["blocks"]
    assert len(blocks) == len(t_video)
    np.testing.assert_array_equal(blocks.t_us, t_video)
    assert blocks.data.shape[1] == 640 and blocks.meta["sr"] == 16000


def test_frame_audio_in_blocks_equals_the_whole_call(grid_wave):
    """audio.frames frames a long recording BATCH_FRAMES at a time in batch mode: each block's
    windows are the whole call's, sample for sample (ends zero-padded as before)."""
    y = F.to_mono(grid_wave, 16000)
    for offset in (0.0, 0.013, -0.05):
        ref = F.frame_audio(y, 16000, offset_s=offset, n_frames=80)
        parts = [F.frame_audio(y, 16000, offset_s=offset, first=a, n_frames=min(7, 80 - a))
                 for a in range(0, 80, 7)]
        np.testing.assert_array_equal(np.concatenate(parts), ref)
    from facegraph.nodes.audio import nodes_features as NF
    out = run_node(NF.AudioFrames, {}, {"audio": grid_wave})
    whole = F.frame_audio(y, 16000, n_frames=len(out["blocks"]))
    np.testing.assert_array_equal(out["blocks"].data, whole)
    node = NF.AudioFrames({"n_frames": 600}, RunContext(node_id="f"))  # 24 s, zero-padded
    node.setup({"audio": grid_wave})
    blocks = [o["blocks"] for o in node.generate()]
    assert [len(b) for b in blocks] == [250, 250, 100]
    np.testing.assert_array_equal(np.concatenate([b.data for b in blocks]),
                                  F.frame_audio(y, 16000, n_frames=600))


def test_frame_audio_windows_are_centred_on_frame_instants():
    sr, fps = 16000, 25.0
    y = np.arange(1, 16000 + 1, dtype=np.float32)        # sample i holds i + 1
    frames = F.frame_audio(y, sr, fps=fps)
    assert frames.shape == (25, 640)
    for t in (0, 1, 12, 24):
        centre = int(round(t * sr / fps))
        assert frames[t, 320] == centre + 1              # the window's middle is t / fps
        assert frames[t, 0] == (centre - 320 + 1 if centre >= 320 else 0)   # zero-padded
    # an offset shifts the windows: the first sample of y is 20 ms after video frame 0
    shifted = F.frame_audio(y, sr, fps=fps, n_frames=3, offset_s=0.020)
    assert shifted[1, 320] == int(round((0.040 - 0.020) * sr)) + 1


# --- streaming == batch -------------------------------------------------------------------
@pytest.mark.parametrize("cls", FEATURE_NODES, ids=lambda c: c.type_name)
def test_feature_nodes_stream_equals_batch(grid_blocks, cls):
    batch = run_node(cls, {}, {"blocks": grid_blocks})["features"]
    node = cls({}, RunContext(node_id="n", mode="stream"))
    node.setup({})
    packets = [node.process({"blocks": grid_blocks[i]})["features"]
               for i in range(len(grid_blocks))]
    stream = Chunk.concat(packets)
    assert batch.data.shape[0] == len(grid_blocks) and batch.data.dtype == np.float32
    np.testing.assert_array_equal(stream.t_us, batch.t_us)
    np.testing.assert_allclose(stream.data, batch.data, rtol=1e-6, atol=1e-6)
    assert batch.meta["names"] == F.feature_names(cls.kind)
    # the library function gives the node's numbers
    np.testing.assert_allclose(F.frame_features(grid_blocks.data, cls.kind), batch.data,
                               rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("capture_block_s", [0.010, 0.0625, 0.0])
def test_audio_frames_streams_packets_with_the_batch_samples(grid_wave, grid_blocks,
                                                             capture_block_s):
    node = AudioFrames({"capture_block_s": capture_block_s}, RunContext(mode="stream"))
    node.setup({"audio": grid_wave})
    packets = [p["blocks"] for p in node.generate()]
    assert all(len(p) == 1 for p in packets)
    np.testing.assert_array_equal(np.concatenate([p.data for p in packets]), grid_blocks.data)
    np.testing.assert_array_equal(np.concatenate([p.t_us for p in packets]), grid_blocks.t_us)


@pytest.mark.parametrize("block", [1, 160, 1001])
def test_ring_buffer_framer_equals_frame_audio(grid_wave, block):
    y = F.to_mono(grid_wave)
    ref = F.frame_audio(y, 16000, offset_s=0.013)
    framer = F.AudioFramer(16000, offset_s=0.013)
    parts = [framer.push(y[i:i + block]) for i in range(0, len(y), block)]
    assert len(framer.buf) < 2 * 640 + block      # bounded: a ring buffer, not the recording
    got = np.concatenate(parts + [framer.flush(len(ref))])
    np.testing.assert_array_equal(got, ref)


def test_deltas_node_stream_equals_batch_and_function(grid_blocks):
    mfcc = run_node(MFCC, {}, {"blocks": grid_blocks})["features"]
    batch = run_node(Deltas, {}, {"features": mfcc})["features"]
    assert batch.data.shape == (len(mfcc), 26)
    node = Deltas({})
    node.setup({})
    padded = pad_edges(mfcc, 2, 2)  # what the streaming scheduler feeds packet by packet
    stream = Chunk.concat([node.process({"features": padded[i:i + 5].replace(pad=(2, 2))})
                           ["features"] for i in range(len(mfcc))])
    np.testing.assert_allclose(stream.data, batch.data, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(batch.data[:, 13:], F.deltas(mfcc.data), rtol=1e-6, atol=1e-6)
    full = F.clip_features(read_audio_cached(grid_blocks), "mfcc", deltas=True)
    np.testing.assert_allclose(full, batch.data, rtol=1e-5, atol=1e-4)


def read_audio_cached(blocks):
    return read_audio(blocks.meta["source"])


def test_frame_features_many_shares_lpc_and_matches(grid_blocks):
    many = F.frame_features_many(grid_blocks.data, F.KINDS)
    for kind in F.KINDS:
        np.testing.assert_allclose(many[kind], F.frame_features(grid_blocks.data, kind),
                                   rtol=1e-6, atol=1e-6)


# --- LSF ----------------------------------------------------------------------------------
@pytest.mark.parametrize("order", [10, 12, 11])
def test_lsf_in_range_interleaved_and_reconstruct_lpc(grid_blocks, order):
    a = F.lpc(grid_blocks.data, order=order)
    w = F.lpc_to_lsf(a)
    assert w.shape == (len(a), order)
    assert np.all(w > 0) and np.all(w < np.pi)
    assert np.all(np.diff(w, axis=1) > 0)
    # interleaving: P(z) vanishes on the unit circle at the odd-numbered LSFs, Q at the even
    p = order
    ext = np.concatenate([a, np.zeros((len(a), 1))], axis=1)
    P, Q = ext + ext[:, ::-1], ext - ext[:, ::-1]
    z = np.exp(1j * w)
    k = np.arange(p + 2)
    valP = np.abs(np.einsum("tk,tjk->tj", P, z[:, :, None] ** (-k)))
    valQ = np.abs(np.einsum("tk,tjk->tj", Q, z[:, :, None] ** (-k)))
    assert valP[:, 0::2].max() < 1e-6 and valQ[:, 1::2].max() < 1e-6
    # and the LSFs give back the polynomial
    np.testing.assert_allclose(F.lsf_to_lpc(w), a, atol=1e-8)


# --- formants -----------------------------------------------------------------------------
@pytest.mark.parametrize("vowel", [((700, 1220, 2600), (80, 90, 120)),   # /a/
                                   ((300, 2300, 3000), (60, 100, 120)),  # /i/
                                   ((500, 1000, 2500), (70, 80, 120))])  # /o/-ish
def test_formants_of_synthetic_vowel_within_5_percent(vowel):
    freqs, bws = vowel
    y = synthetic_vowel(freqs, bws)
    out = F.clip_features((y, 16000), "formants")
    found = np.median(out[3:-3, :3], axis=0)
    np.testing.assert_allclose(found, freqs, rtol=0.05)
    assert np.all(np.isfinite(out))


def test_formant_tracking_stream_state_continues(grid_blocks):
    whole = F.formants(grid_blocks.data, 16000)
    out1, state = F.formants(grid_blocks.data[:30], 16000, return_state=True)
    out2 = F.formants(grid_blocks.data[30:], 16000, state=state)
    np.testing.assert_array_equal(np.concatenate([out1, out2]), whole)
    # F1 < F2 < F3 < F4 on every frame
    assert np.all(np.diff(whole[:, :4], axis=1) > 0)


# --- CCA ----------------------------------------------------------------------------------
def test_cca_recovers_planted_correlation():
    rng = np.random.default_rng(1)
    N = 3000
    z = rng.standard_normal(N)
    X = rng.standard_normal((N, 8))
    Y = rng.standard_normal((N, 5))
    X[:, 2] += 1.5 * z        # corr(X2, Y4) = 1.5^2 / (1 + 1.5^2) = 0.692
    Y[:, 4] += 1.5 * z
    X = X @ rng.standard_normal((8, 8))   # hide it behind mixing
    Y = Y @ rng.standard_normal((5, 5))
    cca = CCA(reg=0.0).fit(X, Y)
    assert abs(cca.correlations_[0] - 2.25 / 3.25) < 0.03
    assert cca.correlations_[1] < 0.1
    u, v = cca.transform(X, Y)
    assert abs(np.corrcoef(u[:, 0], v[:, 0])[0, 1] - cca.correlations_[0]) < 1e-9
    assert abs(abs(np.corrcoef(u[:, 0], z)[0, 1]) - np.sqrt(2.25 / 3.25)) < 0.03
    assert abs(first_canonical_correlation(X, Y, reg=0.0) - cca.correlations_[0]) < 1e-9
    # agrees with scikit-learn's NIPALS CCA on the first pair
    from sklearn.cross_decomposition import CCA as SkCCA
    a, b = SkCCA(n_components=1).fit(X, Y).transform(X, Y)
    assert abs(np.corrcoef(a[:, 0], b[:, 0])[0, 1] - cca.correlations_[0]) < 1e-4


def test_cca_is_defined_when_frames_are_fewer_than_dimensions():
    rng = np.random.default_rng(2)
    X, Y = rng.standard_normal((10, 13)), rng.standard_normal((10, 20))
    r = first_canonical_correlation(X, Y)
    assert np.isfinite(r) and 0.9 < r <= 1.0      # overfits, as the small-sample end of Fig. 5
    with pytest.raises(InputError, match="NaN"):
        CCA().fit(np.full((5, 2), np.nan), Y[:5])
    with pytest.raises(InputError, match="same N"):
        CCA().fit(X, Y[:5])


def test_figure5_on_grid_audio_and_a_planted_visual_signal(grid_blocks, tmp_path):
    feats = F.frame_features_many(grid_blocks.data, ("mfcc", "energy"))
    rng = np.random.default_rng(3)
    feats["noise"] = rng.standard_normal((len(grid_blocks), 1))
    # a "visual" signal that follows the energy: CCA with energy must find it, more with N
    Y = np.c_[feats["energy"][:, 0] + rng.normal(0, 3, len(grid_blocks)),
              rng.standard_normal(len(grid_blocks))]
    res = correlation_vs_frames(feats, Y, sizes=(10, 25, 75, 500), n_draws=20)
    assert list(res["sizes"]) == [10, 25, 75]
    e = res["kinds"]["energy"]["mean"]
    assert e[-1] > 0.8 and e[-1] > res["kinds"]["noise"]["mean"][-1] + 0.4
    assert res["kinds"]["mfcc"]["mean"][-1] > 0.8
    csv, png = write_figure5(res, tmp_path / "f5.csv", tmp_path / "f5.png")
    lines = csv.read_text().splitlines()
    assert lines[0].startswith("n_frames,kind") and len(lines) == 1 + 9
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- bad input ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", F.KINDS)
def test_silence_gives_finite_features(kind):
    out = F.clip_features((np.zeros(16000, np.float32), 16000), kind)
    assert out.shape[0] == 25 and np.all(np.isfinite(out))
    tiny = F.clip_features((np.full(16000, 1e-30, np.float32), 16000), kind)
    assert np.all(np.isfinite(tiny))


@pytest.mark.parametrize("kind", F.KINDS)
def test_clipped_and_very_short_audio(grid_wave, kind):
    loud = Waveform(np.clip(grid_wave.samples * 20.0, -1.0, 1.0), grid_wave.sr)
    out = F.clip_features(loud, kind)
    assert out.shape[0] == 75 and np.all(np.isfinite(out))
    over = Waveform(grid_wave.samples * 20.0, grid_wave.sr)  # beyond full scale: clipped
    np.testing.assert_allclose(F.clip_features(over, kind), out, rtol=1e-5, atol=1e-4)
    short = F.clip_features((grid_wave.samples[8000:8200], grid_wave.sr), kind)  # 4.5 ms
    assert short.shape[0] == 1 and np.all(np.isfinite(short))


@pytest.mark.parametrize("sr_in", [8000, 11025, 22050, 44100, 48000, 96000])
@pytest.mark.parametrize("channels", [1, 2])
def test_any_rate_and_channel_count_written_and_read_back(tmp_path, sr_in, channels):
    import soundfile
    t = np.arange(int(sr_in * 0.5)) / sr_in
    tone = 0.3 * np.sin(2 * np.pi * 440 * t) + 0.2 * np.sin(2 * np.pi * 1700 * t)
    data = np.stack([tone] * channels, axis=1) if channels == 2 else tone
    ext = "flac" if sr_in <= 96000 and channels == 1 else "wav"
    path = tmp_path / f"tone_{sr_in}_{channels}.{ext}"
    soundfile.write(str(path), data, sr_in)
    wave = read_audio(path)
    assert wave.sr == sr_in
    blocks = run_node(AudioFrames, {}, {"audio": wave})["blocks"]
    assert blocks.data.shape == (13, 640)        # 0.5 s: frames at 0, 40, ..., 480 ms
    for cls in FEATURE_NODES:
        out = run_node(cls, {}, {"blocks": blocks})["features"].data
        assert np.all(np.isfinite(out)), cls.type_name
    # the tone's energy is the same whatever the rate it was stored at
    e = run_node(Energy, {}, {"blocks": blocks})["features"].data[3:-3, 0]
    expected = 10 * np.log10(0.3 ** 2 / 2 + 0.2 ** 2 / 2)
    np.testing.assert_allclose(e, expected, atol=0.2)


def test_video_without_audio_stream_is_a_clear_error(tmp_path, grid_s1):
    from facegraph.nodes.io.writers import write_mp4
    frames, _, _ = read_video(grid_s1 / "video" / f"{CLIPS[0]}.mpg", stop=5)
    path = write_mp4(tmp_path / "silent.mp4", frames, fps=25.0)
    with pytest.raises(InputError, match="no audio stream"):
        F.clip_features(path, "mfcc")
    with pytest.raises(InputError, match="not connected"):
        run_node(AudioFrames, {}, {"audio": None})


def test_bad_samples_and_parameters_are_input_errors():
    with pytest.raises(InputError, match="NaN"):
        F.clip_features((np.array([0.0, np.nan, 0.1], np.float32), 16000), "mfcc")
    with pytest.raises(InputError, match="no samples"):
        F.clip_features((np.zeros(0, np.float32), 16000), "lpc")
    with pytest.raises(InputError, match="unknown audio feature kind"):
        F.clip_features((np.zeros(100, np.float32), 16000), "pitch")
    with pytest.raises(InputError, match="order"):
        F.lpc(np.zeros((2, 640)), order=1000)
    with pytest.raises(InputError, match="sr"):
        run_node(MFCC, {}, {"blocks": Chunk(np.zeros((2, 640), np.float32), [0, 40000])})


@pytest.mark.parametrize("n_frames", [10, 75, 90])
def test_audio_frames_n_frames_same_in_both_modes(grid_wave, n_frames):
    batch = run_node(AudioFrames, {"n_frames": n_frames}, {"audio": grid_wave})["blocks"]
    assert batch.data.shape == (n_frames, 640)
    node = AudioFrames({"n_frames": n_frames}, RunContext(mode="stream"))
    node.setup({"audio": grid_wave})
    stream = np.concatenate([p["blocks"].data for p in node.generate()])
    np.testing.assert_array_equal(stream, batch.data)
    if n_frames > 75:   # past the end of the recording: zero windows, finite features
        assert not batch.data[-1].any()
        assert np.isfinite(run_node(LSF, {}, {"blocks": batch})["features"].data).all()

"""Batch mode in bounded memory (issue 12, item 1): stream segments run chunk by chunk with the
same context and state rules as one whole-stream call, so the numbers do not depend on the chunk
size (chunk=0 is the whole stream as one chunk), batch equals streaming, and peak memory does
not grow with the input's length."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facegraph.runtime import load_environment
from facegraph.runtime.batch import BatchScheduler
from facegraph.runtime.chunked import Spill, segments
from facegraph.runtime.graphfile import load_graph_doc
from facegraph.runtime.stream import StreamScheduler
from facegraph.runtime.validate import build_graph

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


@pytest.fixture(scope="module")
def env():
    import runtime_testnodes
    return load_environment(extra_plugins=[("testnodes", runtime_testnodes)])


def graph(env, nodes, **top):
    return build_graph(load_graph_doc({"facegraph": 1, "nodes": nodes, **top}), env)


# two sources, a value input, a join and two context nodes in a row
from test_runtime_stream import JOIN  # noqa: E402


@pytest.mark.parametrize("n", [1, 2, 5, 23])
def test_numbers_do_not_depend_on_the_chunk_size(env, tmp_path, n):
    nodes = {k: dict(v) for k, v in JOIN.items()}
    for s in ("src", "src2"):
        nodes[s] = {**nodes[s], "params": {**nodes[s]["params"], "n": n}}
    g = graph(env, nodes)
    assert [sorted(s) for s in segments(g, g.nodes)] == [
        ["add", "col", "off", "sm", "sm2", "src", "src2"]]
    whole = BatchScheduler(env, use_cache=False, cache_dir=tmp_path, chunk=0).run(g)
    ref = whole.values[("col", "data")]
    assert ref["x"].shape == (n, 1)
    for chunk in (1, 2, 3, 7, 64):
        got = BatchScheduler(env, use_cache=False, cache_dir=tmp_path, chunk=chunk).run(g)
        np.testing.assert_array_equal(got.values[("col", "data")]["x"], ref["x"])
        np.testing.assert_array_equal(got.values[("col", "data")]["t_us"], ref["t_us"])
    s = StreamScheduler(env, use_cache=False, cache_dir=tmp_path).run(g)
    np.testing.assert_array_equal(s.values[("col", "data")]["x"], ref["x"])


def test_chunks_are_bounded_and_kept_streams_spill_to_disk(env, tmp_path):
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 100}},
                    "sm": {"type": "test.smooth", "in": {"x": "src.x"}}})
    res = BatchScheduler(env, use_cache=False, cache_dir=tmp_path, chunk=8).run(
        g, keep_streams=True)
    y = res.streams[("sm", "y")]
    assert isinstance(y.data, np.memmap) and len(y) == 100  # read back from the spill file
    x = np.arange(100.0)
    xp = np.concatenate([[0, 0], x, [99, 99]])
    np.testing.assert_allclose(np.asarray(y.data)[:, 0],
                               np.convolve(xp, np.ones(5) / 5, "valid"), rtol=1e-12)
    assert not list((tmp_path / "spill").glob(".spill.*"))  # unlinked once mapped
    # the counter source yields one packet per step: smooth never sees more than 8 + context
    import runtime_testnodes
    seen = []
    orig = runtime_testnodes.Smooth.process

    def spy(self, chunks):
        seen.append(len(chunks["x"]))
        return orig(self, chunks)
    runtime_testnodes.Smooth.process = spy
    try:
        BatchScheduler(env, use_cache=False, cache_dir=tmp_path, chunk=8).run(g)
    finally:
        runtime_testnodes.Smooth.process = orig
    assert max(seen) <= 8 + 4 and sum(n - 4 for n in seen) == 100
    # a source that yields its whole stream at once (audio.frames did) is cut into chunks too
    g = graph(env, {"src": {"type": "test.counter", "params": {"n": 100, "block": 100}},
                    "sm": {"type": "test.smooth", "in": {"x": "src.x"}}})
    seen.clear()
    runtime_testnodes.Smooth.process = spy
    try:
        res = BatchScheduler(env, use_cache=False, cache_dir=tmp_path, chunk=8).run(
            g, keep_streams=True)
    finally:
        runtime_testnodes.Smooth.process = orig
    assert max(seen) <= 8 + 4 and sum(n - 4 for n in seen) == 100
    np.testing.assert_array_equal(np.asarray(res.streams[("sm", "y")].data), np.asarray(y.data))


def test_spill_of_objects_and_of_changing_shapes(tmp_path):
    from facegraph.runtime import Chunk
    s = Spill(tmp_path)
    s.add(Chunk(np.ones((2, 3)), [0, 1]))
    s.add(Chunk(np.ones((1, 4)), [2]))  # another shape: kept as a list from here on
    c = s.chunk()
    assert len(c) == 3 and [np.shape(r) for r in c.data] == [(3,), (3,), (4,)]
    s = Spill(tmp_path)
    s.add(Chunk([{"a": 1}], [0]))
    assert s.chunk().data == [{"a": 1}]
    assert Spill(tmp_path).chunk() is None


def _real_env():
    from facegraph.runtime import default_environment
    return default_environment()


def test_track_video_and_sparse_overlay_match_the_whole_stream_call(grid_s1, tmp_path):
    """Real GRID s1: tracking (stateful: warm start across chunk boundaries) and an overlay of
    the sparse hand labels (every 15th frame, matched by the overlay itself) give the same
    frames and parameters in chunks of 7 as in one whole-stream call."""
    env = _real_env()
    video = str(grid_s1 / "video" / "bbaf2n.mpg")
    doc = {"facegraph": 1, "nodes": {
        "src": {"type": "io.read_video", "params": {"path": video}},
        "lm": {"type": "io.read_landmarks",
               "params": {"path": str(grid_s1 / "landmarks" / "bbaf2n")}},
        "model": {"type": "face.load", "params": {"face": "grid_s1"}},
        "fit": {"type": "aam.fit", "in": {"frames": "src.frames", "model": "model.aam"}},
        "labels": {"type": "io.overlay", "in": {"frames": "src.frames",
                                                "landmarks": "lm.landmarks"}},
        "mesh": {"type": "io.overlay", "in": {"frames": "labels.frames",
                                              "landmarks": "fit.landmarks",
                                              "model": "model.aam"}}}}
    g = build_graph(load_graph_doc(doc), env)
    out = {}
    for chunk in (0, 7):
        res = BatchScheduler(env, use_cache=False, chunk=chunk).run(
            g, targets=["mesh", "fit"], keep_streams=True)
        out[chunk] = {k: np.asarray(res.streams[k].data) for k in
                      [("mesh", "frames"), ("fit", "params"), ("labels", "frames")]}
        assert len(res.streams[("mesh", "frames")]) == 75
    for k in out[0]:
        np.testing.assert_array_equal(out[7][k], out[0][k], err_msg=str(k))
    src = np.asarray(BatchScheduler(env, use_cache=False).run(
        build_graph(load_graph_doc({"facegraph": 1, "nodes": {"src": doc["nodes"]["src"]}}),
                    env), keep_streams=True).streams[("src", "frames")].data)
    drawn = np.flatnonzero((out[7][("labels", "frames")] != src).any(axis=(1, 2, 3)))
    assert list(drawn) == [0, 15, 30, 45, 60]  # the labelled frames, and only those


def _bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_engine
    finally:
        sys.path.pop(0)
    return bench_engine


def _peak_rss(tmp_path, video, name):
    g = tmp_path / "copy.json"
    g.write_text(json.dumps({"facegraph": 1, "nodes": {
        "src": {"type": "io.read_video", "params": {"path": str(video)}},
        "write": {"type": "io.write_video", "in": {"frames": "src.frames", "audio": "src.audio"},
                  "params": {"path": f"out/{name}.mp4", "preset": "ultrafast"}}}}))
    code, peak, _, err = _bench().run_peak(
        [sys.executable, "-m", "facegraph", "run", str(g), "--no-cache", "--quiet"], tmp_path,
        dict(os.environ), timeout=300)
    assert code == 0, err
    return peak


@pytest.mark.slow
def test_batch_peak_memory_does_not_grow_with_the_input(tmp_path):
    """A real `facegraph run` in batch mode decoding and re-encoding 75 and 1,500 frames (a
    GRID s1 clip looped in the test's folder): the long run's peak RSS is within 1.5x of the
    short one's (whole streams: 1,500 x 311 KB = 450 MB more, 5.6x measured). The sound track
    is a value, held whole: 21 MB of the difference (60 s of 44.1 kHz stereo float32)."""
    from facegraph.nodes.io.media import video_info
    looped = _bench().looped_video
    short = _peak_rss(tmp_path, looped(tmp_path / "v75.mp4", 75), "short")
    long_ = _peak_rss(tmp_path, looped(tmp_path / "v1500.mp4", 1500), "long")
    assert video_info(tmp_path / "out" / "long.mp4")["n_frames"] == 1500
    print(f"batch peak RSS: 75 frames {short / 2**20:.0f} MiB, 1500 frames "
          f"{long_ / 2**20:.0f} MiB")
    assert long_ < 1.5 * short, (short / 2**20, long_ / 2**20)


_LONG_TRACK = r"""
import json, sys
from pathlib import Path
import numpy as np
from facegraph.runtime import Chunk, RunContext
from facegraph.nodes.io.nodes_write import WriteTrack

def hwm():
    return int(Path("/proc/self/status").read_text().split("VmHWM:")[1].split()[0]) * 1024

out, scratch, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
node = WriteTrack({"path": out, "csv": False}, RunContext(node_id="track", cache_dir=scratch))
node.setup({})
rng = np.random.default_rng(0)
lm, pr = rng.normal(180, 40, (25, 68, 2)), rng.normal(0, 1, (25, 40))
for i in range(0, n, 25):  # an hour's track as the tracker hands it over, 25 frames a chunk
    t = np.arange(i, i + 25) * 40000
    node.process({"landmarks": Chunk(lm + i, t), "params": Chunk(pr, t),
                  "converged": Chunk(np.ones(25, bool), t)})
before = hwm()
node.finish()
node.close()
print(json.dumps({"before": before, "after": hwm()}))
"""


@pytest.mark.slow
def test_an_hour_long_track_is_written_without_growing_the_peak(tmp_path):
    """io.write_track on an hour of tracking (90,000 frames: 98 MB of landmarks, 29 MB of
    parameters) in a real subprocess: the streams spilled as they arrived are written out as
    NPZ block by block, so finishing raises the peak RSS by a few MB, not by the track
    (reading the whole spill back and converting it in one piece cost about 130 MB); the NPZ
    reads back whole."""
    out = tmp_path / "hour.npz"
    proc = subprocess.run([sys.executable, "-c", _LONG_TRACK, str(out), str(tmp_path / "scratch"),
                           "90000"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    peak = json.loads(proc.stdout)
    grew = (peak["after"] - peak["before"]) / 2**20
    print(f"write_track of 90,000 frames: peak {peak['before'] / 2**20:.0f} -> "
          f"{peak['after'] / 2**20:.0f} MiB")
    assert grew < 30, grew
    with np.load(out, allow_pickle=False) as z:
        assert z["landmarks"].shape == (90000, 68, 2) and z["params"].shape == (90000, 40)
        assert z["landmarks"].dtype == np.float64 and z["converged"].all()
        np.testing.assert_array_equal(z["timestamps_us"], np.arange(90000) * 40000)
        assert z["landmarks"][89999, 0, 0] > 89975
    assert not list((tmp_path / "scratch").glob(".spill.*"))


def test_long_sound_is_decoded_to_a_memmap(grid_s1, tmp_path, monkeypatch):
    """Past SPILL_BYTES, read_audio decodes into a file (unlinked at once) and returns a
    memmap with the same samples as in memory; the MP4 writer takes it without a copy."""
    from facegraph.nodes.io import media
    from facegraph.nodes.io.writers import _audio_samples
    clip = grid_s1 / "video" / "bbaf2n.mpg"
    ref = media.read_audio(clip)
    monkeypatch.setattr(media, "SPILL_BYTES", 100_000)
    got = media.read_audio(clip, spill_dir=tmp_path / "spill")
    assert isinstance(got.samples, np.memmap) and got.sr == ref.sr
    np.testing.assert_array_equal(np.asarray(got.samples), ref.samples)
    assert not list((tmp_path / "spill").iterdir())
    assert np.shares_memory(_audio_samples(got.samples, "x"), got.samples)


def test_a_timeline_that_writes_nothing_aligns_no_phones(grid_s1, tmp_path):
    """text.export_timeline with no path writes nothing, so the forced alignment feeding it
    (minutes for an hour of sound) is not run at all."""
    from facegraph.runtime.cache import signatures
    env = _real_env()
    clip = str(grid_s1 / "video" / "bbaf2n.mpg")
    doc = {"facegraph": 1, "nodes": {
        "sound": {"type": "io.read_audio", "params": {"path": clip}},
        "phones": {"type": "text.align", "in": {"audio": "sound.audio"},
                   "params": {"transcript": None}},
        "timeline": {"type": "text.export_timeline",
                     "in": {"phones": "phones.phones", "audio": "sound.audio"},
                     "params": {"path": None}}}}
    g = build_graph(load_graph_doc(doc), env)
    sched = BatchScheduler(env, use_cache=False, cache_dir=tmp_path)
    state, _ = sched.plan(g, signatures(g), g.sinks())
    assert state == {"sound": "skip", "phones": "skip", "timeline": "run"}


def _rss_file():
    status = Path("/proc/self/status").read_text()
    return int(status.split("RssFile:")[1].split()[0]) * 1024


def test_a_memmapped_sound_track_leaves_no_pages_behind(grid_s1, tmp_path, monkeypatch):
    """The MP4 writer drops the pages of a memmapped sound track it has checked and encoded,
    so an hour of sound (1.3 GB) does not end up resident; the file still gets all of it."""
    from facegraph.nodes.common import Waveform
    from facegraph.nodes.io import media
    from facegraph.nodes.common import release_pages
    from facegraph.nodes.io.writers import Mp4Writer
    big = np.memmap(tmp_path / "big.f32", np.float32, "w+", shape=(10_000_000, 1))
    big[:] = 0.25
    big.flush()
    del big
    ro = np.memmap(tmp_path / "big.f32", np.float32, "r", shape=(10_000_000, 1))
    before = _rss_file()
    assert float(ro[::1024].sum()) > 0 and float(np.asarray(ro).sum()) > 0  # touch 40 MB
    touched = _rss_file()
    release_pages(ro, ro.ctypes.data + ro.nbytes)
    assert touched - before > 30e6 and touched - _rss_file() > 30e6
    monkeypatch.setattr(media, "SPILL_BYTES", 100_000)
    clip = grid_s1 / "video" / "bbaf2n.mpg"
    wave = media.read_audio(clip, spill_dir=tmp_path / "spill")
    frames, _, fps = media.read_video(clip)
    w = Mp4Writer(tmp_path / "out.mp4", fps, Waveform(wave.samples, wave.sr, str(clip)),
                  preset="ultrafast")
    w.write(frames)
    w.close()
    back = media.read_audio(tmp_path / "out.mp4")
    assert abs(back.duration_s - len(frames) / fps) < 0.1


_SOUND_PATH = r"""
import json, sys
from pathlib import Path
from facegraph.nodes.aam import AAM
from facegraph.nodes.audio.nodes_features import AudioFrames
from facegraph.nodes.io.nodes_read import ReadAudio
from facegraph.nodes.speech.motion import MotionIndex
from facegraph.nodes.speech.nodes_motion import AddMotion
from facegraph.nodes.text.align import pause_cuts
from facegraph.runtime import RunContext, load_environment, run_node

def hwm():
    return int(Path("/proc/self/status").read_text().split("VmHWM:")[1].split()[0]) * 1024

wav, work, model, index = sys.argv[1:5]
codec = load_environment().types["Audio"]
model, index = AAM.load(model), MotionIndex.load(index)
before = hwm()
# what voice_to_face does with its sound: decoded by its source, cached by the value cache
# (and handed on as the cache loads it back), framed, its prosody, its pauses looked for
sound = run_node(ReadAudio, {"path": wav}, {}, RunContext(node_id="sound", cache_dir=work))
codec.save(sound["audio"], Path(work) / "entry")
sound = codec.load(Path(work) / "entry")
frames = AudioFrames({}, RunContext(node_id="frames"))
frames.setup({"audio": sound})
n = sum(len(out["blocks"]) for out in frames.generate())
AddMotion({}, RunContext(node_id="move")).setup({"motion": index, "audio": sound,
                                                 "model": model})
cuts = pause_cuts(sound.samples, sound.sr)
print(json.dumps({"before": before, "peak": hwm(), "frames": n, "cuts": len(cuts),
                  "bytes": sound.samples.nbytes}))
"""


def _sound_path_peak(tmp_path, wav, model, index):
    work = tmp_path / f"work_{wav.stem}"
    proc = subprocess.run([sys.executable, "-c", _SOUND_PATH, str(wav), str(work), str(model),
                           str(index)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_a_long_sound_is_read_by_windows_not_copied_whole(grid_s1, grid_aam_folder,
                                                          motion_setup, tmp_path):
    """voice_to_face's sound path on 10 minutes of 44.1 kHz stereo (212 MB of float32, a GRID
    s1 clip's sound looped in a WAV in the test's folder) against 2 minutes, in real
    subprocesses: io.read_audio, the value cache's Audio codec, audio.frames (mixing and
    resampling to 16 kHz), speech.add_motion's prosody and text.align's pause search read the
    sound by windows, so the peak RSS grows by a fraction of the sound, not by copies of it
    (each whole mono or 16 kHz copy, or the resident pages of a memmap read through, was
    part of the peak: an hour of voice_to_face peaked at 2.47x its 3 s run)."""
    import scipy.io.wavfile
    from facegraph.nodes.io.media import read_audio
    clip = read_audio(grid_s1 / "video" / "bbaf2n.mpg")
    assert clip.sr == 44100 and clip.samples.shape[1] == 2
    one = (np.asarray(clip.samples) * 32767).astype(np.int16)
    index = tmp_path / "motion"
    motion_setup[0].save(index)
    peaks = {}
    for minutes in (2, 10):
        n = minutes * 60 * clip.sr
        wav = tmp_path / f"sound{minutes}.wav"
        scipy.io.wavfile.write(wav, clip.sr, np.tile(one, (-(-n // len(one)), 1))[:n])
        peaks[minutes] = _sound_path_peak(tmp_path, wav, grid_aam_folder, index)
        wav.unlink()
        assert peaks[minutes]["frames"] == minutes * 60 * 25
    long_, short = peaks[10], peaks[2]
    grew = (long_["peak"] - short["peak"]) / 2**20
    print(f"sound path peak RSS: 2 min {short['peak'] / 2**20:.0f} MiB, 10 min "
          f"{long_['peak'] / 2**20:.0f} MiB (the sound: {long_['bytes'] / 2**20:.0f} MiB)")
    assert long_["bytes"] == 10 * 60 * 44100 * 2 * 4 and long_["cuts"] >= 11  # 60 s pieces
    # what does grow: the motion track (45 float64 a frame, 12,000 frames more: 4 MiB, built
    # in two arrays)
    assert grew < 0.15 * long_["bytes"] / 2**20, grew

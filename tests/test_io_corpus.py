"""The GRID corpus reader, word alignments and .pts landmarks on the real sample data."""

from __future__ import annotations

import numpy as np
import pytest

from facegraph.nodes.common import split_clips
from facegraph.nodes.io.corpus import (SOUND_SR, corpus_sound, grid_sentence, read_align,
                                       read_clip_landmarks, read_grid_corpus, stack_landmarks)
from facegraph.nodes.io.media import read_audio
from facegraph.nodes.io.pts import read_pts, write_pts
from facegraph.runtime import InputError


@pytest.fixture(scope="session")
def corpus(grid_s1):
    return read_grid_corpus(grid_s1)


def test_grid_s1_clips_and_transcripts(corpus, grid_s1):
    assert len(corpus.clips) == 300 and corpus.names() == sorted(corpus.names())
    clip = corpus.clips[0]
    assert clip.name == "bbaf2n"
    assert clip.transcript == "bin blue at f two now"
    assert clip.video.endswith("video/bbaf2n.mpg")
    assert clip.align.endswith("align/bbaf2n.align")
    assert clip.landmarks_dir.endswith("landmarks/bbaf2n")


def test_transcripts_follow_the_grammar_the_names_spell(corpus):
    # two independent sources of the sentence: the .align words and the clip name
    for clip in corpus.clips:
        assert clip.transcript == grid_sentence(clip.name), clip.name
        assert len(clip.transcript.split()) == 6


def test_read_align(grid_s1):
    words = read_align(grid_s1 / "align" / "bbaf2n.align")
    assert [w.word for w in words] == "bin blue at f two now".split()
    assert words[0].start_s == pytest.approx(23750 / 25000) and words[0].end_s == pytest.approx(1.18)
    assert words[-1].end_s == pytest.approx(53000 / 25000)
    full = read_align(grid_s1 / "align" / "bbaf2n.align", keep_silence=True)
    assert full[0].word == "sil" and full[-1].end_s == pytest.approx(74500 / 25000)
    assert all(a.end_s == pytest.approx(b.start_s) for a, b in zip(full, full[1:]))


def test_bad_align(tmp_path):
    p = tmp_path / "bad.align"
    p.write_text("0 100 sil\n100 x bin\n")
    with pytest.raises(InputError, match="bad.align:2"):
        read_align(p)
    p.write_text("0 100 sil\n50 20 bin\n")
    with pytest.raises(InputError, match="bad.align:2.*increase"):
        read_align(p)


def test_subsets(grid_s1, corpus):
    train, heldout = split_clips(corpus.names())
    held = read_grid_corpus(grid_s1, split="heldout")
    tr = read_grid_corpus(grid_s1, split="train")
    assert held.names() == heldout and len(held.clips) == 30
    assert tr.names() == train and len(tr.clips) == 270
    assert not set(held.names()) & set(tr.names())
    assert read_grid_corpus(grid_s1, count=5).names() == corpus.names()[:5]
    assert read_grid_corpus("data:grid_s1", count=5).names() == corpus.names()[:5]
    assert read_grid_corpus(grid_s1, split="heldout", count=2).names() == heldout[:2]
    some = read_grid_corpus(grid_s1, clips=["swai1s", "bbaf2n"])
    assert some.names() == ["bbaf2n", "swai1s"]
    assert some.clips[1].transcript == "set white at i one soon"


def test_subset_errors(grid_s1):
    with pytest.raises(InputError, match="no clips named.*nosuch"):
        read_grid_corpus(grid_s1, clips=["bbaf2n", "nosuch"])
    heldout = split_clips(read_grid_corpus(grid_s1).names())[1]
    with pytest.raises(InputError, match="not in the 'train' split"):
        read_grid_corpus(grid_s1, clips=[heldout[0]], split="train")
    with pytest.raises(InputError, match="split"):
        read_grid_corpus(grid_s1, split="test")
    with pytest.raises(InputError, match="count"):
        read_grid_corpus(grid_s1, count=0)
    with pytest.raises(InputError, match="no such corpus"):
        read_grid_corpus(grid_s1 / "nosuch")


def test_grid_others_and_talking_face(data_root):
    others = read_grid_corpus(data_root / "grid_others")
    assert len(others.clips) == 10
    by = {c.name: c for c in others.clips}
    assert by["id2_vcd_swwp2s"].align.endswith("swwp2s.align")  # speaker prefix in the name
    assert by["id2_vcd_swwp2s"].transcript == "set white with p two soon"
    assert by["brbk7n"].align is None and by["brbk7n"].transcript == "bin red by k seven now"
    assert all(c.landmarks_dir for c in others.clips)
    tf = read_grid_corpus(data_root / "talking_face")
    assert tf.names() == ["franck"] and tf.clips[0].align is None
    lm = read_clip_landmarks(tf.clips[0])
    assert len(lm) > 100 and all(k % 24 == 0 for k in lm)


def test_clip_landmarks(corpus, grid_s1):
    lm = read_clip_landmarks(corpus.clips[0])
    assert list(lm) == [0, 15, 30, 45, 60]
    raw = np.loadtxt(grid_s1 / "landmarks" / "bbaf2n" / "0015.pts", skiprows=3, max_rows=68)
    np.testing.assert_allclose(lm[15], raw - 1)  # 1-based on disk, 0-based in memory
    assert lm[0].shape == (68, 2) and 0 < lm[0][:, 0].min() and lm[0][:, 0].max() < 360
    frames, pts = stack_landmarks(lm)
    assert frames.tolist() == [0, 15, 30, 45, 60] and pts.shape == (5, 68, 2)


def test_pts_round_trip(tmp_path, grid_s1):
    pts = read_pts(grid_s1 / "landmarks" / "bbaf2n" / "0030.pts")
    pts = pts + np.random.default_rng(1).uniform(-0.3, 0.3, pts.shape)  # sub-pixel values
    write_pts(tmp_path / "a.pts", pts)
    np.testing.assert_allclose(read_pts(tmp_path / "a.pts"), pts, atol=6e-4)


@pytest.fixture
def pts_text(grid_s1):
    return (grid_s1 / "landmarks" / "bbaf2n" / "0000.pts").read_text()


def test_pts_wrong_count(tmp_path, pts_text):
    lines = pts_text.splitlines()
    p = tmp_path / "short.pts"
    p.write_text("\n".join(lines[:3] + lines[3:70] + ["}"]) + "\n")  # 67 points, header says 68
    with pytest.raises(InputError, match="short.pts.*67"):
        read_pts(p)
    p.write_text(pts_text.replace("n_points: 68", "n_points: 67")
                 .replace(lines[3] + "\n", "", 1))
    with pytest.raises(InputError, match="short.pts: expected 68 points, found 67"):
        read_pts(p)


def test_pts_nan_and_outside(tmp_path, pts_text, corpus):
    lines = pts_text.splitlines()
    p = tmp_path / "nan.pts"
    p.write_text("\n".join(lines[:10] + ["nan 12.0"] + lines[11:]) + "\n")
    with pytest.raises(InputError, match="nan.pts.*NaN"):
        read_pts(p)
    far = tmp_path / "lm"
    far.mkdir()
    (far / "0000.pts").write_text("\n".join(lines[:10] + ["900.0 100.0"] + lines[11:]) + "\n")
    with pytest.raises(InputError, match="0000.pts.*outside the 360x288"):
        read_clip_landmarks(far, image_size=(288, 360))
    assert len(read_clip_landmarks(far, image_size=None)) == 1


def test_corpus_sound_is_decoded_once_and_read_back_from_the_cache(corpus, tmp_path):
    names = corpus.names()[:3]
    calls = []
    first = corpus_sound(corpus, names, cache=tmp_path,
                         progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    want = read_audio(corpus.clips[0].video, sr=SOUND_SR, mono=True).mono()
    assert first[names[0]].dtype == np.float32 and np.array_equal(first[names[0]], want)
    assert 2.5 < len(want) / SOUND_SR < 3.5           # a GRID clip is 3 s
    again = corpus_sound(corpus, names[::-1], cache=tmp_path,   # any order: the same entry
                         progress=lambda done, total: calls.append("decoded again"))
    assert len(calls) == 3 and all(np.array_equal(first[n], again[n]) for n in names)
    with pytest.raises(InputError, match="no clips named"):
        corpus_sound(corpus, ["nosuchclip"], cache=tmp_path)


def test_corpus_sound_of_many_clips_is_decoded_over_the_cores_the_same(corpus, tmp_path):
    names = corpus.names()[:95]   # 4 parts of at most 30 clips: the worker processes decode
    calls = []
    sound = corpus_sound(corpus, names, cache=tmp_path,
                         progress=lambda done, total: calls.append((done, total)))
    assert list(sound) == names and calls[-1] == (95, 95) and len(calls) >= 4
    by_name = {c.name: c for c in corpus.clips}
    for n in names[::23]:   # the same samples as one read_audio in this process
        want = read_audio(by_name[n].video, sr=SOUND_SR, mono=True).mono()
        assert sound[n].dtype == np.float32 and np.array_equal(sound[n], want)

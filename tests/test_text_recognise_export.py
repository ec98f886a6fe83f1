"""Lip-sync from audio alone (pocketsphinx phone recognition) and the Rhubarb-compatible
exports (JSON, TSV, XML, Moho DAT, phones TSV), each read back."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from facegraph.nodes.common import split_clips
from facegraph.nodes.io.media import read_audio
from facegraph.nodes.text import align as A
from facegraph.nodes.text import export as X
from facegraph.nodes.text.nodes_text import Align, ExportTimeline
from facegraph.nodes.text.phones import PHONES, check_track
from facegraph.runtime import InputError, run_node


def frame_labels(track, n):
    """One phone per 10 ms frame (pauses as SIL)."""
    lab = np.array(["SIL"] * n, dtype=object)
    for p, a, b in zip(track["phone"], track["start_s"], track["end_s"]):
        lab[int(round(a * 100)):int(round(b * 100))] = "SIL" if p in ("SIL", "SP") else p
    return lab


@pytest.fixture(scope="module")
def heldout(grid_s1):
    names = sorted(p.stem for p in (grid_s1 / "align").glob("*.align"))
    return split_clips(names)[1][:3]


def test_recognised_phones_agree_with_the_forced_alignment_on_heldout_clips(grid_s1, heldout):
    rec, al = A.PhoneRecogniser(), A.Aligner(confidence=False)
    agree, vis = [], []
    for clip in heldout:
        w = read_audio(grid_s1 / "video" / f"{clip}.mpg")
        words = A.grid_transcript(A.read_grid_align(grid_s1 / "align" / f"{clip}.align"))
        ref = al.align(w.mono(), w.sr, words)
        hyp = rec.recognise(w.mono(), w.sr, clip)
        check_track(hyp)
        assert hyp["recognised"] and hyp["words"] == [] and set(hyp["word"]) == {-1}
        assert hyp["start_s"][0] == 0.0 and abs(hyp["end_s"][-1] - w.duration_s) < 0.02
        assert len(hyp["phone"]) >= 8   # a six-word GRID sentence, not one long silence
        n = int(round(w.duration_s * 100))
        r, h = frame_labels(ref, n), frame_labels(hyp, n)
        agree.append(np.mean(r == h))
        vis.append(np.mean([X.RHUBARB[a] == X.RHUBARB[b] for a, b in zip(r, h)]))
    # measured 0.68 phone / 0.77 Rhubarb-shape agreement on 8 held-out clips; chance is far lower
    assert np.mean(agree) > 0.5 and np.mean(vis) > 0.6


def test_a_long_recording_is_recognised_in_segments_cut_at_pauses(grid_s1, heldout, monkeypatch):
    """Past SEGMENT_S the phone loop decodes pieces cut at the quietest moment near each limit
    (memory bounded for an hour of sound): on 4 GRID clips back to back (12 s, stereo, cut
    every 4 s at most) the cuts fall in pauses and the phones agree with one whole-utterance
    decoding of the same sound."""
    waves = [read_audio(grid_s1 / "video" / f"{c}.mpg") for c in heldout + heldout[:1]]
    y = np.concatenate([np.asarray(w.samples) for w in waves])  # (n, 2) at 44.1 kHz
    sr = waves[0].sr
    whole = A.PhoneRecogniser().recognise(y, sr, "whole")
    monkeypatch.setattr(A, "SEGMENT_S", 4.0)
    monkeypatch.setattr(A, "PAUSE_SEARCH_S", 1.5)
    cuts = A.pause_cuts(y, sr)
    assert len(cuts) >= 4 and cuts[0] == 0 and np.all(np.diff(cuts) <= 400)
    mono = y.mean(axis=1)
    rms = lambda f: np.sqrt(np.mean(np.square(mono[int(f * sr / 100) - 441:int(f * sr / 100) + 441])))
    loud = np.sqrt(np.mean(np.square(mono)))
    assert all(rms(c) < 0.3 * loud for c in cuts[1:-1]), [rms(c) / loud for c in cuts[1:-1]]
    pieces = A.PhoneRecogniser().recognise(y, sr, "pieces")
    check_track(pieces)
    assert pieces["end_s"][-1] == pytest.approx(whole["end_s"][-1]) == pytest.approx(
        len(y) / sr, abs=0.02)
    n = int(round(len(y) / sr * 100))
    a, b = frame_labels(whole, n), frame_labels(pieces, n)
    agree = np.mean(a == b)  # cepstral means per piece differ: not identical, close
    shapes = np.mean([X.RHUBARB[u] == X.RHUBARB[v] for u, v in zip(a, b)])
    assert agree > 0.7 and shapes > 0.8, (agree, shapes)
    short = A.PhoneRecogniser().recognise(y[:3 * sr], sr)  # one piece: as before
    assert short["phone"] == A.PhoneRecogniser().recognise(y[:3 * sr].mean(axis=1), sr)["phone"]


def test_recognised_track_from_segments_closes_gaps_and_merges_pauses():
    segs = [("SIL", 0, 20), ("+NSN+", 21, 30), ("B", 31, 40), ("AH0", 42, 50), ("SIL", 51, 80)]
    tr = A.recognised_track(segs, 100)
    assert tr["phone"] == ["SIL", "B", "AH", "SIL"]
    assert tr["start_s"] == pytest.approx([0.0, 0.31, 0.42, 0.51]) and tr["end_s"][-1] == 1.0
    assert A.recognised_track([], 50)["phone"] == ["SIL"]
    with pytest.raises(InputError, match="shorter than 0.1 s"):
        A.PhoneRecogniser().recognise(np.zeros(100, np.float32), 16000)


def test_align_node_without_transcript_recognises(grid_s1):
    w = read_audio(grid_s1 / "video" / "bbaf2n.mpg")
    for params in ({}, {"transcript": None}, {"transcript": "  "}):
        out = run_node(Align, params, {"audio": w})
        assert out["report"]["recognised"] is True and out["phones"]["recognised"]


def test_every_export_is_written_and_read_back(tmp_path, grid_s1):
    w = read_audio(grid_s1 / "video" / "bbaf2n.mpg")
    phones = A.Aligner(confidence=False).align(w.mono(), w.sr, "bin blue at f two now")
    paths = run_node(ExportTimeline, {"path": str(tmp_path / "cues.json"), "dat_fps": 25.0},
                     {"phones": phones, "audio": w})["paths"]
    assert [p.rsplit("cues", 1)[1] for p in paths] == list(X.TIMELINE_FILES)
    js, tsv, ptsv, xml, dat = (open(p).read() for p in paths)
    # JSON: Rhubarb's keys, its shapes, contiguous cues covering the phones
    tl = json.loads(js)
    assert tl["metadata"]["soundFile"] == w.source
    assert tl["metadata"]["duration"] == pytest.approx(w.duration_s, abs=1e-3)
    cues = tl["mouthCues"]
    assert {c["value"] for c in cues} <= set("ABCDEFGHX")
    assert cues[0]["value"] == "X" and cues[0]["start"] == 0.0
    assert all(a["end"] == b["start"] and a["value"] != b["value"] for a, b in zip(cues, cues[1:]))
    assert "A" in [c["value"] for c in cues] and "G" in [c["value"] for c in cues]  # B of bin, F
    assert {p["value"] for p in tl["phones"]} <= set(PHONES)
    # TSV: start<TAB>shape per cue, then the end with X
    rows = [line.split("\t") for line in tsv.splitlines()]
    assert [r[1] for r in rows[:-1]] == [c["value"] for c in cues] and rows[-1][1] == "X"
    assert [float(r[0]) for r in rows[:-1]] == pytest.approx([c["start"] for c in cues])
    # phones TSV
    prow = [line.split("\t") for line in ptsv.splitlines()]
    assert [r[1] for r in prow[:-1]] == phones["phone"]
    # XML
    root = ET.fromstring(xml)
    assert root.tag == "rhubarbResult"
    assert root.findtext("metadata/soundFile") == w.source
    assert float(root.findtext("metadata/duration")) == pytest.approx(w.duration_s, abs=1e-3)
    xc = root.findall("mouthCues/mouthCue")
    assert [(float(c.get("start")), float(c.get("end")), c.text) for c in xc] == [
        (pytest.approx(c["start"]), pytest.approx(c["end"]), c["value"]) for c in cues]
    # Moho DAT: frame numbers from 1 at 25 fps, increasing, the shapes of the cues
    lines = dat.splitlines()
    assert lines[0] == "MohoSwitch1"
    frames = [(int(a), b) for a, b in (line.split() for line in lines[1:])]
    assert frames[0] == (1, "X") and frames[-1][1] == "X"
    assert all(f1 < f2 for (f1, _), (f2, _) in zip(frames, frames[1:]))
    by_frame = dict(frames)
    for c in cues:
        f = int(round(c["start"] * 25)) + 1
        if sum(1 for d in cues if int(round(d["start"] * 25)) + 1 == f) == 1:
            assert by_frame[f] == c["value"]
    assert frames[-1][0] == int(round(cues[-1]["end"] * 25)) + 1


def test_export_escapes_and_rejects_bad_rates(tmp_path):
    tl = X.timeline({"phone": ["SIL"], "start_s": [0.0], "end_s": [0.5]},
                    source='a <b> & "c".wav')
    assert ET.fromstring(X.timeline_xml(tl)).findtext("metadata/soundFile") == 'a <b> & "c".wav'
    with pytest.raises(InputError, match="dat_fps"):
        X.timeline_dat(tl, fps=0)

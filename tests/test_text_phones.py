"""Text family, phone side: espeak-ng synthesis, pocketsphinx alignment, exports (real audio)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facegraph.nodes.io.media import read_audio
from facegraph.nodes.text import align as A
from facegraph.nodes.text import espeak as E
from facegraph.nodes.text import export as X
from facegraph.nodes.text.nodes_text import Align, AlignCorpus, ExportTimeline, Speak
from facegraph.nodes.text.phones import PHONES, espeak_to_arpabet, strip_stress
from facegraph.runtime import InputError, RunContext, run_node


# --- espeak-ng -------------------------------------------------------------------------------

def test_speak_grid_sentence_has_expected_phones_and_audio():
    audio, tr = E.synthesize("bin blue at f two now")
    assert audio.sr == 22050 and audio.samples.shape[1] == 1
    assert 0.8 < audio.duration_s < 4.0
    speech = [p for p in tr["phone"] if p not in ("SIL", "SP")]
    assert speech == "B IH N B L UW AE T EH F T UW N AW".split()
    assert tr["phone"][0] == "SIL" and tr["phone"][-1] == "SIL"
    assert tr["words"] == ["bin", "blue", "at", "f", "two", "now"]
    s, e = np.array(tr["start_s"]), np.array(tr["end_s"])
    assert np.allclose(s[1:], e[:-1]) and abs(e[-1] - audio.duration_s) < 0.01
    # the audio is loud where the phones are speech, quiet in the leading silence
    y = audio.mono()
    lead = y[:int(tr["end_s"][0] * audio.sr)]
    body = y[int(tr["start_s"][1] * audio.sr):int(tr["end_s"][-2] * audio.sr)]
    assert np.sqrt(np.mean(body ** 2)) > 10 * (np.sqrt(np.mean(lead ** 2)) + 1e-6)


def test_speak_digits_symbols_and_unknown_words_use_espeak_rules():
    _, tr = E.synthesize("42 & zxqv")
    speech = [p for p in tr["phone"] if p not in ("SIL", "SP")]
    # forty-two and ... z-x-q-v: F AO R T IY T UW at the start, AE N D for '&'
    assert speech[:7] == "F AO R T IY T UW".split()
    assert "AE N D".split() == speech[7:10]
    assert set(speech) <= set(PHONES) and tr["unknown_espeak"] == []


@pytest.mark.parametrize("text", ["", "   ", "...!?", "-- ,;"])
def test_speak_rejects_empty_and_punctuation_only(text):
    with pytest.raises(InputError, match="text.speak"):
        E.synthesize(text)


def test_long_text_in_pieces_with_progress():
    text = " ".join(["The quick brown fox jumps over the lazy dog."] * 30)
    seen = []
    audio, tr = E.synthesize(text, piece_chars=200, progress=lambda d, n: seen.append((d, n)))
    assert len(seen) >= 6 and seen[-1][0] == seen[-1][1]
    assert abs(tr["end_s"][-1] - audio.duration_s) < 0.01
    assert tr["words"].count("fox") == 30
    assert np.all(np.diff(tr["start_s"]) > 0)


def test_espeak_table_and_stress():
    assert espeak_to_arpabet("'aU") == (("AW",), True)
    assert espeak_to_arpabet("A@") == (("AA", "R"), True)
    assert espeak_to_arpabet("zz9")[1] is False
    assert strip_stress("AH0") == "AH" and strip_stress("<sil>") == "SIL"


def test_speak_node_outputs_phones_and_audio():
    out = run_node(Speak, {"text": "set white by a one again"})
    assert out["audio"].sr == 22050
    assert out["phones"]["words"][0] == "set"


# --- pocketsphinx ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bbaf2n(grid_s1):
    return read_audio(grid_s1 / "video" / "bbaf2n.mpg")


def test_alignment_matches_grid_word_timings(grid_s1):
    clips = A.grid_clips(grid_s1)[:4]
    out = A.align_corpus(grid_s1, clips)
    assert sorted(out["clips"]) == clips and not out["failed"]
    errs = np.concatenate([A.word_boundary_errors(out["clips"][c], out["grid_words"][c])
                           for c in clips])
    assert len(errs) == 4 * 6 * 2
    assert np.median(errs) < 0.03
    tr = out["clips"][clips[0]]
    assert tr["phone"][0] == "SIL" and tr["phone"][-1] == "SIL"
    assert set(tr["phone"]) <= set(PHONES)
    json.dumps(out)   # JSON-able: the runtime caches it as a value


def test_mismatched_transcript_scores_low_or_fails(bbaf2n):
    al = A.Aligner()
    good = al.align(bbaf2n.mono(), bbaf2n.sr, "bin blue at f two now")
    assert good["ok"] and good["score"] > 0.8
    for wrong in ("place green with q nine soon", "bin blue"):
        bad = al.align(bbaf2n.mono(), bbaf2n.sr, wrong)
        assert bad["score"] < 0.5
        if not bad["ok"]:
            assert bad["phone"] == []      # no invented timings


def test_transcript_with_digits_and_unknown_words(bbaf2n):
    out = A.Aligner(confidence=False).align(bbaf2n.mono(), bbaf2n.sr, "Bin blue, at F 2 now!")
    assert out["ok"] and out["added_words"] == ["2"]
    assert out["words"] == ["bin", "blue", "at", "f", "2", "now"]


def test_align_node_fails_clearly_on_wrong_transcript(bbaf2n):
    with pytest.raises(InputError, match="does not match"):
        run_node(Align, {"transcript": "place green with q nine soon"}, {"audio": bbaf2n})
    # no transcript: the phones are recognised from the audio alone (issue 15), not an error
    rec = run_node(Align, {}, {"audio": bbaf2n})
    assert rec["report"]["recognised"] and rec["phones"]["words"] == []
    out = run_node(Align, {"transcript": "bin blue at f two now"}, {"audio": bbaf2n})
    assert out["report"]["score"] > 0.8 and out["phones"]["words"][-1] == "now"


def test_align_corpus_node_split_and_progress(data_root):
    events = []
    ctx = RunContext(node_id="ac", data_root=str(data_root),
                     emit=lambda name, **kw: events.append((name, kw)))
    out = run_node(AlignCorpus, {"split": "heldout", "count": 2}, ctx=ctx)["alignment"]
    assert len(out["clips"]) == 2
    assert any(n == "progress" for n, _ in events)
    with pytest.raises(InputError, match="not a GRID"):
        run_node(AlignCorpus, {"root": str(data_root / "mesh")}, ctx=ctx)


# --- exports ---------------------------------------------------------------------------------

def test_timeline_json_and_tsv_written_and_read_back(tmp_path):
    _, tr = E.synthesize("bin blue at f two now")
    out = run_node(ExportTimeline, {"path": str(tmp_path / "tl.json"), "sound": "x.wav"},
                   {"phones": tr})
    paths = out["paths"]
    tl = json.loads(open(paths[0]).read())
    assert tl["mouthCues"][0]["value"] == "X" and tl["metadata"]["soundFile"] == "x.wav"
    assert [c["value"] for c in tl["mouthCues"]][1] == "A"       # the B of "bin" closes the lips
    assert any(c["value"] == "G" for c in tl["mouthCues"])       # the F of "f"
    lines = open(paths[1]).read().splitlines()
    assert lines[0] == "0.000\tX" and len(lines) == len(tl["mouthCues"]) + 1
    phones = open(paths[2]).read().splitlines()
    assert phones[1].split("\t")[1] == "B"
    assert run_node(ExportTimeline, {"path": None}, {"phones": tr})["paths"] == []
    with pytest.raises(InputError, match="visemes"):
        X.timeline(tr, visemes="data")


# --- graphs ----------------------------------------------------------------------------------

@pytest.mark.parametrize("graph", ["text_to_face.json", "lipsync.json"])
def test_graphs_validate(graph):
    import subprocess
    import sys
    from facegraph.runtime.paths import project_root
    path = project_root() / "graphs" / graph
    r = subprocess.run([sys.executable, "-m", "facegraph", "validate", str(path), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    bad = subprocess.run([sys.executable, "-m", "facegraph", "validate", str(path), "--set",
                          "k=0"], capture_output=True, text=True)
    assert bad.returncode == 1 and "k" in bad.stdout

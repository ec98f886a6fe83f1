"""Forced alignment of speech to its transcript at phone level, with pocketsphinx; and phone
recognition from the recording alone (no transcript).

pocketsphinx 5 (its US-English acoustic model and CMU dictionary ship in the wheel) aligns in
two passes: ``set_align_text`` and a decode give the word segmentation, ``set_alignment`` and a
second decode give phones (10 ms frames). A transcript that does not fit the audio either fails
to align (score 0, no timings invented) or aligns with a poor acoustic fit: the confidence
compares the forced alignment's acoustic log-likelihood per frame with an unconstrained phone
loop's (the usual likelihood-ratio confidence), mapped to 0..1 by a logistic calibrated on GRID
s1 (correct transcripts: ratio median -6, wrong ones: median -19, units of pocketsphinx's
log base 1.0001 after its score scaling).

Without a transcript, :func:`recognise_phones` decodes the recording with pocketsphinx's
free phone loop (``allphone`` with the phone language model in the wheel), as Rhubarb Lip Sync
does for audio without dialog text: the phones are less exact than a forced alignment's (GRID s1
held-out clips: frame-level agreement with the forced alignment in ``benchmarks/bench_newcomer``),
but they need nothing but the audio.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import threading
from math import gcd
from pathlib import Path

import numpy as np
from pocketsphinx import Decoder, get_model_path

from facegraph.nodes.common import read_rows
from facegraph.nodes.io.corpus import SOUND_SR, corpus_sound, read_grid_corpus
from facegraph.runtime import InputError
from facegraph.runtime.parallel import cpu_workers, process_map, worker_kept

from .espeak import pronounce
from .phones import PAUSES, PHONE_INDEX, label_pauses, make_track, strip_stress

SR = 16000          # pocketsphinx's model rate
FRAME_S = 0.01      # pocketsphinx frame period
GRID_UNIT_S = 1.0 / 25000.0   # GRID .align time unit
# logistic calibration of the per-frame log-likelihood ratio (see the module docstring)
CONF_CENTER, CONF_SCALE = -12.0, 2.5
# the fraction of loud frames inside pauses an alignment may have before its score drops,
# reaching 0 at OK + SPAN (GRID s1, 15 clips: correct transcripts 0.00-0.12, the last two
# words missing 0.03-0.50, the first word missing 0.04-0.23: a heuristic, not a guarantee)
SIL_SPEECH_OK, SIL_SPEECH_SPAN = 0.12, 0.2
_LOG_BASE = math.log(1.0001)
_LOCK = threading.Lock()


def to_pcm16(y, sr):
    """Mono float samples at ``sr`` -> 16 kHz int16 bytes (polyphase resampling)."""
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if sr != SR:
        # only when resampling: the corpus sound the alignment workers get is 16 kHz already,
        # and scipy.signal (700 modules) cost each of them 0.5-0.8 CPU s
        from scipy.signal import resample_poly  # deferred: heavy (CONTRIBUTING.md, "Imports")
        g = gcd(int(sr), SR)
        y = resample_poly(y, SR // g, int(sr) // g)
    return (np.clip(y, -1.0, 1.0) * 32767.0).astype(np.int16).tobytes()


def decoder_input(y, sr, source="audio"):
    """Mono samples ``y`` at ``sr`` -> (16 kHz int16 bytes, number of 10 ms frames); an
    InputError naming ``source`` when shorter than 0.1 s or not finite."""
    y = np.asarray(y, dtype=np.float32).reshape(-1)
    if y.size < sr * 0.1 or not np.all(np.isfinite(y)):
        raise InputError(f"text.align: {source} is shorter than 0.1 s or not finite")
    pcm = to_pcm16(y, sr)
    return pcm, len(pcm) // 2 // int(SR * FRAME_S)


def normalise_transcript(text):
    """Lower-case words: punctuation dropped (apostrophes inside words kept)."""
    words = re.findall(r"[a-z0-9]+(?:'[a-z]+)?", text.lower())
    return words


class Aligner:
    """Phone-level forced aligner (pocketsphinx), reusable across utterances.

    Parameters
    ----------
    confidence : bool
        Also decode with a free phone loop to score the fit (about 0.15 s per 3 s of audio).
        Without it the score is 1 for any transcript that aligns at all.
    """

    def __init__(self, confidence=True):
        self.confidence = confidence
        self._decoder = None
        self._loop = None

    def _decoders(self):
        if self._decoder is None:
            # cmn="batch": cepstral mean over the whole utterance, so the features do not
            # depend on the utterances this decoder saw before (its search still does, a
            # little: see align_corpus)
            self._decoder = Decoder(samprate=SR, bestpath=False, loglevel="FATAL", cmn="batch")
        if self.confidence and self._loop is None:
            lm = os.path.join(get_model_path(), "en-us", "en-us-phone.lm.bin")
            self._loop = Decoder(samprate=SR, allphone=lm, bestpath=False, loglevel="FATAL",
                                 cmn="batch")
        return self._decoder, self._loop

    def _add_missing_words(self, words):
        """Words not in the CMU dictionary get espeak-ng's pronunciation; returns them."""
        dec = self._decoder
        added = []
        for w in dict.fromkeys(words):
            if dec.lookup_word(w) is None:
                phones = pronounce(w)
                if not phones:
                    raise InputError(f"text.align: cannot pronounce transcript word {w!r}")
                dec.add_word(w, " ".join(phones), True)
                added.append(w)
        return added

    def align(self, y, sr, transcript, source="audio"):
        """Align mono samples ``y`` (any rate ``sr``) to ``transcript``.

        Returns
        -------
        dict
            A PhoneTrack (see :mod:`.phones`) with ``score`` (0..1), ``ok`` (bool),
            ``llr_per_frame`` and ``added_words`` (pronounced by espeak-ng). When the
            transcript cannot be aligned at all, ``ok`` is False, ``score`` 0 and the phones
            are empty: no timings are invented.
        """
        words = normalise_transcript(transcript)
        if not words:
            raise InputError(f"text.align: the transcript for {source} has no words")
        pcm, n_frames = decoder_input(y, sr, source)
        with _LOCK:
            dec, loop = self._decoders()
            added = self._add_missing_words(words)
            dec.set_align_text(" ".join(words))
            dec.start_utt()
            dec.process_raw(pcm, full_utt=True)
            dec.end_utt()
            if dec.hyp() is None:   # no path through the transcript: do not touch the result
                return _failed(words, added)
            forced = _seg_loglik(dec)
            dec.set_alignment()
            dec.start_utt()
            dec.process_raw(pcm, full_utt=True)
            dec.end_utt()
            alignment = [(w.name, w.start, w.duration, [(p.name, p.start, p.duration)
                                                        for p in w]) for w in dec.get_alignment()]
            if loop is not None:
                loop.start_utt()
                loop.process_raw(pcm, full_utt=True)
                loop.end_utt()
                free = _seg_loglik(loop)
                llr = (forced - free) / max(n_frames, 1)
                score = 1.0 / (1.0 + math.exp(-(llr - CONF_CENTER) / CONF_SCALE))
            else:
                llr, score = float("nan"), 1.0
        track = _alignment_to_track(alignment, words, score, llr, added)
        # speech the alignment calls silence (a transcript missing words pushes them into the
        # final <sil>, which the acoustic ratio alone does not catch)
        frac = speech_in_pauses(pcm, track)
        track["speech_in_pauses"] = frac
        track["score"] = float(track["score"] * (1.0 - np.clip((frac - SIL_SPEECH_OK)
                                                              / SIL_SPEECH_SPAN, 0.0, 1.0)))
        return track


def speech_in_pauses(pcm, track):
    """Fraction of the loud 10 ms frames of ``pcm`` (16 kHz int16 bytes) that ``track`` puts
    inside SIL/SP. Loud: log energy above the midpoint of its 10th and 90th percentiles."""
    y = np.frombuffer(pcm, dtype=np.int16).astype(np.float64)
    hop = int(SR * FRAME_S)
    n = len(y) // hop
    if n == 0:
        return 0.0
    e = np.log10((y[:n * hop].reshape(n, hop) ** 2).mean(axis=1) + 1.0)
    lo, hi = np.percentile(e, [10, 90])
    loud = e > lo + 0.5 * (hi - lo)
    in_pause = np.zeros(n, bool)
    for p, a, b in zip(track["phone"], track["start_s"], track["end_s"]):
        if p in PAUSES:
            in_pause[int(round(a / FRAME_S)):int(round(b / FRAME_S))] = True
    return float((loud & in_pause).sum() / max(loud.sum(), 1))


def _seg_loglik(decoder):
    # seg().ascore comes back through logmath.exp; take it back to log units
    return sum(math.log(max(s.ascore, 1e-300)) / _LOG_BASE for s in decoder.seg())


def _failed(words, added):
    return make_track([], [], [], words, [], [], [], score=0.0, ok=False,
                      llr_per_frame=None, added_words=added)


def _alignment_to_track(alignment, words, score, llr, added):
    phones, starts, ends, word_of = [], [], [], []
    wstart, wend = [], []
    wi = 0
    for name, start, dur, plist in alignment:
        base = re.sub(r"\(\d+\)$", "", name)
        is_pause = base.startswith("<") or base.startswith("[") or base == "sil"
        if not is_pause:
            wstart.append(start * FRAME_S)
            wend.append((start + dur) * FRAME_S)
        for pname, pstart, pdur in (plist or [(name, start, dur)]):
            p = "SIL" if is_pause else strip_stress(pname)
            if p in PAUSES:
                p = "_"
            phones.append(p)
            starts.append(pstart * FRAME_S)
            ends.append((pstart + pdur) * FRAME_S)
            word_of.append(-1 if is_pause or p == "_" else wi)
        if not is_pause:
            wi += 1
    phones = label_pauses(phones, starts, ends)
    return make_track(phones, starts, ends, words, word_of, wstart, wend, score=float(score),
                      ok=True, llr_per_frame=None if math.isnan(llr) else float(llr),
                      added_words=added)


# --- GRID corpus -------------------------------------------------------------------------

def read_grid_align(path):
    """GRID ``.align`` file -> list of ``(start_s, end_s, word)`` (``sil``/``sp`` included)."""
    path = Path(path)
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        return [(int(a) * GRID_UNIT_S, int(b) * GRID_UNIT_S, w) for a, b, w in rows]
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a GRID .align file ({exc})") from None


def grid_transcript(rows):
    """The words of a GRID alignment without ``sil``/``sp``."""
    return " ".join(w for _, _, w in rows if w not in ("sil", "sp"))


def grid_clips(root):
    """Sorted clip names of a GRID speaker folder that have both video and alignment."""
    root = Path(root)
    if not (root / "align").is_dir() or not (root / "video").is_dir():
        raise InputError(f"{root}: not a GRID speaker folder (needs video/ and align/)")
    return sorted(p.stem for p in (root / "align").glob("*.align")
                  if (root / "video" / f"{p.stem}.mpg").exists())


class PhoneRecogniser:
    """Phones from a recording alone: pocketsphinx's phone loop (``allphone`` decoding with its
    US-English phone language model), reusable across utterances.

    Filler units (``+NSN+`` noise, ``+SPN+`` and the like) count as silence; the result is a
    PhoneTrack with no words (``word`` all -1), ``score`` 1 and ``recognised`` True.
    """

    def __init__(self):
        self._decoder = None

    def recognise(self, y, sr, source="audio", check=None):
        """Recognise the phones of samples ``y`` (any rate ``sr``; shape (n,), or (n, channels)
        mixed to mono a segment at a time); returns a PhoneTrack.

        A recording longer than :data:`SEGMENT_S` is decoded in segments cut at pauses
        (:func:`pause_cuts`), each one utterance, so memory stays bounded (one whole-hour
        utterance would hold an hour of features and search state, and its float64 and 16 kHz
        copies); a shorter one is one utterance, as before. ``check()`` is called between
        segments (a cancellation check).
        """
        y = np.asarray(y)
        n = len(y)
        if n < sr * 0.1:
            raise InputError(f"text.align: {source} is shorter than 0.1 s or not finite")
        cuts = pause_cuts(y, sr)
        bounds = [int(round(c * sr * FRAME_S)) for c in cuts[:-1]] + [n]  # the last to the end
        segs, n_frames = [], 0
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            if check is not None:
                check()
            block = np.asarray(read_rows(y, a, b), np.float32)  # a memmap's pages dropped
            block = block.mean(axis=1) if block.ndim == 2 else block.reshape(-1)
            if not np.all(np.isfinite(block)):
                raise InputError(f"text.align: {source} is shorter than 0.1 s or not finite")
            pcm = to_pcm16(block, sr)
            n_frames = len(pcm) // 2 // int(SR * FRAME_S)
            segs.extend((w, cuts[k] + s, cuts[k] + e) for w, s, e in self._decode(pcm))
        return recognised_track(segs, cuts[-2] + n_frames)

    def _decode(self, pcm):
        """One utterance's ``(unit, start frame, end frame exclusive)`` segments."""
        with _LOCK:
            if self._decoder is None:
                lm = os.path.join(get_model_path(), "en-us", "en-us-phone.lm.bin")
                self._decoder = Decoder(samprate=SR, allphone=lm, bestpath=False,
                                        loglevel="FATAL", cmn="batch")
            dec = self._decoder
            dec.start_utt()
            dec.process_raw(pcm, full_utt=True)
            dec.end_utt()
            return [(s.word, s.start_frame, s.end_frame + 1) for s in dec.seg()]


SEGMENT_S = 60.0  # phone recognition of longer recordings runs in segments of at most this
PAUSE_SEARCH_S = 10.0  # each cut at the quietest moment of the segment's last this many s
_PAUSE_WIN = 10  # 10 ms frames: the quietest 100 ms


def pause_cuts(y, sr, *, segment_s=None, search_s=None):
    """Where to cut samples ``y`` (n,) or (n, channels) at ``sr`` for decoding in pieces:
    10 ms frame indices ``[0, c1, ..., n_frames]``, each piece at most ``segment_s``
    (default :data:`SEGMENT_S`) long, each cut in the middle of the quietest 100 ms (lowest
    energy) of the piece's last ``search_s`` (default :data:`PAUSE_SEARCH_S`), a pause when
    there is one. A recording no longer than ``segment_s`` is one piece. Only the searched
    windows are read (an hour is not copied)."""
    segment_s = SEGMENT_S if segment_s is None else segment_s
    search_s = min(PAUSE_SEARCH_S if search_s is None else search_s, segment_s / 2)
    hop = sr * FRAME_S
    total = int(len(y) // hop)
    seg, search = int(segment_s / FRAME_S), int(search_s / FRAME_S)
    cuts = [0]
    while total - cuts[-1] > seg:
        lo = cuts[-1] + seg - search
        a = int(round(lo * hop))
        w = np.asarray(read_rows(y, a, int(round((lo + search) * hop))), np.float64)
        w = np.square(w.mean(axis=1) if w.ndim == 2 else w)
        edges = np.round(np.arange(int(len(w) // hop)) * hop).astype(int)  # 10 ms frames
        energy = np.add.reduceat(w, edges)
        smooth = np.convolve(energy, np.ones(_PAUSE_WIN), "valid")
        cuts.append(lo + int(np.argmin(smooth)) + _PAUSE_WIN // 2)
    cuts.append(max(total, cuts[-1] + 1))
    return cuts


def recognised_track(segments, n_frames):
    """A PhoneTrack from decoder segments ``(unit, start_frame, end_frame)`` (10 ms frames, end
    exclusive): fillers and unknown units become pauses, neighbouring pauses merge, gaps are
    closed, the track covers ``0 .. n_frames``."""
    phones, starts, ends = [], [], []
    for unit, a, b in segments:
        p = strip_stress(unit)
        if p not in PHONE_INDEX or p in PAUSES:
            p = "_"
        a = max(a, ends[-1] if ends else 0)
        if b <= a:
            continue
        if starts and a > ends[-1]:
            ends[-1] = a             # close gaps: the previous unit lasts until this one
        if phones and p == "_" and phones[-1] == "_":
            ends[-1] = b
            continue
        phones.append(p)
        starts.append(a)
        ends.append(b)
    if not phones:
        phones, starts, ends = ["_"], [0], [max(n_frames, 1)]
    starts[0] = 0
    if ends[-1] < n_frames:
        if phones[-1] == "_":
            ends[-1] = n_frames
        else:
            phones.append("_")
            starts.append(ends[-1])
            ends.append(n_frames)
    st = [a * FRAME_S for a in starts]
    en = [b * FRAME_S for b in ends]
    return make_track(label_pauses(phones, st, en), st, en, [], [-1] * len(phones), [], [],
                      score=1.0, ok=True, llr_per_frame=None, added_words=[], recognised=True)


def align_corpus(root=None, clips=None, *, corpus=None, confidence=False, progress=None,
                 min_score=0.05, workers=None, sound=None, cache=None, recognise=False):
    """Forced-align GRID clips to their ``.align`` transcripts (or, with ``recognise``,
    recognise their phones from the audio alone).

    Parameters
    ----------
    root : path, optional
        A GRID speaker folder (``video/<clip>.mpg``, ``align/<clip>.align``).
    clips : list of str, optional
        Clip names (default: all).
    corpus : Corpus, optional
        Instead of ``root``: clips with ``video`` and ``align`` paths (``io.read_corpus``).
    confidence : bool
        Compute the likelihood-ratio score (slower); else 1 for every clip that aligns.
    progress : callable, optional
        ``progress(done, total)``.
    min_score : float
        Clips scoring lower are listed in ``failed`` instead of ``clips``.
    workers : int, optional
        Processes to spread the clips over (default: the cores available,
        :func:`facegraph.runtime.parallel.process_map`). Each clip is decoded on its own
        (``cmn="batch"``), but a decoder's result depends slightly on what it decoded before
        (which part a worker takes second depends on timing): a boundary of 1 clip in 270 can
        move by one 10 ms frame from run to run.
    sound : dict, optional
        ``{clip: mono float32 samples at 16 kHz}`` of the clips (default:
        :func:`facegraph.nodes.io.corpus.corpus_sound`, decoded once and cached, ``cache``
        its cache root).
    recognise : bool
        Phones from the audio alone (:class:`PhoneRecogniser`, no transcript needed; every clip
        succeeds, score 1, no word timings): what a recording without its words gets, so a map
        trained on these phones meets the recogniser's errors in training as it will in use.

    Returns
    -------
    dict
        JSON-able: ``{"clips": {clip: PhoneTrack}, "grid_words": {clip: [[start_s, end_s,
        word], ...]}, "scores": {clip: score}, "failed": [clip, ...],
        "phone_set": "arpabet-nostress"}``.
    """
    if corpus is None:
        if root is None:
            raise InputError("text.align_corpus: give a corpus folder or a Corpus value")
        names = grid_clips(root) if clips is None else list(clips)
        corpus = read_grid_corpus(root, clips=names)
    chosen = [c for c in corpus.clips if clips is None or c.name in set(clips)]
    items = [(c.name, str(c.align) if c.align else None) for c in chosen]
    if sound is None:
        sound = corpus_sound(corpus, [c.name for c in chosen], cache=cache)
    workers = cpu_workers() if workers is None else max(1, int(workers))
    # parts of 10 clips, not task_parts' shrinking tail: a decoder's result depends slightly
    # on the clips it decoded before (bgauzp's first boundary: 0.51 s from a fresh decoder or
    # after clips 10-19, 0.50 s after clips 0-9), so other parts would move a few boundaries
    per_task = 10
    parts = [items[i:i + per_task] for i in range(0, len(items), per_task)]
    if workers <= 1 or len(parts) <= 1:
        return _align_items(items, sound, confidence, min_score, progress, recognise)
    with tempfile.TemporaryDirectory(prefix="facegraph-align-") as tmp:
        tasks = []
        for i, part in enumerate(parts):   # each worker reads its clips' sound from a file
            samples = Path(tmp) / f"part{i:03d}.npz"
            np.savez(samples, **{name: sound[name] for name, _ in part})
            tasks.append((part, str(samples), confidence, min_score,
                          str(Path(tmp) / f"part{i:03d}.json"), recognise))
        tell = None if progress is None else (
            lambda done, total: progress(sum(len(p) for p in parts[:done]), len(items)))
        paths, _ = process_map(_align_part, tasks, workers=workers, progress=tell)
        pieces = [json.loads(Path(p).read_text()) for p in paths]
    out = {"clips": {}, "grid_words": {}, "scores": {}, "failed": [],
           "phone_set": "arpabet-nostress"}
    for piece in pieces:   # in clip order
        for key in ("clips", "grid_words", "scores"):
            out[key].update(piece[key])
        out["failed"].extend(piece["failed"])
    return out


def _align_part(items, samples, confidence, min_score, out_path, recognise=False):
    """Worker task of :func:`align_corpus`: align ``items`` (their sound in the ``.npz`` file
    ``samples``), write the result as JSON. A worker keeps its aligner for its next tasks
    (:func:`~facegraph.runtime.parallel.worker_kept`): making pocketsphinx's decoder and its
    first utterance (loading the acoustic model and dictionary) cost about 0.3-0.5 CPU s,
    several clips' alignment (the results depend only slightly on what a decoder saw before,
    see :func:`align_corpus`)."""
    with np.load(samples, allow_pickle=False) as z:
        sound = {name: z[name] for name, _ in items}
    aligner = worker_kept(("text.align_corpus", bool(recognise), bool(confidence)),
                          lambda: PhoneRecogniser() if recognise else Aligner(confidence))
    Path(out_path).write_text(json.dumps(_align_items(items, sound, confidence, min_score,
                                                      recognise=recognise, aligner=aligner)))
    return out_path


def _align_items(items, sound, confidence, min_score, progress=None, recognise=False,
                 aligner=None):
    """Align ``(name, align path or None)`` items one after another (``sound``: their 16 kHz
    samples), or recognise their phones (``aligner``: the Aligner or PhoneRecogniser to use,
    default a new one)."""
    if aligner is None:
        aligner = PhoneRecogniser() if recognise else Aligner(confidence=confidence)
    out = {"clips": {}, "grid_words": {}, "scores": {}, "failed": [],
           "phone_set": "arpabet-nostress"}
    for i, (name, align_path) in enumerate(items):
        if recognise:
            out["clips"][name] = aligner.recognise(sound[name], SOUND_SR, source=name)
            out["scores"][name] = 1.0
        elif align_path is None or not Path(align_path).exists():
            out["failed"].append(name)
            continue
        else:
            rows = read_grid_align(align_path)
            track = aligner.align(sound[name], SOUND_SR, grid_transcript(rows), source=name)
            out["grid_words"][name] = [[a, b, w] for a, b, w in rows if w not in ("sil", "sp")]
            out["scores"][name] = track["score"]
            if track["ok"] and track["score"] >= min_score:
                out["clips"][name] = track
            else:
                out["failed"].append(name)
        if progress is not None:
            progress(i + 1, len(items))
    return out


def word_boundary_errors(aligned, grid_words):
    """Absolute differences (s) between aligned and reference word boundaries.

    ``aligned``: a PhoneTrack; ``grid_words``: ``[[start_s, end_s, word], ...]`` in the same
    word order. Both the start and the end of every word count. Returns a float array.
    """
    a0, a1 = np.asarray(aligned["word_start_s"]), np.asarray(aligned["word_end_s"])
    if len(a0) != len(grid_words):
        return np.zeros(0)
    g = np.asarray([[r[0], r[1]] for r in grid_words], float)
    return np.abs(np.concatenate([a0 - g[:, 0], a1 - g[:, 1]]))

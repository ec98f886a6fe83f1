"""The one phone set used everywhere in the text family, and PhoneTrack values.

Phones are ARPAbet without stress (pocketsphinx's US-English set: 39 phones) plus two pause units:
``SIL`` (silence at the ends of an utterance or a long pause) and ``SP`` (a short pause between
words). espeak-ng reports its own phoneme mnemonics; :data:`ESPEAK_TO_ARPABET` maps them here.

A *PhoneTrack* (port type ``PhoneTrack``, see ``nodes/common.py``) is a JSON-able dict::

    {"phone": [str, ...], "start_s": [float, ...], "end_s": [float, ...],
     "word": [int, ...]          # index into "words" of the word a phone belongs to, -1 for pauses
     "words": [str, ...], "word_start_s": [...], "word_end_s": [...],   # optional
     "score": float}             # optional: alignment confidence 0..1

Phones are contiguous and in time order (``start_s[i+1] == end_s[i]``).
"""

from __future__ import annotations

import re

import numpy as np

from facegraph.runtime import InputError

ARPABET = (
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW "
    "V W Y Z ZH").split()
PAUSES = ("SIL", "SP")
PHONES = tuple(ARPABET) + PAUSES
PHONE_INDEX = {p: i for i, p in enumerate(PHONES)}

# A short pause (between words) is at most this long; a longer one, or one at an utterance end,
# is SIL.
SHORT_PAUSE_S = 0.15

# espeak-ng's English phoneme mnemonics (stress marks removed) onto ARPAbet. Collected by
# synthesising 6000 CMU-dictionary words with espeak-ng 1.51 ("en-us"); the letters follow
# espeak-ng's phsource/ph_english. A mnemonic that is two ARPAbet phones splits its duration
# (the first phone takes 60%). An empty tuple drops the event (its time goes to the previous
# phone); "_" is a pause.
ESPEAK_TO_ARPABET = {
    # vowels
    "a": ("AE",), "aa": ("AE",), "a#": ("AH",), "A:": ("AA",), "A@": ("AA", "R"),
    "0": ("AA",), "O": ("AO",), "O:": ("AO",), "O2": ("AO",), "O@": ("AO", "R"),
    "o@": ("AO", "R"), "o": ("OW",), "oU": ("OW",), "OI": ("OY",),
    "aI": ("AY",), "aI3": ("AY", "ER"), "aI@": ("AY", "AH"), "aU": ("AW",),
    "@": ("AH",), "@-": ("AH",), "@2": ("AH",), "@5": ("AH",), "V": ("AH",), "@L": ("AH", "L"),
    "3": ("ER",), "3:": ("ER",), "e": ("EH",), "E": ("EH",), "E2": ("EH",), "e@": ("EH", "R"),
    "eI": ("EY",), "i": ("IY",), "i:": ("IY",), "I": ("IH",), "I2": ("IH",), "I#": ("IH",),
    "i@": ("IY", "AH"), "i@3": ("IH", "R"), "u": ("UW",), "u:": ("UW",), "U": ("UH",),
    "U@": ("UH", "R"),
    # consonants
    "p": ("P",), "b": ("B",), "t": ("T",), "t#": ("T",), "t2": ("T",), "d": ("D",),
    "k": ("K",), "g": ("G",), "x": ("K",), "?": ("T",), "f": ("F",), "v": ("V",),
    "T": ("TH",), "D": ("DH",), "s": ("S",), "z": ("Z",), "S": ("SH",), "Z": ("ZH",),
    "h": ("HH",), "m": ("M",), "n": ("N",), "n-": ("N",), "N": ("NG",), "l": ("L",),
    "l/": ("L",), "r": ("R",), "r-": ("R",), "w": ("W",), "j": ("Y",), "tS": ("CH",),
    "dZ": ("JH",),
    # pauses and markers
    "_": ("_",), "_:": ("_",), "_!": ("_",), "_|": ("_",), ";": (), "||": ("_",), "|": (),
}


def strip_stress(phone):
    """ARPAbet ``"AH0"`` -> ``"AH"``; pocketsphinx's ``"<sil>"``/``"sil"`` -> ``"SIL"``."""
    p = phone.strip()
    if p.lower() in ("<sil>", "sil", "<s>", "</s>"):
        return "SIL"
    if p.lower() in ("sp", "<sp>"):
        return "SP"
    return re.sub(r"[0-2]$", "", p.upper())


def espeak_to_arpabet(mnemonic):
    """ARPAbet phones for one espeak-ng phoneme mnemonic (stress marks removed).

    Returns a tuple (empty: drop the event; ``("_",)``: a pause) and whether the table knew it.
    Unknown mnemonics lose trailing modifiers (``#``, digits, ``-``) and are looked up again;
    a still unknown one becomes ``AH`` (reported by the caller).
    """
    m = mnemonic.lstrip("',%=")
    if m in ESPEAK_TO_ARPABET:
        return ESPEAK_TO_ARPABET[m], True
    base = re.sub(r"[#0-9\-/]+$", "", m)
    if base in ESPEAK_TO_ARPABET:
        return ESPEAK_TO_ARPABET[base], True
    if not m:
        return (), True
    return ("AH",), False


def label_pauses(phones, starts, ends):
    """Rename pauses: ``SIL`` at the ends of the utterance or longer than
    :data:`SHORT_PAUSE_S`, ``SP`` otherwise. Lists in, list out."""
    out = list(phones)
    n = len(out)
    for i, p in enumerate(out):
        if p in PAUSES or p == "_":
            short = (ends[i] - starts[i]) <= SHORT_PAUSE_S
            out[i] = "SP" if (short and 0 < i < n - 1) else "SIL"
    return out


def make_track(phones, starts, ends, words=None, word_of=None, word_starts=None,
               word_ends=None, **extra):
    """A PhoneTrack dict from lists (validated: known phones, increasing times)."""
    track = {"phone": [str(p) for p in phones],
             "start_s": [float(t) for t in starts], "end_s": [float(t) for t in ends],
             "word": [int(w) for w in (word_of if word_of is not None else [-1] * len(phones))],
             "words": list(words or []),
             "word_start_s": [float(t) for t in (word_starts or [])],
             "word_end_s": [float(t) for t in (word_ends or [])]}
    track.update(extra)
    check_track(track)
    return track


def check_track(track, what="phones"):
    """Raise :class:`InputError` unless ``track`` is a usable PhoneTrack; returns it."""
    if not isinstance(track, dict) or not all(k in track for k in ("phone", "start_s", "end_s")):
        raise InputError(f"{what}: expected a PhoneTrack dict with phone, start_s, end_s")
    n = len(track["phone"])
    if len(track["start_s"]) != n or len(track["end_s"]) != n:
        raise InputError(f"{what}: phone, start_s and end_s differ in length")
    bad = sorted({p for p in track["phone"] if p not in PHONE_INDEX})
    if bad:
        raise InputError(f"{what}: phones not in the ARPAbet set: {bad}")
    s, e = np.asarray(track["start_s"], float), np.asarray(track["end_s"], float)
    if n and (not np.all(np.isfinite(s)) or not np.all(np.isfinite(e)) or np.any(e < s)
              or np.any(s[1:] < e[:-1] - 1e-6)):
        raise InputError(f"{what}: phone times must be finite, in order and not overlap")
    return track


def track_duration(track):
    """Seconds from 0 to the end of the last phone."""
    return float(track["end_s"][-1]) if track["phone"] else 0.0


def shift_track(track, offset_s):
    """A copy of ``track`` with every time moved by ``offset_s`` seconds."""
    out = dict(track)
    for k in ("start_s", "end_s", "word_start_s", "word_end_s"):
        if k in track:
            out[k] = [float(t) + offset_s for t in track[k]]
    return out


def concat_tracks(tracks):
    """One PhoneTrack from consecutive pieces whose times are already absolute."""
    out = {"phone": [], "start_s": [], "end_s": [], "word": [], "words": [],
           "word_start_s": [], "word_end_s": []}
    for t in tracks:
        base = len(out["words"])
        for k in ("phone", "start_s", "end_s", "words", "word_start_s", "word_end_s"):
            out[k].extend(t.get(k, []))
        out["word"].extend([w + base if w >= 0 else -1 for w in t.get("word", [-1] * len(
            t["phone"]))])
    return out

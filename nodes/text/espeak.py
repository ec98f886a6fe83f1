"""Text to speech with phone timings: espeak-ng's library through ctypes.

The ``espeakng-loader`` wheel carries ``libespeak-ng.so`` and its data. In
``AUDIO_OUTPUT_SYNCHRONOUS`` mode with ``espeakINITIALIZE_PHONEME_EVENTS`` the library calls our
callback with 22.05 kHz int16 samples and events; a phoneme event (type 7) carries the espeak
mnemonic and its ``audio_position`` (ms from the start of the synthesis call), a word event
(type 1) the character span of the word. The command line gives no timings (no mbrola voices
here), hence the library.

espeak-ng is one global state per process: every call holds :data:`_LOCK`.
"""

from __future__ import annotations

import ctypes
import re
import threading

import numpy as np

from facegraph.nodes.common import Waveform
from facegraph.runtime import InputError

from .phones import PAUSES, concat_tracks, espeak_to_arpabet, label_pauses, make_track

_LOCK = threading.Lock()
_STATE = {}

AUDIO_OUTPUT_SYNCHRONOUS = 2
INITIALIZE_PHONEME_EVENTS = 0x0001
CHARS_UTF8 = 1
ENDPAUSE = 0x1000
EVENT_LIST_TERMINATED, EVENT_WORD, EVENT_PHONEME = 0, 1, 7
PARAM_RATE, PARAM_PITCH = 1, 3

# Text longer than this is synthesised in pieces (split at sentence ends, then at spaces), so
# progress can be shown and memory stays bounded.
PIECE_CHARS = 400


class _ID(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p),
                ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint),
                ("text_position", ctypes.c_int), ("length", ctypes.c_int),
                ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                ("user_data", ctypes.c_void_p), ("id", _ID)]


_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int,
                             ctypes.POINTER(_Event))


def _library():
    """Load and initialise espeak-ng once; returns ``(lib, sample_rate)``."""
    if "lib" not in _STATE:
        try:
            import espeakng_loader  # deferred: optional (CONTRIBUTING.md, "Imports")
            lib = ctypes.CDLL(espeakng_loader.get_library_path())
            data = espeakng_loader.get_data_path()
        except (ImportError, OSError) as exc:
            raise InputError(f"text.speak: espeak-ng library not available ({exc}); "
                             "install the espeakng-loader wheel") from None
        lib.espeak_Initialize.restype = ctypes.c_int
        sr = lib.espeak_Initialize(AUDIO_OUTPUT_SYNCHRONOUS, 0, data.encode(),
                                   INITIALIZE_PHONEME_EVENTS)
        if sr <= 0:
            raise InputError(f"text.speak: espeak_Initialize failed (data at {data})")
        buf = {"audio": [], "events": []}

        def on_synth(wav, n, events):
            if n > 0 and wav:
                buf["audio"].append(np.ctypeslib.as_array(wav, shape=(n,)).copy())
            i = 0
            while events[i].type != EVENT_LIST_TERMINATED:
                e = events[i]
                name = e.id.string.decode("ascii", "replace") if e.type == EVENT_PHONEME else ""
                buf["events"].append((e.type, e.audio_position, e.sample, e.text_position,
                                      e.length, name))
                i += 1
            return 0

        cb = _CALLBACK(on_synth)
        lib.espeak_SetSynthCallback(cb)
        _STATE.update(lib=lib, sr=sr, cb=cb, buf=buf, voice=None)
    return _STATE["lib"], _STATE["sr"]


def _raw_synth(text, voice, rate, pitch):
    """One espeak_Synth call: ``(int16 samples, events)``; caller holds the lock."""
    lib, sr = _library()
    if _STATE["voice"] != voice:
        if lib.espeak_SetVoiceByName(voice.encode()) != 0:
            raise InputError(f"text.speak: unknown espeak-ng voice {voice!r}")
        _STATE["voice"] = voice
    lib.espeak_SetParameter(PARAM_RATE, int(rate), 0)
    lib.espeak_SetParameter(PARAM_PITCH, int(pitch), 0)
    buf = _STATE["buf"]
    buf["audio"].clear()
    buf["events"].clear()
    data = text.encode("utf-8")
    r = lib.espeak_Synth(ctypes.c_char_p(data), len(data) + 1, 0, 0, 0, CHARS_UTF8 | ENDPAUSE,
                         None, None)
    if r != 0:
        raise InputError(f"text.speak: espeak_Synth failed with code {r}")
    audio = np.concatenate(buf["audio"]) if buf["audio"] else np.zeros(0, np.int16)
    return audio, list(buf["events"])


def split_text(text, piece_chars=PIECE_CHARS):
    """Pieces of at most about ``piece_chars`` characters, cut after sentence ends where
    possible, else at spaces (a single longer word stays whole)."""
    text = " ".join(text.split())
    if len(text) <= piece_chars:
        return [text] if text else []
    sentences = re.split(r"(?<=[.!?;:])\s+", text)
    pieces, cur = [], ""
    for s in sentences:
        words = s.split(" ")
        for w in words:
            if cur and len(cur) + 1 + len(w) > piece_chars:
                pieces.append(cur)
                cur = w
            else:
                cur = f"{cur} {w}" if cur else w
        if len(cur) > piece_chars // 2:
            pieces.append(cur)
            cur = ""
    if cur:
        pieces.append(cur)
    return pieces


def _events_to_track(text, events, n_samples, sr, unknown):
    """PhoneTrack (times relative to this piece) from one call's events."""
    duration = n_samples / float(sr)
    raw = []   # (time_s, phone or "_", word index)
    words, word_pos = [], []
    for etype, ms, sample, tpos, length, name in events:
        t = sample / float(sr) if sample else ms / 1000.0
        if etype == EVENT_WORD:
            words.append(text[max(tpos - 1, 0):max(tpos - 1, 0) + length].strip())
            word_pos.append(t)
        elif etype == EVENT_PHONEME:
            arpa, known = espeak_to_arpabet(name)
            if not known:
                unknown.add(name)
            if not arpa:  # a marker: its time belongs to the previous phone
                continue
            w = len(words) - 1 if arpa != ("_",) else -1
            raw.append((t, arpa, w))
    phones, starts, ends, word_of = [], [], [], []
    for i, (t, arpa, w) in enumerate(raw):
        t_end = raw[i + 1][0] if i + 1 < len(raw) else duration
        if t_end <= t:
            continue
        if len(arpa) == 1:
            parts = [(arpa[0], t, t_end)]
        else:  # a diphthong-plus-r mnemonic: the first phone takes 60% of the time
            mid = t + 0.6 * (t_end - t)
            parts = [(arpa[0], t, mid), (arpa[1], mid, t_end)]
        for p, a, b in parts:
            phones.append(p)
            starts.append(a)
            ends.append(b)
            word_of.append(w)
    if phones and starts[0] > 0:   # lead-in before the first event is silence
        phones.insert(0, "_")
        starts.insert(0, 0.0)
        ends.insert(0, starts[1])
        word_of.insert(0, -1)
    # merge consecutive pauses
    merged = []
    for p, a, b, w in zip(phones, starts, ends, word_of):
        if merged and p == "_" and merged[-1][0] == "_":
            merged[-1][2] = b
        else:
            merged.append([p, a, b, w])
    phones = [m[0] for m in merged]
    starts = [m[1] for m in merged]
    ends = [m[2] for m in merged]
    word_of = [m[3] for m in merged]
    wstart, wend = [], []
    for wi in range(len(words)):
        idx = [i for i, w in enumerate(word_of) if w == wi]
        wstart.append(starts[idx[0]] if idx else word_pos[wi])
        wend.append(ends[idx[-1]] if idx else word_pos[wi])
    phones = label_pauses(["_" if p == "_" else p for p in phones], starts, ends)
    return make_track(phones, starts, ends, words, word_of, wstart, wend)


def synthesize(text, *, voice="en-us", rate=175, pitch=50, piece_chars=PIECE_CHARS,
               progress=None):
    """Speak ``text`` with espeak-ng; return the audio and its phones with times.

    Parameters
    ----------
    text : str
        Any text: numbers, symbols and words in no dictionary go through espeak-ng's rules.
    voice : str
        An espeak-ng voice name (``"en-us"``).
    rate : int
        Words per minute (80..450).
    pitch : int
        0..99.
    piece_chars : int
        Longer text is synthesised in pieces of about this many characters.
    progress : callable, optional
        ``progress(done, total)`` after each piece.

    Returns
    -------
    audio : Waveform
        float32 (n, 1) at espeak-ng's rate (22050 Hz).
    phones : dict
        A PhoneTrack (see :mod:`.phones`), ARPAbet without stress, times in seconds from the
        start of ``audio``; ``unknown_espeak`` lists espeak mnemonics the table did not know.

    Raises
    ------
    InputError
        Empty text, or text with nothing to pronounce (punctuation only).
    """
    if not isinstance(text, str) or not text.strip():
        raise InputError("text.speak: text is empty")
    pieces = split_text(text, piece_chars)
    lib, sr = _library()
    unknown = set()
    audio_parts, tracks, offset = [], [], 0.0
    for i, piece in enumerate(pieces):
        with _LOCK:
            samples, events = _raw_synth(piece, voice, rate, pitch)
        track = _events_to_track(piece, events, len(samples), sr, unknown)
        shifted = dict(track)
        for k in ("start_s", "end_s", "word_start_s", "word_end_s"):
            shifted[k] = [t + offset for t in track[k]]
        tracks.append(shifted)
        audio_parts.append(samples)
        offset += len(samples) / float(sr)
        if progress is not None:
            progress(i + 1, len(pieces))
    track = concat_tracks(tracks)
    if not any(p not in PAUSES for p in track["phone"]):
        raise InputError(f"text.speak: nothing to pronounce in {text[:60]!r} "
                         "(punctuation or symbols only)")
    # pauses of consecutive pieces join up; relabel over the whole utterance
    track = _merge_pauses(track)
    track["unknown_espeak"] = sorted(unknown)
    y = np.concatenate(audio_parts).astype(np.float32) / 32768.0
    return Waveform(y.reshape(-1, 1), int(sr), "espeak-ng"), track


def _merge_pauses(track):
    keep = []
    for i, p in enumerate(track["phone"]):
        if keep and p in PAUSES and track["phone"][keep[-1][0]] in PAUSES:
            keep[-1][1] = i
        else:
            keep.append([i, i])
    phones = [track["phone"][a] for a, b in keep]
    starts = [track["start_s"][a] for a, b in keep]
    ends = [track["end_s"][b] for a, b in keep]
    word_of = [track["word"][a] for a, b in keep]
    phones = label_pauses(["_" if p in PAUSES else p for p in phones], starts, ends)
    return make_track(phones, starts, ends, track["words"], word_of, track["word_start_s"],
                      track["word_end_s"])


def pronounce(word, *, voice="en-us"):
    """ARPAbet phones (no pauses) espeak-ng gives one word: for words in no dictionary."""
    with _LOCK:
        samples, events = _raw_synth(word, voice, 175, 50)
    lib, sr = _library()
    track = _events_to_track(word, events, len(samples), sr, set())
    return [p for p in track["phone"] if p not in PAUSES]

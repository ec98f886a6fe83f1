"""The data contracts shared by every node family: port types and the small value classes.

Stream types (one packet per timestamp, arrays with a leading time axis T):

``Frames``      uint8 (T, H, W, 3) RGB images. meta: ``fps``, ``source``.
``Landmarks``   float64 (T, n_points, 2) x, y in 0-based pixels of the frame. meta: ``frame_size``
                (H, W).
``AAMParams``   float64 (T, 4 + n_shape + n_app): the global similarity (4), shape parameters p,
                appearance parameters lambda. meta: ``n_shape``, ``n_app``, ``frame_size`` (H, W).
``AudioBlocks`` float32 (T, n): mono samples of the audio frame centred on each video frame.
                meta: ``sr``, ``fps``, ``window`` (samples).
``Features``    float32 (T, D) per-frame features (MFCC, LPC, ...). meta: ``kind``, ``names``.
``Flags``       bool (T,) per-frame flags (``converged``).

Value types (once per run):

``Audio``       :class:`Waveform`.
``AAMModel``    ``facegraph.nodes.aam.AAM`` (the aam family registers its codec).
``Corpus``      :class:`Corpus`: clips with their video, transcript, alignment, landmarks.
``Track``       dict of arrays as written by ``io.write_track``.
``PhoneTrack``  dict with ``phone`` (list of str), ``start_s``, ``end_s`` (float arrays).
"""

from __future__ import annotations

import json
import mmap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import soxr

from facegraph.runtime import InputError

# Rhubarb Lip Sync's mouth shapes: A closed (M B P), B slightly open with clenched teeth (most
# consonants, EE), C open (EH, AE), D wide open (AA), E slightly rounded (AO, ER), F puckered
# (UW, OW, W), G upper teeth on the lower lip (F V), H tongue up (long L), X rest (silence).
RHUBARB = {  # ARPAbet without stress, pauses SIL SP
    "P": "A", "B": "A", "M": "A",
    "K": "B", "G": "B", "S": "B", "Z": "B", "T": "B", "D": "B", "N": "B", "NG": "B", "CH": "B",
    "JH": "B", "SH": "B", "ZH": "B", "TH": "B", "DH": "B", "Y": "B", "HH": "B", "IY": "B",
    "IH": "B", "R": "B",
    "EH": "C", "AE": "C", "EY": "C", "AH": "C",
    "AA": "D", "AW": "D", "AY": "D",
    "AO": "E", "ER": "E", "OY": "E",
    "UW": "F", "OW": "F", "W": "F", "UH": "F",
    "F": "G", "V": "G",
    "L": "H",
    "SIL": "X", "SP": "X",
}

STREAM_TYPES = {
    "Frames": "RGB images, uint8 (T, H, W, 3)",
    "Landmarks": "points in 0-based pixels, float64 (T, n_points, 2)",
    "AAMParams": "similarity(4) + shape p + appearance lambda, float64 (T, 4+n_shape+n_app)",
    "AudioBlocks": "mono audio samples per video frame, float32 (T, n); meta sr",
    "Features": "per-frame features, float32 (T, D)",
    "Flags": "per-frame booleans, bool (T,)",
}


@dataclass
class Waveform:
    """Audio samples with their rate.

    Attributes
    ----------
    samples : np.ndarray [shape=(n, channels), dtype=float32]
        In [-1, 1].
    sr : int
        Samples per second.
    source : str
        The file it came from, for messages.
    """

    samples: np.ndarray
    sr: int
    source: str = ""

    @property
    def duration_s(self):
        return len(self.samples) / float(self.sr)

    def mono(self):
        """float32 (n,): the channels averaged (the whole sound in memory: for a long one,
        read it by windows with :class:`SoundReader`)."""
        s = np.asarray(self.samples, dtype=np.float32)
        return s.mean(axis=1) if s.ndim == 2 else s


def _save_waveform(w, folder):
    """``audio.npy`` (uncompressed, so it loads as a memmap) and ``audio.json``; the samples are
    copied a block at a time, so a memmapped hour is not read into memory to be cached."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    samples = w.samples
    if not isinstance(samples, np.ndarray) or not samples.flags.c_contiguous:
        samples = np.ascontiguousarray(samples)
    with open(folder / "audio.npy", "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, np.lib.format.header_data_from_array_1_0(samples))
        for i in range(0, len(samples), SOUND_BLOCK):
            f.write(read_rows(samples, i, i + SOUND_BLOCK).tobytes())
    (folder / "audio.json").write_text(json.dumps({"source": w.source, "sr": int(w.sr)}))


def _load_waveform(folder):
    """A long sound comes back as a read-only memmap of the entry's ``audio.npy`` (read a
    block at a time by its consumers, see :class:`SoundReader`); a short one in memory."""
    folder = Path(folder)
    meta = json.loads((folder / "audio.json").read_text())
    if not (folder / "audio.npy").exists():  # an entry written before audio.npy
        with np.load(folder / "audio.npz", allow_pickle=False) as z:
            return Waveform(z["samples"], int(z["sr"]), meta["source"])
    big = (folder / "audio.npy").stat().st_size > SPILL_BYTES
    samples = np.load(folder / "audio.npy", mmap_mode="r" if big else None, allow_pickle=False)
    return Waveform(samples, int(meta["sr"]), meta["source"])


# --- long sounds, a block at a time --------------------------------------------------------
# An hour of sound is 230 MB of 16 kHz mono float32 (1.3 GB at 44.1 kHz stereo). Sources hand
# long sounds on as read-only memmaps (``io.read_audio`` decodes past SPILL_BYTES into a file;
# the cache loads them back so); their consumers read them a block at a time and drop the
# pages they have read: a memmap's pages, once touched, count in the process's RSS as much as
# a copy would.

SPILL_BYTES = 16 * 2**20  # sounds beyond this are memmaps, not arrays in memory
SOUND_BLOCK = 1 << 18  # samples per block read (1 MiB of float32 mono: 16 s at 16 kHz)


def _mapping(a):
    """The ``mmap.mmap`` under an array (a memmap, or a view of one), else None."""
    while a is not None and not isinstance(a, mmap.mmap):
        a = getattr(a, "_mmap", None) or getattr(a, "base", None)
    return a


def release_pages(a, upto, start=None):
    """Drop this process's pages of a read-only memmap ``a`` (or a view of one) between the
    addresses ``start`` (default: the mapping's start) and ``upto``, whole pages only; the
    data stays in the file and the page cache, and is read again if touched. No-op for
    arrays that are not memmaps."""
    mm = _mapping(a)
    if mm is None:
        return
    base = np.frombuffer(mm, np.uint8).ctypes.data
    lo = 0 if start is None else max(0, (start - base) // mmap.PAGESIZE * mmap.PAGESIZE)
    hi = min(len(mm), (upto - base) // mmap.PAGESIZE * mmap.PAGESIZE)
    if hi > lo:
        mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


def read_rows(a, lo, hi):
    """A copy of rows ``lo:hi`` of ``a``; when ``a`` is a memmap, the pages read are dropped
    (:func:`release_pages`), so reading a long sound block by block holds one block."""
    part = a[lo:hi]
    copy = np.array(part)
    if len(part) and _mapping(a) is not None:
        start = part.ctypes.data
        release_pages(a, start + (len(part) - 1) * part.strides[0] + part[-1].nbytes, start)
    return copy


class SoundReader:
    """A recording's samples mixed to mono (and resampled to ``sr``), read by windows
    ``read(lo, hi)``: a block of the source at a time, so no whole copy of a long sound (a
    memmap) is ever made. The samples are the same, bit for bit, as one whole-array call's:

    - ``clip=True`` (:func:`facegraph.nodes.audio.to_mono`): each channel clipped to [-1, 1],
      summed and scaled by 1 / channels, resampled, clipped again;
    - ``clip=False`` (:meth:`Waveform.mono`): the channels' mean, resampled;

    resampled as ``librosa.resample(y, orig_sr=, target_sr=, res_type="soxr_hq")`` does (soxr's
    HQ filter, which streams: a block at a time gives the same samples), zero-padded or cut to
    ``ceil(n * sr / orig_sr)`` samples as librosa does.

    Windows are meant to move forward (each ``lo`` at or after the previous one); one that
    starts before the samples still held reads the recording again from its start.

    Parameters
    ----------
    waveform : Waveform or (np.ndarray, number)
        Samples ``(n,)`` or ``(n, channels)`` and their rate in Hz.
    sr : int > 0 or None
        The rate to read at (default: the recording's own).
    clip : bool
        Clip as :func:`~facegraph.nodes.audio.to_mono` does (see above).
    what : str
        Named in error messages (a file name, a node id).
    """

    def __init__(self, waveform, sr=None, *, clip=True, what="audio"):
        if isinstance(waveform, Waveform):
            samples, orig_sr, what = waveform.samples, waveform.sr, waveform.source or what
        else:
            try:
                samples, orig_sr = waveform
            except (TypeError, ValueError):
                raise InputError(f"{what}: expected a Waveform or (samples, sr), "
                                 f"got {type(waveform).__name__}") from None
        if not isinstance(samples, np.ndarray):
            samples = np.asarray(samples, dtype=np.float32)
        if samples.ndim not in (1, 2):
            raise InputError(f"{what}: audio samples must be (n,) or (n, channels), "
                             f"got shape {samples.shape}")
        if samples.size == 0:
            raise InputError(f"{what}: the audio has no samples")
        if not (isinstance(orig_sr, (int, np.integer, float)) and orig_sr > 0):
            raise InputError(f"{what}: sample rate must be a positive number, got {orig_sr!r}")
        sr = orig_sr if sr is None else sr
        if not (isinstance(sr, (int, np.integer, float)) and sr > 0):
            raise InputError(f"{what}: target sample rate must be a positive number, "
                             f"got {sr!r}")
        self.samples, self.orig_sr, self.sr = samples, orig_sr, sr
        self.clip, self.what = clip, what
        self.resampled = int(orig_sr) != int(sr)
        n = len(samples)
        self.n = int(np.ceil(n * (float(sr) / float(orig_sr)))) if self.resampled else n
        self._restart()

    def __len__(self):
        return self.n

    def _restart(self):
        self.pos = 0  # source samples read
        self.parts, self.buf_lo = [], 0  # output blocks held, the first starting at buf_lo
        self.made = 0  # output samples made
        self.stream = None
        if self.resampled:  # soxr: librosa's resampler
            self.stream = soxr.ResampleStream(float(self.orig_sr), float(self.sr), 1,
                                              dtype="float32", quality="HQ")

    def _mono(self, x):
        """One block of source rows -> float32 mono, as the whole-array call would make it."""
        x = np.asarray(x, dtype=np.float32)
        if not np.isfinite(x).all():
            raise InputError(f"{self.what}: the audio contains NaN or infinite samples")
        if not self.clip:
            return x.mean(axis=1) if x.ndim == 2 else x
        if x.ndim == 1:
            return np.clip(x, -1.0, 1.0)
        y = np.clip(x[:, 0], -1.0, 1.0)  # the channels' mean, column by column
        for c in range(1, x.shape[1]):
            y += np.clip(x[:, c], -1.0, 1.0)
        if x.shape[1] > 1:
            y *= np.float32(1.0 / x.shape[1])
        return y

    def _more(self):
        """The next source block, mono (and resampled), onto the blocks held."""
        y = self._mono(read_rows(self.samples, self.pos, self.pos + SOUND_BLOCK))
        self.pos += SOUND_BLOCK
        last = self.pos >= len(self.samples)
        if self.stream is not None:
            y = self.stream.resample_chunk(y, last=last)
            if self.clip:
                np.clip(y, -1.0, 1.0, out=y)
        y = y[:self.n - self.made]
        if last and self.made + len(y) < self.n:  # librosa's length: zeros at the end
            y = np.concatenate([y, np.zeros(self.n - self.made - len(y), np.float32)])
        self.made += len(y)
        self.parts.append(y)

    def read(self, lo, hi):
        """float32 ``(hi - lo,)``: samples ``lo .. hi - 1`` at ``sr``, zeros outside the
        recording."""
        lo, hi = int(lo), int(hi)
        out = np.zeros(max(0, hi - lo), np.float32)
        a, b = max(lo, 0), min(hi, self.n)
        if b <= a:
            return out
        if a < self.buf_lo:
            self._restart()
        while self.parts and self.buf_lo + len(self.parts[0]) <= a:  # not needed again
            self.buf_lo += len(self.parts.pop(0))
        while self.made < b:
            self._more()
        at = self.buf_lo
        for part in self.parts:
            i, j = max(a, at), min(b, at + len(part))
            if i < j:
                out[i - lo:j - lo] = part[i - at:j - at]
            at += len(part)
            if at >= b:
                break
        return out


@dataclass
class Clip:
    """One recording of a corpus. Paths are absolute strings; missing parts are ``None``."""

    name: str
    video: str
    align: str | None = None
    landmarks_dir: str | None = None
    transcript: str = ""


@dataclass
class Corpus:
    """A set of clips (GRID layout: ``video/``, ``align/``, ``landmarks/<clip>/<frame>.pts``)."""

    root: str
    clips: list = field(default_factory=list)

    def to_json(self):
        return {"root": self.root, "clips": [vars(c) for c in self.clips]}

    @classmethod
    def from_json(cls, d):
        return cls(d["root"], [Clip(**c) for c in d["clips"]])

    def names(self):
        return [c.name for c in self.clips]


def _save_corpus(c, folder):
    Path(folder).mkdir(parents=True, exist_ok=True)
    (Path(folder) / "corpus.json").write_text(json.dumps(c.to_json()))


def _load_corpus(folder):
    return Corpus.from_json(json.loads((Path(folder) / "corpus.json").read_text()))


def register_face_types(types):
    """Register the shared face types (idempotent: every family calls it)."""
    for name, doc in STREAM_TYPES.items():
        types.add(name, parent="Array", doc=doc)
    types.add("Audio", doc="a Waveform: samples (n, channels) float32 and sr",
              save=_save_waveform, load=_load_waveform)
    types.add("Model", doc="a trained model (a folder on disk)")
    types.add("AAMModel", parent="Model", doc="an Active Appearance Model")
    types.add("Corpus", doc="clips with video, transcripts, alignments, sparse landmarks",
              save=_save_corpus, load=_load_corpus)
    types.add("Track", parent="Json", doc="a per-frame track: dict of arrays (landmarks, params, ...)")
    types.add("PhoneTrack", parent="Table", doc="phones with start_s and end_s")


# GRID speaker 1's held-out clips: every 10th clip by sorted name (30 of 300). No model that is
# measured on them (AAM, voice maps, unit selection) may train on them; see ``split_clips``.
HELDOUT_EVERY = 10


def split_clips(names, every=HELDOUT_EVERY):
    """``(train, heldout)``: every ``every``-th name (sorted, starting with the 10th) is held out.

    The one split every family uses for GRID s1, so figures from different issues are measured
    on the same clips.
    """
    names = sorted(names)
    heldout = [n for i, n in enumerate(names) if i % every == every - 1]
    held = set(heldout)
    return [n for n in names if n not in held], heldout


# the AAMParams layout (module docstring): similarity, then the visual parameters p, lambda
N_SIMILARITY = 4


def visual_params(params):
    """The visual parameters (shape p then appearance lambda) of AAMParams rows:
    ``(T, 4 + n_shape + n_app)`` -> ``(T, n_shape + n_app)``."""
    params = np.asarray(params, dtype=np.float64)
    if params.ndim != 2 or params.shape[1] <= N_SIMILARITY:
        raise InputError(f"expected AAMParams (T, 4 + n_shape + n_app), got shape {params.shape}")
    return params[:, N_SIMILARITY:]


def full_params(visual, similarity):
    """AAMParams rows from visual parameters ``(T, n_shape + n_app)`` and one similarity (4,)
    (or per-frame similarities (T, 4))."""
    visual = np.asarray(visual, dtype=np.float64)
    sim = np.broadcast_to(np.asarray(similarity, dtype=np.float64), (len(visual), N_SIMILARITY))
    return np.concatenate([sim, visual], axis=1)

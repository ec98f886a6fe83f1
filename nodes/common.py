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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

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
        """float32 (n,): the channels averaged."""
        s = np.asarray(self.samples, dtype=np.float32)
        return s.mean(axis=1) if s.ndim == 2 else s


def _save_waveform(w, folder):
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / "audio.npz", samples=w.samples, sr=np.int64(w.sr))
    (folder / "audio.json").write_text(json.dumps({"source": w.source}))


def _load_waveform(folder):
    folder = Path(folder)
    with np.load(folder / "audio.npz", allow_pickle=False) as z:
        samples, sr = z["samples"], int(z["sr"])
    return Waveform(samples, sr, json.loads((folder / "audio.json").read_text())["source"])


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

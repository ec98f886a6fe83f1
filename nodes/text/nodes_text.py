"""The text family's nodes: thin adapters over :mod:`.espeak`, :mod:`.align`, :mod:`.unitsel`
and :mod:`.export`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import threadpoolctl

from facegraph.nodes.common import split_clips
from facegraph.nodes.io.corpus import corpus_sound, read_grid_corpus
from facegraph.nodes.io.writers import write_track
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value
from facegraph.runtime.paths import resolve_input_path

from ..constraints import node_params
from . import align as A
from . import espeak as E
from . import export as X
from .unitsel import build_units, UnitIndex


def _path(node, name):
    v = node.p[name]
    return None if v in (None, "") else resolve_input_path(str(v), None,
                                                           node.ctx.data_root or None)


def _progress(node, what):
    return lambda done, total: node.ctx.progress(done, total, what)


class Speak(Node):
    """Text to speech with phone timings (espeak-ng): 22.05 kHz audio and its ARPAbet phones.
    Numbers, symbols and unknown words go through espeak-ng's rules; long text is spoken in
    pieces with progress."""

    type_name = "text.speak"
    version = "1"
    outputs = {
        "phones": value("PhoneTrack", "phones with start_s/end_s (s), words, ARPAbet no stress"),
        "audio": value("Audio", "the speech, float32 (n, 1) at 22050 Hz"),
    }
    params = {
        "text": Param(str, doc="what to say"),
        "voice": Param(str, "en-us", doc="espeak-ng voice"),
        "rate": Param(int, 175, range=(80, 450), doc="speaking rate, words per minute"),
        "pitch": Param(int, 50, range=(0, 99), doc="voice pitch"),
    }

    def finish(self):
        audio, phones = E.synthesize(self.p["text"], voice=self.p["voice"], rate=self.p["rate"],
                                     pitch=self.p["pitch"], progress=_progress(self, "speak"))
        if phones.get("unknown_espeak"):
            self.ctx.warn(f"espeak phonemes not in the table (spoken as AH): "
                          f"{phones['unknown_espeak']}")
        return {"phones": phones, "audio": audio}


class Align(Node):
    """Phones of a recording, for lip-syncing a user's own voice: forced alignment to its
    transcript (pocketsphinx), or, with no transcript, phone recognition from the recording
    alone (pocketsphinx's phone loop, as Rhubarb Lip Sync does). A transcript that does not
    fit scores low (and fails below min_score) instead of getting invented timings."""

    type_name = "text.align"
    version = "1"
    inputs = {"audio": value("Audio", "the recording (any rate, mixed to mono)")}
    outputs = {
        "phones": value("PhoneTrack", "aligned phones; score 0..1, ok"),
        "report": value("Json", "score, llr_per_frame, words added from espeak-ng"),
    }
    params = {
        "transcript": Param(str, None, doc="the words spoken (none: recognise the phones "
                            "from the recording alone)"),
        "transcript_path": Param("path", None, doc="a text file with the words (instead)"),
        "min_score": Param(float, 0.2, range=(0.0, 1.0),
                           doc="fail when the alignment confidence is below this"),
        "confidence": Param(bool, True, doc="score the fit against a free phone loop"),
    }

    def setup(self, values):
        self.audio = values.get("audio")

    def finish(self):
        if self.audio is None:
            raise InputError(f"{self.ctx.node_id}: connect the 'audio' input")
        text = self.p["transcript"]
        path = _path(self, "transcript_path")
        if path is not None:
            try:
                text = path.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                raise InputError(f"{self.ctx.node_id}: cannot read transcript {path}: "
                                 f"{exc}") from None
        source = self.audio.source or "audio"
        if text is None or (path is None and not text.strip()):
            track = A.PhoneRecogniser().recognise(self.audio.samples, self.audio.sr, source,
                                                  check=self.ctx.check_cancelled)
            return {"phones": track, "report": {"score": None, "ok": True, "recognised": True,
                                                "llr_per_frame": None, "added_words": []}}
        if not text.strip():
            raise InputError(f"{self.ctx.node_id}: the transcript file {path} is empty")
        track = A.Aligner(confidence=self.p["confidence"]).align(
            self.audio.mono(), self.audio.sr, text, source=self.audio.source or "audio")
        report = {k: track[k] for k in ("score", "ok", "llr_per_frame", "added_words")}
        report["recognised"] = False
        if not track["ok"] or track["score"] < self.p["min_score"]:
            raise InputError(
                f"{self.ctx.node_id}: the transcript does not match "
                f"{self.audio.source or 'the recording'} (alignment score {track['score']:.2f}"
                f" < min_score {self.p['min_score']}; no timings invented)")
        return {"phones": track, "report": report}


class AlignCorpus(Node):
    """Phone-labelled corpus: forced alignment of each GRID clip's audio to its transcript,
    word boundaries kept beside GRID's own for checking. JSON-able, so the runtime caches it."""

    type_name = "text.align_corpus"
    version = "3"  # 3: "heldout" (2: the corpus sound decoded at 16 kHz, io.corpus_sound)
    inputs = {"corpus": value("Corpus", "clips with video and .align (default: root)",
                              optional=True)}
    outputs = {"alignment": value("Json", "{clips: {clip: PhoneTrack}, grid_words, scores, "
                                          "failed, heldout}")}
    params = {
        "root": Param("path", "data:grid_s1", doc="GRID speaker folder (when no corpus)"),
        "clips": Param(list, None, doc="clip names (default: all)"),
        "split": Param(str, "all", choices=("all", "train", "heldout"),
                       doc="which part of split_clips"),
        "count": Param(int, None, range=(1, None), doc="only the first N clips"),
        "confidence": Param(bool, False, doc="score each clip (slower, about 3x)"),
    }

    def setup(self, values):
        self.corpus = values.get("corpus")

    def _corpus_sound(self):
        """``(corpus, clip names, their 16 kHz sound, held-out clips)`` for the clips asked for
        (``clips``, ``split``, ``count``), the sound decoded once and cached
        (io.corpus_sound); the held-out clips are split_clips's of the whole corpus, whatever
        part of it is aligned, so a consumer (text.build_units) keeps them out explicitly."""
        if self.corpus is not None:
            names = self.corpus.names()
        else:
            names = A.grid_clips(_path(self, "root"))
        if self.p["clips"]:
            missing = sorted(set(self.p["clips"]) - set(names))
            if missing:
                raise InputError(f"{self.ctx.node_id}: clips not in the corpus: {missing[:5]}")
            names = list(self.p["clips"])
        train, held = split_clips(names)
        names = {"all": sorted(names), "train": train, "heldout": held}[self.p["split"]]
        if self.p["count"]:
            names = names[:self.p["count"]]
        corpus = (self.corpus if self.corpus is not None
                  else read_grid_corpus(_path(self, "root"), clips=names))
        cache = self.ctx.cache_root or None
        sound = corpus_sound(corpus, names, cache=cache,   # shared with speech.build_motion
                             progress=_progress(self, "decoding the corpus sound"))
        return corpus, names, sound, held

    def finish(self):
        corpus, names, sound, held = self._corpus_sound()
        out = A.align_corpus(corpus=corpus, clips=names, confidence=self.p["confidence"],
                             progress=_progress(self, "align"), sound=sound)
        if out["failed"]:
            self.ctx.warn(f"{len(out['failed'])} clips did not align: {out['failed'][:5]}")
        return {"alignment": {**out, "heldout": held}}


class RecogniseCorpus(AlignCorpus):
    """Phones of each clip recognised from its audio alone (pocketsphinx's phone loop, as
    text.align without a transcript): training input for maps that read recognised phones, so
    they learn with the recogniser's errors they will meet in use. Same output layout as
    text.align_corpus (every clip succeeds, score 1, no word timings)."""

    type_name = "text.recognise_corpus"
    version = "2"  # 2: "heldout"
    inputs = {"corpus": value("Corpus", "clips with their audio (default: root)",
                              optional=True)}
    outputs = {"alignment": value("Json", "{clips: {clip: PhoneTrack}, scores, failed: [], "
                                          "heldout}")}
    params = {k: v for k, v in AlignCorpus.params.items() if k != "confidence"}

    def finish(self):
        corpus, names, sound, held = self._corpus_sound()
        out = A.align_corpus(corpus=corpus, clips=names, sound=sound, recognise=True,
                             progress=_progress(self, "recognise"))
        return {"alignment": {**out, "heldout": held}}


class BuildUnits(Node):
    """Unit-selection index over the phone instances of a tracked, aligned corpus (training
    clips of split_clips by default), with the phones' visual similarity (DTW over context
    trajectories), Table 1 and viseme clusters."""

    type_name = "text.build_units"
    version = "5"  # 5: pose, blinks and upper-face projectors for the whole-face trajectories
    inputs = {
        "model": value("AAMModel", "the AAM the tracks belong to"),
        "tracks": value("CorpusTracks", "{clip: {params, converged, ...}}"),
        "alignment": value("Json", "text.align_corpus output"),
    }
    outputs = {
        "units": value("UnitIndex", "the index (frames, instances, contexts, similarity)"),
        "similarity": value("Json", "Table 1, visemes, the 0..1 similarity matrix"),
    }
    params = {
        "split": Param(str, "train", choices=("all", "train"),
                       doc="index the training clips only (held-out ones stay unseen)"),
        **node_params(
            UnitIndex, max_context="context phones stored on each side",
            n_app_features=("appearance parameters in the similarity features", 3)),
        "features": Param(str, "mouth", choices=("mouth", "params"),
                          doc="similarity features: lip/chin landmarks or scaled parameters"),
        "n_visemes": Param(int, 12, range=(2, 41), doc="viseme clusters"),
    }

    def setup(self, values):
        self.model, self.tracks, self.alignment = (values.get("model"), values.get("tracks"),
                                                   values.get("alignment"))

    def finish(self):
        for k in ("model", "tracks", "alignment"):
            if getattr(self, k) is None:
                raise InputError(f"{self.ctx.node_id}: connect the {k!r} input")
        aligned = self.alignment.get("clips", {}) if isinstance(self.alignment, dict) else {}
        names = sorted(set(self.tracks) & set(aligned))
        if self.p["split"] == "train":
            # the held-out clips of the whole corpus (the one split every figure uses): as the
            # alignment names them (text.align_corpus), else split_clips of the tracked clips
            # (then all of the corpus), never a re-split of whatever subset was aligned
            held = self.alignment.get("heldout") if isinstance(self.alignment, dict) else None
            if held is None:
                _, held = split_clips(sorted(self.tracks))
            names = [c for c in names if c not in set(held)]
        what = f"indexing the phones of {len(names)} clips, their visual similarity"
        self.ctx.progress(0, 1, what)   # one stage, so a first run says what it is doing
        # One BLAS thread: the DTW products are small, and beside the run's other nodes on a
        # shared machine OpenBLAS threads cost more than they save (measured at load ~10:
        # 3.3 -> 2.4 CPU s, 9.2 -> 5.5 s wall)
        with threadpoolctl.threadpool_limits(1, user_api="blas"):
            units = build_units(self.model, self.tracks, self.alignment, names,
                                max_context=self.p["max_context"],
                                n_app_features=self.p["n_app_features"],
                                features=self.p["features"])
        self.ctx.progress(1, 1, what)
        return {"units": units, "similarity": units.similarity_report(
            n_visemes=self.p["n_visemes"])}


class UnitSelect(Node):
    """Phones -> AAM parameter trajectory at 25 Hz by unit selection: k instances in the most
    visually similar contexts, time-warped, averaged, cross-faded across joins (the mouth); the
    head pose, brows, eyes and blinks run on from the recordings of one selected instance per
    phone (a Viterbi path that keeps recordings running). Phones missing from the index back
    off to the most similar present phone (reported)."""

    type_name = "text.unit_select"
    version = "6"  # 6: runs play whole recorded frames; 5: whole-face runs carried over phones
    inputs = {
        "phones": value("PhoneTrack", "target phones with times"),
        "units": value("UnitIndex", "text.build_units output"),
        "model": value("AAMModel", "for the frame size in the stream meta", optional=True),
    }
    outputs = {
        "params": Port("AAMParams", doc="float64 (T, 4 + n_shape + n_app) at fps; the model's "
                                        "default similarity"),
        "report": value("Json", "back-offs, frames"),
    }
    params = {
        "k": Param(int, 12, range=(1, 100), doc="instances averaged per phone"),
        "context": Param(int, 1, range=(0, 5), doc="context phones compared on each side"),
        "smoothing": Param(float, 0.1, range=(0.0, 1.0),
                           doc="cross-fade half-width across joins, s"),
        "duration_weight": Param(float, 0.2, range=(0.0, None),
                                 doc="weight of duration mismatch in the selection cost"),
        "piece_s": Param(float, 10.0, range=(0.5, None), doc="output chunk length, s"),
        "articulation": Param(float, None, range=(0.0, 5.0),
                              doc="scale of the mouth's deviations from the mean (default: the "
                                  "index's, fitted on its own clips; 1: plain average)"),
        "whole_face": Param(bool, True, doc="pose, brows, eyes and blinks from the selected "
                            "recordings (False: the mean pose and the averaged upper face)"),
        "motion": Param(float, 1.0, range=(0.0, 5.0),
                        doc="head motion gain (1: as much as the recorded speaker, 0: still)"),
        "blinks": Param(bool, True, doc="keep the recordings' blinks (False: instances "
                                        "without one where a phone has them)"),
        "seed": Param(int, 0, range=(0, None), doc="another seed, another performance"),
    }

    def setup(self, values):
        self.phones, self.units, self.model = (values.get("phones"), values.get("units"),
                                               values.get("model"))
        self.report = {}

    def generate(self):
        if self.phones is None or self.units is None:
            raise InputError(f"{self.ctx.node_id}: connect 'phones' and 'units'")
        u = self.units
        fps = u.fps
        n = int(np.ceil(float(self.phones["end_s"][-1]) * fps)) if self.phones["phone"] else 0
        if n == 0:
            raise InputError(f"{self.ctx.node_id}: the phone track is empty")
        step = max(1, int(round(self.p["piece_s"] * fps)))
        meta = {"fps": fps, "n_shape": u.n_shape_, "n_app": u.n_app_}
        if self.model is not None:
            meta["frame_size"] = tuple(int(x) for x in self.model.frame_size)
        backoff = {}
        kw = {"k": self.p["k"], "context": self.p["context"],
              "duration_weight": self.p["duration_weight"]}
        path = (u.motion_path(self.phones, seed=self.p["seed"], blinks=self.p["blinks"], **kw)
                if self.p["whole_face"] else None)   # once: the pieces join up
        for f0 in range(0, n, step):
            f1 = min(n, f0 + step)
            params, rep = u.synthesize(self.phones, smoothing=self.p["smoothing"],
                                       frame_range=(f0, f1), path=path,
                                       motion=self.p["motion"],
                                       articulation=self.p["articulation"], **kw)
            backoff.update(rep["backoff"])
            self.ctx.progress(f1, n, "unit selection (frames)")
            t_us = (np.arange(f0, f1) * (1e6 / fps)).round().astype(np.int64)
            yield {"params": Chunk(params, t_us, dict(meta))}
        if backoff:
            self.ctx.warn("phones with no instance in the corpus, backed off: " + ", ".join(
                f"{p}->{q}" for p, q in sorted(backoff.items())))
        self.report = {"backoff": backoff, "n_frames": n, "fps": fps}

    def finish(self):
        return {"report": self.report}


class ExportTimeline(Node):
    """Phone and viseme timeline for animators, in Rhubarb Lip Sync's formats beside each
    other: JSON (mouthCues, metadata.soundFile and duration, plus the ARPAbet phones), TSV, XML,
    Moho DAT, and the phones as TSV. Nothing is written when path is empty."""

    type_name = "text.export_timeline"
    version = "2"
    inputs = {
        "phones": value("PhoneTrack", "phones with times"),
        "similarity": value("Json", "text.build_units similarity (for visemes='data')",
                            optional=True),
        "audio": value("Audio", "the sound the cues go with (its file and duration go into "
                       "the metadata)", optional=True),
    }
    outputs = {"paths": value("Json", "files written")}
    params = {
        "path": Param("outpath", None, doc="<stem>.json; .tsv, .xml, .dat and .phones.tsv go "
                      "beside it"),
        "visemes": Param(str, "rhubarb", choices=("rhubarb", "data"),
                         doc="Rhubarb's A-H/X shapes, or the learned clusters"),
        "sound": Param(str, "", doc="sound file named in the metadata (default: the audio "
                       "input's file)"),
        "dat_fps": Param(float, 24.0, range=(1.0, 240.0), doc="frame rate of the Moho DAT file"),
    }

    @classmethod
    def inputs_used(cls, params):
        # no path: nothing is written, so the phones (forced alignment of the whole
        # recording: minutes for an hour of sound) are not computed either
        return set(cls.inputs) if params.get("path") else set()

    def setup(self, values):
        self.phones, self.sim = values.get("phones"), values.get("similarity")
        self.audio = values.get("audio")

    def finish(self):
        if not self.p["path"]:
            return {"paths": []}
        if self.phones is None:
            raise InputError(f"{self.ctx.node_id}: connect 'phones'")
        groups = self.sim.get("visemes") if isinstance(self.sim, dict) else None
        sound = self.p["sound"] or (getattr(self.audio, "source", "") or "")
        duration = self.audio.duration_s if self.audio is not None else None
        tl = X.timeline(self.phones, visemes=self.p["visemes"], groups=groups, source=sound,
                        duration=duration)
        return {"paths": X.write_timeline(Path(self.p["path"]).expanduser(), tl,
                                          dat_fps=self.p["dat_fps"])}


class TrackOut(Node):
    """Write the face track of a synthesised parameter stream (the NPZ of io.write_track:
    landmarks (T, 68, 2) in 0-based pixels of the output frame, params, timestamps_us) when
    path is given; nothing otherwise."""

    type_name = "text.track_out"
    version = "1"
    inputs = {
        "params": Port("AAMParams", doc="float (T, n_params)"),
        "model": value("AAMModel", "the model that places the landmarks"),
    }
    outputs = {"path": value("Json", "the file written, or null")}
    params = {"path": Param("outpath", None, doc="track .npz (empty: write nothing)")}
    stateful = True

    def setup(self, values):
        self.model = values.get("model")
        self.parts, self.times = [], []

    def process(self, chunks):
        c = chunks["params"]
        if self.p["path"]:
            self.parts.append(np.asarray(c.data))
            self.times.append(c.t_us)
        return {}

    def finish(self):
        if not self.p["path"] or not self.parts:
            return {"path": None}
        params = np.concatenate(self.parts)
        track = {"params": params, "landmarks": self.model.landmarks(params),
                 "timestamps_us": np.concatenate(self.times),
                 "converged": np.ones(len(params), bool),
                 "frame_size": np.asarray(self.model.frame_size, np.int64)}
        path = Path(self.p["path"]).expanduser()
        write_track(path, track)
        return {"path": str(path)}



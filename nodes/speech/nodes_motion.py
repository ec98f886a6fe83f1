"""Nodes of speech-driven head motion and blinks (thin adapters over ``motion.py``).

``speech.build_motion``: a tracked corpus with its sound -> a :class:`MotionIndex` (value, cached
as a folder). ``speech.add_motion``: any ``AAMParams`` stream (unit selection, a voice map) + the
sound it will be played with -> the same stream with head pose, brows and eyes (blinks) taken
from recordings of the corpus chosen by that sound's prosody.
"""

from __future__ import annotations

import numpy as np

from facegraph.nodes.common import SoundReader
from facegraph.nodes.io.corpus import SOUND_SR, corpus_sound
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value
from facegraph.runtime.models import model_codec

from ..constraints import node_params
from .common import select_training_clips
from .motion import MotionIndex, apply_motion, prosody, region_weights


def register_types(types):
    """Register ``MotionIndex`` (called from the speech plugin's type hook)."""
    types.add("MotionIndex", parent="Model",
              doc="whole-face trajectories and prosody of a corpus (speech.build_motion)",
              **model_codec(MotionIndex))


class BuildMotion(Node):
    """Index the whole-face trajectories (pose, shape, appearance) and the prosody (energy,
    voicing, pitch; normalised per recording) of the training clips of a tracked corpus, with
    their blinks."""

    type_name = "speech.build_motion"
    version = "2"  # 2: the index folder on the runtime's model layer (a v1 cache entry is stale)
    inputs = {
        "corpus": value("Corpus", "the clips (their sound is read from the video files)"),
        "tracks": value("CorpusTracks", "{clip: {params, landmarks, converged}}"),
        "model": value("AAMModel", "the AAM the tracks belong to"),
    }
    outputs = {"motion": value("MotionIndex", "the index"),
               "report": value("Json", "clips, blinks per minute of the corpus speaker")}
    params = {
        "split": Param(str, "train", choices=("train", "all"),
                       doc="index the training clips of split_clips only (held-out stay unseen)"),
        **node_params(MotionIndex, segment_s="length of one picked window, s",
                      top="windows drawn at random among the best N"),
    }

    def setup(self, values):
        self.corpus, self.tracks, self.model = (values.get("corpus"), values.get("tracks"),
                                                values.get("model"))

    def finish(self):
        for k in ("corpus", "tracks", "model"):
            if getattr(self, k) is None:
                raise InputError(f"{self.ctx.node_id}: connect the {k!r} input")
        clips = select_training_clips(self.corpus, self.tracks, self.p["split"],
                                      where=self.ctx.node_id)
        # the same samples text.align_corpus decoded (cached once for both)
        sound = corpus_sound(self.corpus, clips, cache=self.ctx.cache_root or None,
                             progress=lambda i, n: self.ctx.progress(i, n, "reading the "
                                                                            "corpus sound"))
        audio = {c: (sound[c], SOUND_SR) for c in clips}
        t = self.tracks
        motion = MotionIndex(segment_s=self.p["segment_s"], top=self.p["top"]).fit(
            {c: np.asarray(t[c]["params"]) for c in clips},
            {c: np.asarray(t[c]["landmarks"]) for c in clips}, audio,
            n_shape=self.model.n_shape,
            converged={c: np.asarray(t[c]["converged"]) for c in clips if "converged" in t[c]})
        return {"motion": motion, "report": {"clips": len(motion.clip_names_),
                                             "blinks_per_min": motion.blinks_per_min_}}


class AddMotion(Node):
    """Head motion, brows and blinks for a speaking face: the upper face and the pose of the
    input parameters are replaced by recorded ones chosen by the prosody of the sound (pauses,
    loudness, pitch), the mouth is kept. Seeded: another seed, another performance."""

    type_name = "speech.add_motion"
    version = "1"
    inputs = {
        "params": Port("AAMParams", doc="float64 (T, n_params) of the model the index was built on"),
        "motion": value("MotionIndex", "speech.build_motion output"),
        "audio": value("Audio", "the sound the face is played with"),
        "model": value("AAMModel", "the model (its upper-face projectors)"),
    }
    outputs = {"params": Port("AAMParams", doc="float64 (T, n_params), same timestamps"),
               "report": value("Json", "the recordings used: [clip, first frame, at frame]")}
    params = {
        "motion": Param(float, 1.0, range=(0.0, 5.0),
                        doc="head motion gain (1: as much as the recorded speaker, 0: still)"),
        "blinks": Param(bool, True, doc="keep the recordings' blinks (False: only windows "
                                        "without one)"),
        "seed": Param(int, 0, range=(0, None), doc="random choice among the best windows"),
    }

    def setup(self, values):
        self.index, audio, self.model = (values.get("motion"), values.get("audio"),
                                         values.get("model"))
        if self.index is None or audio is None or self.model is None:
            raise InputError(f"{self.ctx.node_id}: connect 'motion', 'audio' and 'model'")
        if self.model.n_shape != self.index.n_shape_:
            raise InputError(f"{self.ctx.node_id}: the motion index has {self.index.n_shape_} "
                             f"shape parameters, the model {self.model.n_shape}")
        self.fps = float(self.index.fps)
        # read by windows: a long recording is never copied whole
        target = prosody(SoundReader(audio, 16000, clip=False, what=f"{self.ctx.node_id}: audio"),
                         16000, fps=self.fps)
        self.track = self.index.synthesize(target, seed=self.p["seed"],
                                           blinks=self.p["blinks"])
        self.projectors = region_weights(self.model)
        self.report = {"sources": self.track["sources"]}

    def process(self, chunks):
        pc = chunks["params"].core
        params = self.model.check_params(pc.data, f"{self.ctx.node_id}: params")
        n = len(self.track["pose"])
        f = np.clip(np.round(np.asarray(pc.t_us) * self.fps / 1e6).astype(int), 0, n - 1)
        motion = {k: self.track[k][f] for k in ("pose", "shape", "app")}
        out = apply_motion(params, motion, self.projectors, gain=self.p["motion"],
                           n_shape=self.model.n_shape)
        return {"params": Chunk(out, pc.t_us, dict(pc.meta))}

    def finish(self):
        return {"report": self.report}

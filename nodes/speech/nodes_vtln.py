"""Nodes of test-time VTLN (thin adapters over ``vtln.py``).

``speech.train_vtln``: a tracked corpus -> the training clips' MFCC model (Json, cached).
``speech.vtln_warp``: a recording + that model -> the warp (Number) for ``audio.mfcc``'s
``warp`` input, chosen from the recording alone before the stream starts.
"""

from __future__ import annotations

import numpy as np

from facegraph.nodes.common import SoundReader
from facegraph.runtime import InputError, Node, value

from .common import corpus_features, select_training_clips
from .nodes_linear import feature_options
from .vtln import WarpEstimator, recording_warp, MAX_FRAMES

SR, FPS = 16000, 25.0


class TrainVTLN(Node):
    """Fit the VTLN model (a Gaussian mixture of the training clips' normalised MFCCs 1-12)
    on the training clips of a tracked corpus (the clips ``speech.train_network`` uses)."""

    type_name = "speech.train_vtln"
    version = "1"
    inputs = {
        "corpus": value("Corpus", "the clips with their audio (io.read_corpus)"),
        "tracks": value("CorpusTracks", "AAM tracks of the clips (which clips are tracked)"),
    }
    outputs = {"vtln": value("Json", "the VTLN model: warps, loudness floor, mixture arrays")}

    def setup(self, values):
        corpus, tracks = values.get("corpus"), values.get("tracks")
        for name, v in (("corpus", corpus), ("tracks", tracks)):
            if v is None:
                raise InputError(f"{self.ctx.node_id}: input {name!r} is not connected")
        clips = select_training_clips(corpus, tracks, "train", None, where=self.ctx.node_id,
                                      minimum=2)
        feats = corpus_features(corpus, "mfcc", clips=clips,
                                n_frames={c: len(tracks[c]["params"]) for c in clips},
                                cache_dir=self.ctx.cache_root or None,
                                options=feature_options("mfcc"))   # the network's: one memo
        self.model = WarpEstimator().fit([feats[c] for c in clips]).to_json()

    def finish(self):
        return {"vtln": self.model}


class VTLNWarp(Node):
    """The MFCC warp of a recording (its first 60 s at most) that makes it sound most like
    the training corpus (maximum likelihood under ``speech.train_vtln``'s model); 1 for a
    recording with too little loud sound."""

    type_name = "speech.vtln_warp"
    version = "1"
    inputs = {"audio": value("Audio", "the recording"),
              "vtln": value("Json", "the VTLN model (speech.train_vtln)")}
    outputs = {"warp": value("Number", "the warp, for audio.mfcc's warp input"),
               "report": value("Json", "{warp, log_likelihood: {warp: mean per loud frame}}")}

    def setup(self, values):
        audio, model = values.get("audio"), values.get("vtln")
        for name, v in (("audio", audio), ("vtln", model)):
            if v is None:
                raise InputError(f"{self.ctx.node_id}: input {name!r} is not connected")
        est = WarpEstimator.from_json(model, f"{self.ctx.node_id}: input 'vtln'")
        reader = SoundReader(audio, SR, what=f"{self.ctx.node_id}: audio")
        # read only what is scored (an hour is not copied)
        y = reader.read(0, min(len(reader), int((MAX_FRAMES + 1) * SR / FPS)))
        self.warp, ll = recording_warp(est, y, SR, fps=FPS)
        self.report = {"warp": self.warp, "log_likelihood": {
            str(w): (v if np.isfinite(v) else None) for w, v in ll.items()}}

    def finish(self):
        return {"warp": self.warp, "report": self.report}

"""Nodes of the linear voice-to-face map (thin adapters over ``linear.py``).

``speech.train_linear``: a tracked corpus -> a :class:`LinearVoiceMap` (value, cached as a model
folder). ``speech.map_linear``: a ``Features`` stream + the map -> an ``AAMParams`` stream behind
the model's default similarity, so ``aam.render`` can draw it. The mapping node declares
``(context, context)`` frames of context per instance (its ``context`` parameter, at least the
model's), so the streaming scheduler delays it by exactly that many frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.runtime import InputError, Node, Param, value
from facegraph.runtime.models import LoadModel, model_codec

from ..constraints import node_param, node_params
from ._mapnode import map_ports, VoiceMapNode
from .common import (corpus_features, full_params, select_training_clips,
                     stack_context_valid)
from .linear import LinearVoiceMap, train_linear_map

# Chosen on validation clips taken from the training clips (the last 40 of split_clips' 270;
# the held-out 30 never used): context 0/2/4 x components 3/5/8/all, best mean correlation of
# the first 3 shape parameters at context 4 with 5 canonical factors (0.49 vs 0.34 at context 0
# with all factors). The library defaults (LinearVoiceMap, train_linear_map) stay the plain map.
DEFAULT_CONTEXT = 4
DEFAULT_COMPONENTS = 5


def register_types(types):
    """Register ``LinearVoiceMap`` (called from the speech plugin's type hook)."""
    types.add("LinearVoiceMap", parent="Model",
              doc="the CCA-linear audio-to-AAM map (speech.train_linear)",
              **model_codec(LinearVoiceMap))


def feature_options(kind, *, n_mfcc=13, order=12, deltas=False):
    """The feature options a speech-map node passes to ``clip_features`` for ``kind``."""
    if kind == "mfcc":
        return {"n_mfcc": int(n_mfcc), **({"deltas": True} if deltas else {})}
    if kind in ("lpc", "lsf", "formants"):
        return {"order": int(order)}
    return {}


class TrainLinear(Node):
    """Fit the CCA-linear voice map (Eqs. 6-8: CCA projection of the audio features, then
    least squares to the AAM shape and appearance parameters) on the training clips of a
    tracked corpus."""

    type_name = "speech.train_linear"
    version = "2"
    inputs = {
        "corpus": value("Corpus", "the clips with their audio (io.read_corpus)"),
        "tracks": value("CorpusTracks", "AAM tracks of the clips: clip -> {params, converged}"),
        "model": value("AAMModel", "the AAM the tracks are in (layout, default similarity)",
                       optional=True),
    }
    outputs = {"linear": value("LinearVoiceMap", "the fitted map (a model folder)")}
    params = {
        "feature": node_param(LinearVoiceMap, "feature", "audio feature set"),
        "n_mfcc": Param(int, 13, range=(2, 64), doc="MFCC coefficients (feature mfcc)"),
        "deltas": Param(bool, False, doc="append MFCC deltas (feature mfcc)"),
        "order": Param(int, 12, range=(2, 48), doc="LPC order (features lpc, lsf, formants)"),
        **node_params(
            LinearVoiceMap,
            n_components=("canonical factors kept (null: all)", DEFAULT_COMPONENTS),
            context=("frames of audio context stacked on each side", DEFAULT_CONTEXT),
            reg="CCA ridge, fraction of mean variance"),
        "clips": Param(str, "train", choices=("train", "all"),
                       doc="train: the training clips of split_clips (held-out never used)"),
        "n_clips": Param(int, None, range=(2, None), doc="only the first n training clips"),
        "out": Param("outpath", None, doc="also write the model folder here"),
    }

    def setup(self, values):
        corpus, tracks, aam = values.get("corpus"), values.get("tracks"), values.get("model")
        for name, v in (("corpus", corpus), ("tracks", tracks)):
            if v is None:
                raise InputError(f"{self.ctx.node_id}: input {name!r} is not connected")
        p = self.p
        clips = select_training_clips(corpus, tracks, p["clips"], p["n_clips"],
                                      where=self.ctx.node_id)
        options = feature_options(p["feature"], n_mfcc=p["n_mfcc"], order=p["order"],
                                  deltas=p["deltas"])
        feats = corpus_features(
            corpus, p["feature"], clips=clips,
            n_frames={c: len(tracks[c]["params"]) for c in clips},
            cache_dir=self.ctx.cache_root or None, options=options,
            progress=lambda d, t: self.ctx.progress(d, t, "audio features"))
        try:
            self.model = train_linear_map(
                feats, tracks, clips, feature=p["feature"], feature_options=options,
                n_components=p["n_components"], context=p["context"], reg=p["reg"], aam=aam)
        except InputError as exc:
            raise InputError(f"{self.ctx.node_id}: {exc}") from None
        if p["out"]:
            self.model.save(Path(p["out"]))

    def finish(self):
        return {"linear": self.model}


class MapLinear(VoiceMapNode):
    """Map audio features to AAM parameters with the CCA-linear map, frame by frame (output:
    the model's default similarity, then the predicted shape and appearance parameters)."""

    type_name = "speech.map_linear"
    version = "1"
    inputs, outputs = map_ports(
        {"linear": value("LinearVoiceMap", "the fitted map (speech.train_linear)")})
    params = {
        "context": node_param(LinearVoiceMap, "context", "frames of context on each side: at "
                              "least the model's", DEFAULT_CONTEXT),
    }
    context = (DEFAULT_CONTEXT, DEFAULT_CONTEXT)  # per instance: from the parameter

    def setup(self, values):
        model = values.get("linear")
        if model is None:
            raise InputError(f"{self.ctx.node_id}: input 'linear' is not connected")
        b, a = model.context_
        if b > self.context[0] or a > self.context[1]:
            raise InputError(f"{self.ctx.node_id}: the map needs context {model.context_} but "
                             f"the node declares {self.context}; set context >= {max(a, b)}")
        sim = model.meta_.get("default_similarity")
        if sim is None:
            raise InputError(f"{self.ctx.node_id}: the map has no default similarity")
        self.model, self.similarity = model, np.asarray(sim, float)
        self.aam = values.get("model")
        if self.aam is not None and self.aam.n_params != 4 + model.n_visual_:
            raise InputError(f"{self.ctx.node_id}: the AAM has {self.aam.n_params} parameters "
                             f"but the map predicts {4 + model.n_visual_}")

    def process(self, chunks):
        c = chunks["features"]
        kind = c.meta.get("kind")
        if kind and kind != self.model.feature:
            raise InputError(f"{self.ctx.node_id}: features are {kind!r} but the map was "
                             f"trained on {self.model.feature!r}")
        X = np.asarray(c.data, dtype=np.float64)
        pb, pa = c.pad
        b, a = self.model.context_
        # keep exactly the model's context around the output frames
        X = X[pb - b:len(X) - (pa - a)]
        core = c.core
        try:
            Y = self.model.predict(stack_context_valid(X, b, a))
        except InputError as exc:
            raise InputError(f"{self.ctx.node_id}: {exc}") from None
        m = self.model.meta_
        meta = {"n_shape": m.get("n_shape"), "n_app": m.get("n_app"),
                "frame_size": m.get("frame_size"), "fps": c.meta.get("fps"),
                "period_us": c.meta.get("period_us"), "source": c.meta.get("source", "")}
        return self._outputs(full_params(Y, self.similarity), core.t_us, meta)


class LoadLinear(LoadModel):
    """Load a fitted linear voice map from its model folder (written by speech.train_linear's
    ``out`` or ``LinearVoiceMap.save``)."""

    type_name = "speech.load_linear"
    version = "1"
    model_class = LinearVoiceMap
    outputs = {"linear": value("LinearVoiceMap", "the map")}

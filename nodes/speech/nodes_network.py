"""Nodes of the voice network (thin adapters over ``network.py``).

``speech.train_network``: a tracked corpus -> a trained :class:`VoiceNetwork` (value, cached as a
model folder). ``speech.map_network``: a ``Features`` stream + the network -> an ``AAMParams``
stream. The mapping node needs ``C`` frames of audio on either side of each output frame; its
``context`` parameter (the network's context) sets its declared context ``(C, C)`` per instance,
so a streaming scheduler delays it by exactly ``C`` frames: the face of frame t is out as soon
as the features of frame t + C are in (latency: C frames plus the one being framed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.runtime import InputError, Node, Param, value
from facegraph.runtime.models import LoadModel, SaveModel, model_codec

from ..constraints import node_param, node_params
from ._mapnode import map_ports, VoiceMapNode
from .common import PHONE_CLASSES, corpus_features, select_training_clips, warped_features
from .network import (VoiceNetwork, check_phones, predict_params, train_voice_network,
                      uses_phones)
from .nodes_linear import feature_options, MapLinear

DEFAULT_CONTEXT = 6   # frames each side, chosen from the study (docs/speech_network.md)
DEFAULT_HIDDEN = 20    # with the warped copies (4x the frames) 20 beat 10 (bench_voice --study)
DEFAULT_ALPHA = 100.0
# Vocal-tract-length warps of the training audio (MFCC filterbank warps; 1 = the recordings as
# they are): the copies teach the network that formants moved up or down by 10-20% are the
# same mouth, so voices other than GRID s1's drive it (benchmarks/bench_voice.py).
DEFAULT_WARPS = (0.85, 0.9, 1.0, 1.1, 1.2)
PHONES_IN = value("PhoneTrack", "the recording's phones (text.align without a transcript), for "
                                "a network trained with them", optional=True)


def register_types(types):
    """Register ``VoiceNetwork`` (called from the speech plugin's type hook)."""
    types.add("VoiceNetwork", parent="Model", doc="the MFCC-to-AAM network (speech.train_network)",
              **model_codec(VoiceNetwork))


class TrainNetwork(Node):
    """Train the voice network (audio features with context -> AAM shape and appearance
    parameters) on the training clips of a tracked corpus; early stopping on whole clips."""

    type_name = "speech.train_network"
    version = "2"
    inputs = {
        "corpus": value("Corpus", "the clips with their audio (io.read_corpus)"),
        "tracks": value("CorpusTracks", "AAM tracks of the clips: clip -> {params, converged}"),
        "model": value("AAMModel", "the AAM the tracks are in (layout, similarity for rendering)"),
        "phones": value("Json", "phones recognised in the clips' audio (text.align_corpus with "
                                "recognise=true): the network also reads their mouth-shape "
                                "classes, and then needs the phones of what it maps",
                        optional=True),
    }
    outputs = {"network": value("VoiceNetwork", "the trained network (a model folder)")}
    params = {
        **node_params(
            VoiceNetwork,
            hidden=("hidden units", DEFAULT_HIDDEN),
            context=("frames of audio context on each side", DEFAULT_CONTEXT),
            activation="hidden activation",
            alpha=("L2 weight penalty", DEFAULT_ALPHA),
            max_iter="maximum L-BFGS iterations",
            validation_fraction="fraction of clips held back for early stopping",
            patience="iterations without a better validation loss before stopping",
            articulation="scale output movement to the real one (validation clips)"),
        "seed": node_param(VoiceNetwork, "random_state",
                           "random seed (initial weights, validation clips)"),
        "members": node_param(VoiceNetwork, "members",
                              "networks from different initial weights, averaged (one network "
                              "of members x hidden units; training costs members x)"),
        "feature": Param(str, "mfcc", choices=("mfcc", "lpc", "lsf", "formants", "energy"),
                         doc="audio feature set"),
        "n_mfcc": Param(int, 13, range=(2, 64), doc="MFCC coefficients (feature mfcc)"),
        "order": Param(int, 12, range=(2, 48), doc="LPC order (features lpc, lsf, formants)"),
        "clips": Param(str, "train", choices=("train", "all"),
                       doc="train: the training clips of split_clips (held-out ones never "
                           "used); all: every tracked clip"),
        "n_clips": Param(int, None, range=(2, None),
                         doc="use only the first n training clips (sorted)"),
        "warps": Param(list, list(DEFAULT_WARPS),
                       doc="vocal-tract-length warps of the training audio (feature mfcc; [1] "
                           "or [] trains on the recordings only): the voices it works for"),
        "out": Param("outpath", None, doc="also write the model folder here"),
    }

    def setup(self, values):
        corpus, tracks, aam = values.get("corpus"), values.get("tracks"), values.get("model")
        for name, v in (("corpus", corpus), ("tracks", tracks), ("model", aam)):
            if v is None:
                raise InputError(f"{self.ctx.node_id}: input {name!r} is not connected")
        p = self.p
        clips = select_training_clips(corpus, tracks, p["clips"], p["n_clips"],
                                      where=self.ctx.node_id, minimum=2)
        options = self._feature_options()
        feats = corpus_features(
            corpus, p["feature"], clips=clips,
            n_frames={c: len(tracks[c]["params"]) for c in clips},
            cache_dir=self.ctx.cache_root or None, options=options,
            progress=lambda d, t: self.ctx.progress(d, t, "audio features"))
        augmented = warped_features(
            corpus, p["feature"], p["warps"] or (), options=options, clips=clips,
            n_frames={c: len(tracks[c]["params"]) for c in clips},
            cache_dir=self.ctx.cache_root or None,
            progress=lambda d, t: self.ctx.progress(d, t, "warped audio features"))
        heard = values.get("phones")
        phones = None if heard is None else dict(heard.get("clips", {}))
        try:
            self.net = train_voice_network(
                feats, tracks, clips, feature=p["feature"], feature_options=options, aam=aam,
                augmented=augmented, phones=phones,
                hidden=p["hidden"], context=p["context"], activation=p["activation"],
                alpha=p["alpha"], max_iter=p["max_iter"],
                validation_fraction=p["validation_fraction"], patience=p["patience"],
                articulation=p["articulation"], random_state=p["seed"],
                members=p["members"],
                progress=lambda d, t: self.ctx.progress(d, t, "training"))
        except InputError as exc:
            raise InputError(f"{self.ctx.node_id}: {exc}") from None
        if p["out"]:
            self.net.save(Path(p["out"]))

    def _feature_options(self):
        return feature_options(self.p["feature"], n_mfcc=self.p["n_mfcc"], order=self.p["order"])

    def finish(self):
        return {"network": self.net}


class MapNetwork(VoiceMapNode):
    """Map audio features to AAM parameters with the voice network, frame by frame; declares
    ``(context, context)`` frames of context, so streaming delays it by ``context`` frames."""

    type_name = "speech.map_network"
    version = "1"
    inputs, outputs = map_ports(
        {"network": value("VoiceNetwork", "the trained network (speech.train_network)"),
         "phones": PHONES_IN})
    params = {
        "context": node_param(VoiceNetwork, "context", "frames of context on each side: the "
                              "network's context (at least)", DEFAULT_CONTEXT),
    }
    context = (DEFAULT_CONTEXT, DEFAULT_CONTEXT)  # per instance: from the parameter

    def setup(self, values):
        net = values.get("network")
        if net is None:
            raise InputError(f"{self.ctx.node_id}: input 'network' is not connected")
        if not isinstance(net, VoiceNetwork):
            raise InputError(f"{self.ctx.node_id}: input 'network' is a "
                             f"{type(net).__name__}, not a VoiceNetwork")
        if net.context > self.context[0]:
            raise InputError(f"{self.ctx.node_id}: the network needs {net.context} frames of "
                             f"context on each side but the node declares {self.context[0]}; "
                             f"set its parameter context={net.context}")
        self.net = net
        self.phones = values.get("phones")
        check_phones(net, self.phones, self.ctx.node_id)   # a clear error before streaming
        self.trim = self.context[0] - int(net.context)   # extra padding beyond the network's
        self.aam = values.get("model")
        if self.aam is not None and self.aam.n_params != 4 + net.n_outputs_:
            raise InputError(f"{self.ctx.node_id}: the AAM has {self.aam.n_params} parameters "
                             f"but the network predicts {4 + net.n_outputs_}")
        self.meta = {"n_shape": net.meta.get("n_shape"), "n_app": net.meta.get("n_app"),
                     "frame_size": net.meta.get("frame_size"), "fps": net.meta.get("fps", 25.0),
                     "source": "speech.map_network"}

    def process(self, chunks):
        c = chunks["features"]
        b, a = c.pad
        X = np.asarray(c.data)
        # a network trained with phones reads their classes too, appended here per row
        width = self.net.n_features_in_ - (len(PHONE_CLASSES) if uses_phones(self.net) else 0)
        if X.ndim != 2 or X.shape[1] != width:
            kind = self.net.meta.get("feature", "?")
            raise InputError(f"{self.ctx.node_id}: features of shape {X.shape}, the network "
                             f"expects (frames, {width}) {kind} features "
                             f"with options {self.net.meta.get('feature_options', {})}")
        kind = c.meta.get("kind")
        if kind and self.net.meta.get("feature") and kind != self.net.meta["feature"]:
            raise InputError(f"{self.ctx.node_id}: got {kind!r} features, the network was "
                             f"trained on {self.net.meta['feature']!r}")
        if (b, a) != self.context:
            raise InputError(f"{self.ctx.node_id}: chunk padded {c.pad}, expected "
                             f"{self.context} (run it through a facegraph scheduler or "
                             f"run_node)")
        rows = slice(self.trim, len(X) - self.trim)
        params = predict_params(self.net, X[rows], padded=True, phones=self.phones,
                                t_s=c.t_us[rows] / 1e6)
        core = c.core
        meta = dict(self.meta, period_us=c.meta.get("period_us"))
        return self._outputs(params, core.t_us, meta)


class LoadNetwork(LoadModel):
    """Load a trained voice network from its model folder (written by speech.train_network's
    ``out`` or ``VoiceNetwork.save``)."""

    type_name = "speech.load_network"
    version = "1"
    model_class = VoiceNetwork
    outputs = {"network": value("VoiceNetwork", "the network")}


class MapVoice(VoiceMapNode):
    """Audio features -> AAM parameters with the map chosen by ``map``: the voice network or
    the CCA-linear map (so one graph serves both, ``--set map=linear|network``)."""

    type_name = "speech.map_voice"
    version = "1"
    inputs, outputs = map_ports(
        {"network": value("VoiceNetwork", "the voice network (map=network)", optional=True),
         "linear": value("LinearVoiceMap", "the CCA-linear map (map=linear)", optional=True),
         "phones": PHONES_IN})
    params = {
        "map": Param(str, "network", choices=("network", "linear"), doc="which map drives the face"),
        "context": node_param(VoiceNetwork, "context", "frames of context on each side: at "
                              "least the chosen map's", DEFAULT_CONTEXT),
    }
    context = (DEFAULT_CONTEXT, DEFAULT_CONTEXT)

    @classmethod
    def inputs_used(cls, params):
        """Only the chosen map's input: the other map is not trained for nothing."""
        if params.get("map", "network") == "network":
            return set(cls.inputs) - {"linear"}
        return set(cls.inputs) - {"network", "phones"}

    def __init__(self, params=None, ctx=None):
        super().__init__(params, ctx)
        c = self.context[0]
        cls = MapNetwork if self.p["map"] == "network" else MapLinear
        self.inner = cls({"context": c}, self.ctx)

    def setup(self, values):
        key = self.p["map"]
        if values.get(key) is None:
            raise InputError(f"{self.ctx.node_id}: map={key!r} but input {key!r} is not "
                             f"connected")
        self.inner.setup({key: values[key], "model": values.get("model"),
                          "phones": values.get("phones")})

    def process(self, chunks):
        return self.inner.process(chunks)

    def close(self):
        self.inner.close()


class SaveNetwork(SaveModel):
    """Write a voice network as a model folder (atomic; overwrites)."""

    type_name = "speech.save_network"
    version = "1"
    inputs = {"network": value("VoiceNetwork", "the network")}

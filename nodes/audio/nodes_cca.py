"""The Figure 5 analysis as a node: audio features + AAM tracks of a corpus -> CSV and PNG."""

from __future__ import annotations

import numpy as np

from facegraph.nodes.common import split_clips
from facegraph.runtime import InputError, Node, Param, value

from ..constraints import node_param
from .cca import CCA, FIGURE5_SIZES, correlation_vs_frames, figure5_table, write_figure5
from .corpus import corpus_features_many, training_pairs
from .features import KINDS

DEFAULT_KINDS = ["mfcc", "lsf", "lpc", "formants"]


def pooled_frames(corpus, tracks, kinds, *, clips=None, cache_dir=None, progress=None):
    """Audio features of every kind and the visual parameters of the same frames, pooled over
    clips (converged frames only).

    Returns
    -------
    features : dict kind -> np.ndarray [shape=(N, D_kind)]
    Y : np.ndarray [shape=(N, n_shape + n_app)]
    """
    names = sorted(set(tracks) & set(corpus.names())) if clips is None else list(clips)
    if not names:
        raise InputError("pooled_frames: the corpus and the tracks share no clip")
    n_frames = {c: len(tracks[c]["params"]) for c in names}
    per_kind = corpus_features_many(corpus, list(kinds), clips=names, n_frames=n_frames,
                                    cache_dir=cache_dir, progress=progress)
    feats, Y = {}, None
    for kind in kinds:
        feats[kind], Y = training_pairs(per_kind[kind], tracks, names)
    return feats, Y


class CCAAnalysis(Node):
    """The paper's Figure 5: first canonical correlation between each audio feature set and the
    AAM parameters (shape and appearance) against the number of randomly drawn frames, averaged
    over draws; writes a CSV and a PNG plot."""

    type_name = "audio.cca_analysis"
    version = "1"
    inputs = {
        "corpus": value("Corpus", "the clips with their audio (io.read_corpus)"),
        "tracks": value("CorpusTracks", "AAM tracks of the clips"),
    }
    outputs = {
        "table": value("Table", "n_frames, kind, mean_corr, sd_corr per row"),
        "csv": value("File", "the CSV written"),
        "png": value("File", "the plot written"),
    }
    params = {
        "kinds": Param(list, DEFAULT_KINDS, doc=f"feature sets, of {list(KINDS)}"),
        "sizes": Param(list, list(FIGURE5_SIZES), doc="numbers of frames drawn"),
        "draws": Param(int, 100, range=(1, 10000), doc="random draws per size"),
        "seed": Param(int, 0, doc="random seed"),
        "reg": node_param(CCA, "reg", "CCA ridge, fraction of mean variance"),
        "clips": Param(str, "all", choices=("all", "train"),
                       doc="frames of every tracked clip, or the training clips only"),
        "csv": Param("outpath", "out/cca_figure5.csv", doc="CSV to write"),
        "png": Param("outpath", "out/cca_figure5.png", doc="PNG to write"),
    }

    def setup(self, values):
        corpus, tracks = values.get("corpus"), values.get("tracks")
        for name, v in (("corpus", corpus), ("tracks", tracks)):
            if v is None:
                raise InputError(f"{self.ctx.node_id}: input {name!r} is not connected")
        bad = [k for k in self.p["kinds"] if k not in KINDS]
        if bad or not self.p["kinds"]:
            raise InputError(f"{self.ctx.node_id}: parameter 'kinds': {bad or 'empty'}; "
                             f"expected some of {list(KINDS)}")
        names = sorted(set(tracks) & set(corpus.names()))
        if self.p["clips"] == "train":  # the split of the whole corpus, not of the tracked part
            train = set(split_clips(corpus.names())[0])
            names = [n for n in names if n in train]
        feats, Y = pooled_frames(corpus, tracks, self.p["kinds"], clips=names,
                                 cache_dir=self.ctx.cache_root or None,
                                 progress=lambda d, t: self.ctx.progress(d, t, "features"))
        try:
            sizes = [int(s) for s in self.p["sizes"]]
        except (TypeError, ValueError):
            raise InputError(f"{self.ctx.node_id}: parameter 'sizes' must be integers") from None
        self.result = correlation_vs_frames(
            feats, Y, sizes=sizes, n_draws=self.p["draws"], seed=self.p["seed"],
            reg=self.p["reg"], progress=lambda d, t: self.ctx.progress(d, t, "draws"))
        self.result["n_frames_available"] = len(Y)
        csv, png = write_figure5(self.result, self.p["csv"], self.p["png"],
                                 title=f"{len(names)} clips, {len(Y)} frames")
        self.paths = (str(csv), str(png))

    def finish(self):
        table = figure5_table(self.result)
        table["n_frames"] = np.asarray(table["n_frames"])
        return {"table": table, "csv": self.paths[0], "png": self.paths[1]}

"""The ``aam`` family's 3D nodes: thin adapters over :mod:`facegraph.nodes.aam.nrsfm` and
:mod:`facegraph.nodes.aam.dense`.

``aam.nrsfm`` (value: a 3D shape basis from tracked 2D shapes), ``aam.dense_model`` (value: the
dense 2D+3D model of an AAM), ``aam.load_dense`` (value: a dense model folder).

Both values are dicts of numpy arrays and JSON (``NRSfM.to_dict()``, ``DenseAAM.to_dict()``),
which the runtime's cache stores as they are; port type ``Json``.
"""

from __future__ import annotations

import warnings

import numpy as np

from facegraph.nodes.common import split_clips
from facegraph.nodes.io.corpus import read_clip_landmarks
from facegraph.runtime import InputError, Node, Param, Port, value
from facegraph.runtime.paths import resolve_input_path

from ..constraints import node_params
from .dense import DenseAAM, RBFMeshFitter, load_face_mesh
from .nrsfm import NRSfM, NRSfMWarning


def _even(n, k):
    """k indices spread evenly over range(n) (all of them when n <= k)."""
    return np.arange(n) if n <= k else np.unique(np.linspace(0, n - 1, k).round().astype(int))


def shapes_from_tracks(tracks, clips="train", converged_only=True):
    """Stack the tracked 2D shapes of a CorpusTracks dict.

    Parameters
    ----------
    tracks : dict {clip: {"landmarks": (T, n, 2), "converged": (T,) bool, ...}}
    clips : {"train", "all"} or list of str
        ``"train"``: the training split of :func:`facegraph.nodes.common.split_clips`.
    converged_only : bool
        Keep only the frames whose fit converged.

    Returns
    -------
    np.ndarray [shape=(N, n, 2)]
    """
    if not isinstance(tracks, dict) or not tracks:
        raise InputError(f"tracks: expected a non-empty CorpusTracks dict, got "
                         f"{type(tracks).__name__}")
    names = sorted(tracks)
    if clips == "train":
        names = split_clips(names)[0]
    elif clips != "all":
        missing = [c for c in clips if c not in tracks]
        if missing:
            raise InputError(f"tracks: no clips named {missing[:5]}")
        names = list(clips)
    out = []
    for name in names:
        tr = tracks[name]
        try:
            L = np.asarray(tr["landmarks"], float)
        except (KeyError, TypeError) as exc:
            raise InputError(f"tracks[{name!r}]: no 'landmarks' array") from exc
        keep = np.asarray(tr.get("converged", np.ones(len(L), bool)), bool) if converged_only \
            else np.ones(len(L), bool)
        keep &= np.isfinite(L).all(axis=(1, 2))
        out.append(L[keep])
    if not out or sum(len(x) for x in out) == 0:
        raise InputError("tracks: no converged frames in the chosen clips")
    return np.concatenate(out)


def shapes_from_corpus(corpus, clips="train"):
    """The sparse labels (N, n, 2) of a Corpus's clips (``"train"`` split or ``"all"``)."""

    chosen = list(corpus.clips)
    if clips == "train":
        train = set(split_clips(corpus.names())[0])
        chosen = [c for c in chosen if c.name in train]
    out = [pts for c in chosen if c.landmarks_dir
           for _, pts in sorted(read_clip_landmarks(c, image_size=None).items())]
    if not out:
        raise InputError(f"corpus {corpus.root}: no sparse landmarks in the chosen clips")
    return np.stack(out).astype(float)


class NRSfMNode(Node):
    """Non-rigid structure from motion: per-frame poses and a 3D shape basis (mean + K modes)
    from tracked 2D shapes: CorpusTracks (the training clips' converged frames), a Corpus
    (its sparse labels) or a Landmarks stream. Falls back to the generic face's depth (with a
    warning naming the reason) when there are too few frames or too little head rotation;
    ``prior: regularise`` pulls the mean towards the generic face instead."""

    type_name = "aam.nrsfm"
    version = "1"
    inputs = {
        "tracks": value("CorpusTracks", "{clip: {landmarks, converged, ...}}", optional=True),
        "corpus": value("Corpus", "clips with sparse landmarks (used when no tracks)",
                        optional=True),
        "landmarks": Port("Landmarks", doc="float64 (T, n, 2) shapes (used when no values)",
                          optional=True),
    }
    outputs = {"basis": value("Json", "NRSfM.to_dict(): mean (n, 3), modes (K, n, 3), coefs, "
                                      "rotations, scales, x2d, info")}
    params = {
        **node_params(
            NRSfM, n_modes="3D deformation modes K",
            prior="generic-face prior: none, regularise (pull the mean towards it), rigid (take "
                  "its depth)",
            prior_weight="weight of the prior, relative to the data term",
            init="starting rotations: rigid factorisation, or dai (Dai, Li & He; for large "
                 "deformations)",
            min_rotation_deg="fall back to the rigid prior below this head rotation (90th "
                             "percentile)"),
        "clips": Param(str, "train", choices=("train", "all"), doc="clips of tracks/corpus used"),
        "max_frames": Param(int, 300, range=(10, None), doc="shapes used at most (evenly "
                            "spread); more frames cost time, not accuracy"),
    }
    stateful = True

    def setup(self, values):
        self.values = values
        self._stream = []

    def process(self, chunks):
        c = chunks.get("landmarks")
        if c is not None and len(c):
            self._stream.append(np.asarray(c.core.data, float))
        return {}

    def _shapes(self):
        tracks, corpus = self.values.get("tracks"), self.values.get("corpus")
        if tracks is not None:
            return shapes_from_tracks(tracks, self.p["clips"])
        if corpus is not None:
            return shapes_from_corpus(corpus, self.p["clips"])
        if self._stream:
            return np.concatenate(self._stream)
        raise InputError(f"{self.ctx.node_id}: connect tracks, corpus or landmarks")

    def finish(self):
        X = self._shapes()
        X = X[_even(len(X), self.p["max_frames"])]
        model = NRSfM(**{k: self.p[k] for k in ("n_modes", "prior", "prior_weight", "init",
                                                 "min_rotation_deg")},
                      prior_shape=load_face_mesh(self.ctx.data_root or None,
                                                 n_landmarks=X.shape[1]).landmarks)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", NRSfMWarning)
            model.fit(X)
        for w in caught:
            self.ctx.warn(str(w.message))
        return {"basis": model.to_dict()}


class DenseModel(Node):
    """The dense 2D+3D AAM: the generic 468-vertex face fitted by Gaussian RBF to the AAM's
    mean shape and modes (dense 2D modes), to the NRSfM basis (dense 3D modes), a least-squares
    map from AAM shape parameters to 3D coefficients, and texture coordinates of every vertex
    in the AAM's reference frame. With ``path``, also written as a model folder."""

    type_name = "aam.dense_model"
    version = "6"  # 6: folds left relaxed (rest_); 5: jaw points 1, 4 mirrored; 4: depth_reg
    inputs = {
        "model": value("AAMModel", "the AAM"),
        "basis": value("Json", "aam.nrsfm's basis"),
    }
    outputs = {"dense": value("Json", "DenseAAM.to_dict()"),
               "path": value("File", "the model folder written (None without path)",
                             optional=True)}
    params = {
        **node_params(RBFMeshFitter, width="RBF kernel width, relative to the face size",
                      reg="RBF regularisation (kernel diagonal is 1)",
                      depth_reg="RBF regularisation of the depth (smoothing: no pits)"),
        "path": Param("outpath", None, doc="also write the model folder here"),
    }

    def finish(self):
        aam = self.values.get("model")
        if aam is None or not hasattr(aam, "shape_modes"):
            raise InputError(f"{self.ctx.node_id}: input 'model' must be an AAMModel")
        basis = NRSfM.from_dict(self.values.get("basis") or {})
        p = c = None
        if getattr(basis, "x2d_", None) is not None and len(basis.x2d_) == len(basis.coefs_):
            p = aam.params_from_landmarks(basis.x2d_)[:, 4:4 + aam.n_shape]
            c = basis.coefs_
        mesh = load_face_mesh(self.ctx.data_root or None, n_landmarks=aam.n_points)
        dense = DenseAAM.build(aam, basis, shape_params=p, coefs=c, mesh=mesh,
                               width=self.p["width"], reg=self.p["reg"],
                               depth_reg=self.p["depth_reg"])
        path = None
        if self.p["path"]:
            path = str(self.p["path"])
            dense.save(path)
        return {"dense": dense.to_dict(), "path": path}


class LoadDense(Node):
    """Load a dense 2D+3D model folder (written by aam.dense_model's ``path``)."""

    type_name = "aam.load_dense"
    version = "1"
    outputs = {"dense": value("Json", "DenseAAM.to_dict()")}
    params = {"path": Param("path", doc="model folder (manifest.json + arrays.npz)")}

    def finish(self):
        path = resolve_input_path(str(self.p["path"]), None, self.ctx.data_root or None)
        return {"dense": DenseAAM.load(path).to_dict()}

"""The ``aam`` family's nodes: thin adapters over :mod:`facegraph.nodes.aam` (model, fit, corpus).

``aam.build`` (value), ``aam.load`` (value), ``aam.save``, ``aam.sample`` (value: GRID s1's
cached sample model and tracks), ``aam.fit`` (stream, stateful tracking), ``aam.render``
(stream), ``aam.track_corpus`` (value).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from facegraph.nodes.common import split_clips
from facegraph.nodes.io.media import read_video
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value
from facegraph.runtime.models import SaveModel
from facegraph.runtime.paths import resolve_input_path

from .blend import StillFollower
from .corpus import SAMPLE_CLIPS, bootstrap, build_from_corpus, sample_model, track_corpus
from .fit import Fitter, Tracker
from .image import load_detector
from .model import AAM, DEFAULTS, build_aam

_BUILD_PARAMS = {
    "shape_variance": Param(float, DEFAULTS["shape_variance"], range=(0.01, 1.0),
                            doc="fraction of shape variance kept"),
    "max_shape": Param(int, DEFAULTS["max_shape"], range=(1, 200), doc="cap on shape modes"),
    "app_variance": Param(float, DEFAULTS["app_variance"], range=(0.01, 1.0),
                          doc="fraction of appearance variance kept"),
    "max_app": Param(int, DEFAULTS["max_app"], range=(1, 500),
                     doc="cap on colour appearance modes"),
    "max_app_fit": Param(int, DEFAULTS["max_app_fit"], range=(0, 500),
                         doc="cap on grey appearance modes per fitting level"),
    "scales": Param(list, list(DEFAULTS["scales"]), doc="fitting levels (fractions of the "
                    "reference frame, in (0, 1])"),
    "max_app_frames": Param(int, DEFAULTS["max_app_frames"], range=(3, None),
                            doc="appearance PCA uses at most this many frames"),
}


def _in_path(node, name):
    v = node.p[name]
    return None if v is None else resolve_input_path(str(v), None, node.ctx.data_root or None)


def _model(node, values, name="model"):
    m = values.get(name)
    if not isinstance(m, AAM):
        raise InputError(f"{node.ctx.node_id}: input {name!r} must be an AAMModel, got "
                         f"{type(m).__name__}")
    return m


class Build(Node):
    """Build an AAM: from a Corpus value (its sparse labels; by default the clips of the
    training split) or from Landmarks + Frames streams (landmarks matched to frames by
    timestamp). With ``bootstrap``, the first model tracks every frame of the training clips
    and is rebuilt from the frames that converged."""

    type_name = "aam.build"
    version = "1"
    inputs = {
        "corpus": value("Corpus", "clips with sparse landmarks", optional=True),
        "landmarks": Port("Landmarks", doc="float (T', n, 2) labels, matched to frames by time",
                          optional=True),
        "frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB", optional=True),
    }
    outputs = {"aam": value("AAMModel", "the model")}
    params = {
        **_BUILD_PARAMS,
        "split": Param(str, "train", choices=("train", "all"),
                       doc="corpus clips used: the training split or all"),
        "count": Param(int, None, range=(1, None), doc="use only the first N of those clips"),
        "bootstrap": Param(bool, False, doc="track the clips and rebuild from converged frames"),
    }

    def setup(self, values):
        self.corpus = values.get("corpus")
        self.L, self.F = [], []

    def process(self, chunks):
        lm, fr = chunks.get("landmarks"), chunks.get("frames")
        if lm is None and fr is None:  # building from the corpus value alone
            return {}
        if lm is None or fr is None:
            raise InputError(f"{self.ctx.node_id}: building from streams needs both "
                             "'landmarks' and 'frames'")
        period = int(fr.meta.get("period_us") or 40000)
        for i, t in enumerate(lm.t_us):
            j = int(np.argmin(np.abs(fr.t_us - t)))
            if abs(int(fr.t_us[j]) - int(t)) <= period // 2:
                self.L.append(np.asarray(lm.data[i], dtype=np.float64))
                self.F.append(np.asarray(fr.data[j]))
        return {}

    def _options(self):
        opts = {k: self.p[k] for k in _BUILD_PARAMS}
        opts["scales"] = tuple(float(s) for s in opts["scales"])
        return opts

    def finish(self):
        opts = self._options()
        progress = lambda d, n, w: self.ctx.progress(d, n, w)  # noqa: E731
        if self.L:
            return {"aam": build_aam(np.stack(self.L), np.stack(self.F), progress=progress, **opts)}
        if self.corpus is None:
            raise InputError(f"{self.ctx.node_id}: connect a 'corpus' or 'landmarks' + 'frames'")
        names = self.corpus.names()
        if self.p["split"] == "train":
            names = split_clips(names)[0]
        names = names[: self.p["count"]] if self.p["count"] else names
        aam = build_from_corpus(self.corpus, names, progress=progress, **opts)
        if self.p["bootstrap"]:
            tracks = track_corpus(aam, self.corpus, names,
                                  progress=lambda d, n, c: self.ctx.progress(d, n, "bootstrap"))
            aam = bootstrap(aam, self.corpus, tracks, names, **opts)
        return {"aam": aam}


class Load(Node):
    """Load an AAM model folder (manifest.json + arrays.npz); without a path, GRID s1's sample
    model (built and cached on first use, see ``facegraph.nodes.aam.sample_model``)."""

    type_name = "aam.load"
    version = "1"
    outputs = {"aam": value("AAMModel", "the model")}
    params = {"path": Param("path", None, doc="model folder (default: the GRID s1 sample model)")}

    def finish(self):
        path = _in_path(self, "path")
        if path is None:
            return {"aam": sample_model(self.ctx.data_root or None,
                                        self.ctx.cache_root or None, with_tracks=False)}
        return {"aam": AAM.load(path)}


class Save(SaveModel):
    """Write an AAM model folder atomically."""

    type_name = "aam.save"
    version = "1"
    inputs = {"aam": value("AAMModel", "the model")}


class Sample(Node):
    """GRID s1's sample model and its tracks of all 300 clips, or of the 270 training clips
    only (cached on disk after the first run; the held-out clips are tracked when first asked
    for)."""

    type_name = "aam.sample"
    version = "2"  # 2: clips
    outputs = {"aam": value("AAMModel", "the model"),
               "tracks": value("CorpusTracks", "tracks of the GRID s1 clips")}
    params = {"n_train": Param(int, None, range=(3, None),
                               doc="build from only the first N training clips"),
              "clips": Param(str, "all", choices=SAMPLE_CLIPS,
                             doc="the clips tracked: all 300, or the training clips of "
                                 "split_clips (what a job that never looks at the held-out "
                                 "clips needs)")}

    def finish(self):
        aam, tracks = sample_model(self.ctx.data_root or None, self.ctx.cache_root or None,
                                   n_train=self.p["n_train"], progress=self.ctx.progress,
                                   clips=self.p["clips"])
        return {"aam": aam, "tracks": tracks}


class Fit(Node):
    """Fit the model to every frame (project-out inverse compositional, multi-resolution),
    tracking: each frame starts from the previous one; the first frame and frames after a lost
    track start from a face detection, or from the ``landmarks`` input when it has a packet at
    that time."""

    type_name = "aam.fit"
    version = "1"
    stateful = True
    inputs = {
        "frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB"),
        "model": value("AAMModel", "the model"),
        "landmarks": Port("Landmarks", doc="optional starting landmarks, matched by time",
                          optional=True),
    }
    outputs = {
        "params": Port("AAMParams", doc="float64 (T, n_params): similarity, p, lambda"),
        "landmarks": Port("Landmarks", doc="float64 (T, n_points, 2) fitted, 0-based pixels"),
        "converged": Port("Flags", doc="bool (T,): the fit converged (not lost)"),
    }
    params = {
        "warm_iters": Param(int, 4, range=(1, 100), doc="iterations per frame when tracking"),
        "lost_factor": Param(float, 2.0, range=(0.1, 100.0),
                             doc="lost when the residual exceeds this times the training max"),
        "appearance": Param(bool, True, doc="solve the appearance parameters (else 0)"),
    }

    def setup(self, values):
        self.aam = _model(self, values)
        self.fitter = Fitter(self.aam, warm_iters=self.p["warm_iters"],
                             lost_factor=self.p["lost_factor"], appearance=self.p["appearance"])
        self.tracker = Tracker(self.fitter)
        load_detector()  # here, not on a live stream's first frame

    def process(self, chunks):
        fr = chunks["frames"].core
        lm = chunks.get("landmarks")
        starts = {}
        if lm is not None:
            for i, t in enumerate(lm.t_us):
                starts[int(t)] = np.asarray(lm.data[i])
        P, L, C = [], [], []
        for frame, t in zip(fr.data, fr.t_us):
            self.ctx.check_cancelled()
            res = self.tracker.step(frame, starts.get(int(t)) if self.tracker.previous is None
                                    else None)
            P.append(res["params"])
            L.append(res["landmarks"])
            C.append(res["converged"])
        H, W = np.asarray(fr.data[0]).shape[:2]
        meta = {**fr.meta, "n_shape": self.aam.n_shape, "n_app": self.aam.n_app,
                "frame_size": (H, W)}
        return {"params": Chunk(np.array(P), fr.t_us, meta),
                "landmarks": Chunk(np.array(L), fr.t_us, meta),
                "converged": Chunk(np.array(C, dtype=bool), fr.t_us, meta)}


class Render(Node):
    """Synthesise faces from AAM parameters: appearance from lambda warped to the shape from p,
    placed by the similarity, over a background stream (matched by time) or black."""

    type_name = "aam.render"
    version = "2"
    inputs = {
        "params": Port("AAMParams", doc="float64 (T, n_params)"),
        "model": value("AAMModel", "the model"),
        "background": Port("Frames", doc="frames to draw over, matched by time", optional=True),
        "still": value("Array", "uint8 (H, W, 3) RGB still to draw every frame over (when no "
                       "background stream or background_image is given)", optional=True),
    }
    outputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB")}
    params = {
        "height": Param(int, None, range=(8, 8192), doc="frame height (default: the model's "
                        "training frames, or the background's)"),
        "width": Param(int, None, range=(8, 8192), doc="frame width (as height)"),
        "alpha": Param(float, 1.0, range=(0.0, 1.0), doc="opacity of the face"),
        "feather": Param(int, 0, range=(0, 50), doc="soft edge width, pixels"),
        "fps": Param(float, 25.0, range=(0.1, 1000.0), doc="frame rate written into meta"),
        "background_image": Param("path", None, doc="a still background for every frame: an "
                                  "image file, or a video whose first frame is used (used when "
                                  "no background stream is connected; overrides still)"),
        "follow": Param(bool, True, doc="over a still: fit the model to the still once, warp "
                        "the still every frame so its head, hair and neck move with the face "
                        "(frame edge fixed), and match the face's colour to it"),
    }

    def setup(self, values):
        self.aam = _model(self, values)
        self.still = values.get("still")
        if self.p["background_image"]:  # an explicit background overrides the face's own still
            self.still = _read_still(self.p["background_image"])
        elif self.still is not None:
            self.still = np.asarray(self.still)
            if self.still.ndim != 3 or self.still.shape[2] != 3 or self.still.dtype != np.uint8:
                raise InputError(f"{self.ctx.node_id}: input 'still' must be a uint8 (H, W, 3) "
                                 f"RGB image, got {self.still.dtype} {self.still.shape}")
        self.follower = None
        if self.still is not None and self.p["follow"]:
            self.follower = _still_follower(self, self.still)
        # The first render builds lookup tables (about 10 ms): pay for it here, not on a live
        # stream's first frame.
        rest = np.concatenate([self.aam.default_similarity, np.zeros(self.aam.n_params - 4)])
        self.aam.render(rest[None])


    def process(self, chunks):
        pc = chunks["params"].core
        bg = chunks.get("background")
        background = None
        if bg is not None:
            idx = np.searchsorted(bg.t_us, pc.t_us).clip(0, len(bg) - 1)
            prev = (idx - 1).clip(0)
            closer = np.abs(bg.t_us[prev] - pc.t_us) < np.abs(bg.t_us[idx] - pc.t_us)
            idx = np.where(closer, prev, idx)
            background = np.asarray(bg.data)[idx]
        elif self.follower is not None:  # the still's head moved to each frame's face
            background = self.follower.warp_many(self.aam.landmarks(pc.data))
        elif self.still is not None:
            background = self.still  # AAM.render takes one (H, W, 3) still for every frame
        size = None
        if self.p["height"] or self.p["width"]:
            H0, W0 = self.aam.frame_size
            size = (self.p["height"] or H0, self.p["width"] or W0)
            if background is not None and tuple(background.shape[1:3]) != size:
                raise InputError(f"{self.ctx.node_id}: background frames are "
                                 f"{background.shape[1:3]}, not the requested {size}")
        frames = self.aam.render(pc.data, frame_size=size, background=background,
                                 alpha=self.p["alpha"], feather=self.p["feather"],
                                 match_colour=self.follower is not None)
        meta = {"fps": pc.meta.get("fps", self.p["fps"]), "frame_size": frames.shape[1:3],
                "period_us": pc.meta.get("period_us", int(round(1e6 / self.p["fps"])))}
        return {"frames": Chunk(frames, pc.t_us, meta)}


def _still_follower(node, still):
    """A :class:`~.blend.StillFollower` of the still, its face found by fitting the model
    (from a face detection); ``None`` with a warning when the model does not fit it."""
    fit = node.aam.fit_frame(still)
    if not fit.get("converged") or fit.get("landmarks") is None:
        node.ctx.warn(f"{node.ctx.node_id}: the model does not fit the still; the face is "
                      "drawn over it without moving it (set follow=false to silence this)")
        return None
    return StillFollower(still, fit["landmarks"])


def _read_still(path):
    """uint8 (H, W, 3) RGB: an image file, or the first frame of a video."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such background image")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is not None:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    frames, _, _ = read_video(path, stop=1)
    return frames[0]


class TrackCorpus(Node):
    """Track every frame of every clip of a corpus (warm start; re-initialised from labels or
    a face detection when lost)."""

    type_name = "aam.track_corpus"
    version = "1"
    inputs = {"model": value("AAMModel", "the model"), "corpus": value("Corpus", "the clips")}
    outputs = {"tracks": value("CorpusTracks", "{clip: {params, landmarks, converged, "
                               "timestamps_us, residual}}")}
    params = {
        "clips": Param(list, None, doc="clip names (default: all, or the split)"),
        "split": Param(str, "all", choices=("all", "train", "heldout"), doc="which clips"),
    }

    def finish(self):
        aam = _model(self, self.values)
        corpus = self.values.get("corpus")
        names = self.p["clips"] or corpus.names()
        if self.p["split"] != "all":
            train, held = split_clips(corpus.names())
            keep = set(train if self.p["split"] == "train" else held)
            names = [n for n in names if n in keep]
        tracks = track_corpus(aam, corpus, names,
                              progress=lambda d, n, c: self.ctx.progress(d, n, c))
        return {"tracks": tracks}

"""Source nodes of the cloning graphs: the target face model and the performer's frames.

``retarget.target``     a target AAMModel value: one of the shipped targets (built from the
                        sparse labels of ../shared/data and cached) or a model folder.
``retarget.performer``  the performer's frames: a video file replayed (``io.read_video``) or,
                        when ``camera`` is set, a camera (``io.camera``): one graph serves both
                        (``--set camera=0``), since graph files have no conditional nodes.
"""

from __future__ import annotations

from pathlib import Path

from facegraph.nodes.aam import AAM
from facegraph.nodes.io.media import read_video
from facegraph.nodes.io.nodes_read import Camera, ReadVideo
from facegraph.runtime import InputError, Node, Param, Port, value
from facegraph.runtime.paths import data_root as default_root

from .targets import TARGETS, build_target


class RetargetTarget(Node):
    """A target face model for cloning: ``woman`` (GRID brbk7n), ``man`` (GRID swiz3n) or
    ``fgnet`` (the FGNET talking face), built from their sparse labels (short clips augmented by
    tracking, helped by the source model when connected) and cached; or any AAM folder."""

    type_name = "retarget.target"
    version = "2"
    inputs = {"source": value("AAMModel", "the source model, whose directions help track a "
                                          "short target clip (optional)", optional=True)}
    outputs = {"model": value("AAMModel", "the target AAM"),
               "still": value("Array", "uint8 (H, W, 3) RGB: the first frame of the target's "
                                       "own video, a background for aam.render (None for a "
                                       "model folder)", optional=True)}
    params = {
        "name": Param(str, "woman", choices=tuple(sorted(TARGETS)), doc="a shipped target"),
        "path": Param("path", None, doc="an AAM model folder instead of a shipped target"),
        "augment": Param(bool, True, doc="augment a short clip's labels by tracking it"),
    }

    def finish(self):
        if self.p["path"]:
            return {"model": AAM.load(self.p["path"]), "still": None}
        source = (self.values or {}).get("source")
        model = build_target(self.p["name"], source=source, augment=self.p["augment"],
                             data_root=self.ctx.data_root or None,
                             cache=self.ctx.cache_root or None,
                             progress=lambda d, n, w: self.ctx.progress(d, n, w))
        return {"model": model, "still": _first_frame(self.p["name"], self.ctx.data_root)}


def _first_frame(name, data_root):
    """The first frame of a shipped target's video."""
    root = Path(data_root) if data_root else default_root()
    frames, _, _ = read_video(root / TARGETS[name]["video"], stop=1)
    return frames[0]


class RetargetPerformer(Node):
    """The performer: a video file (replayed in real time when ``paced``) or a camera when
    ``camera`` is given. Delegates to ``io.read_video`` / ``io.camera``."""

    type_name = "retarget.performer"
    version = "1"
    outputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB"),
               "audio": value("Audio", "the video's sound (None for a camera)", optional=True)}
    params = {
        "video": Param("path", None, doc="video file (when no camera)"),
        "camera": Param(int, None, range=(0, None), doc="camera number: use a camera instead"),
        "paced": Param(bool, True, doc="replay the file in real time"),
        "start": Param(int, 0, range=(0, None), doc="first frame of the file"),
        "stop": Param(int, None, range=(1, None), doc="frame of the file to stop before"),
        "max_frames": Param(int, None, range=(1, None), doc="camera: stop after this many"),
    }

    def __init__(self, params=None, ctx=None):
        super().__init__(params, ctx)
        if self.p["camera"] is not None:
            self.inner = Camera({"index": self.p["camera"], "max_frames": self.p["max_frames"]},
                                self.ctx)
        else:
            if not self.p["video"]:
                raise InputError(f"{self.ctx.node_id}: give a video or a camera")
            self.inner = ReadVideo({"path": self.p["video"], "paced": self.p["paced"],
                                    "start": self.p["start"], "stop": self.p["stop"]}, self.ctx)

    def paced(self):
        return self.inner.paced()

    def setup(self, values):
        self.inner.setup(values)

    def generate(self):
        yield from self.inner.generate()

    def finish(self):
        out = self.inner.finish() or {}
        return {"audio": out.get("audio")}

    def close(self):
        self.inner.close()

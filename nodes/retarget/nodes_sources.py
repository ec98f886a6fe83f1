"""The source node of the cloning graphs: the performer's frames (the target face is
``face.load``: one node for every face a graph names).

``retarget.performer``  the performer's frames: a video file replayed (``io.read_video``) or,
                        when ``camera`` is set, a camera (``io.camera``): one graph serves both
                        (``--set camera=0``), since graph files have no conditional nodes.
"""

from __future__ import annotations

from facegraph.nodes.io.nodes_read import Camera, ReadVideo
from facegraph.runtime import InputError, Node, Param, Port, value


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

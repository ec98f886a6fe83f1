"""Nodes for looking at results: landmarks (and the model's mesh) over frames; two videos side
by side. Streams are matched by timestamp, so sparse landmarks (a few labelled frames) draw on
their frames only."""

from __future__ import annotations

import numpy as np

from facegraph.runtime import InputError, Node, Param, Port, value

from . import draw as D
from ._util import match_times, period_us


def _rgb(node, name):
    c = node.p[name]
    if not (isinstance(c, (list, tuple)) and len(c) == 3 and all(0 <= v <= 255 for v in c)):
        raise InputError(f"{node.ctx.node_id}: {name} must be [r, g, b] in 0..255, got {c!r}")
    return tuple(int(v) for v in c)


class Overlay(Node):
    """Draw landmarks as dots over frames, with the triangle mesh of an AAM (its
    ``triangles``) when a model is connected. In batch mode every frame is kept and sparse
    landmarks draw on their own frames; when streaming, the scheduler joins the two inputs by
    timestamp, so frames without landmarks are dropped: stream dense landmarks (a tracker's)."""

    type_name = "io.overlay"
    version = "1"
    inputs = {
        "frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB"),
        "landmarks": Port("Landmarks", doc="float (T', n, 2) 0-based pixels, matched by time"),
        "model": value("AAMModel", "draw its triangle mesh (model.triangles)", optional=True),
    }
    outputs = {"frames": Port("Frames", doc="the frames with the drawing")}
    params = {
        "radius": Param(int, 2, range=(0, 20), doc="dot radius, pixels"),
        "thickness": Param(int, 1, range=(1, 10), doc="mesh line width, pixels"),
        "mesh": Param(bool, True, doc="draw the model's mesh when a model is connected"),
        "color": Param(list, [0, 255, 0], doc="dot colour [r, g, b]"),
        "edge_color": Param(list, [255, 255, 0], doc="mesh colour [r, g, b]"),
    }

    def setup(self, values):
        model = values.get("model")
        self.triangles = None
        if model is not None and self.p["mesh"]:
            self.triangles = getattr(model, "triangles", None)
            if self.triangles is None:
                raise InputError(f"{self.ctx.node_id}: the model has no 'triangles'")
        self.color, self.edge_color = _rgb(self, "color"), _rgb(self, "edge_color")

    def process(self, chunks):
        f, lm = chunks["frames"], chunks["landmarks"]
        if f is None or len(f) == 0:
            return {}
        out = np.array(f.data, copy=True)
        if lm is not None and len(lm):
            idx = match_times(f.t_us, lm.t_us, period_us(f) // 2)
            hit = np.flatnonzero(idx >= 0)
            if len(hit):
                out[hit] = D.draw_landmarks(out[hit], np.asarray(lm.data)[idx[hit]],
                                            self.triangles, color=self.color,
                                            edge_color=self.edge_color, radius=self.p["radius"],
                                            thickness=self.p["thickness"])
        return {"frames": f.replace(data=out)}


class SideBySide(Node):
    """Put two frame streams side by side, scaled to one height (the left's by default). A left
    frame with no right frame at its time gets a black right half."""

    type_name = "io.side_by_side"
    version = "1"
    inputs = {
        "left": Port("Frames", doc="uint8 (T, H, W, 3) RGB"),
        "right": Port("Frames", doc="uint8 (T', H', W', 3) RGB, matched to left by time"),
    }
    outputs = {"frames": Port("Frames", doc="uint8 (T, height, W1 + gap + W2, 3)")}
    params = {
        "height": Param(int, None, range=(16, 8192), doc="output height (default: the left's)"),
        "gap": Param(int, 0, range=(0, 256), doc="black columns between the two"),
    }

    def setup(self, values):
        self.right_shape = None

    def process(self, chunks):
        left, right = chunks["left"], chunks["right"]
        if left is None or len(left) == 0:
            return {}
        if right is not None and len(right):
            self.right_shape = np.asarray(right.data).shape[1:]
            idx = match_times(left.t_us, right.t_us, period_us(left) // 2)
            rdata = np.asarray(right.data)
        else:
            idx = np.full(len(left), -1)
        shape = self.right_shape or np.asarray(left.data).shape[1:]
        rframes = np.zeros((len(left),) + tuple(shape), np.uint8)
        hit = idx >= 0
        if hit.any():
            rframes[hit] = rdata[idx[hit]]
        out = D.side_by_side(left.data, rframes, self.p["height"], self.p["gap"])
        meta = dict(left.meta, frame_size=tuple(out.shape[1:3]))
        return {"frames": left.replace(data=out, meta=meta)}

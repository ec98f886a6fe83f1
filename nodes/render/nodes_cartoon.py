"""The ``render.cartoon`` node: a stylised face from landmarks (see :mod:`.cartoon`)."""

from __future__ import annotations

import numpy as np

from facegraph.runtime import Chunk, InputError, Node, Param, Port, value

from .cartoon import render_cartoon, resolve_palette


class RenderCartoon(Node):
    """Draw a cartoon face (filled skin, lips, mouth, eyes, brows; outlines; antialiased) from a
    Landmarks stream, or from AAMParams and their model. The palette comes from the model's mean
    appearance ("model"), a fixed one ("default"), or a dict of colours over either."""

    type_name = "render.cartoon"
    version = "1"
    inputs = {"landmarks": Port("Landmarks", doc="(T, 68, 2) 0-based frame pixels",
                                optional=True),
              "params": Port("AAMParams", doc="parameters of `model` (instead of landmarks)",
                             optional=True),
              "model": value("AAMModel", "the model of `params`; also the palette's source",
                             optional=True)}
    outputs = {"frames": Port("Frames", doc="(T, H, W, 3) uint8 RGB")}
    params = {
        "frame_size": Param(list, None, doc="[height, width] (default: the stream's frame_size "
                                            "or the model's training frame size)"),
        "palette": Param("any", None, doc="'model', 'default' or {name: [r, g, b]} "
                                          "(default: 'model' when a model is connected)"),
        "line_scale": Param(float, 1.0, range=(0, 10), doc="outline thickness multiplier"),
        "eye_scale": Param(float, 1.35, range=(0.5, 3), doc="eye enlargement (cartoon eyes)"),
        "fps": Param(float, 25.0, range=(1, 240), doc="frame rate written into meta when the "
                                                      "input stream has none"),
    }

    def setup(self, values):
        self.values = values
        self.model = values.get("model")
        self.palette = resolve_palette(self.p["palette"], self.model)

    def process(self, chunks):
        lm_chunk, par_chunk = chunks.get("landmarks"), chunks.get("params")
        if lm_chunk is not None:
            c, lm = lm_chunk, np.asarray(lm_chunk.data, dtype=np.float64)
        elif par_chunk is not None:
            if self.model is None:
                raise InputError(f"{self.ctx.node_id}: the params input needs the model input")
            c, lm = par_chunk, self.model.landmarks(np.asarray(par_chunk.data))
        else:
            raise InputError(f"{self.ctx.node_id}: connect landmarks, or params and model")
        size = self.p["frame_size"] or c.meta.get("frame_size") or (
            self.model.frame_size if self.model is not None else None)
        if size is None:
            raise InputError(f"{self.ctx.node_id}: no frame size (set frame_size [H, W])")
        frames = render_cartoon(lm, size, self.palette, line_scale=self.p["line_scale"],
                                eye_scale=self.p["eye_scale"])
        meta = {k: v for k, v in c.meta.items() if k in ("fps", "source")}
        meta.setdefault("fps", self.p["fps"])
        meta["frame_size"] = tuple(int(v) for v in size)
        return {"frames": Chunk(frames, c.t_us, meta)}

"""The ``render`` family's 3D nodes: thin adapters over :mod:`facegraph.nodes.render.mesh3d` and
:mod:`facegraph.nodes.render.preview`.

``render.mesh3d`` (stream: AAMParams + AAM + dense model -> Frames, offscreen) and
``render.preview`` (sink: an interactive window that follows the stream, or with
``offscreen: true`` the same frames written to an MP4 file).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.nodes.aam.dense import DenseAAM
from facegraph.nodes.io.writers import Mp4Writer
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value

from .mesh3d import STYLES, AppearanceTexture, MeshRenderer, dense_vertices, head_poses, posed
from .preview import check_display, PreviewWindow

_VIEW = {
    "width": Param(int, 640, range=(16, 4096), doc="frame width, pixels"),
    "height": Param(int, 480, range=(16, 4096), doc="frame height, pixels"),
    "style": Param(str, "textured", choices=STYLES, doc="textured (near-photoreal), flat, or "
                   "toon (quantised shading with outlines)"),
    "yaw": Param(float, 0.0, range=(-180.0, 180.0), doc="camera yaw around the face, degrees"),
    "pitch": Param(float, 0.0, range=(-89.0, 89.0), doc="camera pitch, degrees"),
    "zoom": Param(float, 1.0, range=(0.1, 10.0), doc="> 1 moves the camera closer"),
    "spin": Param(float, 0.0, range=(-720.0, 720.0), doc="turntable: extra yaw in degrees per "
                  "second of stream time"),
    "antialias": Param(bool, False, doc="FXAA edge smoothing"),
    "pose": Param(str, "front", choices=("front", "follow"), doc="front: the face looks at "
                  "the camera; follow: it turns as the tracked head does (pose from the "
                  "landmarks)"),
}


def _inputs(node, values):

    aam = values.get("model")
    if aam is None or not hasattr(aam, "appearance_image"):
        raise InputError(f"{node.ctx.node_id}: input 'model' must be an AAMModel")
    dense = DenseAAM.from_dict(values.get("dense") or {})
    if dense.n_shape != aam.n_shape or tuple(dense.ref_size) != tuple(aam.ref_size):
        raise InputError(f"{node.ctx.node_id}: the dense model was built for another AAM "
                         f"({dense.n_shape} shape modes, reference frame {dense.ref_size}; the "
                         f"AAM has {aam.n_shape}, {tuple(aam.ref_size)})")
    return aam, dense


def _spun(vertices, degrees):
    """Rotate vertices (n, 3) about the vertical axis through their centroid."""
    if not degrees:
        return vertices
    a = np.radians(degrees)
    c = vertices.mean(0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return (vertices - c) @ R.T + c


class _Mesh3DBase(Node):
    stateful = True

    def _start(self, values):
        self.aam, self.dense = _inputs(self, values)
        self.texture = AppearanceTexture(self.aam, pad=self.dense.uv_pad)
        self.renderer = None
        self._t0 = None

    def _renderer(self):
        if self.renderer is None:
            self.renderer = MeshRenderer(
                self.dense.triangles, self.dense.uv, size=(self.p["height"], self.p["width"]),
                style=self.p["style"], yaw=self.p["yaw"], pitch=self.p["pitch"],
                zoom=self.p["zoom"], antialias=self.p["antialias"], off_screen=True)
        return self.renderer

    def _frames(self, c):
        """Render the packets of an AAMParams chunk: (T, H, W, 3) uint8."""
        params = np.asarray(c.data, float)
        if params.ndim != 2 or params.shape[1] != self.aam.n_params:
            raise InputError(f"{self.ctx.node_id}: params must be (T, {self.aam.n_params}), got "
                             f"{params.shape}")
        verts = dense_vertices(self.dense, self.aam, params)
        if self.p["pose"] == "follow":
            verts = np.stack([posed(v, R) for v, R in
                              zip(verts, head_poses(self.dense, self.aam, params, verts))])
        lam = params[:, 4 + self.aam.n_shape:]
        r = self._renderer()
        if self._t0 is None:
            self._t0 = int(c.t_us[0])
        out = np.zeros((len(params), self.p["height"], self.p["width"], 3), np.uint8)
        for i in range(len(params)):
            deg = self.p["spin"] * (int(c.t_us[i]) - self._t0) / 1e6
            out[i] = r.render(_spun(verts[i], deg), self.texture(lam[i]))
        return out

    def close(self):
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None


class Mesh3D(_Mesh3DBase):
    """Render AAM parameters in 3D: the dense 2D+3D model's mesh (shape from p through the 3D
    basis) textured with the AAM appearance from lambda, lit, seen by a camera at yaw/pitch,
    offscreen (EGL). The global similarity is not used: the camera frames the face."""

    type_name = "render.mesh3d"
    version = "1"
    inputs = {
        "params": Port("AAMParams", doc="float64 (T, 4 + n_shape + n_app)"),
        "model": value("AAMModel", "the AAM (appearance)"),
        "dense": value("Json", "aam.dense_model's dense model"),
    }
    outputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB; meta fps")}
    params = dict(_VIEW)

    def setup(self, values):
        self._start(values)

    def process(self, chunks):
        c = chunks["params"]
        if c is None or len(c) == 0:
            return {}
        c = c.core
        meta = {"fps": c.meta.get("fps", 25.0), "source": c.meta.get("source", ""),
                "frame_size": (self.p["height"], self.p["width"])}
        return {"frames": Chunk(self._frames(c), c.t_us, meta)}


class Preview(_Mesh3DBase):
    """An interactive 3D preview of an AAMParams stream (rotate with the mouse; space or the
    button plays/pauses; sliders for the leading shape and appearance parameters; a frame
    scrubber), following the stream as it runs. Needs a display; with ``offscreen: true`` the
    frames are written to the MP4 file ``out`` instead (the same rendering), with the
    ``audio`` input's sound when it is connected."""

    type_name = "render.preview"
    version = "1"
    inputs = {**Mesh3D.inputs,
              "audio": value("Audio", "sound for the offscreen MP4 (stream time 0 = sound "
                             "time 0)", optional=True)}
    outputs = {"path": value("File", "the MP4 written when offscreen (else null)",
                             optional=True)}
    params = {
        **_VIEW,
        "offscreen": Param(bool, False, doc="no window: write the frames to the MP4 file `out`"),
        "out": Param("outpath", "out/preview.mp4", doc="MP4 file (offscreen mode)"),
        "fps": Param(float, None, range=(0.1, 240.0), doc="playback / file frame rate "
                     "(default: the stream's, else 25)"),
        "wait": Param(bool, True, doc="keep the window open after the stream ends, until it is "
                      "closed"),
        "sliders": Param(int, 3, range=(0, 10), doc="sliders per parameter kind (shape, "
                         "appearance)"),
    }

    def setup(self, values):
        self._start(values)
        self.window = None
        self.writer = None
        self.audio = values.get("audio")
        if not self.p["offscreen"]:

            check_display()
            self.window = PreviewWindow(
                self.dense, self.aam, size=(self.p["height"], self.p["width"]),
                style=self.p["style"], fps=self.p["fps"] or 25.0,
                n_shape_sliders=self.p["sliders"], n_app_sliders=self.p["sliders"],
                pose=self.p["pose"]).start()

    def process(self, chunks):
        c = chunks["params"]
        if c is None or len(c) == 0:
            return {}
        c = c.core
        if self.window is not None:
            if self.window.closed:  # the user closed it: keep consuming the stream
                return {}
            self.window.push(np.asarray(c.data, float))
            return {}

        if self.writer is None:
            fps = self.p["fps"] or c.meta.get("fps") or 25.0
            self.writer = Mp4Writer(Path(self.p["out"]).expanduser(), float(fps), self.audio,
                                    t0_us=0 if self.audio is not None else None)
        self.writer.write(self._frames(c), c.t_us)
        return {}

    def finish(self):
        if self.window is not None:
            self.window.end_of_stream()
            if self.p["wait"]:
                self.window.wait()
            else:
                self.window.play_out(timeout=600)
            return {"path": None}
        if self.writer is None:
            raise InputError(f"{self.ctx.node_id}: no parameters arrived, nothing to write to "
                             f"{self.p['out']}")
        path = self.writer.close()
        self.writer = None
        return {"path": str(path)}

    def close(self):
        super().close()
        if getattr(self, "writer", None) is not None:
            self.writer.abort()
            self.writer = None
        if getattr(self, "window", None) is not None and not self.window.closed:
            self.window.stop()

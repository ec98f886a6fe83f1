"""The ``face`` family's nodes: thin adapters over :mod:`facegraph.nodes.face`.

``face.load``   a face by the one convention (``grid_s1``, ``woman``, ``man``, ``fgnet`` or a
                face / AAM folder) -> its AAM, its own still and the still's landmarks.
``face.build``  one recording -> a face folder (writes it; progress; the path as output).
``face.speak_as``  parameters synthesised for GRID s1 -> the same speech on another face.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.nodes.retarget.mapping import Retargeting
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value
from facegraph.runtime.paths import resolve_input_path

from ..constraints import node_param
from .build import BUILD_DEFAULTS, build_face
from .folder import BUILTIN_FACES, resolve_face

FACE_PARAM_DOC = ("a face: " + ", ".join(BUILTIN_FACES) + ", or a face folder "
                  "(graphs/build_face.json) or AAM folder")
ENROL = "enrol"  # a performer without a model yet: face.drive enrols them live


class LoadFace(Node):
    """A face by name or path: its AAM, the still it is drawn over by default (its own frame,
    never another person's) and the still's landmarks."""

    type_name = "face.load"
    version = "1"
    inputs = {"source": value("AAMModel", "a source model whose directions help track a short "
                              "built-in target clip (woman, man); optional", optional=True)}
    outputs = {"aam": value("AAMModel", "the face's AAM"),
               "still": value("Array", "uint8 (H, W, 3) RGB: the face's own still (None for a "
                              "bare AAM folder)", optional=True),
               "neutral": value("Array", "float64 (68, 2): the still's landmarks (None for a "
                                "bare AAM folder)", optional=True)}
    params = {"face": Param("path", None, names=tuple(BUILTIN_FACES) + (ENROL,),
                            doc=FACE_PARAM_DOC + f"; {ENROL!r}: none yet (a live performer "
                                "enrolled by face.drive)"),
              "augment": Param(bool, True, doc="woman, man: augment the short clip's labels "
                                               "by tracking it (helped by 'source')")}

    def finish(self):
        spec = self.p["face"]
        if spec is not None and str(spec) == ENROL:
            return {"aam": None, "still": None, "neutral": None}
        if spec is not None and str(spec) not in BUILTIN_FACES:
            spec = resolve_input_path(str(spec), None, self.ctx.data_root or None)
        face = resolve_face(spec, source=(self.values or {}).get("source"),
                            data_root=self.ctx.data_root or None,
                            cache=self.ctx.cache_root or None, augment=self.p["augment"],
                            progress=lambda d, n, w: self.ctx.progress(d, n, w))
        if face.still is None:
            self.ctx.warn(f"{face.source}: a bare AAM folder has no still of its own; the face "
                          "is drawn over black (build a face folder with graphs/build_face.json)")
        return {"aam": face.aam, "still": face.still, "neutral": face.neutral}


class BuildFace(Node):
    """One ordinary recording (3 s to an hour, any resolution) -> a face folder: automatic
    landmarks on a spread of frames, bad detections rejected, diverse frames chosen, the AAM
    built, the whole recording tracked, rebuilt from converged frames when that measurably
    helps; written atomically with a neutral still, report.json and contact.png."""

    type_name = "face.build"
    version = "1"
    outputs = {"path": value("File", "the face folder written"),
               "summary": value("Json", "the gist of report.json: frames examined, usable, "
                                "used, rejected, agreement, speed")}
    params = {
        "video": Param("path", doc="the recording"),
        "out": Param("outpath", doc="the face folder to write"),
        "name": Param(str, None, doc="the person's name (default: the file's stem)"),
        "detector": Param(str, "dlib", doc="landmark detector (see detect.landmarks)"),
        "per_second": Param(float, BUILD_DEFAULTS["per_second"], range=(0.01, 100.0),
                            doc="frames examined by the detector per second of recording"),
        "max_model": Param(int, BUILD_DEFAULTS["max_model"], range=(10, 5000),
                           doc="frames the model is built from"),
        "rebuild": Param(bool, True, doc="rebuild from converged tracked frames when it helps"),
    }

    def finish(self):
        video = resolve_input_path(str(self.p["video"]), None, self.ctx.data_root or None)
        if not video.exists():
            raise InputError(f"{self.ctx.node_id}: {video}: no such recording")
        out = Path(self.p["out"]).expanduser()
        face = build_face(video, name=self.p["name"], detector=self.p["detector"],
                          per_second=self.p["per_second"], max_model=self.p["max_model"],
                          rebuild=self.p["rebuild"],
                          progress=lambda d, n, w: self.ctx.progress(d, n, w))
        face.save(out)
        r = face.report
        self.ctx.progress(
            1, 1, f"face folder {out}: {r['good_detections']} of {r['examined']} examined frames "
                 f"usable, model from {len(r['frames_used'])}, "
                 f"{r['realtime_factor']:.1f}x real time")
        agree = r["label_vs_track_iod"]
        summary = {"examined": r["examined"], "usable": r["good_detections"],
                   "used": len(r["frames_used"]), "rejected": r["rejected"],
                   "label_vs_track_iod": None if agree is None else round(agree["mean"], 4),
                   "realtime_factor": round(r["realtime_factor"], 2)}
        return {"path": str(out), "summary": summary}


def same_model(a, b):
    """True when two AAMs are the same model (the same object, or equal means and modes): a
    face speaking as itself needs no cloning."""
    if a is b:
        return True
    return (a.n_params == b.n_params and a.n_points == b.n_points
            and all(np.array_equal(getattr(a, k), getattr(b, k))
                    for k in ("shape_mean", "shape_modes", "app_mean", "app_modes")))


class SpeakAs(Node):
    """Parameters synthesised for the ``source`` model (GRID s1's voice and text maps) moved onto
    another face by expression cloning (head motion followed); unchanged when the face is the
    source model itself, so ``--set face=grid_s1`` gives exactly the uncloned output."""

    type_name = "face.speak_as"
    version = "1"
    inputs = {"params": Port("AAMParams", doc="float64 (T, n_params) of the source model"),
              "source": value("AAMModel", "the model the parameters belong to"),
              "face": value("AAMModel", "the face to speak with")}
    outputs = {"params": Port("AAMParams", doc="float64 (T, n_params) of the face")}
    params = {"clamp": node_param(Retargeting, "clamp",
                                  "clamp to +-clamp standard deviations of the face (null: no "
                                  "clamp)")}

    def setup(self, values):
        source, face = values.get("source"), values.get("face")
        if source is None or face is None:
            raise InputError(f"{self.ctx.node_id}: inputs 'source' and 'face' are needed")
        self.r = None
        if not same_model(source, face):
            self.r = Retargeting(clamp=self.p["clamp"], pose="follow").fit(
                source, face, source_name="grid_s1", target_name="face")
        self.face = face

    def process(self, chunks):
        c = chunks["params"]
        if self.r is None:
            return {"params": c.replace()}
        out = self.r.transform(np.asarray(c.data, dtype=np.float64))
        meta = dict(c.meta, n_shape=self.face.n_shape, n_app=self.face.n_app,
                    frame_size=tuple(self.face.frame_size))
        return {"params": Chunk(out, c.t_us, meta)}

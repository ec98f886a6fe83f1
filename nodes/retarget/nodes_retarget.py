"""Nodes of the ``retarget`` family: thin adapters over :mod:`facegraph.nodes.retarget.mapping`.

``retarget.build``  source and target AAMModel values -> a Retargeting value (and the target
                    model to render with: extended by the appended modes when asked).
``retarget.map``    AAMParams stream of the source -> AAMParams (and Landmarks) of the target.
"""

from __future__ import annotations

import copy

import numpy as np

from facegraph.nodes.io.pts import read_pts
from facegraph.nodes.io.writers import write_track
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value

from ..constraints import node_params
from .mapping import Retargeting


class RetargetBuild(Node):
    """Expression cloning, set up once: the mapping from a source AAM's parameters to a target
    AAM's (shape and appearance bases in one space, R from their inner products, scaled by the
    models' standard deviations, clamped). Its report says how much of each source mode the
    target captures."""

    type_name = "retarget.build"
    version = "2"
    inputs = {"source": value("AAMModel", "the performer's model (e.g. GRID s1); absent for a "
                              "performer enrolled live (face.drive): no mapping, the target "
                              "as it is", optional=True),
              "target": value("AAMModel", "the face to animate"),
              "source_face_neutral": value("Array", "float64 (68, 2): the performer's neutral "
                                           "face (face.load's neutral), when no "
                                           "source_neutral .pts is given", optional=True),
              "target_face_neutral": value("Array", "float64 (68, 2): the target's neutral "
                                           "face, as source_face_neutral", optional=True)}
    outputs = {"retargeting": value("Retargeting", "the fitted mapping (None without a source)",
                                    optional=True),
               "target": value("AAMModel", "the target to render the mapped parameters with "
                                           "(with the appended modes when append_missing)"),
               "report": value("Json", "captured fraction per source mode, mode counts",
                               optional=True)}
    params = {
        **node_params(
            Retargeting,
            clamp="clamp mapped parameters to +-clamp target standard deviations",
            gain="exaggerate (>1) or attenuate (<1)",
            scaling="sd: match each person's range of motion; geometric: same pixels",
            max_sd_ratio="bound on the sd scaling relative to the geometric one",
            appearance="map appearance too",
            append_missing="append source directions the target lacks as extra modes",
            min_missing="energy fraction outside the target above which to append",
            pose="fixed: target at its default place; follow: copy head motion"),
        "source_neutral": Param("path", None, doc=".pts of the source's neutral face"),
        "target_neutral": Param("path", None, doc=".pts of the target's neutral face"),
        "source_name": Param(str, "source", doc="name of the source model in messages"),
        "target_name": Param(str, "target", doc="name of the target model in messages"),
    }

    def setup(self, values):
        self.values = values
        if values.get("target") is None:
            raise InputError(f"{self.ctx.node_id}: input 'target' (AAMModel) is missing")

    def finish(self):
        p = self.p
        if self.values.get("source") is None:  # enrolled live: face.drive maps it later
            return {"retargeting": None, "target": self.values["target"], "report": None}
        # a .pts parameter, else the face's own neutral (its still's landmarks: mouth closed),
        # else the model's mean. Neutral-to-neutral matters: mean-to-mean pairs a speaker's
        # half-open mean mouth with a target's closed one, and the target's lips then cross
        # when the performer closes his (lbax4n onto man: r 0.10 -> 0.96)
        neutrals = {k: (read_pts(p[k]) if p[k] else self.values.get(k.replace("_", "_face_")))
                    for k in ("source_neutral", "target_neutral")}
        r = Retargeting(**{k: p[k] for k in Retargeting._parameter_constraints}, **neutrals)
        r.fit(self.values["source"], self.values["target"], source_name=p["source_name"],
              target_name=p["target_name"])
        rep = r.report_
        if rep["target_fewer_modes"]:
            self.ctx.warn(f"target {rep['target']!r} has fewer modes than source "
                          f"{rep['source']!r} (shape {rep['n_shape']['target']} < "
                          f"{rep['n_shape']['source']} or appearance {rep['n_app']['target']} < "
                          f"{rep['n_app']['source']}); it captures "
                          f"{rep['shape_captured_variance']:.0%} of the source's shape variance")
        return {"retargeting": r, "target": r.augment_target(self.values["target"]),
                "report": rep}


class RetargetMap(Node):
    """Map a stream of source AAM parameters onto the target model, frame by frame. A frame
    that did not converge (flag false, or non-finite parameters) holds the last good target
    frame; such frames are counted (value output ``stats``)."""

    type_name = "retarget.map"
    version = "1"
    stateful = True
    inputs = {"params": Port("AAMParams", doc="source parameters (T, 4 + n_shape + n_app)"),
              "converged": Port("Flags", doc="per-frame convergence of the source fit",
                                optional=True),
              "retargeting": value("Retargeting", "from retarget.build"),
              "target": value("AAMModel", "the target model (for landmarks and frame size)",
                              optional=True)}
    outputs = {"params": Port("AAMParams", doc="target parameters"),
               "landmarks": Port("Landmarks", doc="target landmarks, 0-based frame pixels "
                                                  "(when the target is connected)"),
               "stats": value("Json", "frames mapped and frames held")}
    params = {
        "neutral_frame": Param(int, -1, range=(-1, None),
                               doc="source frame index taken as the neutral face (-1: the "
                                   "retargeting's neutral)"),
        **node_params(Retargeting, gain=("override the retargeting's gain", None)),
        "track": Param("outpath", None, doc="also write the target track here (NPZ as "
                                            "io.write_track: landmarks in the target frame, "
                                            "params, timestamps_us, converged)"),
    }

    def setup(self, values):
        self.values = values
        r = values.get("retargeting")
        if r is None:
            raise InputError(f"{self.ctx.node_id}: input 'retargeting' is missing")
        if self.p["gain"] is not None:  # a shallow copy: the cached value stays as built
            r = copy.copy(r)
            r.gain = self.p["gain"]
        self.r = r
        self.target = values.get("target")
        self.last = None
        self.neutral = None
        self.seen = 0
        self.held = 0
        self.parts = []
        if self.p["track"] and self.target is None:
            raise InputError(f"{self.ctx.node_id}: track needs the target input (landmarks)")

    def process(self, chunks):
        c = chunks["params"]
        x = np.asarray(c.data, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.r.n_params_source:
            raise InputError(f"{self.ctx.node_id}: params have shape {x.shape}, the "
                             f"retargeting's source has {self.r.n_params_source} parameters")
        ok = np.all(np.isfinite(x), axis=1)
        flags = chunks.get("converged")
        if flags is not None:
            f = np.asarray(flags.data, dtype=bool).reshape(-1)
            if len(f) != len(x):
                raise InputError(f"{self.ctx.node_id}: {len(f)} converged flags for "
                                 f"{len(x)} parameter rows")
            ok &= f
        k = self.p["neutral_frame"]
        if (k >= 0 and self.neutral is None and self.seen <= k < self.seen + len(x)
                and ok[k - self.seen]):
            self.neutral = x[k - self.seen].copy()
        out = np.empty((len(x), self.r.n_params_target))
        if ok.any():
            out[ok] = self.r.transform(x[ok], source_neutral=self.neutral)
        if self.last is None:  # nothing good yet: the target's neutral face
            self.last = self.r.transform(
                self.r.source_neutral_ if self.neutral is None else self.neutral)
        for t in range(len(x)):  # hold the last good frame over the bad ones
            if ok[t]:
                self.last = out[t]
            else:
                out[t] = self.last
        self.seen += len(x)
        self.held += int((~ok).sum())
        meta = dict(c.meta, n_shape=self.r.n_shape_out, n_app=self.r.n_app_out)
        result = {}
        if self.target is not None:
            meta["frame_size"] = tuple(self.target.frame_size)
            result["landmarks"] = Chunk(self.target.landmarks(out), c.t_us, dict(meta))
        result["params"] = Chunk(out, c.t_us, meta)
        if self.p["track"]:
            self.parts.append((out, result["landmarks"].data, c.t_us, ok))
        return result

    def finish(self):
        if self.held:
            self.ctx.warn(f"{self.held} of {self.seen} source frames did not converge; "
                          f"the last good target frame was held")
        if self.p["track"] and self.parts:
            params, lms, t_us, ok = (np.concatenate(x) for x in zip(*self.parts))
            write_track(self.p["track"], {
                "params": params, "landmarks": lms, "timestamps_us": t_us, "converged": ok,
                "frame_size": np.asarray(self.target.frame_size, np.int64)})
        return {"stats": {"frames": self.seen, "held": self.held}}

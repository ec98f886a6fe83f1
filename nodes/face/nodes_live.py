"""``face.drive``: a performer's frames drive a target face, live.

With the performer's model (``source``, e.g. ``--set source_model=grid_s1`` or a face folder)
it tracks every frame (:class:`~facegraph.nodes.aam.fit.Tracker`) and maps the parameters onto
the target (``retarget.map``). Without one (``--set source_model=enrol``) it **enrols** the
performer (:mod:`facegraph.nodes.face.enrol`): the detector's landmarks drive the target while
the first seconds' good detections build the performer's face in a child process; on the first
frame after that face is loaded and prepared (on a thread, so no frame waits for it) it
switches to AAM tracking. The face is kept as a face folder (``enrol_face``) for next time.
"""

from __future__ import annotations

import time

import numpy as np

from facegraph.nodes.aam import Fitter, Tracker
from facegraph.nodes.aam.image import load_detector
from facegraph.nodes.detect.landmarks import get_detector, largest_face
from facegraph.nodes.io.writers import write_track
from facegraph.nodes.retarget.mapping import Retargeting
from facegraph.nodes.retarget.nodes_retarget import RetargetMap
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value

from .enrol import ENROL_DEFAULTS, Enrolment, LandmarkDrive


class Drive(Node):
    """A performer drives a target: AAM tracking with the performer's model mapped onto the
    target, or, with no performer model, live enrolment (detector landmarks drive the target
    while the performer's face is built in the background, then AAM tracking)."""

    type_name = "face.drive"
    version = "1"
    stateful = True
    inputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB: the performer"),
              "target": value("AAMModel", "the face to animate (e.g. retarget.build's target)"),
              "source": value("AAMModel", "the performer's model; absent (face.load of "
                              "'enrol'): enrol the performer live", optional=True),
              "retargeting": value("Retargeting", "source -> target mapping (retarget.build); "
                                   "fitted here when absent", optional=True),
              "target_neutral": value("Array", "float64 (68, 2): the target's neutral face "
                                      "(face.load's neutral): enrolment maps neutral to "
                                      "neutral", optional=True)}
    outputs = {"params": Port("AAMParams", doc="float64 (T, n_params) of the target"),
               "landmarks": Port("Landmarks", doc="float64 (T, 68, 2) target landmarks"),
               "converged": Port("Flags", doc="bool (T,): the performer was found (tracked "
                                 "or detected) in this frame"),
               "enrolment": value("Json", "enrolled: frames detected, the frame and time of "
                                  "the switch, the face folder, build seconds", optional=True)}
    params = {
        "gain": Param(float, 1.0, range=(0.0, None), doc="exaggerate (>1) or attenuate (<1)"),
        "clamp": Param(float, 3.0, range=(0.1, None), doc="clamp to +-clamp target sd's"),
        "warm_iters": Param(int, 4, range=(1, 100), doc="fit iterations per tracked frame"),
        "lost_factor": Param(float, 2.0, range=(0.1, 100.0),
                             doc="lost when the residual exceeds this times the model's "
                                 "training maximum (as aam.fit)"),
        "enrol_lost_factor": Param(float, 6.0, range=(0.1, 100.0),
                                   doc="lost_factor for a face enrolled from a few seconds: "
                                       "it fits later frames with a larger residual while "
                                       "tracking as well (FGNET after 5 s: residual median "
                                       "3x the training maximum, error 0.021 IOD against the "
                                       "detector); 2 flagged 92% of such frames lost"),
        "enrol_seconds": Param(float, ENROL_DEFAULTS["seconds"], range=(0.5, 600.0),
                               doc="enrolment: seconds of the stream labelled by the detector "
                                   "before the performer's face is built"),
        "enrol_face": Param("outpath", "out/enrolled_face",
                            doc="enrolment: the face folder kept for next time "
                                "(--set source_model=this)"),
        "detector": Param(str, "dlib", doc="landmark detector (see detect.landmarks): labels "
                          "the frames while enrolling, restarts a lost track (empty: the "
                          "fitter's own Haar detection)"),
        "track": Param("outpath", None, doc="also write the target track here (NPZ as "
                                            "io.write_track)"),
    }

    def setup(self, values):
        self.target = values.get("target")
        if self.target is None:
            raise InputError(f"{self.ctx.node_id}: input 'target' (AAMModel) is missing")
        self.mapper = self.tracker = self.enrol = None
        self.parts, self.last, self.frames_seen = [], None, 0
        self.switch = None
        source, r = values.get("source"), values.get("retargeting")
        self.detector = self._detector(required=source is None and r is None)
        if source is None and r is None:  # enrol
            self.target_neutral = values.get("target_neutral")
            self.drive = LandmarkDrive(self.target, self.target_neutral, clamp=self.p["clamp"],
                                       gain=self.p["gain"])
            self.enrol = Enrolment(self.p["enrol_face"], self._prepare,
                                   seconds=self.p["enrol_seconds"])
            self.last_detection = None
            return
        if source is None:
            raise InputError(f"{self.ctx.node_id}: a retargeting needs its source model "
                             "(input 'source')")
        load_detector()  # here, not on a live stream's first frame
        self.tracker, self.mapper = self._prepare_model(source, r)

    def _detector(self, required):
        """The 68-point detector: enrolment's labeller (required), else a restart for lost
        tracks when it is installed (the fitter's own Haar detection otherwise)."""
        if not self.p["detector"]:
            if required:
                raise InputError(f"{self.ctx.node_id}: enrolment needs a detector")
            return None
        try:
            return get_detector(self.p["detector"])
        except InputError:
            if required:
                raise
            return None

    # --- tracking --------------------------------------------------------------------------
    def _prepare_model(self, source, r=None, frame=None, landmarks=None, neutrals=None,
                       lost_factor=None):
        """(Tracker, retarget.map node) for a performer model; warmed up on a frame."""
        fitter = Fitter(source, warm_iters=self.p["warm_iters"],
                        lost_factor=lost_factor or self.p["lost_factor"])
        if r is None:
            r = Retargeting(clamp=self.p["clamp"], gain=self.p["gain"], **(neutrals or {})).fit(
                source, self.target, source_name="performer", target_name="target")
        mapper = RetargetMap({}, self.ctx)
        mapper.setup({"retargeting": r, "target": self.target})
        if frame is not None:  # the first tracked frame pays no set-up cost
            fitter.fit(frame, landmarks)
        return Tracker(fitter), mapper

    def _prepare(self, face):
        """On the enrolment thread: the enrolled face ready to track."""
        return self._prepare_model(face.aam, None, *self._warm, neutrals={
            "source_neutral": face.neutral, "target_neutral": self.target_neutral},
            lost_factor=self.p["enrol_lost_factor"])

    def _track(self, frame, t):
        res = self.tracker.step(frame)
        if not res["converged"] and self.detector is not None:
            # lost: restart from the 68-point detector (better than the fitter's Haar box)
            L, _, _, why = largest_face(self.detector.detect(frame), np.asarray(frame).shape[:2])
            if why is None:
                again = self.tracker.step(frame, L)
                if again["converged"]:
                    res = again
        out = self.mapper.process({"params": Chunk(res["params"][None], [t]),
                                   "converged": Chunk(np.array([res["converged"]]), [t])})
        return out["params"].data[0], bool(res["converged"])

    # --- enrolment -------------------------------------------------------------------------
    def _detect(self, frame, t):
        faces = self.detector.detect(frame)
        L, _, _, why = largest_face(faces, np.asarray(frame).shape[:2])
        ok = why is None
        if ok:
            self.drive.add(L)
            self.last_detection = L
        self._warm = (frame, self.last_detection)
        self.enrol.add(t, frame, L, ok)
        q = self.drive.transform(L[None])[0] if ok else None
        return q, ok

    def _maybe_switch(self, t):
        if not self.enrol.ready():
            return
        if self.enrol.error is not None:
            raise self.enrol.error
        self.tracker, self.mapper = self.enrol.state
        self.tracker.reset(self.last_detection)
        self.mapper.last = self.last  # hold the enrolment's last target frame if lost at once
        self.switch = {"frame": self.frames_seen, "t_us": int(t), "wall": time.perf_counter(),
                       "cpu": time.thread_time()}
        self.tracked_ok = 0
        self.ctx.progress(1, 1, f"performer enrolled after {self.frames_seen} frames "
                                f"(face folder {self.enrol.out}); tracking")

    def process(self, chunks):
        fr = chunks["frames"].core
        Q, C = [], []
        for frame, t in zip(fr.data, fr.t_us):
            self.ctx.check_cancelled()
            if self.enrol is not None and self.switch is None:
                self._maybe_switch(t)
            if self.tracker is not None:
                q, ok = self._track(frame, t)
                if self.switch is not None:
                    self.tracked_ok += ok
            else:
                q, ok = self._detect(frame, t)
            if q is None:  # no face yet or lost: hold the last target frame
                q = self.last if self.last is not None else self._rest()
            self.last = q
            Q.append(q)
            C.append(ok)
            self.frames_seen += 1
        self.t_last, self.cpu_last = time.perf_counter(), time.thread_time()
        Q = np.array(Q)
        meta = {**fr.meta, "n_shape": self.target.n_shape, "n_app": self.target.n_app,
                "frame_size": tuple(self.target.frame_size)}
        L = self.target.landmarks(Q)
        C = np.array(C, bool)
        if self.p["track"]:
            self.parts.append((Q, L, np.asarray(fr.t_us), C))
        return {"params": Chunk(Q, fr.t_us, meta), "landmarks": Chunk(L, fr.t_us, dict(meta)),
                "converged": Chunk(C, fr.t_us, dict(meta))}

    def _rest(self):
        return np.concatenate([self.target.default_similarity,
                               np.zeros(self.target.n_params - 4)])

    def finish(self):
        if self.p["track"] and self.parts:
            params, lms, t_us, ok = (np.concatenate(x) for x in zip(*self.parts))
            write_track(self.p["track"], {
                "params": params, "landmarks": lms, "timestamps_us": t_us, "converged": ok,
                "frame_size": np.asarray(self.target.frame_size, np.int64)})
        if self.enrol is None:
            return {"enrolment": None}
        return {"enrolment": self._finish_enrolment()}

    def _finish_enrolment(self):
        e = self.enrol
        if e.building and not e.ready():  # the stream ended first: keep the face anyway
            self.ctx.progress(0, None, "stream ended during enrolment: finishing the face")
            e.thread.join(timeout=300)
        if e.error is not None:
            raise e.error
        if not e.building:
            self.ctx.warn(f"enrolment: the stream ended after {e.seen} frames, before "
                          f"{e.seconds:g} s with enough good detections: no face was built")
        elif e.ready():
            self.ctx.progress(1, 1, f"enrolled face kept at {e.out} (next time: "
                                    f"--set source_model={e.out})")
        info = {"frames_detected": e.seen, "switch": None, "tracked_frames": 0,
                "tracked_seconds": None, "face": str(e.out) if e.ready() else None,
                "build_seconds": e.build_seconds}
        if self.switch is not None:  # throughput once enrolled (the switch frame to the last)
            info["switch"] = {k: self.switch[k] for k in ("frame", "t_us")}
            info["tracked_frames"] = self.frames_seen - self.switch["frame"]
            info["tracked_seconds"] = self.t_last - self.switch["wall"]
            n = max(info["tracked_frames"], 1)
            info["tracked_converged"] = self.tracked_ok / n
            # this node's own CPU per tracked frame (its thread): what it costs, whatever the load
            info["tracked_cpu_ms"] = 1e3 * (self.cpu_last - self.switch["cpu"]) / n
        return info

    def close(self):
        if self.enrol is not None:
            self.enrol.close()

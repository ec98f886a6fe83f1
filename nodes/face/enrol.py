"""Live enrolment: a performer with no model yet drives a target from the detector's landmarks
while their own AAM is built in the background, then switches to AAM tracking.

- :class:`LandmarkDrive` maps detector landmarks straight onto a target's parameters (before
  the performer has a model): the deviation from the performer's running mean shape (pose
  removed by a similarity), carried into the target's reference frame, projected onto its
  shape modes and clamped.
- :class:`Enrolment` collects the good detections of the first seconds, then builds the
  performer's face in a separate **process** (``python -m facegraph.nodes.face.enrol``: building
  takes seconds of CPU; a thread would hold the GIL in its Python parts and stall the stream;
  the child uses one BLAS thread, so the live stream keeps a core. It is not niced: on a busy
  machine a niced build starved for tens of seconds while the stream fell behind anyway).
  The frames go to the child as an ``.npz`` and the face comes back as a face folder (no
  pickle either way), which is also the face kept for next time. Loading it and setting up the
  fitter and the retargeting happen on a thread, so the stream never waits: the caller switches
  on the first frame after :meth:`Enrolment.ready` turns true.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from facegraph.nodes.aam import build_aam
from facegraph.nodes.aam.shape import project_shape
from facegraph.nodes.geometry import apply_similarity, fit_similarity, umeyama
from facegraph.runtime import InputError

from .build import MIN_GOOD, _neutral_index, choose_diverse, contact_sheet
from .folder import Face

__all__ = ["LandmarkDrive", "Enrolment", "build_from_detections", "ENROL_DEFAULTS"]

ENROL_DEFAULTS = {
    "seconds": 5.0,     # of stream time collected before building
    "max_model": 40,    # frames the model is built from (diverse detections; the build
                        # time grows with them, and 40 cover a few seconds well)
    "max_keep": 150,    # good detections kept while collecting (a spread)
}


class LandmarkDrive:
    """Detector landmarks of a performer -> a target's AAM parameters, without a performer
    model.

    Neutral to neutral, as the retargeting after the switch (``source_neutral`` the enrolled
    face's still, ``target_neutral`` the target's): the performer's neutral is, among the
    detections so far, the one :func:`~facegraph.nodes.face.build._neutral_index` picks (near
    the mean, mouth closed: the rule that picks the enrolled face's still). Each frame's shape
    is aligned onto it (removing head pose), the deviation is rotated and scaled into the
    target's reference frame (the similarity from the performer's neutral onto the target's),
    added to the target's neutral and projected onto its shape modes, clamped to +-``clamp``
    standard deviations; appearance stays the target's mean, pose its default.

    Parameters
    ----------
    target : AAM-like
    target_neutral : np.ndarray [shape=(68, 2)] or None
        The target's neutral landmarks in any frame (default: its mean shape).
    clamp, gain : float
    max_keep : int
        Detections kept to choose the neutral from (a spread of them).
    """

    def __init__(self, target, target_neutral=None, clamp=3.0, gain=1.0, max_keep=150):
        self.target = target
        self.clamp, self.gain = float(clamp), float(gain)
        self.s0 = np.asarray(target.shape_mean, float)
        self.sd = np.asarray(target.shape_sd, float)
        self.base = self.s0 if target_neutral is None else apply_similarity(
            fit_similarity(np.asarray(target_neutral, float), self.s0),
            np.asarray(target_neutral, float))
        self.n_params = 4 + target.n_shape + target.n_app
        self.kept, self.max_keep = [], int(max_keep)
        self.neutral = None

    def add(self, landmarks):
        """Add a good detection (68, 2); the neutral is chosen again among those kept."""
        self.kept.append(np.asarray(landmarks, float))
        if len(self.kept) > self.max_keep:
            self.kept = self.kept[::2]
        L = np.stack(self.kept)
        self.neutral = L[_neutral_index(L)]

    def transform(self, landmarks):
        """(T, 68, 2) detector landmarks (NaN rows allowed: they give NaN) -> (T, n_params)."""
        L = np.asarray(landmarks, float).reshape(-1, *self.s0.shape)
        out = np.full((len(L), self.n_params), np.nan)
        good = np.isfinite(L).all(axis=(1, 2))
        if not good.any() or self.neutral is None:
            return out
        N = self.neutral
        aligned = apply_similarity(fit_similarity(L[good], N[None]), L[good])
        a, rot, _ = umeyama(N, self.base)
        shape = self.base + self.gain * a * (aligned - N) @ rot.T
        _, p = project_shape(self.s0, self.target.shape_modes, shape)
        k = self.clamp * self.sd
        out[good, 4:4 + self.target.n_shape] = np.clip(p, -k, k)
        out[good, :4] = np.asarray(self.target.default_similarity, float)
        out[good, 4 + self.target.n_shape:] = 0.0  # the target's mean appearance
        return out


def build_from_detections(frames, landmarks, *, name="performer", max_model=40,
                          aam_options=None):
    """A :class:`Face` from frames and their (good) detections: diverse frames build the AAM,
    the neutral still is the detection nearest the mean with the mouth closed.

    Parameters
    ----------
    frames : np.ndarray [shape=(N, H, W, 3), dtype=uint8]
    landmarks : np.ndarray [shape=(N, 68, 2)]
    """
    t0 = time.perf_counter()
    L = np.asarray(landmarks, float)
    if len(L) < MIN_GOOD:
        raise InputError(f"enrolment: {len(L)} good detections, at least {MIN_GOOD} are needed "
                         "(is a face in front of the camera?)")
    chosen = choose_diverse(L, int(max_model))
    aam = build_aam(L[chosen], frames[chosen], **dict(aam_options or {}))
    k = _neutral_index(L)
    report = {"name": name, "enrolled": True, "good_detections": int(len(L)),
              "frames_used": [int(i) for i in chosen], "still_frame": int(k),
              "model": {"n_shape": int(aam.n_shape), "n_app": int(aam.n_app)},
              "seconds": {"build": time.perf_counter() - t0}}
    store = {int(i): frames[i] for i in chosen}
    contact = contact_sheet(store, chosen, L[chosen])
    return Face(aam, frames[k], L[k], name=name, report=report, contact=contact,
                source="enrolment")


class Enrolment:
    """Collect a performer's good detections, build their face in a child process, get it
    ready (on a thread) for the switch to tracking.

    Parameters
    ----------
    out : path
        The face folder to write (kept for next time: ``--set source_model=out``).
    prepare : callable
        ``prepare(face) -> state``, run on a thread once the face is loaded (set up the fitter
        and the retargeting, warm them up); its result is :attr:`state`.
    seconds : float
        Stream time collected before building (at least ``MIN_GOOD`` good detections).
    """

    def __init__(self, out, prepare, *, name="performer", seconds=ENROL_DEFAULTS["seconds"],
                 max_model=ENROL_DEFAULTS["max_model"], max_keep=ENROL_DEFAULTS["max_keep"]):
        self.out = Path(out)
        self.prepare = prepare
        self.name, self.seconds = name, float(seconds)
        self.max_model, self.max_keep = int(max_model), int(max_keep)
        self.frames, self.landmarks, self.t_us = [], [], []
        self.t_first = None
        self.seen = 0
        self.thread = None
        self.proc = None
        self.state = None
        self.error = None
        self.build_seconds = None
        self._ready = threading.Event()
        self._tmp = None

    def add(self, t_us, frame, landmarks, ok):
        """Offer one frame; kept (a spread of at most ``max_keep``) when ``ok``. Starts the
        build once ``seconds`` of stream time have passed with enough good detections."""
        if self.thread is not None:
            return
        t_us = int(t_us)
        self.t_first = t_us if self.t_first is None else self.t_first
        self.seen += 1
        if ok:
            self.frames.append(np.asarray(frame, np.uint8))
            self.landmarks.append(np.asarray(landmarks, float))
            self.t_us.append(t_us)
            if len(self.frames) > self.max_keep:  # keep every other one: still a spread
                self.frames, self.landmarks, self.t_us = (x[::2] for x in (
                    self.frames, self.landmarks, self.t_us))
        if (t_us - self.t_first) / 1e6 >= self.seconds and len(self.frames) >= MIN_GOOD:
            self._start()

    @property
    def building(self):
        return self.thread is not None

    def ready(self):
        """True once the face is built, loaded and prepared (or failed: see :attr:`error`)."""
        return self._ready.is_set()

    def _start(self):
        self._tmp = tempfile.TemporaryDirectory(prefix="facegraph-enrol-")
        data = Path(self._tmp.name) / "detections.npz"
        np.savez(data, frames=np.stack(self.frames), landmarks=np.stack(self.landmarks),
                 max_model=np.int64(self.max_model))
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
                   MKL_NUM_THREADS="1")
        self.t_build = time.perf_counter()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "facegraph.nodes.face.enrol", str(data), str(self.out),
             self.name], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self.frames = self.landmarks = None  # in the child now
        self.thread = threading.Thread(target=self._wait, name="facegraph-enrol", daemon=True)
        self.thread.start()

    def _wait(self):
        try:
            _, err = self.proc.communicate()
            if self.proc.returncode:
                lines = err.decode(errors="replace").strip().splitlines()
                raise InputError(f"enrolment: building the performer's face failed: "
                                 f"{lines[-1] if lines else f'exit {self.proc.returncode}'}")
            self.build_seconds = time.perf_counter() - self.t_build
            self.face = Face.load(self.out)
            self.state = self.prepare(self.face)
        except BaseException as exc:  # handed to the stream thread, which raises it
            self.error = exc
        finally:
            self._tmp.cleanup()
            self._ready.set()

    def close(self):
        """Stop a build still running (the stream ended first) and wait for the thread."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.thread is not None:
            self.thread.join(timeout=30)


def _main(argv):
    """``python -m facegraph.nodes.face.enrol DETECTIONS.npz OUT [NAME]``: the child process."""
    data, out = argv[0], argv[1]
    name = argv[2] if len(argv) > 2 else "performer"
    with np.load(data, allow_pickle=False) as z:
        frames, L, k = z["frames"], z["landmarks"], int(z["max_model"])
    build_from_detections(frames, L, name=name, max_model=k).save(out)


if __name__ == "__main__":  # pragma: no cover (run as a child process by Enrolment)
    _main(sys.argv[1:])

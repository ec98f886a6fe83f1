"""From one unlabelled recording to a face: detect landmarks on a spread of frames, reject bad
detections, choose diverse frames, build the AAM, track the whole recording, rebuild from the
frames that converged when that measurably helps, pick a neutral still.

Faster than real time on 2 cores: the detector (~20 ms a frame) runs only on a spread of frames
(``per_second`` of recording, at least ``min_examined``); every other frame is tracked by the
AAM (~2 ms a frame). The recording is decoded twice (detection, tracking) and never held whole:
only the examined frames that passed the checks are kept (as JPEG in memory above 640x480).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from facegraph.nodes.aam import build_aam, Tracker
from facegraph.nodes.detect.landmarks import get_detector, largest_face, mean_shape, REASONS
from facegraph.nodes.geometry import apply_similarity, fit_similarity
from facegraph.nodes.io.media import iter_video_frames, video_info
from facegraph.nodes.retarget.measures import mouth_opening
from facegraph.runtime import InputError

from .folder import Face

__all__ = ["build_face", "BUILD_DEFAULTS", "MIN_GOOD", "choose_diverse", "heldout_error",
           "iod_error", "contact_sheet"]

MIN_GOOD = 10  # good detections needed to build a model
BUILD_DEFAULTS = {
    "per_second": 2.0,      # detections per second of recording
    "min_examined": 40,     # ... but at least this many frames examined (short clips)
    "max_examined": 600,    # ... and at most this many (an hour-long recording)
    "max_model": 80,        # frames the first model is built from (diverse detections)
    "max_rebuild": 200,     # converged tracked frames added for the rebuild
    "max_heldout": 40,      # held-out detections used to measure agreement and the rebuild
    "min_score": 0.0,       # detector confidence below this is rejected
    "max_shape_error": 0.05,
    "rebuild": True,
    "rebuild_gain": 0.02,   # keep the rebuild only when it lowers the held-out error by 2%
}


def iod_error(found, truth):
    """Mean point error / outer-eye-corner distance (36, 45), per frame."""
    iod = np.linalg.norm(truth[..., 36, :] - truth[..., 45, :], axis=-1)
    return np.linalg.norm(found - truth, axis=-1).mean(-1) / iod


class _FrameStore:
    """Frames kept by index; above 640x480 as JPEG (quality 95) so an HD recording's kept
    frames stay small."""

    def __init__(self):
        self.frames = {}

    def put(self, i, frame):
        if frame.shape[0] * frame.shape[1] > 640 * 480:
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 95])
            self.frames[i] = buf
        else:
            self.frames[i] = frame

    def __getitem__(self, i):
        f = self.frames[i]
        if f.ndim == 1:
            return cv2.cvtColor(cv2.imdecode(f, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return f


class _Frames:
    """A lazy frame sequence over a store (build_aam reads frames by index)."""

    def __init__(self, store, indices):
        self.store, self.indices = store, list(indices)

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, k):
        return self.store[self.indices[k]]


def _estimate_frames(video, info):
    """Frames in the recording: declared, else from the container's duration."""
    if info["n_frames"]:
        return int(info["n_frames"])
    import av  # deferred: heavy (CONTRIBUTING.md, "Imports")
    try:
        with av.open(str(video)) as c:
            if c.duration:
                return int(round(c.duration / 1e6 * info["fps"]))
    except Exception:
        pass
    return 0


def _aligned(L):
    """Shapes (N, 68, 2) mapped by a similarity onto the unit mean face, flattened (N, 136)."""
    mean = mean_shape()
    return apply_similarity(fit_similarity(L, mean[None]), L).reshape(len(L), -1)


def choose_diverse(L, k):
    """Indices of ``k`` diverse shapes (farthest-point sampling on aligned shapes, starting from
    the one nearest the mean). L (N, n, 2) -> int (min(k, N),)."""
    X = _aligned(L)
    if len(X) <= k:
        return np.arange(len(X))
    first = int(np.argmin(np.linalg.norm(X - X.mean(0), axis=1)))
    chosen = [first]
    d = np.linalg.norm(X - X[first], axis=1)
    for _ in range(k - 1):
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(X - X[j], axis=1))
    return np.sort(np.array(chosen))


def _neutral_index(L):
    """The shape nearest the mean with the mouth closed: aligned distance to the mean plus the
    mouth opening (both about 0.01-0.1 for real faces)."""
    X = _aligned(L)
    return int(np.argmin(np.linalg.norm(X - X.mean(0), axis=1) + mouth_opening(L)))


def _placed_mean(aam, L):
    """The model's mean shape placed on detected landmarks by a similarity (a fit's start)."""
    return apply_similarity(fit_similarity(aam.shape_mean, L), aam.shape_mean)


def heldout_error(aam, frames, labels):
    """Mean IOD error of cold fits (from the mean shape placed on each label) against the
    labels: how well a model fits frames it was not built from."""
    if not len(labels):
        return float("nan")
    errs = []
    for f, lab in zip(frames, labels):
        res = aam.fitter.fit(f, _placed_mean(aam, lab), warm=False)
        errs.append(iod_error(res["landmarks"], lab))
    return float(np.mean(errs))


def build_face(video, *, name=None, detector="dlib", start=0, stop=None, exclude=(),
               progress=None, aam_options=None, **options):
    """Build a :class:`~facegraph.nodes.face.folder.Face` from one recording.

    Parameters
    ----------
    video : path
        Any recording PyAV reads (3 s to an hour; any resolution).
    name : str or None
        Default: the file's stem.
    detector : str or LandmarkDetector
    start, stop : int
        Use only frames ``[start, stop)`` of the recording (frame numbers in the report are
        the recording's).
    exclude : collection of int
        Frames the detector must not examine (e.g. labelled frames kept for measuring).
    progress : callable or None
        ``progress(done, total, what)``.
    aam_options : dict or None
        Passed to ``build_aam``.
    **options
        See :data:`BUILD_DEFAULTS`.

    Returns
    -------
    Face
        With ``report`` (see README) and ``contact`` (a contact sheet).

    Raises
    ------
    InputError
        No face in any examined frame, or fewer than 10 good detections (naming how many
        frames were examined and why they were rejected).
    """
    opt = _options(options)
    video = Path(video)
    report_progress = progress or (lambda *a: None)
    t_start = time.perf_counter()
    info = video_info(video)
    n_est = _estimate_frames(video, info)
    start = int(start)
    if n_est:
        n_est = max(0, min(n_est, stop or n_est) - start)
    det = get_detector(detector)
    want = int(np.clip(n_est / info["fps"] * opt["per_second"] if n_est else opt["min_examined"],
                       opt["min_examined"], opt["max_examined"]))

    step = max(1, n_est // want) if n_est else 1
    d = _detect(_numbered(video, start, stop), det, opt, start, step,
                frozenset(int(i) for i in exclude), n_est, report_progress)
    d.check(video)
    d.seconds["detect"] = time.perf_counter() - t_start

    # 2. diverse frames for the model; a spread of the rest held out to measure agreement
    chosen, held = _model_and_heldout(d.L, opt)
    t0 = time.perf_counter()
    aam_options = dict(aam_options or {})
    aam = build_aam(d.L[chosen], _Frames(d.store, d.idx[chosen]), **aam_options)
    d.seconds["build"] = time.perf_counter() - t0
    report_progress(1, 1, "model built")

    t0 = time.perf_counter()
    tracked = _track(_numbered(video, start, stop), start, aam, d, chosen, held, opt,
                     report_progress)
    d.seconds["track"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    aam, rebuild = _rebuild(aam, d, chosen, held, tracked, opt, aam_options)
    d.seconds["rebuild"] = time.perf_counter() - t0

    # 5. the neutral still
    k = _neutral_index(d.L)
    d.seconds["total"] = time.perf_counter() - t_start
    report = _report(video, name, info["fps"], start, det, detector, d, chosen, held, tracked,
                     rebuild, aam, k)
    contact = contact_sheet(d.store, d.idx[chosen], d.L[chosen], d.rejected_examples)
    return Face(aam, d.store[int(d.idx[k])], d.L[k], name=report["name"], report=report,
                contact=contact, source=str(video))


def _options(options):
    """:data:`BUILD_DEFAULTS` updated by ``options`` (an unknown one is an InputError)."""
    unknown = set(options) - set(BUILD_DEFAULTS)
    if unknown:
        raise InputError(f"build_face: unknown option(s) {sorted(unknown)}; known: "
                         f"{sorted(BUILD_DEFAULTS)}")
    return {**BUILD_DEFAULTS, **options}


def _numbered(video, start, stop):
    """(frame number, frame) of ``video[start:stop]`` (decoded afresh on each call)."""
    for i, (_, frame) in enumerate(iter_video_frames(video, start, stop), start):
        yield i, frame


class _Detections:
    """What step 1 found: the good detections (frame numbers ``idx``, landmarks ``L``, kept
    frames in ``store``) and the counts the report and the errors give."""

    def __init__(self):
        self.store = _FrameStore()
        self.idx, self.L, self.score = [], [], []
        self.rejected = {r: 0 for r in REASONS}
        self.rejected_examples = []
        self.examined = self.several = self.n_frames = 0
        self.size = None
        self.seconds = {}

    def check(self, video):
        """Raise when too few frames passed; else turn the lists into arrays."""
        why = ", ".join(f"{v} {k}" for k, v in self.rejected.items() if v)
        if not self.idx:
            raise InputError(f"{video}: no face found: {self.examined} frames examined of "
                             f"{self.n_frames}" + (f" ({why})" if why else ""))
        if len(self.idx) < MIN_GOOD:
            raise InputError(f"{video}: a face was found in too few frames to build a model: "
                             f"{len(self.idx)} good detections in the {self.examined} frames "
                             f"examined (rejected: {why}); at least {MIN_GOOD} are needed")
        self.idx, self.L = np.array(self.idx), np.stack(self.L)


def _detect(frames, det, opt, start, step, exclude, n_est, report_progress):
    """1. Detect on every ``step``-th frame (not in ``exclude``), keeping the good ones."""
    d = _Detections()
    for i, frame in frames:
        d.n_frames = i + 1 - start
        d.size = frame.shape[:2]
        if (i - start) % step or i in exclude:
            continue
        d.examined += 1
        faces = det.detect(frame)
        d.several += len(faces) > 1
        L, score, _, why = largest_face(faces, d.size, min_score=opt["min_score"],
                                        max_shape_error=opt["max_shape_error"])
        if why is None:
            d.idx.append(i)
            d.L.append(L)
            d.score.append(score)
            d.store.put(i, frame)
        else:
            d.rejected[why] += 1
            if len(d.rejected_examples) < 8:
                d.rejected_examples.append((i, why, cv2.resize(frame, (96 * frame.shape[1]
                                            // frame.shape[0], 96), interpolation=cv2.INTER_AREA)))
        if d.examined % 10 == 0:
            report_progress(d.n_frames, n_est or None, "detecting landmarks")
    return d


def _model_and_heldout(good_L, opt):
    """Indices (into the good detections) of the frames the model is built from and of a
    spread of the rest, held out to measure agreement and the rebuild."""
    chosen = choose_diverse(good_L, int(opt["max_model"]))
    rest = np.setdiff1d(np.arange(len(good_L)), chosen)
    if len(rest) < 3 and len(good_L) >= 2 * MIN_GOOD:  # keep a few held out when we can
        rest = chosen[1::4]
        chosen = np.setdiff1d(chosen, rest)
    held = rest[np.unique(np.linspace(0, len(rest) - 1, min(len(rest), opt["max_heldout"]))
                          .round().astype(int))] if len(rest) else rest
    return chosen, held


def _track(frames, start, aam, d, chosen, held, opt, report_progress):
    """3. Track the whole recording (restarting from the model's own labels when lost);
    keep a spread of converged frames for the rebuild (in ``d.store`` under ``("t", i)``)."""
    labels_at = {int(d.idx[j]): d.L[j] for j in chosen}
    held_at = {int(d.idx[j]): j for j in held}
    tracker = Tracker(aam.fitter)
    out = {"held": {}, "converged": 0, "extra_idx": [], "extra_L": []}
    conv_keep = max(1, d.n_frames // max(1, int(opt["max_rebuild"])))  # a spread of them
    for i, frame in frames:
        init = labels_at.get(i) if tracker.previous is None else None  # else warm / detection
        res = tracker.step(frame, init)
        out["converged"] += res["converged"]
        if i in held_at:
            out["held"][held_at[i]] = res["landmarks"]
        if (opt["rebuild"] and res["converged"] and i not in labels_at and i not in held_at
                and i % conv_keep == 0):
            out["extra_idx"].append(i)
            out["extra_L"].append(res["landmarks"])
            d.store.put(("t", i), frame)
        if i % 250 == 0:
            report_progress(i + 1 - start, d.n_frames, "tracking")
    out["agree"] = (np.array([iod_error(out["held"][j], d.L[j]) for j in held])
                    if len(held) else [])
    return out


def _rebuild(aam, d, chosen, held, tracked, opt, aam_options):
    """4. Rebuild from the labels + converged tracked frames; keep the rebuilt model only when
    it fits the held-out frames better by ``rebuild_gain``. Returns (model, report entry)."""
    extra_idx, extra_L = tracked["extra_idx"], tracked["extra_L"]
    if not (opt["rebuild"] and extra_idx and len(held)):
        return aam, {"tried": False}
    pick = np.unique(np.linspace(0, len(extra_idx) - 1,
                                 min(len(extra_idx), int(opt["max_rebuild"]))).round()
                     .astype(int))
    keys = [int(d.idx[j]) for j in chosen] + [("t", extra_idx[k]) for k in pick]
    L2 = np.concatenate([d.L[chosen], np.stack([extra_L[k] for k in pick])])
    aam2 = build_aam(L2, _Frames(d.store, keys), **aam_options)
    hf = _Frames(d.store, d.idx[held])
    e1 = heldout_error(aam, hf, d.L[held])
    e2 = heldout_error(aam2, hf, d.L[held])
    keep = bool(e2 < (1.0 - opt["rebuild_gain"]) * e1)
    return (aam2 if keep else aam), {
        "tried": True, "tracked_frames_added": int(len(pick)),
        "heldout_fit_error_iod": {"first": e1, "rebuilt": e2}, "kept": keep}


def _report(video, name, fps, start, det, detector, d, chosen, held, tracked, rebuild, aam, k):
    """The build report (see README), ``k`` the neutral still's detection."""
    n_frames, agree, total = d.n_frames, tracked["agree"], d.seconds["total"]
    duration = n_frames / fps
    p_var = np.asarray(aam.manifest.get("shape_variance", []), float)
    return {
        "name": name or video.stem, "video": str(video), "fps": fps, "frames": int(n_frames),
        "range": [start, start + int(n_frames)],
        "duration_s": duration, "frame_size": [int(d.size[0]), int(d.size[1])],
        "detector": getattr(det, "name", str(detector)),
        "examined": int(d.examined), "good_detections": int(len(d.idx)),
        "rejected": {r: v for r, v in d.rejected.items() if v},
        "several_faces_frames": int(d.several),
        "several_faces_note": ("several faces in some frames: the largest was used"
                               if d.several else ""),
        "frames_used": [int(i) for i in d.idx[chosen]],
        "heldout_frames": [int(i) for i in d.idx[held]],
        "label_vs_track_iod": ({"mean": float(np.mean(agree)), "median": float(np.median(agree)),
                                "max": float(np.max(agree)), "n": int(len(agree))}
                               if len(agree) else None),
        "converged_fraction": float(tracked["converged"] / max(n_frames, 1)),
        "rebuild": rebuild,
        "model": {"n_shape": int(aam.n_shape), "n_app": int(aam.n_app),
                  "shape_variance": p_var.tolist(),
                  "app_variance": list(aam.manifest.get("app_variance", [])),
                  "variance_target": {"shape": aam.manifest["build_params"]["shape_variance"],
                                      "app": aam.manifest["build_params"]["app_variance"]},
                  "n_training_frames": int(aam.manifest["n_training_frames"])},
        "still_frame": int(d.idx[k]),
        "seconds": dict(d.seconds),
        "realtime_factor": duration / total if total > 0 else None,
    }


def contact_sheet(store, indices, landmarks, rejected=(), *, height=96, columns=10):
    """A contact sheet (RGB uint8): thumbnails of the frames used with their landmarks (green),
    then rejected frames with the reason (red)."""
    tiles = []
    for i, L in zip(indices, landmarks):
        f = store[int(i)]
        s = height / f.shape[0]
        t = cv2.resize(f, (int(round(f.shape[1] * s)), height), interpolation=cv2.INTER_AREA)
        for x, y in L * s:
            cv2.circle(t, (int(round(x)), int(round(y))), 1, (0, 255, 0), -1)
        cv2.putText(t, str(int(i)), (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 0), 1)
        tiles.append(t)
    for i, why, t in rejected:
        t = t.copy()
        cv2.rectangle(t, (0, 0), (t.shape[1] - 1, t.shape[0] - 1), (255, 0, 0), 2)
        cv2.putText(t, f"{i}: {why}", (2, height - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                    (255, 0, 0), 1)
        tiles.append(t)
    w = max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * height, min(columns, len(tiles)) * w, 3), 32, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * height:(r + 1) * height, c * w:c * w + t.shape[1]] = t
    return sheet

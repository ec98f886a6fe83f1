"""Head motion, brows and blinks that belong to the speech, from the recorded corpus.

Unit selection (text) and the voice maps predict the mouth well, but their pose is fixed and their
eyes and brows average towards the mean: the face is a talking photograph. :class:`MotionIndex`
keeps the *whole-face* trajectories of the training recordings (similarity relative to each
clip's mean pose, shape and appearance parameters) beside their prosody (per-recording
normalised energy, voicing, log pitch, 25 Hz). For a new utterance :meth:`MotionIndex.synthesize`
cuts its prosody into overlapping one-second segments and, for each, picks a recorded window whose
prosody is closest (pauses against pauses, stressed loud voiced stretches against the same) and
which joins smoothly onto the previous pick, at random among the best few (seeded: never a fixed
loop), then cross-fades the windows. Blinks come with the recordings; ``blinks=False`` only picks
windows without one. :func:`apply_motion` puts the upper face (brows, eyes, nose bridge: shape and
appearance restricted to that region by linear projectors) and the pose onto any parameter track
whose mouth comes from elsewhere (unit selection, a voice map).
"""

from __future__ import annotations

import numpy as np

from facegraph.nodes.common import SoundReader
from facegraph.nodes.geometry import similarity_matrix
from facegraph.runtime import InputError
from facegraph.runtime.models import EstimatorFolder

from ..constraints import Interval, Items, validate_params

__all__ = ["MotionIndex", "apply_motion", "prosody", "eye_opening", "detect_blinks",
           "recorded_motion", "head_centre", "region_weights", "UPPER_POINTS"]

# iBUG 68: brows 17-26, nose bridge 27-30, eyes 36-47 carry the motion; jaw, lower nose and
# lips stay with the mouth source.
UPPER_POINTS = tuple(range(17, 31)) + tuple(range(36, 48))
_RIGID = (27, 28, 29, 30, 36, 39, 42, 45)       # eye corners and nose bridge: the head's centre
_LID_UP, _LID_DOWN = [37, 38, 43, 44], [41, 40, 47, 46]
_EYE_R, _EYE_L = slice(36, 42), slice(42, 48)


def _iod(L):
    return np.linalg.norm(L[..., _EYE_R, :].mean(-2) - L[..., _EYE_L, :].mean(-2), axis=-1)


def eye_opening(landmarks):
    """Mean eyelid gap over the inter-ocular distance: (T, 68, 2) -> (T,)."""
    L = np.asarray(landmarks, float)
    gap = np.linalg.norm(L[..., _LID_UP, :] - L[..., _LID_DOWN, :], axis=-1).mean(-1)
    return gap / _iod(L)


def head_centre(landmarks):
    """Centre of the rigid points (eye corners, nose bridge) in IOD units of the clip's mean
    inter-ocular distance: (T, 68, 2) -> (T, 2)."""
    L = np.asarray(landmarks, float)
    return L[:, _RIGID].mean(1) / _iod(L).mean()


def detect_blinks(opening, *, fps=25.0, drop=0.6, max_s=0.5):
    """Blink frames and count of a recording's eye opening.

    Parameters
    ----------
    opening : np.ndarray [shape=(T,)]   :func:`eye_opening` of one recording
    drop : float      a blink closes the eyes below ``drop`` times the recording's median opening
    max_s : float     longer closures are not blinks (looking down, a tracking loss)

    Returns
    -------
    flags : np.ndarray [shape=(T,), dtype=bool]   frames inside a blink
    n : int                                       blinks (separate closed runs)
    """
    o = np.asarray(opening, float)
    closed = o < drop * np.median(o)
    flags = np.zeros(len(o), bool)
    n = 0
    edges = np.flatnonzero(np.diff(np.r_[0, closed.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a <= max_s * fps:
            flags[max(a - 1, 0):b + 1] = True   # the frames half-closed on each side too
            n += 1
    return flags, n


_PROSODY_BLOCK = 500  # frames (20 s at 25 fps) of prosody computed at once (yin holds ~17 KB
# of spectra per frame: 8 MB a block; 2,500 frames held 42 MB)


def prosody(y, sr, n_frames=None, *, fps=25.0):
    """Per-frame prosody of a recording, normalised within it (so any voice and level compares).

    Parameters
    ----------
    y : np.ndarray [shape=(n,)] or SoundReader
        Mono samples, or a reader at 16 kHz of a long recording, read a block of frames at a
        time (``SoundReader(waveform, 16000, clip=False)`` gives the numbers of
        ``waveform.mono()``)
    sr : int                      sample rate (Hz) of an array ``y``
    n_frames : int, optional      frames wanted (default: the audio's length at ``fps``)

    Returns
    -------
    np.ndarray [shape=(n_frames, 3), dtype=float32]
        Energy (dB, z-scored over the recording), voicing (0/1: loud enough and pitched), log
        pitch (z-scored over the voiced frames, 0 where unvoiced). Frame ``f`` covers
        ``[f / fps, (f + 1) / fps)``.
    """
    import librosa  # deferred: heavy (CONTRIBUTING.md, "Imports")
    if not isinstance(y, SoundReader):
        y = np.asarray(y, np.float32).ravel()
        if y.size == 0:
            raise InputError("prosody: empty audio")
        # at 16 kHz as librosa.resample(y, orig_sr=sr, target_sr=16000) makes it
        y = SoundReader((y, sr), 16000, clip=False)
    elif y.sr != 16000:
        raise InputError(f"prosody: read the sound at 16000 Hz (the reader is at {y.sr} Hz)")
    sr = 16000
    hop = int(round(sr / fps))
    n = int(np.ceil(len(y) / hop)) if n_frames is None else int(n_frames)
    total = max(len(y), (n + 2) * hop)  # y zero-padded to this many samples
    # In blocks of frames, read as they go: yin over an hour at once holds its
    # autocorrelation spectra for every frame (1.5 GB of complex128), the energy its float64
    # frames (0.5 GB); each frame's value depends on its own samples only, so the blocks give
    # the same numbers.
    m = min(n, 1 + (total - 1024) // hop)  # yin's frames over the padded y, as many as used
    db, f0 = np.empty(n), np.empty(m)
    for a in range(0, n, _PROSODY_BLOCK):
        b, bf = min(n, a + _PROSODY_BLOCK), min(m, a + _PROSODY_BLOCK)
        seg = y.read(a * hop, max(b * hop, (bf - 1) * hop + 1024))  # zeros past the end
        frames = seg[:(b - a) * hop].reshape(b - a, hop)
        db[a:b] = 10 * np.log10(np.mean(frames.astype(np.float64) ** 2, axis=1) + 1e-10)
        if bf > a:
            f0[a:bf] = librosa.yin(seg[:(bf - 1 - a) * hop + 1024], fmin=60, fmax=400, sr=sr,
                                   frame_length=1024, hop_length=hop, center=False)
    f0 = np.pad(f0, (0, max(0, n - len(f0))), mode="edge")[:n]
    loud = db > np.max(db) - 30
    voiced = loud & (f0 < 390)
    out = np.zeros((n, 3), np.float32)
    out[:, 0] = (db - db.mean()) / (db.std() + 1e-6)
    out[:, 1] = voiced
    if voiced.sum() > 2:
        lf = np.log(f0[voiced])
        out[voiced, 2] = (lf - lf.mean()) / (lf.std() + 1e-6)
    return out


def region_weights(aam, points=UPPER_POINTS):
    """Projectors onto the upper face: ``(Ms (n_shape, n_shape), Ma (n_app, n_app))``.

    ``p @ Ms`` keeps of a shape ``p`` only the displacement of ``points`` (least squares over the
    orthonormal modes: ``S diag(w) S^T``); ``lam @ Ma`` keeps of an appearance the reference-frame
    pixels whose interpolated point weight is 1 (``A diag(w) A^T``, the weights spread from the
    points over the triangle mesh). ``I - M`` keeps the rest.
    """
    w = np.zeros(aam.n_points)
    w[list(points)] = 1.0
    S = np.asarray(aam.shape_modes, float)
    Ms = (S * np.repeat(w, 2)[None]) @ S.T
    pix = np.asarray(aam.reference.B_masked @ w).ravel()        # (n_pixels,) 0..1
    A = np.asarray(aam.app_modes, float).reshape(aam.n_app, -1, 3)
    Ma = np.einsum("ipc,p,jpc->ij", A, pix, A)
    return Ms, Ma


def _sim_params(m):
    return np.column_stack([m[:, 0, 0], m[:, 1, 0], m[:, 0, 2], m[:, 1, 2]])


def relative_pose(sim):
    """Each frame's similarity relative to the clip's mean one, ``M^-1 S`` (in the reference
    frame), as ``(log scale, angle, tx, ty)``: (T, 4) -> (T, 4), zero at the mean pose."""
    sim = np.asarray(sim, float)
    mean = similarity_matrix(sim.mean(0))
    rel = np.linalg.inv(mean) @ similarity_matrix(sim)
    z = rel[:, 0, 0] + 1j * rel[:, 1, 0]
    return np.column_stack([np.log(np.abs(z)), np.angle(z), rel[:, 0, 2], rel[:, 1, 2]])


def recorded_motion(params, landmarks, clips, *, fps=25.0):
    """The whole-face motion of tracked recordings, concatenated in the order of ``clips``:
    what the text and the voice motion indexes play back.

    Parameters
    ----------
    params : dict clip -> np.ndarray [shape=(T, >= 4)]   tracked parameters (similarity first)
    landmarks : dict clip -> np.ndarray [shape=(T, 68, 2)] or None
        A clip without landmarks (or with another frame count) has no blinks.

    Returns
    -------
    pose : np.ndarray [shape=(N, 4), dtype=float32]   :func:`relative_pose` of each clip
    pose_sd : np.ndarray [shape=(4,)]                 its standard deviation (+ 1e-9)
    blink : np.ndarray [shape=(N,), dtype=bool]       :func:`detect_blinks` flags
    n_blinks : int
    """
    pose, blink, n_blinks = [], [], 0
    for c in clips:
        P = np.asarray(params[c], float)
        pose.append(relative_pose(P[:, :4]))
        L = None if landmarks is None else landmarks.get(c)
        flags, n = (detect_blinks(eye_opening(L), fps=fps) if L is not None
                    and len(L) == len(P) else (np.zeros(len(P), bool), 0))
        blink.append(flags)
        n_blinks += n
    pose = np.concatenate(pose).astype(np.float32)
    return pose, pose.std(0).astype(np.float64) + 1e-9, np.concatenate(blink), n_blinks


def compose_pose(sim, rel, gain=1.0):
    """Similarities ``S R^gain``: the relative poses ``rel`` (T, 4) of :func:`relative_pose`
    applied within the reference frame of ``sim`` (T, 4) or (4,)."""
    rel = np.asarray(rel, float) * gain
    z = np.exp(rel[:, 0] + 1j * rel[:, 1])
    R = similarity_matrix(np.column_stack([z.real, z.imag, rel[:, 2], rel[:, 3]]))
    S = similarity_matrix(np.broadcast_to(np.asarray(sim, float), (len(rel), 4)))
    return _sim_params(S @ R)


class MotionIndex(EstimatorFolder):
    """Whole-face trajectories and prosody of a corpus, for speech-driven head motion and blinks.

    Parameters
    ----------
    fps : float           frame rate of the tracks (Hz)
    segment_s : float     length of one picked window (s)
    overlap_s : float     cross-fade between consecutive windows (s)
    top : int             a window is drawn at random among the ``top`` cheapest
    join_weight : float   weight of a pose jump at a join against the prosody mismatch
    weights : (3,)        weights of energy, voicing and pitch in the prosody mismatch

    Attributes
    ----------
    pose_ : np.ndarray [shape=(N, 4), dtype=float32]   :func:`relative_pose` of every frame
    shape_ : np.ndarray [shape=(N, n_shape)]           p, each clip centred on the corpus mean
    app_ : np.ndarray [shape=(N, n_app)]               lambda, likewise
    prosody_ : np.ndarray [shape=(N, 3)]               :func:`prosody` of each clip's sound
    blink_ : np.ndarray [shape=(N,), dtype=bool]       frames inside a blink
    clip_start_, clip_len_ : np.ndarray                rows of each clip
    clip_names_ : list of str
    blinks_per_min_ : float                            the corpus speaker's blink rate
    pose_sd_ : np.ndarray [shape=(4,)]                 spread of the relative pose
    """

    _parameter_constraints = {
        "fps": [Interval(float, 0, None, closed="neither")],
        "segment_s": [Interval(float, 0.2, 3.0)],
        "overlap_s": [Interval(float, 0, None)],
        "top": [Interval(int, 1, 100)],
        "join_weight": [Interval(float, 0, None)],
        "weights": [Items(Interval(float, 0, None), 3)],
    }

    def __init__(self, *, fps=25.0, segment_s=1.0, overlap_s=0.24, top=5, join_weight=1.0,
                 weights=(1.0, 0.5, 0.5)):
        self.fps = fps
        self.segment_s = segment_s
        self.overlap_s = overlap_s
        self.top = top
        self.join_weight = join_weight
        self.weights = weights

    def fit(self, params, landmarks, audio, *, n_shape, converged=None):
        """Index recordings.

        Parameters
        ----------
        params : dict clip -> np.ndarray [shape=(T, 4 + n_shape + n_app)]   tracked parameters
        landmarks : dict clip -> np.ndarray [shape=(T, 68, 2)]              the same, as points
        audio : dict clip -> (samples (n,), sr)                             each clip's sound
        converged : dict clip -> bool (T,), optional   clips with a lost frame are left out

        Returns
        -------
        self
        """
        validate_params(self)
        clips = [c for c in sorted(set(params) & set(landmarks) & set(audio))
                 if converged is None or np.all(converged.get(c, True))]
        if not clips:
            raise InputError("speech.build_motion: no clip has a track, landmarks and sound")
        shape, app, pros, lens = [], [], [], []
        for c in clips:
            P = np.asarray(params[c], float)
            if P.ndim != 2 or P.shape[1] < 4 + n_shape or not np.all(np.isfinite(P)):
                raise InputError(f"speech.build_motion: track of {c} has shape {P.shape} or "
                                 "non-finite values")
            y, sr = audio[c]
            shape.append(P[:, 4:4 + n_shape] - P[:, 4:4 + n_shape].mean(0))
            app.append(P[:, 4 + n_shape:] - P[:, 4 + n_shape:].mean(0))
            pros.append(prosody(y, sr, len(P), fps=self.fps))
            lens.append(len(P))
        grand_s = np.concatenate([np.asarray(params[c], float)[:, 4:4 + n_shape]
                                  for c in clips]).mean(0)
        grand_a = np.concatenate([np.asarray(params[c], float)[:, 4 + n_shape:]
                                  for c in clips]).mean(0)
        self.pose_, self.pose_sd_, self.blink_, n_blinks = recorded_motion(
            params, landmarks, clips, fps=self.fps)
        self.shape_ = (np.concatenate(shape) + grand_s).astype(np.float32)
        self.app_ = (np.concatenate(app) + grand_a).astype(np.float32)
        self.prosody_ = np.concatenate(pros).astype(np.float32)
        self.clip_len_ = np.asarray(lens, np.int64)
        self.clip_start_ = np.r_[0, np.cumsum(lens)[:-1]].astype(np.int64)
        self.clip_names_ = clips
        self.n_shape_ = int(n_shape)
        self.blinks_per_min_ = float(n_blinks / (sum(lens) / self.fps / 60.0))
        return self

    def _check_fitted(self):
        if not hasattr(self, "pose_"):
            raise InputError("MotionIndex is not fitted: call fit() or load()")

    def _windows(self, L, blinks):
        """Start rows of every window of ``L`` frames inside one clip (without a blink when
        ``blinks`` is False) and each row's clip."""
        starts, clip_of = [], []
        for ci, (s, n) in enumerate(zip(self.clip_start_, self.clip_len_)):
            k = np.arange(s, s + n - L + 1)
            starts.append(k)
            clip_of.append(np.full(len(k), ci))
        starts, clip_of = np.concatenate(starts), np.concatenate(clip_of)
        if not blinks:
            cum = np.r_[0, np.cumsum(self.blink_)]
            ok = cum[starts + L] - cum[starts] == 0
            starts, clip_of = starts[ok], clip_of[ok]
        if not len(starts):
            raise InputError("speech.add_motion: no recorded window is long enough")
        return starts, clip_of

    def select(self, target, *, seed=0, blinks=True):
        """Window starts for a target prosody (T, 3): ``(starts (n_seg,), placed_at (n_seg,),
        L, overlap)``, greedy left to right (prosody mismatch + pose jump at the join)."""
        self._check_fitted()
        target = np.asarray(target, np.float32)
        T = len(target)
        L = max(2, int(round(self.segment_s * self.fps)))
        O = min(max(1, int(round(self.overlap_s * self.fps))), L - 1)
        starts, clip_of = self._windows(L, blinks)
        rng = np.random.default_rng(seed)
        w = np.asarray(self.weights, np.float32)
        win = np.lib.stride_tricks.sliding_window_view(self.prosody_, L, axis=0)  # (N-L+1, 3, L)
        win = win[starts]
        joinfeat = self.pose_ / self.pose_sd_.astype(np.float32)
        placed = list(range(0, max(T - O, 1), L - O))
        picks = []
        prev = None
        prev_clip = -1
        for at in placed:
            seg = target[at:at + L]
            m = len(seg)
            diff = win[:, :, :m] - seg.T[None]
            cost = np.einsum("nfl,f->n", diff ** 2, w) / m
            if prev is not None:  # the overlap frames of the previous pick against these
                a = joinfeat[prev + L - O:prev + L]
                b = joinfeat[starts[:, None] + np.arange(O)[None]]
                cost = cost + self.join_weight * ((b - a[None]) ** 2).mean(axis=(1, 2))
                cost[clip_of == prev_clip] = np.inf   # never the same recording twice in a row
            k = min(self.top, int(np.isfinite(cost).sum()))
            best = np.argpartition(cost, k - 1)[:k]
            j = int(rng.choice(best))
            prev, prev_clip = int(starts[j]), int(clip_of[j])
            picks.append(prev)
        return np.asarray(picks), np.asarray(placed), L, O

    def synthesize(self, target, *, seed=0, blinks=True):
        """Motion for a target prosody (T, 3) (:func:`prosody` of the sound to be played).

        Returns
        -------
        dict with ``pose`` (T, 4) relative poses, ``shape`` (T, n_shape), ``app`` (T, n_app),
        ``blink`` (T,) bool, ``sources`` [(clip, first frame, placed at frame), ...].
        """
        picks, placed, L, O = self.select(target, seed=seed, blinks=blinks)
        T = len(target)
        parts = {"pose": self.pose_, "shape": self.shape_, "app": self.app_,
                 "blink": self.blink_.astype(np.float32)}
        acc = {k: np.zeros((T,) + v.shape[1:]) for k, v in parts.items()}
        wsum = np.zeros(T)
        ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(O) + 1) / (O + 1))  # raised cosine
        for i, (src, at) in enumerate(zip(picks, placed)):
            n = min(L, T - at)
            wt = np.ones(L)
            if i > 0:
                wt[:O] = ramp
            if i < len(picks) - 1:
                wt[L - O:] = ramp[::-1]
            wt = wt[:n]
            for k, v in parts.items():
                acc[k][at:at + n] += wt.reshape((-1,) + (1,) * (v.ndim - 1)) * v[src:src + n]
            wsum[at:at + n] += wt
        wsum = np.maximum(wsum, 1e-9)
        out = {k: v / wsum.reshape((-1,) + (1,) * (v.ndim - 1)) for k, v in acc.items()}
        out["blink"] = out["blink"] > 0.5
        clip_of = np.searchsorted(self.clip_start_, picks, side="right") - 1
        out["sources"] = [(self.clip_names_[c], int(s - self.clip_start_[c]), int(a))
                          for c, s, a in zip(clip_of, picks, placed)]
        return out

    # --- persistence (no pickle) ----------------------------------------------------------
    model_kind = "motion_index"
    format_version = 2  # 2: the runtime's model layer (1: motion.json + motion.npz)
    _ARRAYS = ("pose_", "shape_", "app_", "prosody_", "blink_", "clip_start_", "clip_len_",
               "pose_sd_")
    _PARAMS = tuple(_parameter_constraints)

    def _fields(self):
        return {"clip_names": self.clip_names_, "n_shape": self.n_shape_,
                "blinks_per_min": self.blinks_per_min_}

    def _set_fields(self, m):
        self.clip_names_, self.n_shape_ = m.field("clip_names", list), m.field("n_shape", int)
        self.blinks_per_min_ = m.field("blinks_per_min", float)


def apply_motion(params, motion, projectors, *, gain=1.0, n_shape):
    """Put a motion's pose and upper face onto parameters whose mouth comes from elsewhere.

    Parameters
    ----------
    params : np.ndarray [shape=(T, 4 + n_shape + n_app)]
    motion : dict   :meth:`MotionIndex.synthesize` output (at least T frames)
    projectors : (Ms, Ma)   :func:`region_weights` of the model
    gain : float    head motion: relative pose scaled by ``gain`` (0: the input's pose)

    Returns
    -------
    np.ndarray [shape=(T, 4 + n_shape + n_app)]
    """
    params = np.asarray(params, float)
    T = len(params)
    Ms, Ma = projectors
    p, lam = params[:, 4:4 + n_shape], params[:, 4 + n_shape:]
    out = np.empty_like(params)
    out[:, :4] = compose_pose(params[:, :4], motion["pose"][:T], gain)
    out[:, 4:4 + n_shape] = p - p @ Ms + motion["shape"][:T] @ Ms
    out[:, 4 + n_shape:] = lam - lam @ Ma + motion["app"][:T] @ Ma
    return out

"""Unit selection: AAM parameter trajectories for a phone sequence from real phone instances.

:class:`UnitIndex` indexes every phone instance of an aligned, tracked corpus with its left and
right context phones and learns the visual similarity of phones (:mod:`.similarity`). For each
target phone :meth:`UnitIndex.synthesize` picks the ``k`` instances of that phone whose contexts
are visually most similar to the target's (and whose durations are closest), warps each to the
target duration, averages them and cross-fades neighbouring phones over ``smoothing`` seconds
around each join. Everything per frame is vectorised (one gather and one weighted sum for the
whole utterance), so synthesis runs far faster than real time.

The mouth is the average of the ``k`` instances; the rest of the face (head pose, brows, eyes and
their blinks) cannot be averaged without going still, so :meth:`UnitIndex.motion_path` picks *one*
recording per run of phones by dynamic programming (Hunt & Black's unit selection: a run starts
on one of a phone's selected instances and may carry its recording on, in real time, over the
next phones; the selection costs, a cost per carried phone and the pose jump at each join
between runs), and :meth:`UnitIndex.synthesize` carries those recordings' whole-face
trajectories, cross-faded between runs like the mouth, onto the output.
"""

from __future__ import annotations

import numpy as np

from facegraph.nodes.speech.motion import apply_motion, recorded_motion, region_weights
from facegraph.runtime import InputError
from facegraph.runtime.models import EstimatorFolder

from ..constraints import Interval, validate_params

from . import similarity as sim
from .phones import PHONE_INDEX, PHONES, check_track

# Visual back-off for a phone with no instance, nearest first (place of articulation, lip
# rounding and opening; the classic viseme groupings). Only used when the learned similarity
# cannot help because the phone never occurs in the corpus.
BACKOFF = {
    "AA": "AH AO AE", "AE": "EH AH AA", "AH": "AA AE EH", "AO": "AA OW AH", "AW": "AA AO OW",
    "AY": "AA AE EY", "B": "P M", "CH": "JH SH S T", "D": "T N Z", "DH": "TH D Z",
    "EH": "AE EY IH", "ER": "R AH UH", "EY": "EH IH IY", "F": "V", "G": "K NG", "HH": "AH EH",
    "IH": "IY EH EY", "IY": "IH EY", "JH": "CH ZH SH Z", "K": "G NG", "L": "N D T", "M": "B P",
    "N": "D T L", "NG": "N K G", "OW": "UW AO UH", "OY": "AO OW IY", "P": "B M", "R": "ER W",
    "S": "Z T", "SH": "CH ZH JH S", "T": "D N S", "TH": "DH T", "UH": "UW OW", "UW": "UH OW W",
    "V": "F", "W": "UW R", "Y": "IY IH", "Z": "S D", "ZH": "SH JH CH Z", "SIL": "SP M",
    "SP": "SIL M",
}
FALLBACK = ("AH", "SIL")   # last resort for any phone


# iBUG 68-point scheme: the outer and inner lip contours, and the chin
MOUTH_POINTS = tuple(range(48, 68))
CHIN_POINTS = (6, 7, 8, 9, 10)


def mouth_feature_map(shape_modes, n_app=0, app_sd=None, *, points=MOUTH_POINTS + CHIN_POINTS,
                      n_app_features=3, app_weight=0.5):
    """Visual features for phone similarity: the lip and chin landmark displacements.

    Parameters
    ----------
    shape_modes : np.ndarray [shape=(n_shape, 2 * n_points)]
        Orthonormal shape modes (interleaved x, y); needs the 68-point iBUG layout.
    n_app : int
        Appearance parameters after the shape ones in a frame (columns kept at 0 except the
        first ``n_app_features``, scaled to the lip-feature spread: teeth and tongue).
    app_sd : np.ndarray [shape=(n_app,)], optional

    Returns
    -------
    np.ndarray [shape=(n_shape + n_app, 2 * len(points) + n_app_features)]
        ``[p, lambda] @ map`` gives the reference-frame displacement (pixels) of the points
        from the mean shape, then the weighted appearance parameters.
    """
    modes = np.asarray(shape_modes, float)
    n_shape = modes.shape[0]
    if modes.shape[1] != 136:
        raise InputError("mouth_feature_map needs a 68-point model")
    cols = np.ravel([[2 * i, 2 * i + 1] for i in points])
    shape_part = modes[:, cols]                                    # (n_shape, 2 * points)
    na = min(n_app_features, n_app)
    out = np.zeros((n_shape + n_app, shape_part.shape[1] + na))
    out[:n_shape, :shape_part.shape[1]] = shape_part
    if na:
        sd = np.asarray(app_sd, float)[:na] if app_sd is not None else np.ones(na)
        # one appearance sd counts like the mean per-coordinate spread of the lip points
        out[n_shape + np.arange(na), shape_part.shape[1] + np.arange(na)] = app_weight / sd
    return out


def _instances(track, n_frames, converged, W, fps):
    """``(phone id, start_s, end_s, context ids (2 W,))`` of every usable phone of a PhoneTrack
    over a clip of ``n_frames``: non-empty, starting inside the clip, and (with ``converged``,
    a bool array per frame) on converged frames only. The context is the W phones before
    (nearest first) and the W after, silence past the ends."""
    ids = np.array([PHONE_INDEX[p] for p in track["phone"]], dtype=int)
    t0 = np.asarray(track["start_s"], float)
    t1 = np.asarray(track["end_s"], float)
    pad = np.full(W, PHONE_INDEX["SIL"])
    padded = np.concatenate([pad, ids, pad])
    for j in range(len(ids)):
        if t1[j] <= t0[j] or t0[j] * fps > n_frames - 1:
            continue
        if converged is not None:
            f0, f1 = int(t0[j] * fps), int(np.ceil(t1[j] * fps)) + 1
            if not np.all(np.asarray(converged)[f0:min(f1, len(converged))]):
                continue
        left = padded[W + j - np.arange(1, W + 1)]
        right = padded[W + j + np.arange(1, W + 1)]
        yield ids[j], t0[j], t1[j], np.concatenate([left, right])


def _overlap_add(frame, values, w, T):
    """Weighted average per output frame of ``values`` (n_pairs, D) landing on ``frame``
    (n_pairs,) with weights ``w``: (T, D). Frames nothing covers (gaps) take the nearest
    covered frame's value."""
    acc = np.zeros((T, values.shape[1]))
    wsum = np.zeros(T)
    np.add.at(acc, frame, values * w[:, None])
    np.add.at(wsum, frame, w)
    empty = wsum <= 0
    if np.any(empty):
        idx = np.flatnonzero(~empty)
        near = idx[np.clip(np.searchsorted(idx, np.flatnonzero(empty)), 0, len(idx) - 1)]
        acc[empty], wsum[empty] = acc[near], wsum[near]
    return acc / wsum[:, None]


def _pairs(ts, te, h, fps, frames, n_total):
    """``(phone, frame, weight)`` pairs: every output frame in ``frames`` = [f0, f1) within
    ``[ts - h, te + h]`` of a phone, weighted 1 inside the phone and by a raised cosine to 0
    over ``h`` outside (the cross-fade); ``h = 0``: each frame from the phone it falls in."""
    f0, f1 = frames
    lo = np.maximum(np.ceil((ts - h) * fps - 1e-9).astype(int), f0)
    hi = np.minimum(np.floor((te + h) * fps - 1e-9).astype(int) + 1, f1)
    cnt = np.maximum(hi - lo, 0)
    phone = np.repeat(np.arange(len(ts)), cnt)
    frame = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)
    t = frame / fps
    ps, pe = ts[phone], te[phone]
    outside = np.maximum(ps - t, 0) + np.maximum(t - pe, 0)
    if h == 0:
        w = ((t >= ps) & (t < pe)).astype(float)
        w[(frame == n_total - 1) & (t >= pe)] = 1.0
    else:
        w = np.where(outside <= 0, 1.0, 0.5 * (1 + np.cos(np.pi * np.minimum(outside / h, 1))))
    return phone, frame, w


class UnitIndex(EstimatorFolder):
    """An index of phone instances with contexts over a tracked, aligned corpus.

    Parameters
    ----------
    max_context : int
        Context phones stored on each side (synthesis may use fewer).
    n_shape_features, n_app_features : int or None
        Leading shape / appearance parameters (each divided by its standard deviation) used as
        the visual features for similarity; ``None``: all shape, 0 appearance.
    app_weight : float
        Weight of the appearance features against the shape features.
    fps : float
        Frame rate of the tracks (Hz).
    centre_clips : bool
        Subtract each clip's mean parameters and add the corpus mean: per-recording offsets
        (head pose, lighting) then do not step at the joins between instances from different
        clips (on GRID s1 held-out clips this raises ``unitsel_corr`` from 0.51 to 0.69).
    random_state : int
        Seed for the instance sampling of the similarity.

    Attributes
    ----------
    frames_ : np.ndarray [shape=(N, n_shape + n_app), dtype=float32]
        Shape and appearance parameters of every corpus frame, clips concatenated.
    clip_names_, clip_start_, clip_len_ : clip name, first row in ``frames_``, frame count.
    inst_phone_ : np.ndarray [shape=(M,), dtype=int]   phone index (:data:`~.phones.PHONES`)
    inst_clip_ : np.ndarray [shape=(M,), dtype=int]    clip index
    inst_t0_, inst_t1_ : np.ndarray [shape=(M,)]       start and end (s) within the clip
    inst_ctx_ : np.ndarray [shape=(M, 2 * max_context), dtype=int]
        Phone indices of the left context (nearest first) then the right context (nearest
        first); utterance ends pad with ``SIL``.
    distance_, similarity_ : np.ndarray [shape=(P, P)]  phone distance and 0..1 similarity
    counts_ : np.ndarray [shape=(P,)]                   instances per phone
    n_shape_, n_app_ : int
    default_similarity_ : np.ndarray [shape=(4,)]
    pose_ : np.ndarray [shape=(N, 4), dtype=float32]
        Every frame's similarity relative to its clip's mean pose
        (:func:`~facegraph.nodes.speech.motion.relative_pose`); ``pose_sd_`` its spread (4,).
    blink_ : np.ndarray [shape=(N,), dtype=bool]   frames inside a blink (from the landmarks)
    upper_shape_, upper_app_ : np.ndarray
        Projectors onto the upper face (:func:`~facegraph.nodes.speech.motion.region_weights`;
        (0, 0) when not given): what the whole-face trajectories replace.
    """

    _parameter_constraints = {
        "max_context": [Interval(int, 0, 5)],
        "n_shape_features": [Interval(int, 0, None), None],
        "n_app_features": [Interval(int, 0, None), None],
        "app_weight": [Interval(float, 0, None)],
        "fps": [Interval(float, 0, None, closed="neither")],
        "centre_clips": [bool],
        "random_state": [Interval(int, 0, 2**32 - 1)],  # what np.random.RandomState takes
    }

    def __init__(self, *, max_context=2, n_shape_features=None, n_app_features=5,
                 app_weight=0.5, fps=25.0, centre_clips=True, random_state=0):
        self.max_context = max_context
        self.n_shape_features = n_shape_features
        self.n_app_features = n_app_features
        self.app_weight = app_weight
        self.fps = fps
        self.centre_clips = centre_clips
        self.random_state = random_state

    # --- fitting -----------------------------------------------------------------------
    def fit(self, params, phones, *, n_shape, shape_sd=None, app_sd=None,
            default_similarity=None, converged=None, feature_map=None, landmarks=None,
            projectors=None, progress=None):
        """Index the instances of ``phones`` over the trajectories ``params``.

        Parameters
        ----------
        params : dict clip -> np.ndarray [shape=(T, 4 + n_shape + n_app)]
            Tracked AAM parameters at ``fps``.
        phones : dict clip -> PhoneTrack
            Alignments; only clips in both dicts are used.
        n_shape : int
        shape_sd, app_sd : np.ndarray, optional
            Standard deviations of the parameters (feature scaling).
        default_similarity : np.ndarray [shape=(4,)], optional
            Written into the similarity columns of synthesised trajectories (default: the mean
            over the corpus).
        converged : dict clip -> bool array (T,), optional
            Instances touching a frame that did not converge are left out.
        feature_map : np.ndarray [shape=(n_shape + n_app, F)], optional
            Linear map from a frame's (p, lambda) to its visual features (e.g.
            :func:`mouth_feature_map`: the lip landmarks); default: the leading parameters
            divided by their standard deviations (see the class parameters).
        landmarks : dict clip -> np.ndarray [shape=(T, 68, 2)], optional
            The tracks as points, for the blinks (none marked without).
        projectors : (Ms, Ma), optional
            Upper-face projectors of the model (:func:`~facegraph.nodes.speech.motion.
            region_weights`); without them synthesis carries no whole-face trajectory.

        Returns
        -------
        self
        """
        validate_params(self)
        clips = sorted(set(params) & set(phones))
        if not clips:
            raise InputError("text.build_units: no clip has both a track and an alignment")
        W = self.max_context
        frames, starts, lens = [], [], []
        inst = []   # (phone, clip, t0, t1, context) of every usable instance
        row = 0
        for ci, name in enumerate(clips):
            P = np.asarray(params[name], dtype=np.float64)
            if P.ndim != 2 or P.shape[1] < 4 + n_shape or not np.all(np.isfinite(P)):
                raise InputError(f"text.build_units: track of {name} has shape {P.shape} or "
                                 "non-finite values")
            frames.append(P[:, 4:])
            starts.append(row)
            lens.append(len(P))
            row += len(P)
            ok = converged.get(name) if converged is not None else None
            inst += [(ph, ci, t0, t1, ctx) for ph, t0, t1, ctx in _instances(
                phones[name], len(P), ok, W, self.fps)]
        if not inst:
            raise InputError("text.build_units: the alignments hold no usable phone instance")
        self.clip_names_ = clips
        if self.centre_clips:
            grand = np.concatenate(frames).mean(axis=0)
            frames = [f - f.mean(axis=0) + grand for f in frames]
        self.frames_ = np.concatenate(frames).astype(np.float32)
        self._index_whole_face(params, landmarks, projectors, default_similarity)
        self.clip_start_ = np.asarray(starts, dtype=np.int64)
        self.clip_len_ = np.asarray(lens, dtype=np.int64)
        ip, ic, it0, it1, ictx = zip(*inst)
        self.inst_phone_ = np.asarray(ip, dtype=np.int64)
        self.inst_clip_ = np.asarray(ic, dtype=np.int64)
        self.inst_t0_ = np.asarray(it0, dtype=float)
        self.inst_t1_ = np.asarray(it1, dtype=float)
        self.inst_ctx_ = np.asarray(ictx, dtype=np.int64).reshape(len(ip), 2 * W)
        self.n_shape_ = int(n_shape)
        self.n_app_ = int(self.frames_.shape[1] - n_shape)
        self.feature_scale_ = self._feature_scale(shape_sd, app_sd)
        self.feature_map_ = (np.zeros((0, 0), np.float32) if feature_map is None
                             else np.asarray(feature_map, np.float32))
        if self.feature_map_.size and self.feature_map_.shape[0] != self.frames_.shape[1]:
            raise InputError(f"text.build_units: feature_map has {self.feature_map_.shape[0]} "
                             f"rows, the tracks {self.frames_.shape[1]} parameters")
        self._fit_similarity(progress)
        self.articulation_ = np.float64(1.0)   # until fit_articulation
        return self

    def _index_whole_face(self, params, landmarks, projectors, default_similarity):
        """``pose_``, ``pose_sd_``, ``blink_``, the upper-face projectors and
        ``default_similarity_`` (the corpus mean unless given) of the clips."""
        sims = np.concatenate([np.asarray(params[c], float)[:, :4] for c in self.clip_names_])
        self.default_similarity_ = (sims.mean(0) if default_similarity is None else
                                    np.asarray(default_similarity, float).reshape(4))
        self.pose_, self.pose_sd_, self.blink_, _ = recorded_motion(
            params, landmarks, self.clip_names_, fps=self.fps)
        Ms, Ma = projectors if projectors is not None else (np.zeros((0, 0)), np.zeros((0, 0)))
        self.upper_shape_ = np.asarray(Ms, np.float32)
        self.upper_app_ = np.asarray(Ma, np.float32)

    def _feature_scale(self, shape_sd, app_sd):
        """Per-column weights of ``frames_`` for the visual features (0 = unused)."""
        ns = self.n_shape_ if self.n_shape_features is None else min(self.n_shape_features,
                                                                      self.n_shape_)
        na = min(self.n_app_features or 0, self.n_app_)
        sd = self.frames_.std(axis=0) + 1e-9
        if shape_sd is not None:
            sd[:self.n_shape_] = np.asarray(shape_sd, float)[:self.n_shape_] + 1e-9
        if app_sd is not None and self.n_app_:
            sd[self.n_shape_:] = np.asarray(app_sd, float)[:self.n_app_] + 1e-9
        w = np.zeros(self.frames_.shape[1])
        w[:ns] = 1.0 / sd[:ns]
        w[self.n_shape_:self.n_shape_ + na] = self.app_weight / sd[self.n_shape_:
                                                                   self.n_shape_ + na]
        return w

    def features(self, clip_index):
        """Visual features of one clip, float32 (T, D_used)."""
        s, n = self.clip_start_[clip_index], self.clip_len_[clip_index]
        return self._features_of(self.frames_[s:s + n])

    def _fit_similarity(self, progress=None):
        """Context trajectories of every instance, then phone distances and visemes."""
        m = len(self.inst_phone_)
        traj = None
        # neighbours' times: an instance's left neighbour starts where the previous instance
        # of the same clip starts (instances are in clip and time order); ends pad by 0.1 s
        t_left = np.empty(m)
        t_right = np.empty(m)
        same_prev = np.r_[False, self.inst_clip_[1:] == self.inst_clip_[:-1]]
        same_next = np.r_[self.inst_clip_[:-1] == self.inst_clip_[1:], False]
        t_left[:] = self.inst_t0_ - 0.1
        t_left[same_prev] = self.inst_t0_[np.flatnonzero(same_prev) - 1]
        t_right[:] = self.inst_t1_ + 0.1
        t_right[same_next] = self.inst_t1_[np.flatnonzero(same_next) + 1]
        for ci in range(len(self.clip_names_)):
            sel = np.flatnonzero(self.inst_clip_ == ci)
            if not len(sel):
                continue
            f = self.features(ci)
            tr = sim.normalised_trajectories(f, t_left[sel], self.inst_t0_[sel],
                                             self.inst_t1_[sel], t_right[sel], fps=self.fps)
            if traj is None:
                traj = np.zeros((m,) + tr.shape[1:], np.float32)
            traj[sel] = tr
        self.distance_, self.raw_distance_, self.counts_ = sim.phone_distances(
            traj, self.inst_phone_, random_state=self.random_state)
        self.similarity_ = sim.similarity_from_distance(self.distance_)

    # --- querying ----------------------------------------------------------------------
    def fit_articulation(self, phones, clips=None, *, k=12, context=1, smoothing=0.1,
                         n_clips=40):
        """Fit ``articulation_``: how much to scale synthesised deviations so the lips move as
        much as the recorded ones (averaging ``k`` instances shrinks them).

        Each of ``n_clips`` indexed clips (evenly spread) is synthesised from its own phones
        with its own instances excluded (as if unseen); the gain is the ratio of the recorded
        to the synthesised standard deviation of the inner-lip gap (with the lip feature map of
        :func:`mouth_feature_map`; otherwise of all visual features), summed over clips,
        clipped to [1, 2]. On GRID s1 (40 training clips kept out of the index) it moved the
        unseen clips' mouth-opening ratio from 0.86 to about 1 at the same correlation.

        Parameters
        ----------
        phones : dict clip -> PhoneTrack   the alignments the index was fitted on
        clips : list of str, optional      which clips (default: all indexed ones)

        Returns
        -------
        self
        """
        self._check_fitted()
        names = [c for c in (clips or self.clip_names_) if c in phones and c in self.clip_names_]
        names = [names[i] for i in np.unique(np.linspace(0, len(names) - 1, n_clips).round()
                                              .astype(int))] if len(names) > n_clips else names
        real_sd, synth_sd = 0.0, 0.0
        for c in names:
            ci = self.clip_names_.index(c)
            p, _ = self.synthesize(phones[c], k=k, context=context, smoothing=smoothing,
                                   articulation=1.0, exclude_clip=ci)
            real = self._opening(self.features(ci))
            n = min(len(real), len(p))
            real_sd += real[:n].std(0).sum()
            synth_sd += self._opening(self._features_of(p[:n, 4:])).std(0).sum()
        self.articulation_ = np.float64(np.clip(real_sd / max(synth_sd, 1e-9), 1.0, 2.0)
                                        if names else 1.0)
        return self

    def _opening(self, feats):
        """Inner-lip gap displacement (T, 1) from the lip features of :func:`mouth_feature_map`
        (the y of points 61-63 against 67-65; the mean shape cancels in a deviation), or the
        features themselves without that map."""
        if not getattr(self, "feature_map_", np.zeros((0, 0))).size:
            return feats
        col = {p: 2 * MOUTH_POINTS.index(p) + 1 for p in (61, 62, 63, 65, 66, 67)}
        lower = feats[:, [col[67], col[66], col[65]]]
        upper = feats[:, [col[61], col[62], col[63]]]
        return (lower - upper).mean(1, keepdims=True)

    def _features_of(self, body):
        """Visual features of parameter rows ``body`` (T, n_shape + n_app), as :meth:`features`."""
        body = np.asarray(body, np.float32)
        if getattr(self, "feature_map_", np.zeros((0, 0))).size:
            return body @ self.feature_map_
        used = self.feature_scale_ > 0
        return body[:, used] * self.feature_scale_[used]

    def _check_fitted(self):
        if not hasattr(self, "frames_"):
            raise InputError("UnitIndex is not fitted: call fit() or load()")

    def present(self, phone):
        """True when ``phone`` has instances in the index."""
        return self.counts_[PHONE_INDEX[phone]] > 0

    def backoff(self, phone):
        """The phone used for ``phone``: itself when present, else the nearest present one."""
        if self.present(phone):
            return phone
        for q in BACKOFF.get(phone, "").split() + list(FALLBACK):
            if self.present(q):
                return q
        return PHONES[int(np.argmax(self.counts_))]

    def _context_similarity(self):
        """Similarity with NaN rows (absent or rare phones) taken from the first phone of the
        back-off list that has a row."""
        s = np.array(self.similarity_, float)
        has_row = np.isfinite(np.diag(s))
        for i, p in enumerate(PHONES):
            if not has_row[i]:
                for q in BACKOFF.get(p, "").split() + list(FALLBACK):
                    j = PHONE_INDEX[q]
                    if has_row[j]:
                        s[i, :] = s[j, :]
                        s[:, i] = s[:, j]
                        s[i, i] = 1.0
                        break
        return np.nan_to_num(s, nan=0.0)

    def select(self, phone_ids, durations, *, which=None, k=12, context=1,
               duration_weight=0.2, decay=0.5, exclude_clip=None, return_cost=False):
        """The ``k`` best instances for each target phone.

        Parameters
        ----------
        phone_ids : np.ndarray [shape=(n,), dtype=int]   target phones (after back-off)
        durations : np.ndarray [shape=(n,)]              target durations (s)
        which : np.ndarray of int, optional   select for these targets only (contexts still
                                              come from the whole sequence); default all
        k : int
        context : int            context phones compared on each side (<= max_context)
        duration_weight : float  weight of ``|log(d_instance / d_target)|`` in the cost
        decay : float            weight of the context phone ``w`` steps away is decay**(w-1)
        exclude_clip : int, optional   never pick instances of this clip (synthesising a clip
                                       of the index as if it were unseen)

        return_cost : bool       also return each pick's selection cost

        Returns
        -------
        np.ndarray [shape=(len(which), k), dtype=int]
            Instance indices, cheapest first (a phone with fewer than ``k`` instances repeats
            its best ones); with ``return_cost``, ``(indices, costs)`` of that shape.
        """
        self._check_fitted()
        W = self.max_context
        context = int(min(max(context, 0), W))
        s = self._context_similarity()
        which = np.arange(len(phone_ids)) if which is None else np.asarray(which, int)
        pad = np.full(W, PHONE_INDEX["SIL"])
        padded = np.concatenate([pad, phone_ids, pad])
        out = np.zeros((len(which), k), dtype=np.int64)
        out_cost = np.zeros((len(which), k))
        inst_dur = self.inst_t1_ - self.inst_t0_
        order = np.argsort(self.inst_phone_, kind="stable")
        bounds = np.searchsorted(self.inst_phone_[order], np.arange(len(PHONES) + 1))
        weights = decay ** np.arange(context)
        for row, i in enumerate(which):
            cand = order[bounds[phone_ids[i]]:bounds[phone_ids[i] + 1]]
            if exclude_clip is not None:
                other = cand[self.inst_clip_[cand] != exclude_clip]
                cand = other if len(other) else cand
            cost = duration_weight * np.abs(np.log(np.maximum(inst_dur[cand], 1e-3)
                                                    / max(durations[i], 1e-3)))
            if context:
                left = padded[W + i - np.arange(1, context + 1)]
                right = padded[W + i + np.arange(1, context + 1)]
                ctx = self.inst_ctx_[cand]
                cost = cost + ((1 - s[left[None, :], ctx[:, :context]]) * weights).sum(1)
                cost = cost + ((1 - s[right[None, :], ctx[:, W:W + context]]) * weights).sum(1)
            if len(cand) > k:
                keep = np.argpartition(cost, k - 1)[:k]
                keep = keep[np.argsort(cost[keep], kind="stable")]
            else:
                keep = np.resize(np.argsort(cost, kind="stable"), k)
            out[row], out_cost[row] = cand[keep], cost[keep]
        return (out, out_cost) if return_cost else out

    def motion_path(self, track, *, k=12, context=1, duration_weight=0.2, seed=0, blinks=True,
                    break_cost=0.5, join_weight=1.0, carry_cost=0.45, jitter=0.3,
                    exclude_clip=None):
        """One instance per target phone whose recording the whole face (pose, brows, eyes,
        blinks) is taken from: runs of one recording played in real time over several phones.

        A Viterbi search over the phones. A phone's states are its ``k`` selected instances
        (:meth:`select`; their selection cost plus seeded uniform noise of ``jitter``: another
        seed, another performance) and, for each state of the phone before, the *carry* of its
        run: the same recording played on in real time (the instance it reaches at the phone's
        middle; ``carry_cost`` a phone, and only while the recording lasts and is tracked). A
        join between runs costs ``break_cost`` plus ``join_weight`` times the mean squared jump
        of the relative pose (in standard deviations) from where the run left its recording to
        the new instance's start; a selected instance its predecessor's run reaches anyway
        continues the run for free. Runs start only on selected instances, so each begins on a
        phone that suits the target's; carried, a run lasts as long as a person holds a head
        movement (picking among the selected instances alone made runs of ~0.25 s: a jittery
        head). ``blinks=False`` avoids instances with a blink in them (when a phone has
        another).

        Returns
        -------
        np.ndarray [shape=(n_phones,), dtype=int]   instance indices (for ``synthesize(path=)``)
        """
        self._check_fitted()
        ids, ts, te = self._targets(track)
        sel, cost = self.select(ids, te - ts, k=k, context=context, exclude_clip=exclude_clip,
                                duration_weight=duration_weight, return_cost=True)
        cost = cost + jitter * np.random.default_rng(seed).random(cost.shape)
        clip_of, t0 = self.inst_clip_, self.inst_t0_
        cum = np.r_[0, np.cumsum(self.blink_)]

        def blinky(inst, a, b):   # a blink between recording times a and b (s)?
            rec = clip_of[inst]
            return cum[self._frame(rec, b) + 1] - cum[self._frame(rec, a)] > 0

        if not blinks:
            cost = cost + 1e3 * blinky(sel, t0[sel], self.inst_t1_[sel])
        feat = self.pose_ / self.pose_sd_.astype(np.float32)
        # a state: its instance, its run's offset (recording time - target time), its cost
        inst, off, acc = sel[0], t0[sel[0]] - ts[0], cost[0]
        insts, back = [inst], []
        for i in range(1, len(ids)):
            carry, ok = self._carry(inst, off, ts[i], te[i])
            c_acc = acc + np.where(ok, carry_cost, np.inf)
            if not blinks:
                c_acc = c_acc + 1e3 * blinky(carry, off + ts[i], off + te[i])
            b = sel[i]
            left = self._frame(clip_of[inst], off + te[i - 1])        # where the runs leave
            jump = ((feat[self._frame(clip_of[b], t0[b])][None] - feat[left][:, None]) ** 2
                    ).mean(-1)                                        # (states, k)
            on = (carry[:, None] == b[None]) & ok[:, None]
            total = acc[:, None] + np.where(on, 0.0, break_cost + join_weight * jump)
            j = np.argmin(total, axis=0)
            cols = np.arange(len(b))
            s_off = np.where(on[j, cols], off[j], t0[b] - ts[i])
            back.append(np.r_[j, np.arange(len(inst))])
            inst, off = np.r_[b, carry], np.r_[s_off, off]
            acc = np.r_[total[j, cols] + cost[i], c_acc]
            insts.append(inst)
        state = int(np.argmin(acc))
        path = [insts[-1][state]]
        for i in range(len(back) - 1, -1, -1):
            state = int(back[i][state])
            path.append(insts[i][state])
        return np.asarray(path[::-1], np.int64)

    def _frame(self, rec, t):
        """Global frame indices of times ``t`` (s) in recordings ``rec`` (held at their ends)."""
        return self.clip_start_[rec] + np.clip(np.round(t * self.fps).astype(np.int64), 0,
                                               self.clip_len_[rec] - 1)

    def _carry(self, inst, off, ts, te):
        """Where runs now at instances ``inst`` with offsets ``off`` (recording - target time,
        s) get to over the target phone ``[ts, te]``: the instance of the same recording whose
        span holds the run's time at the phone's middle (within a frame), and whether it can
        (the recording lasts to the phone's end and has an instance there, i.e. is tracked)."""
        rec = self.inst_clip_[inst]
        pos = off + (ts + te) / 2
        span = self.clip_len_.max() / self.fps + 1.0     # recordings apart on one time axis
        key = self.inst_clip_ * span + self.inst_t0_
        j = np.searchsorted(key, rec * span + pos + 1.0 / self.fps, side="right") - 1
        j = np.maximum(j, 0)
        ok = ((self.inst_clip_[j] == rec) & (self.inst_t1_[j] + 1.0 / self.fps >= pos)
              & (off + te <= (self.clip_len_[rec] - 1) / self.fps))
        return np.where(ok, j, inst), ok

    def runs(self, track, path):
        """The first phone of each phone's run in ``path`` (:meth:`motion_path`): a pick
        continues its predecessor's run when it is the instance that run reaches
        (:meth:`_carry`); the whole face plays each run's recording in real time.

        Returns
        -------
        np.ndarray [shape=(n_phones,), dtype=int]
        """
        _, ts, te = self._targets(track)
        return self._runs(np.asarray(path, np.int64), ts, te)

    def _runs(self, path, ts, te):
        first = np.zeros(len(path), np.int64)
        off = self.inst_t0_[path[0]] - ts[0]
        for i in range(1, len(path)):
            carry, ok = self._carry(path[i - 1:i], np.array([off]), ts[i], te[i])
            if ok[0] and carry[0] == path[i]:
                first[i] = first[i - 1]
            else:
                first[i], off = i, self.inst_t0_[path[i]] - ts[i]
        return first

    def _targets(self, track):
        """Target phone ids (after back-off), start and end times of a PhoneTrack."""
        check_track(track)
        if not track["phone"]:
            raise InputError("text.unit_select: the phone track is empty")
        ids = np.array([PHONE_INDEX[self.backoff(p)] for p in track["phone"]], dtype=np.int64)
        return ids, np.asarray(track["start_s"], float), np.asarray(track["end_s"], float)

    def synthesize(self, track, *, k=12, context=1, smoothing=0.1, duration_weight=0.2,
                   frame_range=None, articulation=None, exclude_clip=None, path=None,
                   motion=1.0):
        """AAM parameters for a PhoneTrack at the index's frame rate.

        Parameters
        ----------
        track : dict
            PhoneTrack (times in s). Phones absent from the index back off (:meth:`backoff`).
        k : int                 instances averaged per phone
        context : int           context phones compared on each side
        smoothing : float       cross-fade half-width around each join (s); 0: hard joins
        duration_weight : float see :meth:`select`
        frame_range : (int, int), optional
            Output frames ``[f0, f1)`` only (long text in pieces); default all.
        articulation : float, optional
            Deviations from the corpus mean are scaled by this (averaging ``k`` instances
            shrinks them); default the index's ``articulation_`` fitted on its own clips
            (:meth:`fit_articulation`), 1 when not fitted.
        exclude_clip : int, optional   see :meth:`select`
        path : np.ndarray [shape=(n_phones,), dtype=int], optional
            :meth:`motion_path` of the same track: the head pose, brows and eyes come from
            these instances' recordings (warped and cross-faded as the mouth is), the mouth
            stays the average. Default: the mean pose and the averaged upper face.
        motion : float          head-motion gain with ``path`` (0: the mean pose)

        Returns
        -------
        params : np.ndarray [shape=(T, 4 + n_shape + n_app)]
            Frame ``f`` is at ``f / fps`` s; similarity columns are ``default_similarity_``
            (composed with the recorded relative pose with ``path``).
        report : dict
            ``backoff``: {phone: used phone} for phones with no instance; ``n_frames``.
        """
        self._check_fitted()
        if k < 1:
            raise InputError("text.unit_select: k must be >= 1")
        fps = self.fps
        ids, ts, te = self._targets(track)
        report = {"backoff": {p: PHONES[i] for p, i in zip(track["phone"], ids)
                              if p != PHONES[i]}}
        if path is not None and (len(path) != len(ids) or not self.upper_shape_.size):
            raise InputError("text.unit_select: the motion path does not fit the phones, or "
                             "the unit index has no upper-face projectors (rebuild it)")
        n_total = int(np.ceil(te[-1] * fps))
        f0, f1 = (0, n_total) if frame_range is None else (max(0, frame_range[0]),
                                                          min(n_total, frame_range[1]))
        report["n_frames"] = n_total
        h = max(float(smoothing), 0.0)
        # which phones touch the requested frames (with their cross-fade margins)
        t_lo, t_hi = f0 / fps - h, (f1 - 1) / fps + h
        live = np.flatnonzero((te + h >= t_lo) & (ts - h <= t_hi))
        sel = self.select(ids, te - ts, which=live, k=k, context=context, exclude_clip=exclude_clip,
                          duration_weight=duration_weight) if len(live) else np.zeros((0, k), int)
        pair_phone, pair_frame, w = _pairs(ts[live], te[live], h, fps, (f0, f1), n_total)
        t = pair_frame / fps
        ps, pe = ts[live][pair_phone], te[live][pair_phone]
        values = self._instance_values(sel[pair_phone], t, ps, pe)
        body = _overlap_add(pair_frame - f0, values, w, f1 - f0)
        T = f1 - f0
        g = float(getattr(self, "articulation_", 1.0) if articulation is None else articulation)
        if g != 1.0:
            grand = self.frames_.mean(axis=0)
            body = grand + g * (body - grand)
        out = np.empty((T, 4 + body.shape[1]))
        out[:, :4] = self.default_similarity_
        out[:, 4:] = body
        if path is not None:
            first = np.asarray(path, np.int64)
            out = self._whole_face(out, first, live[pair_phone], pair_frame - f0, t, ts, te,
                                   w, motion)
        return out, report

    def _whole_face(self, out, path, phone, frame, t, ts, te, w, gain):
        """``out`` (T, n_params) with the pose and upper face of the ``path`` recordings, from
        the (output frame ``frame``, target ``phone``) pairs at times ``t`` with cross-fade
        weights ``w`` (as the mouth's): the whole face runs in real time through each run of
        picks in one recording (:meth:`runs`; its head motion and blinks unwarped),
        cross-faded between runs."""
        first = self._runs(path, ts, te)[phone]
        # each run's offset (recording - output time) in whole frames: the recorded frames play
        # as they were (resampled between frames, a blink closed for a frame or two only
        # half-closes)
        src = t + np.round((self.inst_t0_[path[first]] - ts[first]) * self.fps) / self.fps
        rec = self.inst_clip_[path[first]]
        T = len(out)
        pose = _overlap_add(frame, self._sample(rec, src, self.pose_), w, T)
        # a blink on either side of a join wins its cross-fade (not halved into a droop)
        blink = self._sample(rec, src, self.blink_[:, None].astype(np.float32))[:, 0]
        face = _overlap_add(frame, self._sample(rec, src), w * (1.0 + 50.0 * blink), T)
        return apply_motion(out, {"pose": pose, "shape": face[:, :self.n_shape_],
                                  "app": face[:, self.n_shape_:]},
                            (self.upper_shape_, self.upper_app_), gain=gain,
                            n_shape=self.n_shape_)

    def _instance_values(self, inst, t, ps, pe):
        """The mean over the selected instances ``inst`` (n_pairs, k) of their parameters at
        output times ``t`` (n_pairs,) of phones spanning ``[ps, pe]``: each instance is
        time-warped to the phone's duration inside it and runs in real time outside it
        (the cross-fade margins), sampled linearly between frames."""
        a, b = self.inst_t0_[inst], self.inst_t1_[inst]
        u = ((t - ps) / np.maximum(pe - ps, 1e-6))[:, None]
        src = np.where(u < 0, a + (t - ps)[:, None],
                       np.where(u > 1, b + (t - pe)[:, None], a + u * (b - a)))
        return self._sample(self.inst_clip_[inst], src).mean(axis=1)

    def _sample(self, clip, src, source=None):
        """Rows of ``source`` (default ``frames_``) in recordings ``clip`` at times ``src`` (s,
        same shape), linear between frames, held at the recording's ends."""
        source = self.frames_ if source is None else source
        pos = np.clip(src * self.fps, 0, self.clip_len_[clip] - 1)
        i0 = np.floor(pos).astype(np.int64)
        i1 = np.minimum(i0 + 1, self.clip_len_[clip] - 1)
        frac = (pos - i0)[..., None]
        g0, g1 = self.clip_start_[clip] + i0, self.clip_start_[clip] + i1
        return (1 - frac) * source[g0] + frac * source[g1]

    # --- reporting ---------------------------------------------------------------------
    def similarity_report(self, *, n_visemes=12, top=3):
        """Table 1 (top ``top`` similar phones with scores), viseme clusters and the checks
        the paper reports (/p b m/ and /f v/ in one viseme)."""
        self._check_fitted()
        groups = sim.viseme_clusters(self.distance_, n_visemes=n_visemes)
        present = [p for p in PHONES if np.isfinite(self.similarity_[PHONE_INDEX[p],
                                                                     PHONE_INDEX[p]])]
        return {
            "phones": present,
            "counts": {p: int(self.counts_[PHONE_INDEX[p]]) for p in PHONES if self.present(p)},
            "table": sim.top_similar(self.similarity_, k=top),
            "visemes": groups,
            "pbm_together": sim.together(groups, [p for p in ("P", "B", "M") if p in present]),
            "fv_together": sim.together(groups, [p for p in ("F", "V") if p in present]),
            "similarity": [[None if not np.isfinite(self.similarity_[i, j]) else
                            round(float(self.similarity_[i, j]), 4)
                            for j in range(len(PHONES))] for i in range(len(PHONES))],
            "phone_set": list(PHONES),
        }

    # --- persistence (no pickle) --------------------------------------------------------
    model_kind = "unit_index"
    # 4: pose_, blink_ and the upper-face projectors; 3: articulation_; 2: the runtime's model
    # layer (1: units.json + .npz)
    format_version = 4
    _ARRAYS = ("frames_", "clip_start_", "clip_len_", "inst_phone_", "inst_clip_", "inst_t0_",
               "inst_t1_", "inst_ctx_", "distance_", "raw_distance_", "similarity_", "counts_",
               "default_similarity_", "feature_scale_", "feature_map_", "articulation_",
               "pose_", "pose_sd_", "blink_", "upper_shape_", "upper_app_")
    _PARAMS = tuple(_parameter_constraints)

    def _fields(self):
        return {"clip_names": self.clip_names_, "n_shape": self.n_shape_,
                "n_app": self.n_app_, "phone_set": list(PHONES)}

    def _set_fields(self, m):
        if m.field("phone_set", list) != list(PHONES):
            raise InputError(f"{m.folder / 'manifest.json'}: field 'fields.phone_set': the unit "
                             "index uses a different phone set")
        self.clip_names_ = m.field("clip_names", list)
        self.n_shape_, self.n_app_ = m.field("n_shape", int), m.field("n_app", int)


def build_units(aam, tracks, alignment, clips=None, *, max_context=2, n_app_features=3,
                features="mouth", articulation=True, progress=None):
    """A fitted :class:`UnitIndex` over ``clips`` (default: every clip with a track and an
    alignment) of an AAM's corpus tracks.

    Parameters
    ----------
    aam : AAM
    tracks : dict clip -> {"params", "converged", ...}   (``CorpusTracks``)
    alignment : dict
        :func:`~.align.align_corpus` output (``{"clips": {clip: PhoneTrack}, ...}``).
    features : {"mouth", "params"}
        Similarity features: lip and chin landmarks (:func:`mouth_feature_map`, 68-point
        models) or the leading parameters over their standard deviations.
    articulation : bool
        Fit the articulation gain on the indexed clips (:meth:`UnitIndex.fit_articulation`).
    """
    aligned = alignment.get("clips", {}) if isinstance(alignment, dict) else {}
    names = sorted(set(tracks) & set(aligned)) if clips is None else [
        c for c in clips if c in tracks and c in aligned]
    fmap = None
    if features == "mouth" and aam.n_points == 68:
        fmap = mouth_feature_map(aam.shape_modes, aam.n_app, aam.app_sd,
                                 n_app_features=n_app_features)
    units = UnitIndex(max_context=max_context, n_app_features=n_app_features).fit(
        {c: np.asarray(tracks[c]["params"]) for c in names}, {c: aligned[c] for c in names},
        n_shape=aam.n_shape, shape_sd=aam.shape_sd, app_sd=aam.app_sd,
        default_similarity=aam.default_similarity,
        converged={c: np.asarray(tracks[c]["converged"]) for c in names
                   if "converged" in tracks[c]}, feature_map=fmap,
        landmarks={c: np.asarray(tracks[c]["landmarks"]) for c in names
                   if "landmarks" in tracks[c]},
        projectors=region_weights(aam) if aam.n_points == 68 else None, progress=progress)
    return units.fit_articulation(aligned) if articulation else units

"""Visual similarity of phonemes from the AAM trajectories of their instances.

Coarticulation is taken into account by comparing each phone instance *in its context*: the
feature trajectory over the left neighbour, the phone and the right neighbour, each segment
resampled to a fixed number of points (time normalisation), compared by dynamic time warping.
The distance between two phones is the mean DTW cost over pairs of their instances, less the
mean of their within-phone costs (an energy-distance style correction, so a phone with much
variation is not "far" from everything, floored at a tenth of the raw cost); the similarity
is that distance scaled to 0..1 over pairs of different phones (1 = the closest pair, 0 = the
90th percentile and beyond). Visemes are an average-linkage clustering of the same distances.
"""

from __future__ import annotations

import numpy as np

from .phones import PHONES

# points per segment of an instance's time-normalised trajectory: left, phone, right
SEGMENT_POINTS = (4, 8, 4)


def normalised_trajectories(frames, t_left, t0, t1, t_right, *, fps=25.0,
                            points=SEGMENT_POINTS):
    """Resample per-instance feature trajectories over left neighbour, phone, right neighbour.

    Parameters
    ----------
    frames : np.ndarray [shape=(n_frames, D)]
        One clip's per-frame features; frame ``f`` is at ``f / fps`` seconds.
    t_left, t0, t1, t_right : np.ndarray [shape=(m,)]
        Start of the left neighbour, start and end of the phone, end of the right neighbour (s).
    points : (int, int, int)
        Samples per segment.

    Returns
    -------
    np.ndarray [shape=(m, sum(points), D), dtype=float32]
    """
    segs = []
    for (a, b), n in zip(((t_left, t0), (t0, t1), (t1, t_right)), points):
        u = (np.arange(n) + 0.5) / n
        segs.append(a[:, None] + u[None, :] * (b - a)[:, None])
    times = np.concatenate(segs, axis=1)                     # (m, L)
    pos = np.clip(times * fps, 0, len(frames) - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, len(frames) - 1)
    w = (pos - i0)[..., None]
    return ((1 - w) * frames[i0] + w * frames[i1]).astype(np.float32)


def dtw_costs(a, b):
    """DTW cost between every trajectory of ``a`` and every one of ``b``, vectorised.

    Written by hand because librosa's ``sequence.dtw`` aligns one pair per call; here the
    dynamic programme runs once over all ``m * n`` pairs at the same time.

    Parameters
    ----------
    a : np.ndarray [shape=(m, L, D)]
    b : np.ndarray [shape=(n, L2, D)]

    Returns
    -------
    np.ndarray [shape=(m, n)]
        Accumulated Euclidean cost along the best path, divided by ``L + L2`` (per step).
    """
    m, la, _ = a.shape
    n, lb, _ = b.shape
    # squared distances via |x|^2 + |y|^2 - 2xy, all pairs of points
    aa = (a ** 2).sum(-1)                                    # (m, la)
    bb = (b ** 2).sum(-1)                                    # (n, lb)
    # time axes first so every step of the programme works on contiguous (m, n) planes
    cross = np.einsum("mid,njd->ijmn", a, b, optimize=True)
    cost = np.sqrt(np.maximum(aa.T[:, None, :, None] + bb.T[None, :, None, :] - 2 * cross, 0)
                   ).astype(np.float32)
    # the programme keeps only the previous row of the accumulated cost (two rows of (m, n)
    # planes stay in the CPU's cache; the whole (la+1, lb+1, m, n) table did not: 20% faster,
    # the same numbers) and works in place
    prev = np.full((lb + 1, m, n), np.inf, dtype=np.float32)
    prev[0] = 0.0
    row = np.empty_like(prev)
    best = np.empty((m, n), dtype=np.float32)
    for i in range(1, la + 1):
        row[0] = np.inf
        for j in range(1, lb + 1):
            np.minimum(prev[j], row[j - 1], out=best)
            np.minimum(best, prev[j - 1], out=best)
            np.add(cost[i - 1, j - 1], best, out=row[j])
        prev, row = row, prev
    return prev[lb] / (la + lb)


def phone_distances(trajectories, phone_ids, *, n_phones=len(PHONES), max_per_phone=20,
                    min_instances=3, random_state=0):
    """Mean DTW distance between phones from their instance trajectories.

    Parameters
    ----------
    trajectories : np.ndarray [shape=(M, L, D)]
        Time-normalised context trajectories (:func:`normalised_trajectories`).
    phone_ids : np.ndarray [shape=(M,), dtype=int]
        Index into :data:`~.phones.PHONES` of each instance's phone.
    max_per_phone : int
        At most this many instances per phone (random, reproducible) take part.
    min_instances : int
        Phones with fewer instances get no row (NaN): too few to say how they look.

    Returns
    -------
    distance : np.ndarray [shape=(n_phones, n_phones)]
        Corrected mean distance (>= 0, 0 on the diagonal); NaN for phones with fewer than
        ``min_instances`` instances.
    raw : np.ndarray [shape=(n_phones, n_phones)]
        The mean DTW cost over instance pairs (within-phone pairs exclude self-pairs).
    counts : np.ndarray [shape=(n_phones,), dtype=int]
        Instances of each phone in the corpus.
    """
    rng = np.random.default_rng(random_state)
    counts = np.bincount(phone_ids, minlength=n_phones)
    picks = {}
    for p in np.flatnonzero(counts >= min_instances):
        idx = np.flatnonzero(phone_ids == p)
        if len(idx) > max_per_phone:
            idx = np.sort(rng.choice(idx, max_per_phone, replace=False))
        picks[p] = idx
    present = sorted(picks)
    allidx = np.concatenate([picks[p] for p in present])
    owner = np.concatenate([[p] * len(picks[p]) for p in present])
    raw = np.full((n_phones, n_phones), np.nan)
    # the DTW cost is symmetric (the same steps either way), so each phone is compared with
    # itself and the phones after it only: half the pairs (the programme was 1.7 of the unit
    # index's 2.6 CPU s, on one core while the other idles at the end of a cold run)
    for k, p in enumerate(present):
        later = owner >= p
        c = dtw_costs(trajectories[picks[p]], trajectories[allidx[later]])  # (m_p, later)
        for q in present[k:]:
            block = c[:, owner[later] == q]
            if p == q:
                if block.shape[0] < 2:
                    raw[p, q] = 0.0
                    continue
                mask = ~np.eye(block.shape[0], dtype=bool)
                raw[p, q] = block[mask].mean()
            else:
                raw[p, q] = raw[q, p] = block.mean()
    diag = np.diag(raw).copy()
    # between-phone distance with each phone's own spread taken out (a phone whose instances
    # vary a lot is not far from everything); floored at a tenth of the raw distance so that
    # close phones keep their order instead of all tying at 0
    dist = np.maximum(raw - 0.5 * (diag[:, None] + diag[None, :]), 0.1 * raw)
    np.fill_diagonal(dist, np.where(np.isnan(diag), np.nan, 0.0))
    return dist, raw, counts


def similarity_from_distance(distance, *, top_percentile=90):
    """0..1 similarity: off-diagonal distances scaled from their minimum (similarity 1) to
    their ``top_percentile``-th percentile (0, and clipped there: a rare phone with a few odd
    instances must not squash every other pair towards 1); the diagonal is 1; NaN (absent
    phones) stays NaN."""
    d = np.asarray(distance, float)
    off = d[~np.eye(len(d), dtype=bool)]
    off = off[np.isfinite(off)]
    if not off.size:
        return np.where(np.isfinite(d), 1.0, np.nan)
    lo, hi = off.min(), np.percentile(off, top_percentile)
    s = np.clip(1.0 - (d - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    diag = np.isfinite(np.diag(d))
    s[np.diag_indices(len(d))] = np.where(diag, 1.0, np.nan)
    return s


def top_similar(similarity, *, k=3, phones=PHONES):
    """Table 1: for each phone present, its ``k`` most similar other phones with scores.

    Returns a list of ``{"phone": str, "similar": [[phone, score], ...]}``.
    """
    s = np.asarray(similarity, float)
    rows = []
    for i, p in enumerate(phones):
        if not np.isfinite(s[i, i]):
            continue
        cand = [(phones[j], float(s[i, j])) for j in range(len(phones))
                if j != i and np.isfinite(s[i, j])]
        cand.sort(key=lambda x: -x[1])
        rows.append({"phone": p, "similar": [[q, round(v, 3)] for q, v in cand[:k]]})
    return rows


def viseme_clusters(distance, *, n_visemes=12, phones=PHONES):
    """Average-linkage clustering of the phones present into ``n_visemes`` groups.

    Returns a list of phone lists, largest first (scipy's hierarchical clustering).
    """
    d = np.asarray(distance, float)
    present = [i for i in range(len(phones)) if np.isfinite(d[i, i])]
    if len(present) < 2:
        return [[phones[i]] for i in present]
    sub = d[np.ix_(present, present)]
    sub = 0.5 * (sub + sub.T)
    np.fill_diagonal(sub, 0.0)
    from scipy.cluster.hierarchy import fcluster, linkage  # deferred: heavy (CONTRIBUTING.md, "Imports")
    from scipy.spatial.distance import squareform  # deferred: heavy (CONTRIBUTING.md, "Imports")
    z = linkage(squareform(sub, checks=False), method="average")
    labels = fcluster(z, t=min(n_visemes, len(present)), criterion="maxclust")
    groups = {}
    for i, lab in zip(present, labels):
        groups.setdefault(int(lab), []).append(phones[i])
    return sorted(groups.values(), key=lambda g: (-len(g), g))


def together(groups, members):
    """True when all ``members`` fall in one group of ``groups``."""
    return any(set(members) <= set(g) for g in groups)

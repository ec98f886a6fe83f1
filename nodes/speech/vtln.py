"""Test-time vocal-tract-length normalisation (VTLN) of a recording's MFCCs.

A voice map trained on one speaker follows best the voices whose formants lie where his do:
the warped training copies (``speech.train_network``'s ``warps``) teach it only part of the
invariance. For women's voices (formants ~20-30% higher than GRID s1's) the network followed
their speech at r 0.50; with their MFCCs computed at a warp of 0.75-0.8, at 0.63-0.79
(``benchmarks/bench_voice.py``). This module picks that warp per recording, from the recording
alone, the classic maximum-likelihood way: among :data:`VTLN_WARPS`, the warp whose MFCCs
1-12 (loud frames, mean- and variance-normalised over the recording, so the room and
microphone drop out) are most likely under a diagonal Gaussian mixture of the training
clips' MFCCs, normalised the same way.

Chosen on training-side validation clips only (the network's 40 early-stopping clips): as
they are, they keep warp 1 (the margin, :data:`MARGIN`), so r is unchanged (0.837); with their
spectrum scaled by 0.8, 1.25 or 1.33 (other vocal tracts, simulated exactly as a
frequency-axis scaling) it picks 1.25, 0.8 and 0.75 (medians) and restores r from 0.818 /
0.807 / 0.790 to 0.835-0.836. Mixture sizes 16 and 32 tie there (8: -0.001, 4: -0.003).
"""

from __future__ import annotations

import numpy as np

from facegraph.nodes.audio.features import frame_audio, frame_features, n_video_frames
from facegraph.runtime import InputError

# candidate warps of the recording's spectrum (< 1: formants moved down, as from a longer tract)
VTLN_WARPS = tuple(round(0.7 + 0.05 * i, 2) for i in range(13))     # 0.7 .. 1.3
VTLN_COMPONENTS = 16
LOUD_QUANTILE = 0.3       # frames above this quantile of the training MFCC 0 are scored
MAX_FRAMES = 1500         # the warp is chosen on at most the first 60 s (25 fps)
# a warp must beat warp 1 by this much (mean log-likelihood per loud frame, nats): on GRID s1's
# validation clips the best warp beats 1 by at most 0.46 (so they stay unwarped), on the same
# clips as other vocal tracts by 0.7-5.2
MARGIN = 0.5


def _normalised_loud(X, floor):
    """MFCCs 1-12 of the rows of ``X`` (T, >= 13) whose MFCC 0 exceeds ``floor``, each column
    mean- and variance-normalised over those rows; None when fewer than 10 are loud."""
    X = np.asarray(X, np.float64)
    loud = X[X[:, 0] > floor][:, 1:13]
    if len(loud) < 10:
        return None
    return (loud - loud.mean(0)) / (loud.std(0) + 1e-9)


class WarpEstimator:
    """Maximum-likelihood choice of a recording's MFCC warp (see the module docstring).

    ``fit(features)`` on the training clips' MFCCs (a list of (T, 13+) arrays, unwarped);
    ``choose(by_warp)`` with ``{warp: (T, 13+) MFCCs of the recording at that warp}``.
    Stored as plain arrays (:meth:`to_json` / :meth:`from_json`), never pickled.
    """

    def __init__(self, components=VTLN_COMPONENTS, warps=VTLN_WARPS, random_state=0):
        self.components = components
        self.warps = tuple(float(w) for w in warps)
        self.random_state = random_state

    def fit(self, features):
        from sklearn.mixture import GaussianMixture  # deferred: heavy (CONTRIBUTING.md, "Imports")
        feats = [np.asarray(f, np.float64) for f in features]
        if not feats or any(f.ndim != 2 or f.shape[1] < 13 for f in feats):
            raise InputError("vtln: training features must be (frames, 13 or more) MFCCs")
        self.floor_ = float(np.quantile(np.concatenate([f[:, 0] for f in feats]), LOUD_QUANTILE))
        rows = [z for z in (_normalised_loud(f, self.floor_) for f in feats) if z is not None]
        gmm = GaussianMixture(self.components, covariance_type="diag", max_iter=200,
                              random_state=self.random_state).fit(np.concatenate(rows))
        self.weights_, self.means_, self.variances_ = gmm.weights_, gmm.means_, gmm.covariances_
        return self

    def log_likelihood(self, X):
        """Mean log-likelihood per loud frame of MFCCs ``X`` (-inf when too few are loud)."""
        z = _normalised_loud(X, self.floor_)
        if z is None:
            return -np.inf
        d = z[:, None, :] - self.means_[None]
        comp = (np.log(self.weights_) - 0.5 * np.log(2 * np.pi * self.variances_).sum(1)
                - 0.5 * (d * d / self.variances_[None]).sum(2))
        m = comp.max(1, keepdims=True)
        return float((m[:, 0] + np.log(np.exp(comp - m).sum(1))).mean())

    def choose(self, by_warp):
        """The warp of ``{warp: MFCCs}`` with the highest likelihood, if it beats warp 1 by
        :data:`MARGIN`; else 1.0 (also when none has enough loud frames, e.g. silence)."""
        return self.pick({float(w): self.log_likelihood(X) for w, X in by_warp.items()})

    def pick(self, ll):
        """:meth:`choose` from the warps' log-likelihoods ``{warp: mean per loud frame}``."""
        best = max(ll, key=ll.get)
        if not np.isfinite(ll[best]) or ll[best] - ll.get(1.0, -np.inf) <= MARGIN:
            return 1.0
        return best

    def to_json(self):
        return {"warps": list(self.warps), "floor": self.floor_,
                "weights": self.weights_.tolist(), "means": self.means_.tolist(),
                "variances": self.variances_.tolist()}

    @classmethod
    def from_json(cls, d, what="vtln"):
        try:
            est = cls(components=len(d["weights"]), warps=d["warps"])
            est.floor_ = float(d["floor"])
            est.weights_, est.means_, est.variances_ = (np.asarray(d[k], np.float64) for k in
                                                        ("weights", "means", "variances"))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{what}: not a VTLN model ({exc})") from None
        if est.means_.shape != est.variances_.shape or est.means_.shape[0] != len(est.weights_):
            raise InputError(f"{what}: VTLN model arrays of inconsistent shapes")
        return est


def recording_warp(est, y, sr, *, fps=25.0, mfcc_options=None):
    """The warp ``est`` chooses for mono samples ``y`` at ``sr`` (16 kHz as the features are
    computed; at most :data:`MAX_FRAMES` video frames are read), and ``{warp: log-likelihood}``."""
    n = min(n_video_frames(len(y), sr, fps), MAX_FRAMES)
    frames = frame_audio(np.asarray(y[:int(np.ceil((n + 1) * sr / fps))], np.float32), sr,
                         fps=fps, n_frames=n)
    by_warp = {w: frame_features(frames, "mfcc", sr=sr, warp=w, **(mfcc_options or {}))
               for w in est.warps}
    ll = {w: est.log_likelihood(X) for w, X in by_warp.items()}   # each warp scored once
    return est.pick(ll), ll

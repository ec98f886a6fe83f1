"""The non-linear voice-to-face map: a three-layer network from audio features with context to
AAM parameters (the paper's section 3.2.2).

The network reads standardised per-frame audio features (MFCC by default) of frames
``t - C .. t + C`` stacked into one vector and predicts the standardised AAM shape and appearance
parameters of video frame ``t``::

    x_t = [f_{t-C}, ..., f_t, ..., f_{t+C}]        (2C+1) * D inputs
    h_t = g(W1 x_t + b1)                            H hidden units, g = tanh by default
    y_t = W2 h_t + b2                               K outputs (n_shape + n_app)

Why a hand-written numpy network and not scikit-learn's ``MLPRegressor`` (both measured in the
study, ``docs/speech_network.md``): MLPRegressor offers early stopping only for its stochastic
solvers and only on a random split of *frames*, so neighbouring, nearly identical frames of one
clip land on both sides and the validation loss is optimistic; with L-BFGS it has no early
stopping at all. Here the network is small (a few thousand weights) and the data a few tens of
thousands of frames, so one full-batch evaluation costs a few milliseconds on one core: we train
with ``scipy.optimize``'s L-BFGS on the exact gradient, measure the loss on held-back *whole
clips* after every iteration, and keep the best weights (early stopping with patience).
Full-batch L-BFGS with a fixed seed is exactly reproducible, which minibatch Adam is not without
care, and it needs no learning-rate tuning.
"""

from __future__ import annotations

import time

import numpy as np
import threadpoolctl

from facegraph.runtime import InputError
from facegraph.runtime.models import read_model, write_model

from ..constraints import Interval, Options, validate_params

from .common import (N_SIMILARITY, PHONE_CLASSES, SilenceFloor, full_params, stack_context,
                     stack_context_valid, visual_params, with_phones)

KIND = "voice_network"   # the model folder's kind (runtime model layer)
FORMAT_VERSION = 2       # 2: the runtime's model layer (runtime/models.py)
MAX_CONTEXT = 12         # frames each side speech.map_network can declare as its context

# Activation functions and their derivatives written in terms of the activation's output a.
ACTIVATIONS = {
    "tanh": (np.tanh, lambda a: 1.0 - a * a),
    "relu": (lambda z: np.maximum(z, 0.0), lambda a: (a > 0).astype(a.dtype)),
    "logistic": (lambda z: 0.5 * (1.0 + np.tanh(0.5 * z)), lambda a: a * (1.0 - a)),
}


def n_weights(n_in, hidden, n_out, skip=False):
    """Number of trainable weights (and biases) of the network (``skip``: with the direct
    linear input-to-output layer)."""
    return (n_in + 1) * hidden + (hidden + 1) * n_out + (n_in * n_out if skip else 0)


class _MLP:
    """The 3-layer network's maths over a flat weight vector ``theta``: ``W1 (n_in, H)``, ``b1``,
    ``W2 (H, K)``, ``b2`` and, with ``skip``, a linear input-to-output path ``Wl (n_in, K)``.

    The design matrices are float32: the two big products per evaluation run about four times
    faster than in float64 on one core, while the optimiser (L-BFGS state, weights, loss sums)
    stays float64; the result is still deterministic.
    """

    def __init__(self, n_in, hidden, n_out, skip, activation, alpha, n_rows):
        self.n_in, self.H, self.K = n_in, hidden, n_out
        self.shapes = [(n_in, hidden), (hidden,), (hidden, n_out), (n_out,)] + (
            [(n_in, n_out)] if skip else [])
        self.sizes = [int(np.prod(s)) for s in self.shapes]
        self.act, self.dact = ACTIVATIONS[activation]
        self.alpha, self.N, self.skip = alpha, n_rows, skip

    def init(self, rng):
        """Glorot-uniform weights (as scikit-learn's MLP), zero biases and skip path."""
        def glorot(fan_in, fan_out):
            bound = np.sqrt(6.0 / (fan_in + fan_out))
            return rng.uniform(-bound, bound, (fan_in, fan_out))
        return np.concatenate([glorot(self.n_in, self.H).ravel(), np.zeros(self.H),
                               glorot(self.H, self.K).ravel(), np.zeros(self.K)]
                              + ([np.zeros(self.n_in * self.K)] if self.skip else []))

    def unpack(self, theta):
        out, i = [], 0
        for s, k in zip(self.shapes, self.sizes):
            out.append(theta[i:i + k].reshape(s))
            i += k
        return out

    def forward(self, theta, X):
        """Hidden activations and outputs (float32) of rows ``X``."""
        f32 = np.float32
        W1, b1, W2, b2, *Wl = self.unpack(theta)
        A = self.act(X @ W1.astype(f32) + b1.astype(f32))
        out = A @ W2.astype(f32) + b2.astype(f32)
        if Wl:
            out += X @ Wl[0].astype(f32)
        return A, out

    def loss_grad(self, theta, X, Y):
        """Half the mean squared error plus the L2 penalty, and its gradient (float64)."""
        f32, alpha, N = np.float32, self.alpha, self.N
        W1, _, W2, _, *Wl = self.unpack(theta)
        A, out = self.forward(theta, X)
        E = out - Y
        penalty = np.sum(W1 * W1) + np.sum(W2 * W2) + (np.sum(Wl[0] ** 2) if Wl else 0.0)
        loss = 0.5 * np.mean(E * E, dtype=np.float64) + 0.5 * alpha * penalty / N
        G = E / f32(E.size)                        # d loss / d output
        gW2 = (A.T @ G).astype(np.float64) + alpha * W2 / N
        gb2 = G.sum(0, dtype=np.float64)
        GA = (G @ W2.astype(f32).T) * self.dact(A)
        gW1 = (X.T @ GA).astype(np.float64) + alpha * W1 / N
        gb1 = GA.sum(0, dtype=np.float64)
        grads = [gW1.ravel(), gb1, gW2.ravel(), gb2]
        if Wl:
            grads.append(((X.T @ G).astype(np.float64) + alpha * Wl[0] / N).ravel())
        return loss, np.concatenate(grads)


class VoiceNetwork:
    """Audio features with context -> AAM parameters, a one-hidden-layer network.

    Parameters
    ----------
    hidden : int
        Hidden units (the paper uses about 10).
    context : int
        Frames of context on each side (C); the input is ``(2C + 1) * D`` wide.
    activation : {"tanh", "relu", "logistic"}
    alpha : float
        L2 penalty on the weights (not the biases), as in scikit-learn: the loss is
        ``mean((y - f(x))**2) / 2 + alpha * ||W||^2 / (2 n_frames)`` over standardised outputs.
    max_iter : int
        Maximum L-BFGS iterations (the training length).
    validation_fraction : float
        Fraction of the training *clips* held back for early stopping (0 turns it off).
    patience : int
        Stop after this many iterations without a better validation loss; the best weights are
        kept.
    articulation : {"match", "none"}
        A least-squares map shrinks towards the mean where it is unsure, so its trajectories are
        flatter than real ones. ``"match"`` scales each output's deviation from the mean by
        ``std(real) / std(predicted)`` measured on the validation clips (never on test clips),
        the gain limited to [1, ``max_gain``]: correlations are unchanged, the mouth moves as
        much as a real one. ``"none"`` keeps the raw least-squares output.
    max_gain : float
        Upper limit of the articulation gain.
    output_scaling : {"each", "block"}
        How outputs are standardised for the loss (see :meth:`_output_scale`).
    n_shape : int or None
        Number of leading outputs that are shape parameters (the ``"block"`` scaling).
    skip : bool
        Add a direct linear layer from inputs to outputs (``y = W2 g(W1 x) + Wl x + b``): the
        hidden units then model what a linear map cannot, and with little data the network
        degrades gracefully to (ridge-)linear instead of below it.
    silence_column : int or None
        The input column holding the frame's energy (0 for MFCCs): input frames quieter than
        the training corpus's quietest are read as its silence (:class:`~.common.SilenceFloor`),
        so digital silence or a quieter microphone rests the face instead of extrapolating.
        None turns it off.
    random_state : int
        Seed for the weight initialisation and the validation split: same seed, same data ->
        the same network, bit for bit.
    members : int
        Train this many networks from different initial weights (on the same clips and
        validation split) and average their outputs: the average of several local optima of
        the same least-squares problem varies less with the seed and generalises better
        (``benchmarks/bench_voice.py --study``). The average of M one-hidden-layer networks
        is itself one such network with M x ``hidden`` units (the hidden layers side by side,
        the output weights divided by M), so the model folder, prediction and streaming are
        those of a single network; training costs M times as much. The articulation gain is
        measured on the average.

    Attributes
    ----------
    x_mean_, x_scale_ : np.ndarray [shape=(D,)]
        Input feature standardisation.
    x_lo_, x_hi_ : np.ndarray [shape=(D,)]
        Range of the standardised training features; inputs are clipped to it, so audio unlike
        anything in training (digital silence, clipping) cannot drive the face to extremes.
    y_mean_, y_scale_ : np.ndarray [shape=(K,)]
        Output standardisation.
    y_lo_, y_hi_ : np.ndarray [shape=(K,)]
        Range of the training outputs (unstandardised); predictions are clipped to it.
    gain_ : np.ndarray [shape=(K,)]
        Articulation gain per output (ones with ``articulation="none"``).
    silence_ : SilenceFloor
        The training silence (``floor_``, ``row_``) inputs are floored to.
    W1_ : (n_in, H), b1_ : (H,), W2_ : (H, K), b2_ : (K,), Wl_ : (n_in, K)
        Wl_ is the skip layer (zeros without ``skip``).
    n_iter_ : int
        Iterations run.
    best_iter_ : int
        Iteration whose weights were kept.
    loss_curve_, val_curve_ : list of float
        Training and validation loss after each iteration.
    train_clips_, val_clips_ : list of int
        Indices of the clips used for fitting and for early stopping.
    train_s_ : float
        Training time in seconds.
    meta : dict
        JSON-able facts the caller attaches (feature kind and options, AAM layout, ...); saved
        with the model.
    """

    _parameter_constraints = {
        "hidden": [Interval(int, 1, 1000)],
        "context": [Interval(int, 0, MAX_CONTEXT)],
        "activation": [Options(*ACTIVATIONS)],
        "alpha": [Interval(float, 0, None)],
        "max_iter": [Interval(int, 1, 100000)],
        "validation_fraction": [Interval(float, 0, 0.9)],
        "patience": [Interval(int, 1, None)],
        "articulation": [Options("match", "none")],
        "max_gain": [Interval(float, 1, None)],
        "output_scaling": [Options("each", "block")],
        "n_shape": [Interval(int, 0, None), None],
        "skip": [bool],
        "silence_column": [Interval(int, 0, None), None],
        "random_state": [Interval(int, 0, 2**32 - 1)],  # what np.random.RandomState takes
        "members": [Interval(int, 1, 50)],
    }
    _PARAMS = tuple(_parameter_constraints)  # the estimator parameters a folder keeps
    model_kind = KIND                        # model.load's kind

    def __init__(self, hidden=10, context=6, *, activation="tanh", alpha=100.0, max_iter=400,
                 validation_fraction=0.15, patience=50, articulation="match", max_gain=3.0,
                 output_scaling="each", n_shape=None, skip=False, silence_column=None,
                 random_state=0, members=1):
        self.hidden = hidden
        self.context = context
        self.activation = activation
        self.alpha = alpha
        self.max_iter = max_iter
        self.validation_fraction = validation_fraction
        self.patience = patience
        self.articulation = articulation
        self.max_gain = max_gain
        self.output_scaling = output_scaling
        self.n_shape = n_shape
        self.skip = skip
        self.silence_column = silence_column
        self.random_state = random_state
        self.members = members
        self.meta = {}

    def get_params(self):
        return {k: getattr(self, k) for k in self._PARAMS}

    # --- training --------------------------------------------------------------------------
    def fit(self, X_clips, Y_clips, masks=None, groups=None, progress=None):
        """Train on whole clips.

        Parameters
        ----------
        X_clips : list of np.ndarray [shape=(T_i, D)]
            Per-frame audio features of each clip, row t aligned with video frame t.
        Y_clips : list of np.ndarray [shape=(T_i, K)]
            The visual parameters (AAM shape p then appearance lambda) of the same frames.
        masks : list of np.ndarray [shape=(T_i,), dtype=bool] or None
            Frames to learn from (the AAM track converged); context is still taken from every
            frame of the clip.
        groups : list of hashable or None
            The recording each clip comes from (augmented copies of a clip share its group):
            clips held back for early stopping are whole groups, so no copy of a validation
            clip is fitted. Default: every clip its own group.
        progress : callable or None
            ``progress(iteration, max_iter)`` per L-BFGS iteration (``ctx.progress``: Ctrl-C).

        Returns
        -------
        self
        """
        validate_params(self)
        X_clips, Y_clips, masks = _check_clips(X_clips, Y_clips, masks)
        C, H, D, K = int(self.context), int(self.hidden), X_clips[0].shape[1], Y_clips[0].shape[1]
        rng = np.random.RandomState(self.random_state)

        # Whole clips (whole groups of copies) for validation, chosen by the seed.
        val, train = _split_groups(len(X_clips), groups, self.validation_fraction, rng)
        self._check_enough(train, len(val), masks, D, K)

        # Silence floor and standardisation from the fitting clips only.
        self.silence_ = SilenceFloor(self.silence_column).fit(
            np.concatenate([X_clips[i] for i in train]))
        X_clips = [self.silence_.transform(x) for x in X_clips]
        Xt = np.concatenate([X_clips[i] for i in train])
        Yt = np.concatenate([Y_clips[i][masks[i]] for i in train])
        self.x_mean_ = Xt.mean(0)
        self.x_scale_ = _safe_scale(Xt.std(0))
        self.y_mean_ = Yt.mean(0)
        self.y_scale_ = self._output_scale(Yt.std(0))
        Zt = (Xt - self.x_mean_) / self.x_scale_
        self.x_lo_, self.x_hi_ = Zt.min(0), Zt.max(0)
        self.y_lo_, self.y_hi_ = Yt.min(0), Yt.max(0)

        def design(idx):  # float32 rows (see _MLP)
            if not idx:
                return None, None, None
            xs = [stack_context(self._standardise(X_clips[i]), C, C)[masks[i]] for i in idx]
            ys = [(Y_clips[i][masks[i]] - self.y_mean_) / self.y_scale_ for i in idx]
            clip = np.concatenate([np.full(len(y), j) for j, y in enumerate(ys)])
            return (np.concatenate(xs).astype(np.float32),
                    np.concatenate(ys).astype(np.float32), clip)

        Xtr, Ytr, ctr = design(train)
        Xva, Yva, cva = design(val)
        net = _MLP(Xtr.shape[1], H, K, self.skip, self.activation, float(self.alpha), len(Xtr))
        Xg, Yg, cg = (Xva, Yva, cva) if Xva is not None else (Xtr, Ytr, ctr)
        Pg = self._fit_members(net, rng, Xtr, Ytr, Xva, Yva, Xg, progress)
        self.train_clips_, self.val_clips_, self.n_features_in_, self.n_outputs_ = (
            train, val, D, K)

        self.gain_ = self._articulation_gain(Pg, Yg, cg)
        return self

    def _fit_members(self, net, rng, Xtr, Ytr, Xva, Yva, Xg, progress):
        """Train ``members`` networks (early stopping each) and set the weights of the one
        network averaging them; returns their mean (standardised, ungained) output on ``Xg``."""
        M, parts, Pg, curves, best, train_s = int(self.members), [], 0.0, [], [], 0.0
        for m in range(M):
            # member 0 continues the split's generator (as a single network always has)
            theta0 = net.init(rng if m == 0 else np.random.RandomState([self.random_state, m]))
            state = self._minimise(net, theta0, Xtr, Ytr, Xva, Yva, (
                None if progress is None else
                lambda it, n, m=m: progress(m * int(self.max_iter) + it, M * int(self.max_iter))))
            parts.append([a.copy() for a in net.unpack(state["theta"])])
            Pg = Pg + net.forward(state["theta"], Xg)[1].astype(np.float64) / M
            curves.append((self.loss_curve_, self.val_curve_))
            best.append(state["it"])
            train_s += self.train_s_
        # the members side by side: one network with M x H hidden units averaging them
        self.W1_ = np.hstack([w[0] for w in parts])
        self.b1_ = np.concatenate([w[1] for w in parts])
        self.W2_ = np.vstack([w[2] for w in parts]) / M
        self.b2_ = np.mean([w[3] for w in parts], axis=0)
        self.Wl_ = (np.mean([w[4] for w in parts], axis=0) if self.skip
                    else np.zeros((net.n_in, net.K)))
        self.loss_curve_, self.val_curve_ = curves[-1]
        self.n_iter_ = sum(len(c[0]) for c in curves)
        self.best_iter_, self.member_best_iters_ = best[0], best
        self.train_s_ = train_s
        return Pg

    def _articulation_gain(self, Pg, Yg, cg):
        """Per-output gain from the predictions ``Pg`` of clips ``cg`` the weights were not
        fitted to (ones unless ``articulation="match"``): real over predicted movement, per
        clip as the articulation figure is measured (movement within an utterance), limited to
        [1, max_gain]."""
        if self.articulation != "match":
            return np.ones(Yg.shape[1])
        sd_pred = np.mean([Pg[cg == j].std(0) for j in np.unique(cg)], axis=0)
        sd_real = np.mean([Yg[cg == j].astype(np.float64).std(0) for j in np.unique(cg)], 0)
        return np.clip(sd_real / np.maximum(sd_pred, 1e-9), 1.0, self.max_gain)

    def _check_enough(self, train, n_val, masks, D, K):
        """:class:`InputError` unless the training clips hold at least one usable frame per
        weight of the network."""
        C, H = int(self.context), int(self.hidden)
        n_train_frames = int(sum(masks[i].sum() for i in train))
        need = n_weights((2 * C + 1) * D, H, K, self.skip)
        if not train or n_train_frames < need:
            per_clip = np.mean([m.sum() for m in masks])
            clips = int(np.ceil(need / max(per_clip, 1) / (1 - self.validation_fraction)))
            raise InputError(
                f"too little training data for a network with {H} hidden units and {C} frames "
                f"of context on each side ({need} weights): {len(train)} training clips with "
                f"{n_train_frames} usable frames (after {n_val} clips for early stopping). It "
                f"needs at least {need} training frames (one per weight): about {clips} clips "
                f"of {per_clip:.0f} frames. Give more clips, or fewer hidden units or less "
                f"context.")

    def _minimise(self, net, theta0, Xtr, Ytr, Xva, Yva, progress=None):
        """L-BFGS on the training rows, stopped early when the validation loss has not improved
        for ``patience`` iterations; sets ``loss_curve_``, ``val_curve_``, ``train_s_``.
        Returns ``{"theta": best weights, "it": their iteration, ...}``."""
        state = {"best": np.inf, "theta": theta0.copy(), "it": 0, "since": 0}
        self.loss_curve_, self.val_curve_ = [], []

        def callback(intermediate_result):
            theta = intermediate_result.x
            self.loss_curve_.append(float(intermediate_result.fun))
            it = len(self.loss_curve_)
            if progress is not None:  # scipy passes any exception but StopIteration on
                progress(it, int(self.max_iter))
            if Xva is None:
                state.update(theta=theta.copy(), it=it)
                return
            E = net.forward(theta, Xva)[1] - Yva
            v = 0.5 * float(np.mean(E * E, dtype=np.float64))
            self.val_curve_.append(v)
            if v < state["best"] - 1e-9:
                state.update(best=v, theta=theta.copy(), it=it, since=0)
            else:
                state["since"] += 1
                if state["since"] >= self.patience:
                    raise StopIteration

        t0 = time.perf_counter()
        # One BLAS thread: these products are too small to gain from threads, and on a shared
        # machine OpenBLAS threads cost several times more than they save (measured: 3 ms vs
        # 16 ms per evaluation on 17k frames).
        with threadpoolctl.threadpool_limits(1, user_api="blas"):
            import scipy.optimize  # deferred: heavy (CONTRIBUTING.md, "Imports")
            res = scipy.optimize.minimize(
                lambda theta: net.loss_grad(theta, Xtr, Ytr), theta0, jac=True,
                method="L-BFGS-B", callback=callback,
                options={"maxiter": int(self.max_iter), "maxcor": 20, "gtol": 1e-7,
                         "ftol": 1e-10})
        self.train_s_ = time.perf_counter() - t0
        if not self.loss_curve_:
            state["theta"] = res.x
        return state

    # --- prediction ------------------------------------------------------------------------
    def _output_scale(self, sd):
        """Per-output divisor. ``"each"``: every output to unit variance (all parameters count
        alike in the loss). ``"block"``: one divisor per block (the first ``n_shape`` outputs,
        the rest), the block's RMS standard deviation: the blocks count alike, and within a
        block the parameters keep their relative variance, so the loss goes where the face
        moves (the first modes) rather than to high, barely audible modes."""
        sd = _safe_scale(sd)
        if self.output_scaling == "each":
            return sd
        k = int(self.n_shape) if self.n_shape is not None else len(sd)
        out = np.empty_like(sd)
        for sl in (slice(0, k), slice(k, len(sd))):
            if sd[sl].size:
                out[sl] = np.sqrt(np.mean(sd[sl] ** 2))
        return out

    def _standardise(self, X):
        if hasattr(self, "silence_"):
            X = self.silence_.transform(X)
        Z = (np.asarray(X, dtype=np.float64) - self.x_mean_) / self.x_scale_
        return np.clip(Z, self.x_lo_, self.x_hi_) if hasattr(self, "x_lo_") else Z

    def _check_fitted(self):
        if not hasattr(self, "W1_"):
            raise InputError("this VoiceNetwork is not trained yet: call fit() or load()")

    def predict(self, X, *, padded=False):
        """Visual parameters for each frame.

        Parameters
        ----------
        X : np.ndarray [shape=(T, D)]
            Audio features, one row per video frame.
        padded : bool
            False: ``X`` is a whole clip; its ends are padded by repeating the first and last
            rows, output T rows. True: ``X`` carries ``context`` extra rows at each end (a
            chunk with ``pad == (C, C)``, as a node with context receives), output ``T - 2C``.

        Returns
        -------
        np.ndarray [shape=(T or T - 2C, K), dtype=float64]
            Shape then appearance parameters in the AAM's units, within the training range.
        """
        self._check_fitted()
        X = np.asarray(X)
        if X.ndim != 2 or X.shape[1] != self.n_features_in_:
            raise InputError(f"the network expects features of shape (frames, "
                             f"{self.n_features_in_}), got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise InputError("audio features contain NaN or infinite values")
        C = int(self.context)
        Z = self._standardise(X)
        Z = stack_context_valid(Z, C, C) if padded else stack_context(Z, C, C)
        act = ACTIVATIONS[self.activation][0]
        Y = (act(Z @ self.W1_ + self.b1_) @ self.W2_ + self.b2_ + Z @ self.Wl_) * self.gain_
        return np.clip(Y * self.y_scale_ + self.y_mean_, self.y_lo_, self.y_hi_)

    # --- model folder ----------------------------------------------------------------------
    _ARRAYS = ("x_mean_", "x_scale_", "x_lo_", "x_hi_", "y_mean_", "y_scale_", "y_lo_", "y_hi_",
               "gain_", "W1_", "b1_", "W2_", "b2_", "Wl_")

    def save(self, folder):
        """Write the model folder (``manifest.json`` + ``arrays.npz``) atomically."""
        self._check_fitted()
        fields = {
            "params": self.get_params(),
            "n_features_in": int(self.n_features_in_), "n_outputs": int(self.n_outputs_),
            "training": {"n_iter": int(self.n_iter_), "best_iter": int(self.best_iter_),
                         "train_s": float(getattr(self, "train_s_", 0.0)),
                         "train_clips": [int(i) for i in self.train_clips_],
                         "val_clips": [int(i) for i in self.val_clips_],
                         "final_loss": self.loss_curve_[-1] if self.loss_curve_ else None,
                         "best_val_loss": min(self.val_curve_) if self.val_curve_ else None},
            "meta": self.meta,
        }
        arrays = {k.rstrip("_"): getattr(self, k) for k in self._ARRAYS}
        if hasattr(self, "silence_"):
            arrays.update(silence_floor=np.float64(self.silence_.floor_),
                          silence_row=self.silence_.row_)
        return write_model(folder, KIND, FORMAT_VERSION, arrays=arrays,
                           fields=fields, built_by={"module": f"{__name__}.VoiceNetwork"})

    @classmethod
    def load(cls, folder):
        """Read a model folder written by :meth:`save` (runtime model layer: checksums,
        :class:`InputError` naming the file and the field or array, no pickle)."""
        st = read_model(folder, KIND, FORMAT_VERSION, min_version=FORMAT_VERSION)
        params = st.field("params", dict)
        unknown = sorted(set(params) - set(cls._PARAMS))
        if unknown:
            raise InputError(f"{st.folder / 'manifest.json'}: field 'fields.params' has "
                             f"unknown parameters {unknown}")
        self = cls(**params)
        for k in cls._ARRAYS:
            setattr(self, k, st.array(k.rstrip("_"), dtype=np.float64))
        self.n_features_in_ = st.field("n_features_in", int)
        self.n_outputs_ = st.field("n_outputs", int)
        if "silence_row" in st.arrays:   # models saved before the silence floor have none
            self.silence_ = SilenceFloor(self.silence_column)
            self.silence_.floor_ = float(st.array("silence_floor"))
            self.silence_.row_ = st.array("silence_row", ndim=1, dtype=np.float64)
        validate_params(self)
        manifest = st.fields
        tr = manifest.get("training", {})
        self.n_iter_, self.best_iter_ = tr.get("n_iter", 0), tr.get("best_iter", 0)
        self.train_s_ = tr.get("train_s", 0.0)
        self.train_clips_, self.val_clips_ = tr.get("train_clips", []), tr.get("val_clips", [])
        self.loss_curve_, self.val_curve_ = [], []
        self.meta = manifest.get("meta", {})
        return self


def _split_groups(n, groups, fraction, rng):
    """``(val, train)`` clip indices: ``round(fraction * n_groups)`` (at least 1 when
    ``fraction > 0``) whole groups for validation, chosen by ``rng``. Without groups every clip
    is its own group (the same draw as before groups existed)."""
    if groups is None:
        keys = list(range(n))
    else:
        if len(groups) != n:
            raise InputError(f"{len(groups)} groups for {n} clips")
        keys = list(dict.fromkeys(groups))
    n_val = max(1, int(round(fraction * len(keys)))) if fraction > 0 else 0
    held = {keys[i] for i in rng.permutation(len(keys))[:n_val].tolist()}
    member = range(n) if groups is None else groups
    val = [i for i, g in enumerate(member) if g in held]
    return val, [i for i in range(n) if i not in set(val)]


def _safe_scale(sd):
    sd = np.asarray(sd, dtype=np.float64)
    return np.where(sd > 1e-12, sd, 1.0)


def _check_clips(X_clips, Y_clips, masks):
    if isinstance(X_clips, np.ndarray) or isinstance(Y_clips, np.ndarray):
        raise InputError("fit() takes lists of per-clip arrays (whole clips), not one array")
    X_clips = [np.asarray(x, dtype=np.float64) for x in X_clips]
    Y_clips = [np.asarray(y, dtype=np.float64) for y in Y_clips]
    if len(X_clips) != len(Y_clips):
        raise InputError(f"{len(X_clips)} feature clips but {len(Y_clips)} parameter clips")
    if len(X_clips) < 2:
        raise InputError(f"training needs at least 2 clips (one for early stopping), "
                         f"got {len(X_clips)}")
    if masks is None:
        masks = [np.ones(len(y), bool) for y in Y_clips]
    masks = [np.asarray(m, bool).reshape(-1) for m in masks]
    for i, (x, y, m) in enumerate(zip(X_clips, Y_clips, masks)):
        if x.ndim != 2 or y.ndim != 2:
            raise InputError(f"clip {i}: features and parameters must be 2-D (frames, dims), "
                             f"got {x.shape} and {y.shape}")
        if len(x) != len(y) or len(m) != len(y):
            raise InputError(f"clip {i}: {len(x)} feature frames, {len(y)} parameter frames "
                             f"and {len(m)} mask entries")
        if x.shape[1] != X_clips[0].shape[1] or y.shape[1] != Y_clips[0].shape[1]:
            raise InputError(f"clip {i}: dimensions {x.shape[1]}/{y.shape[1]} differ from clip "
                             f"0's {X_clips[0].shape[1]}/{Y_clips[0].shape[1]}")
        if not np.all(np.isfinite(x)):
            raise InputError(f"clip {i}: NaN or infinite audio features")
        m &= np.isfinite(y).all(1)
    return X_clips, Y_clips, masks


def _training_clips(features, tracks, clips, augmented, phones, fps):
    """``(X, Y, M, G)`` lists for :meth:`VoiceNetwork.fit`: each clip's features (each feature
    set: the original, then the augmented copies; recognised phone classes appended when
    ``phones`` is given), its visual parameters, converged mask and group (the clip)."""
    missing = [c for c in clips if c not in features or c not in tracks]
    if missing:
        raise InputError(f"train_voice_network: clips without features or a track: "
                         f"{missing[:5]}")
    missing = [c for c in clips if phones is not None and c not in phones]
    if missing:
        raise InputError(f"train_voice_network: clips without recognised phones: {missing[:5]}")
    sets = {"original": features, **(augmented or {})}
    X, Y, M, G = [], [], [], []
    for c in clips:
        v = visual_params(tracks[c]["params"])
        conv = tracks[c].get("converged")
        for label, feats in sets.items():
            if c not in feats:
                raise InputError(f"train_voice_network: clip {c!r} has no {label} features")
            f = np.asarray(feats[c])
            if len(f) != len(v):
                raise InputError(f"train_voice_network: clip {c!r} has {len(f)} audio frames "
                                 f"({label}) but {len(v)} tracked frames")
            X.append(f if phones is None else with_phones(f, phones[c], fps=fps))
            Y.append(v)
            M.append(np.ones(len(v), bool) if conv is None else np.asarray(conv, bool))
            G.append(c)
    return X, Y, M, G


def train_voice_network(features, tracks, clips, *, feature="mfcc", feature_options=None,
                        aam=None, sr=16000, fps=25.0, window_s=0.040, augmented=None,
                        phones=None, progress=None, **params):
    """Fit a :class:`VoiceNetwork` on the given clips of a tracked corpus.

    Parameters
    ----------
    features : dict clip -> np.ndarray [shape=(T, D)]
        Per-frame audio features (``speech.common.corpus_features``), rows aligned with the
        track's frames.
    tracks : dict clip -> ClipTrack
        The AAM tracks (``params`` (T, 4 + n_shape + n_app), ``converged`` (T,)).
    clips : list of str
        The training clips (never the held-out ones of ``split_clips``).
    feature, feature_options, sr, fps, window_s
        How the features were computed; recorded in the model so a mapping node can check its
        input.
    aam : AAM or None
        Supplies ``n_shape``, ``n_app``, ``default_similarity`` and ``frame_size`` for rendering
        (without it the similarity is the median tracked one).
    augmented : dict label -> (dict clip -> np.ndarray [shape=(T, D)]) or None
        Extra feature sets of the same clips (the training audio transformed, e.g. the
        vocal-tract-length warps of :func:`augment_warps`), each trained on with the clip's own
        visual targets; a clip and its copies are held back for early stopping together.
        Recorded in ``meta["augmented"]``.
    phones : dict clip -> PhoneTrack or None
        Phones recognised in each clip's audio (``text.align_corpus`` with ``recognise``): their
        classes (:func:`~.common.phone_features`) are appended to every feature set of the clip,
        and the network then needs the same from any recording it maps
        (``meta["phone_classes"]``).
    progress : callable or None
        Passed to :meth:`VoiceNetwork.fit` (per L-BFGS iteration; may raise to stop).
    **params
        :class:`VoiceNetwork` parameters (``hidden``, ``context``, ``alpha``, ...).

    Returns
    -------
    VoiceNetwork
    """
    clips = list(clips)
    X, Y, M, G = _training_clips(features, tracks, clips, augmented, phones, fps)
    if aam is not None:
        params.setdefault("n_shape", int(aam.n_shape))
    # MFCC 0 and log energy are the frame's energy: floor inputs to the corpus's silence.
    params.setdefault("silence_column", 0 if feature in ("mfcc", "energy") else None)
    net = VoiceNetwork(**params).fit(X, Y, M, groups=G, progress=progress)
    sims = np.concatenate([np.asarray(tracks[c]["params"], float)[:, :N_SIMILARITY]
                           for c in clips])
    meta = {"feature": feature, "feature_options": dict(feature_options or {}), "sr": sr,
            "fps": fps, "window_s": window_s, "n_train_clips": len(clips),
            "n_train_frames": int(sum(m.sum() for m in M)),
            "augmented": [str(k) for k in (augmented or {})],
            "train_clip_names": clips, "default_similarity": np.median(sims, 0).tolist()}
    if phones is not None:
        meta["phone_classes"] = list(PHONE_CLASSES)
    if aam is not None:
        meta.update(n_shape=int(aam.n_shape), n_app=int(aam.n_app),
                    frame_size=[int(v) for v in aam.frame_size],
                    default_similarity=np.asarray(aam.default_similarity, float).tolist())
    net.meta = meta
    return net


def uses_phones(net):
    """Whether ``net`` reads recognised phone classes beside its audio features."""
    return bool(getattr(net, "meta", {}).get("phone_classes"))


def check_phones(net, phones, what="speech.map_network"):
    """Whether ``net`` reads phones; :class:`InputError` naming ``what`` when it does and
    ``phones`` is None, or its phone classes are not this version's."""
    if not uses_phones(net):
        return False
    if phones is None:
        raise InputError(f"{what}: the network was trained with recognised phones; connect "
                         f"the recording's phones (text.align without a transcript)")
    if list(net.meta["phone_classes"]) != list(PHONE_CLASSES):
        raise InputError(f"{what}: the network's phone classes {net.meta['phone_classes']} "
                         f"are not this version's {list(PHONE_CLASSES)}; retrain it")
    return True


def network_inputs(net, features, phones=None, t_s=None, *, what="speech.map_network"):
    """The rows ``net`` reads: ``features``, with the classes of ``phones`` (a PhoneTrack of
    the same recording) appended when the network was trained with them (``t_s``: the rows'
    instants, default row t at ``t / fps``)."""
    if not check_phones(net, phones, what):
        return features
    return with_phones(features, phones, t_s, fps=float(net.meta.get("fps", 25.0)))


def predict_params(net, features, *, padded=False, similarity=None, phones=None, t_s=None):
    """AAMParams rows ``(T, 4 + n_shape + n_app)``: the network's p and lambda behind
    ``similarity`` (default: the one recorded at training, ``meta["default_similarity"]``);
    ``phones``: the recording's PhoneTrack, for a network trained with phones (``t_s``: the
    feature rows' instants, default row t at ``t / fps``)."""
    features = network_inputs(net, features, phones, t_s, what="VoiceNetwork")
    sim = net.meta.get("default_similarity") if similarity is None else similarity
    if sim is None:
        raise InputError("VoiceNetwork: no similarity given and the model records none")
    return full_params(net.predict(features, padded=padded), sim)

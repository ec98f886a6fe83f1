"""Audio framing and per-frame features aligned to video frames (librosa-style functions).

Conventions
-----------
- Time axis first: features are ``(T, D)`` float32, one row per *video* frame.
- Video frame ``t`` is the instant ``t / fps`` seconds after the first video frame. Audio frame
  ``t`` is the ``window_s`` (40 ms by default) of samples centred on that instant, zero-padded
  where it runs past either end of the recording (:func:`frame_audio`). Audio frame ``t`` and
  video frame ``t`` therefore describe the same instant, and the hop is ``1 / fps``.
- Every feature below is computed from one frame alone (no look-ahead, no statistics over the
  recording), so a stream fed one frame at a time gives the same numbers as a whole clip. The
  two exceptions declare it: :func:`deltas` needs ``width // 2`` frames either side, and
  :func:`track_formants` is causal with state (the previous frame's formants).
- Silence, clipping and very short input give finite features: a fixed, deterministic noise
  floor (``NOISE_FLOOR``, about -100 dBFS) is added to every frame before the LPC analysis
  (white-noise correction: it keeps the normal equations well conditioned on digital silence),
  and logs use ``amin``.
"""

from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np
from numpy.polynomial import chebyshev

from facegraph.nodes.common import SoundReader, Waveform
from facegraph.nodes.io.media import read_audio
from facegraph.runtime import InputError

KINDS = ("mfcc", "lpc", "lsf", "formants", "energy")
DEFAULT_SR = 16000
DEFAULT_FPS = 25.0
DEFAULT_WINDOW_S = 0.040
NOISE_FLOOR = 1e-5  # RMS of the fixed noise added before LPC (about -100 dBFS)
NOMINAL_FORMANTS = (500.0, 1500.0, 2500.0, 3500.0, 4500.0, 5500.0)  # Hz, a neutral vocal tract


# --------------------------------------------------------------------------------------------
# waveform in, mono at a chosen rate out
# --------------------------------------------------------------------------------------------
def to_mono(waveform, sr=DEFAULT_SR, *, what="audio"):
    """Mono float32 samples at ``sr`` from a :class:`Waveform` of any rate and channel count.

    Parameters
    ----------
    waveform : Waveform or (np.ndarray, int)
        Samples ``(n,)`` or ``(n, channels)`` and their rate in Hz.
    sr : int > 0
        The rate to resample to (soxr HQ: the samples ``librosa.resample(..., res_type="soxr_hq")``
        gives; see :class:`~facegraph.nodes.common.SoundReader`, which reads a long sound
        by windows instead).
    what : str
        Named in error messages (a file name, a node id).

    Returns
    -------
    y : np.ndarray [shape=(n',), dtype=float32]
        In [-1, 1] (samples beyond full scale, as in clipped recordings, are clipped).
    """
    if not (isinstance(sr, (int, np.integer)) and sr > 0):
        raise InputError(f"{what}: target sample rate must be a positive integer, got {sr!r}")
    reader = SoundReader(waveform, sr, what=what)  # the one implementation: see its rules
    return reader.read(0, len(reader))


def n_video_frames(n_samples, sr, fps=DEFAULT_FPS):
    """The number of video frames whose instant ``t / fps`` falls inside ``n_samples`` of audio
    (``ceil(duration * fps)``, at least 1)."""
    return max(1, int(np.ceil(n_samples * fps / float(sr) - 1e-9)))


def frame_times_us(n_frames, fps=DEFAULT_FPS):
    """int64 (T,): microsecond timestamps of video frames ``0..n_frames-1`` (``t / fps``)."""
    return np.round(np.arange(n_frames) * (1e6 / fps)).astype(np.int64)


def frame_audio(y, sr, *, fps=DEFAULT_FPS, n_frames=None, window_s=DEFAULT_WINDOW_S,
                offset_s=0.0, first=0):
    """Cut ``y`` into windows centred on the video frames' instants.

    Parameters
    ----------
    y : np.ndarray [shape=(n,)] or SoundReader
        Mono samples, or a reader of a long recording at ``sr`` (only the samples of the
        frames asked for are read).
    sr : number > 0
        Sample rate of ``y`` in Hz.
    fps : number > 0
        Video frame rate; frame ``t`` is at ``t / fps`` seconds (the hop is ``sr / fps`` samples).
    n_frames : int > 0 or None
        Frames to return (the video's frame count); default :func:`n_video_frames`.
    window_s : number > 0
        Window length in seconds (40 ms = one frame at 25 fps).
    offset_s : number
        Time of the first sample of ``y`` relative to video frame 0 (0 for GRID: both streams
        start at pts 0).
    first : int >= 0
        Return frames ``first .. first + n_frames - 1`` only (``n_frames`` then required):
        a long recording framed a block at a time, each window identical to the whole call's.

    Returns
    -------
    frames : np.ndarray [shape=(n_frames, window), dtype=float32]
        ``window = round(window_s * sr)`` samples; row ``t`` covers samples
        ``[c_t - window // 2, c_t - window // 2 + window)`` with ``c_t = round((t / fps -
        offset_s) * sr)``; samples outside ``y`` are zero.
    """
    if not isinstance(y, SoundReader):
        y = np.asarray(y, dtype=np.float32).reshape(-1)
    if fps <= 0 or window_s <= 0 or sr <= 0:
        raise InputError(f"frame_audio: fps, window_s and sr must be > 0 "
                         f"(got {fps}, {window_s}, {sr})")
    window = int(round(window_s * sr))
    if window < 2:
        raise InputError(f"frame_audio: window_s={window_s} s is under 2 samples at {sr} Hz")
    if n_frames is None:
        n_frames = n_video_frames(len(y), sr, fps)
    n_frames = int(n_frames)
    if n_frames < 1:
        raise InputError(f"frame_audio: n_frames must be >= 1, got {n_frames}")
    centres = np.round((np.arange(first, first + n_frames) / fps - offset_s) * sr).astype(
        np.int64)
    starts = centres - window // 2
    lo, hi = int(starts[0]), int(starts[-1] + window)  # only the samples these frames cover
    if isinstance(y, SoundReader):
        padded = y.read(lo, hi)
    else:
        padded = np.zeros(hi - lo, dtype=np.float32)
        a, b = max(lo, 0), min(hi, len(y))
        if b > a:
            padded[a - lo:b - lo] = y[a:b]
    idx = (starts - lo)[:, None] + np.arange(window)[None, :]
    return padded[idx]


class AudioFramer:
    """Live framing: push sample blocks of any size as they arrive (a microphone, a network
    stream), get the windows of :func:`frame_audio` as soon as each is complete.

    A ring buffer holds the samples from the next window's start on; window ``t`` is released
    once the sample ``c_t + window // 2`` has arrived (half a window, 20 ms, after its instant),
    and :meth:`flush` releases the rest zero-padded. The windows are identical, sample for
    sample, to ``frame_audio`` of the whole recording.

    Parameters
    ----------
    sr, fps, window_s, offset_s : as :func:`frame_audio`
    """

    def __init__(self, sr, *, fps=DEFAULT_FPS, window_s=DEFAULT_WINDOW_S, offset_s=0.0):
        self.sr, self.fps, self.offset_s = sr, fps, offset_s
        self.window = int(round(window_s * sr))
        self.t = 0                                   # next frame to release
        self.base = 0                                # absolute index of self.buf[0]
        self.buf = np.zeros(0, dtype=np.float32)

    def _start(self, t):
        return int(np.round((t / self.fps - self.offset_s) * self.sr)) - self.window // 2

    def _take(self, start):
        out = np.zeros(self.window, dtype=np.float32)
        lo, hi = max(start, self.base), min(start + self.window, self.base + len(self.buf))
        if hi > lo:
            out[lo - start:hi - start] = self.buf[lo - self.base:hi - self.base]
        return out

    def push(self, samples):
        """Append mono samples; returns the completed windows, (k, window) float32."""
        self.buf = np.concatenate([self.buf, np.asarray(samples, np.float32).reshape(-1)])
        end = self.base + len(self.buf)
        out = []
        while self._start(self.t) + self.window <= end:
            out.append(self._take(self._start(self.t)))
            self.t += 1
        keep = max(self._start(self.t), self.base)   # drop what no later window needs
        self.buf, self.base = self.buf[keep - self.base:], keep
        return np.stack(out) if out else np.zeros((0, self.window), np.float32)

    def flush(self, n_frames=None):
        """The remaining windows, zero-padded: up to ``n_frames`` in all (default: every frame
        whose instant lies inside the samples pushed, as :func:`n_video_frames`)."""
        total = n_frames or n_video_frames(self.base + len(self.buf), self.sr, self.fps)
        out = [self._take(self._start(t)) for t in range(self.t, total)]
        self.t = max(self.t, total)
        return np.stack(out) if out else np.zeros((0, self.window), np.float32)


# --------------------------------------------------------------------------------------------
# features of frames (T, window) -> (T, D)
# --------------------------------------------------------------------------------------------
def _check_frames(frames, what="frames"):
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 2 or frames.shape[1] < 2:
        raise InputError(f"{what}: expected audio frames (T, window), got shape {frames.shape}")
    if not np.isfinite(frames).all():
        raise InputError(f"{what}: audio frames contain NaN or infinite samples")
    return frames


@lru_cache(maxsize=32)
def _mel_basis(sr, n_fft, n_mels, fmin, fmax):
    import librosa  # deferred: heavy (CONTRIBUTING.md, "Imports")
    # Sparse (each triangle spans a few bins): the product is ~0.1 ms for a clip; the dense
    # (T, 513) @ (513, 40) product goes through multi-threaded BLAS, whose thread start-up costs
    # tens of times more than the arithmetic at this size (measured on the shared 2-core box).
    import scipy.sparse  # deferred: heavy (CONTRIBUTING.md, "Imports")
    return scipy.sparse.csr_matrix(
        librosa.filters.mel(sr=sr, n_fft=n_fft, n_mels=n_mels, fmin=fmin, fmax=fmax).astype(
            np.float64))


@lru_cache(maxsize=32)
def _window(name, n):
    import scipy.signal  # deferred: heavy (CONTRIBUTING.md, "Imports")
    return scipy.signal.get_window(name, n, fftbins=True)


def _n_fft(window):
    return int(2 ** np.ceil(np.log2(window)))


@lru_cache(maxsize=64)
def _warped_mel_basis(sr, n_fft, n_mels, fmin, fmax, warp):
    """The mel filterbank applied to the spectrum with its frequency axis scaled by ``warp``:
    filter m sees ``S(f / warp)`` (linear interpolation between FFT bins, zero past Nyquist),
    i.e. every formant moved ``warp`` times higher, as from a vocal tract ``warp`` times
    shorter. One sparse matrix, so a warped MFCC costs what a plain one does."""
    basis = _mel_basis(sr, n_fft, n_mels, fmin, fmax)
    if warp == 1.0:
        return basis
    n_bins = 1 + n_fft // 2
    src = np.arange(n_bins) / warp                 # source bin (fractional) of each output bin
    lo = np.floor(src).astype(int)
    frac = src - lo
    keep = lo + 1 < n_bins
    rows = np.concatenate([np.nonzero(keep)[0]] * 2)
    cols = np.concatenate([lo[keep], lo[keep] + 1])
    vals = np.concatenate([1.0 - frac[keep], frac[keep]])
    import scipy.sparse  # deferred: heavy (CONTRIBUTING.md, "Imports")
    interp = scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(n_bins, n_bins))
    return scipy.sparse.csr_matrix(basis @ interp)


def mfcc(frames, sr, *, n_mfcc=13, n_mels=40, fmin=0.0, fmax=None, n_fft=None, amin=1e-10,
         warp=1.0):
    """MFCCs per frame (librosa's mel filterbank and DCT on each frame's power spectrum).

    Parameters
    ----------
    frames : np.ndarray [shape=(T, window)]
    sr : number > 0  [Hz]
    n_mfcc, n_mels : int > 0
    fmin, fmax : number  [Hz]  band of the mel filterbank (``fmax`` default ``sr / 2``)
    n_fft : int or None  FFT size (default: the next power of two >= window)
    amin : number > 0  floor of the mel power before the log (silence stays finite)
    warp : number > 0  vocal-tract-length warp: the spectrum's frequency axis is scaled by
        ``warp`` before the filterbank (> 1: formants higher, as a shorter vocal tract; used to
        augment training audio, see ``speech.network``)

    Returns
    -------
    np.ndarray [shape=(T, n_mfcc), dtype=float32]

    Notes
    -----
    The log is ``librosa.power_to_db(ref=1, top_db=None)``: no clipping relative to the loudest
    frame, which would make a frame's features depend on the rest of the recording.
    """
    import librosa  # deferred: heavy (CONTRIBUTING.md, "Imports")
    frames = _check_frames(frames)
    n_fft = n_fft or _n_fft(frames.shape[1])
    z = np.fft.rfft(frames * _window("hann", frames.shape[1]), n=n_fft, axis=1)
    spec = z.real ** 2 + z.imag ** 2                                        # (T, 1 + n_fft // 2)
    if not warp > 0:
        raise InputError(f"mfcc: warp must be > 0, got {warp!r}")
    mel_t = _warped_mel_basis(float(sr), n_fft, n_mels, float(fmin),
                              None if fmax is None else float(fmax), float(warp)) @ spec.T
    log_mel = librosa.power_to_db(np.asarray(mel_t), ref=1.0, amin=amin, top_db=None)
    return librosa.feature.mfcc(S=log_mel, n_mfcc=n_mfcc).T.astype(np.float32)


def energy(frames, *, amin=1e-10):
    """Log energy per frame: ``10 log10(mean(x^2) + amin)`` dB re full scale; (T, 1) float32."""
    frames = _check_frames(frames)
    return (10.0 * np.log10(np.mean(frames ** 2, axis=1) + amin))[:, None].astype(np.float32)


@lru_cache(maxsize=32)
def _noise(n):
    # Deterministic: the same vector for every frame, in batch and streaming alike.
    return np.random.default_rng(12345).standard_normal(n) * NOISE_FLOOR


def lpc(frames, *, order=12, preemph=0.97, window="hamming"):
    """LPC polynomial per frame (Burg's method, ``librosa.lpc``).

    Each frame is pre-emphasised (``x[n] - preemph * x[n-1]`` within the frame), windowed and
    given the fixed ``NOISE_FLOOR`` (see the module docstring), so silence and near-silence
    give a stable, finite polynomial.

    Returns
    -------
    a : np.ndarray [shape=(T, order + 1), dtype=float64]
        ``A(z) = a[0] + a[1] z^-1 + ... + a[p] z^-p`` with ``a[0] == 1``; minimum phase.
    """
    import librosa  # deferred: heavy (CONTRIBUTING.md, "Imports")
    frames = _check_frames(frames)
    if not (isinstance(order, (int, np.integer)) and 1 <= order < frames.shape[1] - 1):
        raise InputError(f"lpc: order must be an integer in [1, {frames.shape[1] - 2}], "
                         f"got {order!r}")
    x = frames[:, 1:] - preemph * frames[:, :-1] if preemph else frames
    x = x * _window(window, x.shape[1]) + _noise(x.shape[1])
    a = librosa.lpc(x, order=int(order), axis=-1)
    if not np.isfinite(a).all():  # Burg cannot fail on a noise-floored frame; say so if it does
        raise InputError("lpc: non-finite LPC coefficients (degenerate frame)")
    return a


def _deflate(c, root):
    """Divide polynomials (rows of ``c``, highest power first) by ``(z - root)``; drops the
    remainder (zero when ``root`` is a root). Synthetic division, vectorised over rows."""
    out = np.empty((c.shape[0], c.shape[1] - 1))
    acc = np.zeros(c.shape[0])
    for k in range(c.shape[1] - 1):
        acc = c[:, k] + root * acc
        out[:, k] = acc
    return out


def _roots(c):
    """Roots of many polynomials at once (rows of ``c``, highest power first, ``c[:, 0] != 0``):
    eigenvalues of their companion matrices in one batched ``np.linalg.eigvals`` call
    (``np.roots`` does the same one polynomial at a time)."""
    c = c / c[:, :1]
    n = c.shape[1] - 1
    comp = np.zeros((c.shape[0], n, n))
    comp[:, 0, :] = -c[:, 1:]
    comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return np.linalg.eigvals(comp)


@lru_cache(maxsize=16)
def _cheb_to_power(m):
    """(m + 1, m + 1): column k holds T_k(x) in the power basis, lowest power first."""
    out = np.zeros((m + 1, m + 1))
    for k in range(m + 1):
        e = np.zeros(k + 1)
        e[k] = 1.0
        out[:k + 1, k] = chebyshev.cheb2poly(e)
    return out


def _symmetric_roots_cos(g):
    """For palindromic polynomials ``g`` (rows, degree 2m, any coefficient order since they
    are symmetric), the cosines ``x = cos(w)`` of their unit-circle roots ``e^{+-jw}``: (T, m).

    ``z^-m G(z) = g_m + sum_k 2 g_{m-k} cos(k w)`` is a Chebyshev series in x = cos(w) of degree
    m, so its roots are the eigenvalues of an m x m companion matrix instead of the
    2m x 2m one of G (half the size, real roots, batched over rows)."""
    m = (g.shape[1] - 1) // 2
    cheb = np.concatenate([g[:, m:m + 1], 2.0 * g[:, m - 1::-1]], axis=1)   # c_0 .. c_m
    power = cheb @ _cheb_to_power(m).T                                     # lowest power first
    x = _roots(power[:, ::-1]).real
    return np.clip(x, -1.0, 1.0)


def lpc_to_lsf(a):
    """Line spectral frequencies of LPC polynomials.

    ``P(z) = A(z) + z^-(p+1) A(1/z)`` and ``Q(z) = A(z) - z^-(p+1) A(1/z)`` have their roots on
    the unit circle, interleaved, when ``A`` is minimum phase; their trivial roots at ``z = -1``
    and ``z = 1`` are divided out and the angles of the rest in (0, pi) are the LSFs. The
    remaining palindromic polynomials are solved in ``x = cos(w)`` (:func:`_symmetric_roots_cos`).

    Parameters
    ----------
    a : np.ndarray [shape=(T, p + 1)]  with ``a[:, 0] == 1``

    Returns
    -------
    lsf : np.ndarray [shape=(T, p)]  radians, sorted, in (0, pi)
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    p = a.shape[1] - 1
    ext = np.concatenate([a, np.zeros((len(a), 1))], axis=1)   # coefficients of z^0..z^-(p+1)
    rev = ext[:, ::-1]
    P, Q = ext + rev, ext - rev                                  # as polynomials in z, high first
    if p % 2 == 0:
        P, Q = _deflate(P, -1.0), _deflate(Q, 1.0)
    else:
        Q = _deflate(_deflate(Q, 1.0), -1.0)
    x = np.concatenate([_symmetric_roots_cos(P), _symmetric_roots_cos(Q)], axis=1)
    return np.sort(np.arccos(x), axis=1)


def lsf_to_lpc(lsf):
    """The LPC polynomial ``(T, p + 1)`` of line spectral frequencies ``(T, p)`` (inverse of
    :func:`lpc_to_lsf`): the odd-indexed LSFs are P's roots, the even-indexed Q's."""
    lsf = np.atleast_2d(np.asarray(lsf, dtype=np.float64))
    p = lsf.shape[1]
    out = np.empty((len(lsf), p + 1))
    for i, w in enumerate(lsf):
        P = np.array([1.0, 1.0]) if p % 2 == 0 else np.array([1.0])
        Q = np.array([1.0, -1.0]) if p % 2 == 0 else np.array([1.0, 0.0, -1.0])
        for k, wk in enumerate(w):
            quad = np.array([1.0, -2.0 * np.cos(wk), 1.0])
            if k % 2 == 0:
                P = np.convolve(P, quad)
            else:
                Q = np.convolve(Q, quad)
        out[i] = 0.5 * (P + Q)[:p + 1]
    return out


def lsf(frames, *, order=12, preemph=0.97, window="hamming"):
    """Line spectral frequencies per frame (radians in (0, pi), sorted): (T, order) float32."""
    return lpc_to_lsf(lpc(frames, order=order, preemph=preemph, window=window)).astype(np.float32)


def formant_candidates(a, sr, *, fmin=90.0, fmax=5500.0, max_bandwidth=1000.0):
    """Resonances of LPC polynomials: the roots of ``A`` in the upper half plane.

    Returns
    -------
    freqs, bws : np.ndarray [shape=(T, p)]  Hz, sorted by frequency per row; ``nan`` where a
        root is not a formant candidate (real root, below ``fmin``, above ``fmax`` (the formant
        ceiling, 5500 Hz as Praat uses) or within 50 Hz of Nyquist, or bandwidth
        ``-sr / pi * ln|z|`` above ``max_bandwidth``).
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    r = _roots(a)
    f = np.angle(r) * sr / (2 * np.pi)
    bw = -np.log(np.maximum(np.abs(r), 1e-12)) * sr / np.pi
    ok = (r.imag > 0) & (f >= fmin) & (f <= min(fmax, sr / 2 - 50)) & (bw <= max_bandwidth)
    f = np.where(ok, f, np.nan)
    bw = np.where(ok, bw, np.nan)
    order = np.argsort(np.where(ok, f, np.inf), axis=1)
    return np.take_along_axis(f, order, 1), np.take_along_axis(bw, order, 1)


def track_formants(freqs, bws, *, n_formants=4, state=None, smooth=0.3):
    """Assign candidate resonances to formant slots F1..Fn with continuity over time.

    Per frame, the order-preserving choice of ``n_formants`` candidates that minimises
    ``sum_k |log(f_k / prev_k)| + smooth * |log(f_k / nominal_k)|`` (``prev`` is the previous
    frame's tracked formants, ``nominal`` a neutral tract: 500, 1500, 2500, ... Hz). A frame
    with fewer candidates than slots takes them as the lowest formants and holds the rest at
    their previous values (kept increasing). Causal: frame t depends on frames <= t only,
    so a stream tracked packet by packet (passing ``state`` on) equals the whole clip at once.

    Parameters
    ----------
    freqs, bws : np.ndarray [shape=(T, C)]  candidates from :func:`formant_candidates`
    n_formants : int in [1, 6]
    state : (np.ndarray, np.ndarray) or None  previous ``(freqs, bws)`` of shape (n_formants,)

    Returns
    -------
    out : np.ndarray [shape=(T, 2 * n_formants)]  F1..Fn then B1..Bn, Hz
    state : (np.ndarray, np.ndarray)  to pass to the next call
    """
    nominal = np.array(NOMINAL_FORMANTS[:n_formants])
    if state is None:
        prev_f, prev_b = nominal.copy(), np.full(n_formants, 100.0)
    else:
        prev_f, prev_b = (np.array(s, dtype=np.float64) for s in state)
    log_nominal = np.log(nominal)
    out = np.empty((len(freqs), 2 * n_formants))
    # Written as a per-frame loop: the assignment is a tiny combinatorial choice (at most
    # C choose n candidates) with a sequential dependency, which does not vectorise over frames.
    for t in range(len(freqs)):
        ok = ~np.isnan(freqs[t])
        f, b = freqs[t][ok], bws[t][ok]
        log_prev = np.log(prev_f)
        if len(f) >= n_formants:
            combos = _combinations(len(f), n_formants)
            lf = np.log(f)[combos]                                    # (n_combos, n)
            cost = (np.abs(lf - log_prev).sum(1) + smooth * np.abs(lf - log_nominal).sum(1))
            pick = combos[np.argmin(cost)]
            new_f, new_b = f[pick], b[pick]
        else:  # fewer resonances than slots: they are the lowest formants; the rest hold
            new_f, new_b = prev_f.copy(), prev_b.copy()
            new_f[:len(f)], new_b[:len(f)] = f, b
            for k in range(len(f), n_formants):  # keep the held ones above, in order
                new_f[k] = max(new_f[k], new_f[k - 1] * 1.05) if k else new_f[k]
        out[t, :n_formants], out[t, n_formants:] = new_f, new_b
        prev_f, prev_b = new_f, new_b
    return out, (prev_f.copy(), prev_b.copy())


@lru_cache(maxsize=64)
def _combinations(n, k):
    return np.array(list(itertools.combinations(range(n), k)), dtype=np.int64).reshape(-1, k)


def formants(frames, sr, *, order=12, n_formants=4, bandwidths=True, preemph=0.97,
             window="hamming", state=None, return_state=False):
    """Tracked formant frequencies (and bandwidths) per frame, Hz.

    Returns
    -------
    np.ndarray [shape=(T, n_formants * (2 if bandwidths else 1)), dtype=float32]
        F1..Fn, then B1..Bn when ``bandwidths``; plus the tracker state when ``return_state``.
    """
    a = lpc(frames, order=order, preemph=preemph, window=window)
    return _formants_from_lpc(a, sr, order=order, n_formants=n_formants, bandwidths=bandwidths,
                              state=state, return_state=return_state)


def _formants_from_lpc(a, sr, *, order, n_formants=4, bandwidths=True, state=None,
                       return_state=False):
    if not (isinstance(n_formants, (int, np.integer)) and 1 <= n_formants <= 6):
        raise InputError(f"formants: n_formants must be in [1, 6], got {n_formants!r}")
    if 2 * n_formants > order:
        raise InputError(f"formants: order {order} cannot give {n_formants} formants "
                         f"(need order >= {2 * n_formants})")
    f, b = formant_candidates(a, sr)
    out, state = track_formants(f, b, n_formants=n_formants, state=state)
    if not bandwidths:
        out = out[:, :n_formants]
    out = out.astype(np.float32)
    return (out, state) if return_state else out


def deltas(features, *, width=5):
    """Regression deltas over ``width`` frames (``sum_k k (x[t+k] - x[t-k]) / (2 sum_k k^2)``),
    with the edge frames repeated past the ends: the same padding the schedulers use for a node
    with context ``(width // 2, width // 2)``, so batch and streaming agree.

    Parameters
    ----------
    features : np.ndarray [shape=(T, D)]
    width : odd int >= 3

    Returns
    -------
    np.ndarray [shape=(T, D), dtype=float32]
    """
    if width < 3 or width % 2 == 0:
        raise InputError(f"deltas: width must be an odd integer >= 3, got {width!r}")
    x = np.asarray(features, dtype=np.float64)
    n = width // 2
    padded = np.concatenate([np.repeat(x[:1], n, 0), x, np.repeat(x[-1:], n, 0)])
    return deltas_valid(padded, width=width)


def deltas_valid(padded, *, width=5):
    """:func:`deltas` of the interior frames of an already padded ``(T + width - 1, D)`` array."""
    n = width // 2
    x = np.asarray(padded, dtype=np.float64)
    T = len(x) - 2 * n
    num = sum(k * (x[n + k:n + k + T] - x[n - k:n - k + T]) for k in range(1, n + 1))
    return (num / (2.0 * sum(k * k for k in range(1, n + 1)))).astype(np.float32)


# --------------------------------------------------------------------------------------------
# the one entry point other families use
# --------------------------------------------------------------------------------------------
def frame_features(frames, kind, *, sr=DEFAULT_SR, **options):
    """Features of already-cut frames ``(T, window)``: dispatch on ``kind`` (see :data:`KINDS`)."""
    if kind == "mfcc":
        use_deltas = options.pop("deltas", False)
        out = mfcc(frames, sr, **options)
        return np.concatenate([out, deltas(out)], axis=1) if use_deltas else out
    if kind == "lpc":
        return lpc(frames, **options)[:, 1:].astype(np.float32)
    if kind == "lsf":
        return lsf(frames, **options)
    if kind == "formants":
        return formants(frames, sr, **options)
    if kind == "energy":
        return energy(frames, **options)
    raise InputError(f"unknown audio feature kind {kind!r}; expected one of {list(KINDS)}")


_LPC_KINDS = ("lpc", "lsf", "formants")
_LPC_OPTIONS = ("order", "preemph", "window")


def frame_features_many(frames, kinds, *, sr=DEFAULT_SR, options=None):
    """Several feature sets of the same frames at once: ``{kind: (T, D) float32}``.

    The same numbers as :func:`frame_features` per kind; the LPC analysis is run once for the
    kinds built on it (lpc, lsf, formants) when their LPC options agree.

    Parameters
    ----------
    frames : np.ndarray [shape=(T, window)]
    kinds : sequence of str
    options : dict kind -> dict of options, or None
    """
    options = options or {}
    out, lpc_cache = {}, {}
    for kind in kinds:
        opts = dict(options.get(kind, {}))
        if kind not in _LPC_KINDS:
            out[kind] = frame_features(frames, kind, sr=sr, **opts)
            continue
        lpc_opts = {k: opts.pop(k) for k in _LPC_OPTIONS if k in opts}
        key = tuple(sorted(lpc_opts.items()))
        if key not in lpc_cache:
            lpc_cache[key] = lpc(frames, **lpc_opts)
        a = lpc_cache[key]
        if kind == "lpc":
            out[kind] = a[:, 1:].astype(np.float32)
        elif kind == "lsf":
            out[kind] = lpc_to_lsf(a).astype(np.float32)
        else:
            out[kind] = _formants_from_lpc(a, sr, order=a.shape[1] - 1, **opts)
    return out


def feature_names(kind, **options):
    """Column names of :func:`clip_features` for ``kind`` and options."""
    if kind == "mfcc":
        n = options.get("n_mfcc", 13)
        names = [f"mfcc{i}" for i in range(n)]
        return names + [f"d_{s}" for s in names] if options.get("deltas") else names
    if kind in ("lpc", "lsf"):
        return [f"{kind}{i + 1}" for i in range(options.get("order", 12))]
    if kind == "formants":
        n = options.get("n_formants", 4)
        names = [f"F{i + 1}" for i in range(n)]
        return names + ([f"B{i + 1}" for i in range(n)] if options.get("bandwidths", True) else [])
    if kind == "energy":
        return ["log_energy_db"]
    raise InputError(f"unknown audio feature kind {kind!r}; expected one of {list(KINDS)}")


def clip_features(waveform, kind, *, sr=DEFAULT_SR, fps=DEFAULT_FPS, n_frames=None,
                  window_s=DEFAULT_WINDOW_S, offset_s=0.0, **options):
    """Per-video-frame audio features of a recording.

    Parameters
    ----------
    waveform : Waveform, (samples, sr), or path
        A path is decoded with ``facegraph.nodes.io.media.read_audio`` (WAV, FLAC, a video with
        sound, ...).
    kind : {"mfcc", "lpc", "lsf", "formants", "energy"}
    sr : int  analysis rate in Hz (the audio is resampled to it, mono)
    fps : float  video frame rate; row t is the instant t / fps
    n_frames : int or None  rows to return (the video's frame count); default from the duration
    window_s : float  analysis window in seconds
    offset_s : float  time of the first audio sample relative to video frame 0
    **options
        Passed to the feature function: ``n_mfcc``, ``n_mels``, ``deltas`` (mfcc); ``order``,
        ``preemph`` (lpc, lsf, formants); ``n_formants``, ``bandwidths`` (formants).

    Returns
    -------
    np.ndarray [shape=(T, D), dtype=float32]
    """
    if isinstance(waveform, (str, bytes)) or hasattr(waveform, "__fspath__"):
        waveform = read_audio(waveform)
    y = to_mono(waveform, sr)
    frames = frame_audio(y, sr, fps=fps, n_frames=n_frames, window_s=window_s, offset_s=offset_s)
    return frame_features(frames, kind, sr=sr, **options)

"""Writers: MP4 (H.264 + AAC, via PyAV), per-frame tracks (NPZ, CSV), PNG frames.

Every writer is atomic: it writes a temporary file beside the target and renames it into place
(``os.replace``) only when the file is complete, so a reader never sees half a file and a
failed run leaves the previous output untouched.
"""

from __future__ import annotations

import contextlib
import os
import zipfile
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from facegraph.nodes.common import Waveform, release_pages
from facegraph.nodes.io.pts import temp_beside
from facegraph.runtime import InputError

# Rates FFmpeg's native AAC encoder accepts; any other rate is resampled to 48 kHz.
AAC_RATES = (96000, 88200, 64000, 48000, 44100, 32000, 24000, 22050, 16000, 12000, 11025, 8000)


def _temp_beside(path, suffix):
    fd, tmp = temp_beside(path, suffix)
    os.close(fd)
    return tmp


def _unlink(p):
    try:
        os.unlink(p)
    except OSError:
        pass


@contextlib.contextmanager
def _atomic_file(path, suffix):
    """Yield a temporary path beside ``path``; when the block ends without an error it replaces
    ``path`` in one rename, on an error it is removed and ``path`` is left as it was."""
    tmp = _temp_beside(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        _unlink(tmp)
        raise


def _check_frames(frames, where):
    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise InputError(f"{where}: frames must be uint8 RGB of shape (T, H, W, 3), got "
                         f"{frames.dtype} {frames.shape}")
    return frames


def _audio_samples(samples, where):
    s = np.asarray(samples, dtype=np.float32)
    if s.ndim == 1:
        s = s[:, None]
    if s.ndim != 2 or s.shape[1] < 1:
        raise InputError(f"{where}: audio samples must have shape (n,) or (n, channels), "
                         f"got {s.shape}")
    # checked a block at a time and copied only when clipping is needed: an hour of sound
    # (maybe a memmap, see media.read_audio) is not duplicated
    step, clip = 1 << 20, False
    for i in range(0, len(s), step):
        b = s[i:i + step]
        if not np.all(np.isfinite(b)):
            raise InputError(f"{where}: audio samples contain NaN or infinite values")
        clip = clip or bool(len(b) and np.abs(b).max() > 1.0)
        release_pages(samples, b.ctypes.data + b.nbytes)
    return np.clip(s, -1.0, 1.0) if clip else s


class Mp4Writer:
    """Write an MP4 file frame by frame: H.264 video (libx264, yuv420p) and AAC audio.

    Parameters
    ----------
    path : str or Path
        The target file; it appears only when :meth:`close` succeeds (atomic).
    fps : float > 0
        Frame rate.
    audio : Waveform or None
        Sound for the whole file, known up front; it is interleaved with the video as frames
        arrive, and what is left is written at :meth:`close` (the file keeps all the audio even
        when it is longer than the video).
    audio_sr, audio_channels : int or None
        For audio that arrives in pieces through :meth:`write_audio` instead (streaming).
    t0_us : int or None
        The stream time that becomes file time 0 when frames come with timestamps; ``None``:
        the first frame's. Give 0 when the audio starts at stream time 0, so a stream whose
        first packets were dropped keeps its sound in sync (the file then starts late).
    crf : int in [0, 51]
        x264 quality (lower is better; 18 is visually lossless for most content).
    preset : str
        x264 speed preset.
    tune : str or None
        x264 tuning; ``"zerolatency"`` (no lookahead, no B-frames) keeps the per-frame cost
        even for live streams, where lookahead bursts would push frames past the flow limit.

    Odd frame sizes are padded by one edge-replicated row or column (yuv420p needs even sizes).
    Frames are placed by their timestamps when given (``pts = round(t * fps)``), so dropped
    frames in a live stream keep the audio in sync; otherwise one after another.

    Examples
    --------
    >>> with Mp4Writer("out.mp4", fps=25, audio=wave) as w:   # doctest: +SKIP
    ...     for t_us, frame in source:
    ...         w.write(frame[None], [t_us])
    """

    def __init__(self, path, fps=25.0, audio=None, *, audio_sr=None, audio_channels=None,
                 t0_us=None, crf=18, preset="veryfast", tune=None):
        given = fps
        try:
            fps = float(fps)
        except (TypeError, ValueError):
            fps = float("nan")
        if not (fps > 0 and np.isfinite(fps)):
            raise InputError(f"{path}: fps must be a positive number, got {given!r}")
        self.path = Path(path)
        self.fps = float(fps)
        self.crf, self.preset, self.tune = int(crf), str(preset), tune
        self._pending = np.zeros((0, 1), np.float32)
        self.audio_sr = None
        self.audio_channels = None
        if audio is not None:
            if not isinstance(audio, Waveform):
                raise InputError(f"{path}: audio must be a Waveform, got {type(audio).__name__}")
            self._pending = _audio_samples(audio.samples, f"{path} (audio from {audio.source})")
            self._mapped = audio.samples  # a memmap's pages are released as they are encoded
            self.audio_sr, self.audio_channels = int(audio.sr), min(self._pending.shape[1], 2)
            self._pending = self._pending[:, :self.audio_channels]
        elif audio_sr is not None:
            self.audio_sr, self.audio_channels = int(audio_sr), int(audio_channels or 1)
            self._pending = np.zeros((0, self.audio_channels), np.float32)
        self._container = None
        self._tmp = None
        self._size = None        # (H, W) of the frames given
        self._last_pts = -1
        self._t0 = None if t0_us is None else int(t0_us)
        self._audio_pts = 0      # samples sent to the encoder
        self.n_frames = 0

    # -- opening happens on the first frame, when the size is known --
    def _open(self, h, w):
        import av  # deferred: heavy (CONTRIBUTING.md, "Imports")
        self._tmp = _temp_beside(self.path, ".mp4")
        try:
            # faststart: the index goes in front (a second pass at close), so players and
            # browsers can start before the whole file has arrived
            c = av.open(self._tmp, "w", format="mp4", options={"movflags": "+faststart"})
            vs = c.add_stream("libx264", rate=Fraction(self.fps).limit_denominator(1001))
            vs.width, vs.height = w + (w % 2), h + (h % 2)
            vs.pix_fmt = "yuv420p"
            vs.options = {"crf": str(self.crf), "preset": self.preset}
            if os.environ.get("FACEGRAPH_WORKERS", "").isdigit():  # e.g. one per Dask worker
                vs.options["threads"] = os.environ["FACEGRAPH_WORKERS"]
            if self.tune:
                vs.options["tune"] = str(self.tune)
            self._vs, self._as = vs, None
            if self.audio_sr is not None:
                rate = self.audio_sr if self.audio_sr in AAC_RATES else 48000
                self._as = c.add_stream("aac", rate=rate,
                                        layout="stereo" if self.audio_channels == 2 else "mono")
                self._as.bit_rate = 128000
        except Exception as exc:
            _unlink(self._tmp)
            raise InputError(f"{self.path}: cannot open the MP4 encoder ({exc})") from None
        self._container = c
        self._size = (h, w)

    def write(self, frames, t_us=None, check=None):
        """Append frames: uint8 RGB (T, H, W, 3) or one (H, W, 3); ``t_us`` (T,) optional.
        ``check()`` is called before each frame and may raise to stop (cancellation)."""
        import av  # deferred: heavy (CONTRIBUTING.md, "Imports")
        frames = _check_frames(frames, self.path)
        if self._container is None:
            self._open(*frames.shape[1:3])
        elif frames.shape[1:3] != self._size:
            raise InputError(f"{self.path}: frame size changed from {self._size[1]}x"
                             f"{self._size[0]} to {frames.shape[2]}x{frames.shape[1]}")
        h, w = self._size
        if h % 2 or w % 2:
            frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        if t_us is not None:
            t_us = np.asarray(t_us, dtype=np.int64).reshape(-1)
            if len(t_us) != len(frames):
                raise InputError(f"{self.path}: {len(frames)} frames but {len(t_us)} timestamps")
            if self._t0 is None:
                self._t0 = int(t_us[0])
        for k, f in enumerate(frames):
            if check is not None:
                check()
            if t_us is None:
                pts = self._last_pts + 1
            else:
                pts = max(int(round((t_us[k] - self._t0) * self.fps / 1e6)), self._last_pts + 1)
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = pts
            self._mux(self._vs.encode(vf))
            self._last_pts = pts
            self.n_frames += 1
        self._pump_audio((self._last_pts + 1) / self.fps)

    def write_audio(self, samples):
        """Append audio samples (n,) or (n, channels) at ``audio_sr`` (streaming audio)."""
        if self.audio_sr is None:
            raise InputError(f"{self.path}: this writer was opened without audio")
        s = _audio_samples(samples, self.path)
        if s.shape[1] != self.audio_channels:
            s = s.mean(axis=1, keepdims=True) if self.audio_channels == 1 else np.repeat(
                s[:, :1], 2, axis=1)
        self._pending = np.concatenate([self._pending, s])
        if self._container is not None:
            self._pump_audio((self._last_pts + 1) / self.fps)

    def _pump_audio(self, until_s):
        """Encode pending audio up to ``until_s`` seconds of file time (``None``: all)."""
        import av  # deferred: heavy (CONTRIBUTING.md, "Imports")
        if self._as is None or not len(self._pending):
            return
        n = len(self._pending) if until_s is None else max(
            0, min(len(self._pending), int(round(until_s * self.audio_sr)) - self._audio_pts))
        if n == 0:
            return
        block, self._pending = self._pending[:n], self._pending[n:]
        af = av.AudioFrame.from_ndarray(np.ascontiguousarray(block.T), format="fltp",
                                        layout="stereo" if self.audio_channels == 2 else "mono")
        af.sample_rate = self.audio_sr
        af.pts = self._audio_pts
        af.time_base = Fraction(1, self.audio_sr)
        self._audio_pts += n
        self._mux(self._as.encode(af))
        if len(self._pending):
            release_pages(getattr(self, "_mapped", None), self._pending.ctypes.data)

    def _mux(self, packets):
        for p in packets:
            self._container.mux(p)

    def close(self, cut=False):
        """Flush the encoders, finish the file and move it into place. Returns the path.

        ``cut``: end the sound with the last frame instead of writing all of it (a stream
        stopped early: its file holds what was rendered, with its sound, and no more)."""
        if self._container is None:
            if self._tmp is None and self.n_frames == 0:
                raise InputError(f"{self.path}: no frames were written")
            return self.path
        try:
            self._mux(self._vs.encode(None))
            if self._as is not None:
                self._pump_audio((self._last_pts + 1) / self.fps if cut else None)
                self._pending = self._pending[:0]
                self._mux(self._as.encode(None))
            self._container.close()
        except Exception as exc:
            self.abort()
            raise InputError(f"{self.path}: writing the MP4 failed ({exc})") from None
        self._container = None
        os.replace(self._tmp, self.path)
        self._tmp = None
        return self.path

    def abort(self):
        """Stop without producing the file (the temporary file is removed)."""
        if self._container is not None:
            try:
                self._container.close()
            except Exception:
                pass
            self._container = None
        if self._tmp is not None:
            _unlink(self._tmp)
            self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_mp4(path, frames, fps=25.0, audio=None, t_us=None, **options):
    """Write frames (and audio) as an MP4 file, atomically.

    Parameters
    ----------
    path : str or Path
    frames : np.ndarray [shape=(T, H, W, 3), dtype=uint8]
        RGB frames.
    fps : float > 0
    audio : Waveform or None
        Encoded as AAC (all of it, even beyond the last frame).
    t_us : np.ndarray [shape=(T,)] or None
        Frame timestamps in microseconds (gaps are kept); ``None``: consecutive frames.
    **options
        ``crf``, ``preset``: see :class:`Mp4Writer`.

    Returns
    -------
    Path
    """
    frames = _check_frames(frames, path)
    if len(frames) == 0:
        raise InputError(f"{path}: no frames to write")
    with Mp4Writer(path, fps, audio, **options) as w:
        w.write(frames, t_us)
    return Path(path)


# --- tracks ---------------------------------------------------------------------------------

_TRACK_DTYPES = {"landmarks": np.float64, "params": np.float64, "timestamps_us": np.int64,
                 "converged": bool}


def check_track(track, where="track", fps=25.0, cast=True):
    """Validate and normalise a track dict; returns a new dict.

    Keys: ``landmarks`` float64 (T, n, 2) 0-based pixels and/or ``params`` float64 (T, P);
    ``timestamps_us`` int64 (T,) (default: frames at ``fps``); ``converged`` bool (T,)
    (optional). Other keys must be numeric or boolean arrays and are kept. ``cast=False``
    checks the same but leaves the arrays in their own dtypes (no copy of a memmapped track:
    the writers convert a block at a time).
    """
    if not isinstance(track, dict):
        raise InputError(f"{where}: a track is a dict of arrays, got {type(track).__name__}")
    if track.get("landmarks") is None and track.get("params") is None:
        raise InputError(f"{where}: a track needs 'landmarks' or 'params'")
    out = {}
    for key, value in track.items():
        if value is None:
            continue
        a = np.asarray(value)
        if a.dtype == object or a.dtype.kind not in "biuf":
            raise InputError(f"{where}: {key!r} must be a numeric array, got {a.dtype}")
        out[key] = a
    T = len(out["landmarks"] if "landmarks" in out else out["params"])
    if "landmarks" in out and (out["landmarks"].ndim != 3 or out["landmarks"].shape[2] != 2):
        raise InputError(f"{where}: landmarks must have shape (T, n_points, 2), got "
                         f"{out['landmarks'].shape}")
    if "params" in out and out["params"].ndim != 2:
        raise InputError(f"{where}: params must have shape (T, n_params), got "
                         f"{out['params'].shape}")
    if "timestamps_us" not in out:
        out["timestamps_us"] = np.round(np.arange(T) * 1e6 / fps).astype(np.int64)
    for key in ("timestamps_us", "converged"):
        if key in out:
            out[key] = out[key].reshape(-1)
    if cast:
        out.update({k: out[k].astype(d, copy=False) for k, d in _TRACK_DTYPES.items()
                    if k in out})
    for key in ("landmarks", "params", "timestamps_us", "converged"):
        if key in out and len(out[key]) != T:
            raise InputError(f"{where}: {key!r} has {len(out[key])} frames, expected {T}")
    return out


def write_track(path, track, fps=25.0):
    """Write a per-frame track as NPZ (atomic; see :func:`check_track` for the keys).

    Returns
    -------
    Path
    """
    track = check_track(track, path, fps, cast=False)
    with _atomic_file(path, ".npz") as tmp, open(tmp, "wb") as f:
        savez_blocks(f, track, {k: d for k, d in _TRACK_DTYPES.items() if k in track})
    return Path(path)


_BLOCK_ROWS = 4096


def savez_blocks(file, arrays, dtypes=None, rows=_BLOCK_ROWS):
    """``np.savez_compressed(file, **arrays)`` written ``rows`` rows at a time: what
    ``np.load`` reads back is the same, but an hour-long track (a memmap of a spilled stream) is
    never converted or held whole in memory, and the pages of a memmap already written are
    released (:func:`~facegraph.nodes.common.release_pages`). numpy writes each array in one
    piece, hence this.

    Parameters
    ----------
    file : binary file object, opened for writing
    arrays : dict of str -> np.ndarray
    dtypes : dict of str -> dtype, optional
        Convert these arrays to these dtypes (a block at a time) as they are written.
    """
    fmt = np.lib.format
    dtypes = dtypes or {}
    with zipfile.ZipFile(file, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for key, a in arrays.items():
            a = np.asanyarray(a)
            dtype = np.dtype(dtypes.get(key, a.dtype))
            with zf.open(key + ".npy", "w", force_zip64=True) as member:  # as np.savez does
                fmt.write_array_header_1_0(member, {"descr": fmt.dtype_to_descr(dtype),
                                                    "fortran_order": False, "shape": a.shape})
                if a.ndim == 0:
                    member.write(np.asarray(a, dtype).tobytes())
                    continue
                for i in range(0, len(a), rows):
                    block = a[i:i + rows]
                    member.write(np.ascontiguousarray(block, dtype).tobytes())
                    if block.size:
                        release_pages(a, block.ctypes.data + block.nbytes)


def write_track_csv(path, track, fps=25.0):
    """Write a track as CSV, one row per frame (atomic).

    Columns: ``frame``, ``t_us``, ``converged`` (when present), ``x0, y0, ..., x{n-1}, y{n-1}``
    (0-based pixels), ``p0, ..., p{P-1}`` (the parameters).
    """
    track = check_track(track, path, fps, cast=False)
    t = track["timestamps_us"]
    cols, names, fmts = [np.arange(len(t)), t], ["frame", "t_us"], ["%d", "%d"]
    if "converged" in track:
        cols.append(track["converged"].astype(int))
        names.append("converged")
        fmts.append("%d")
    if "landmarks" in track:
        lm = track["landmarks"]
        cols.extend(lm.reshape(len(t), -1).T)
        names += [f"{c}{i}" for i in range(lm.shape[1]) for c in "xy"]
        fmts += ["%.6f"] * (2 * lm.shape[1])
    if "params" in track:
        cols.extend(track["params"].T)
        names += [f"p{i}" for i in range(track["params"].shape[1])]
        fmts += ["%.9g"] * track["params"].shape[1]
    # in blocks of rows: an hour-long track is never one table of text in memory
    with _atomic_file(path, ".csv") as tmp, open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(",".join(names) + "\n")
        for i in range(0, len(t), _BLOCK_ROWS):
            rows = slice(i, i + _BLOCK_ROWS)
            np.savetxt(f, np.column_stack([c[rows] for c in cols]), fmt=fmts, delimiter=",")
            for key in ("landmarks", "params"):  # a memmapped track's pages read so far
                if key in track and len(track[key][rows]):
                    b = track[key][rows]
                    release_pages(track[key], b.ctypes.data + b.nbytes)
    return Path(path)


def read_track(path):
    """Read a track written by :func:`write_track` (NPZ) or :func:`write_track_csv` (CSV).

    Returns
    -------
    dict of np.ndarray
        As :func:`check_track` describes.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such track file")
    if path.suffix.lower() == ".csv":
        return _read_track_csv(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            track = {k: z[k] for k in z.files}
    except Exception as exc:
        raise InputError(f"{path}: not a track NPZ file ({exc})") from None
    return check_track(track, path)


def _read_track_csv(path):
    try:
        with open(path) as f:
            names = f.readline().strip().split(",")
            data = np.loadtxt(f, delimiter=",", ndmin=2)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a track CSV file ({exc})") from None
    if data.shape[1] != len(names) or names[:2] != ["frame", "t_us"]:
        raise InputError(f"{path}: not a track CSV file (header {names[:3]}...)")
    col = {n: i for i, n in enumerate(names)}
    track = {"timestamps_us": data[:, col["t_us"]].astype(np.int64)}
    if "converged" in col:
        track["converged"] = data[:, col["converged"]] != 0
    xs = [n for n in names if n[0] == "x" and n[1:].isdigit()]
    if xs:
        idx = [col[f"{c}{i}"] for i in range(len(xs)) for c in "xy"]
        track["landmarks"] = data[:, idx].reshape(len(data), len(xs), 2)
    ps = [n for n in names if n[0] == "p" and n[1:].isdigit()]
    if ps:
        track["params"] = data[:, [col[f"p{i}"] for i in range(len(ps))]]
    return check_track(track, path)


# --- PNG ------------------------------------------------------------------------------------

def write_png(path, frame):
    """Write one RGB uint8 (H, W, 3) frame as a PNG file (atomic). Returns the path."""
    frame = _check_frames(frame, path)[0]
    ok, buf = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    with _atomic_file(path, ".png") as tmp, open(tmp, "wb") as f:
        f.write(buf.tobytes())
    return Path(path)


def write_pngs(folder, frames, start=0, pattern="{:06d}.png"):
    """Write frames (T, H, W, 3) as numbered PNG files ``folder/pattern.format(start + i)``.

    Returns
    -------
    list of Path
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frames = _check_frames(frames, folder)
    return [write_png(folder / pattern.format(start + i), f) for i, f in enumerate(frames)]


# --- plots ----------------------------------------------------------------------------------

MOUTH_INNER = (62, 66)  # iBUG 68, 0-based: middle of the inner upper and lower lip


SIMILARITY_NAMES = ("a", "b", "tx", "ty")  # AAMParams' first four: scale*cos, scale*sin, shift


def plot_track(path, track, columns=None, title=None):
    """Plot a track over time as a PNG (atomic): parameters, mouth opening, convergence.

    Parameters
    ----------
    path : str or Path
    track : dict
        As :func:`check_track` describes; AAMParams columns are the similarity (4), then
        ``n_shape`` shape parameters, then appearance (``n_shape`` from the track's layout
        keys, as :func:`write_track` stores them).
    columns : list of int or None
        Parameter columns to draw in one panel (default: the AAM layout's panels).
    title : str or None

    Panels, against time (s): by default the similarity transform (a, b, tx, ty) in its own
    panel, then the first 6 shape parameters p1.., then the first 4 appearance parameters
    lambda1.. (without a layout, every column after the similarity in one panel); with
    ``columns``, those columns; for 68-point landmarks, the inner mouth opening (pixels, points
    62-66); frames not converged shaded red in every panel. Uses matplotlib's object API (no
    pyplot state), so it is safe in worker threads.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # deferred: heavy
    from matplotlib.figure import Figure  # deferred: heavy (CONTRIBUTING.md, "Imports")
    track = check_track(track, path)
    t = track["timestamps_us"] / 1e6
    panels = []
    if "params" in track and track["params"].shape[1]:
        n = track["params"].shape[1]
        if columns is not None:
            cols = list(columns)
            bad = [c for c in cols if not 0 <= c < n]
            if bad:
                raise InputError(f"{path}: columns {bad} are not in the track's {n} parameters")
            panels.append(("parameter", [(c, f"col {c}") for c in cols]))
        else:
            panels += _param_panels(n, track.get("n_shape"))
    if "landmarks" in track and track["landmarks"].shape[1] == 68:
        panels.append(("mouth", None))
    if not panels:
        raise InputError(f"{path}: nothing to plot (no params, no 68-point landmarks)")
    fig = Figure(figsize=(8, 2.2 * len(panels) + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (kind, cols) in zip(axes, panels):
        if kind != "mouth":
            for c, name in cols:
                ax.plot(t, track["params"][:, c], lw=1, label=name)
            ax.set_ylabel(kind)
            ax.legend(loc="upper right", fontsize=7, ncol=min(len(cols), 8))
        else:
            lm = track["landmarks"]
            a, b = MOUTH_INNER
            ax.plot(t, np.linalg.norm(lm[:, a] - lm[:, b], axis=1), lw=1.2, color="k")
            ax.set_ylabel("mouth opening (px)")
        if "converged" in track and not track["converged"].all():
            lost = ~track["converged"]
            ax.fill_between(t, 0, 1, where=lost, color="red", alpha=0.15,
                            transform=ax.get_xaxis_transform(), step="mid")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    with _atomic_file(path, ".png") as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


def _param_panels(n, n_shape=None):
    """The default panels of AAMParams with ``n`` columns: ``[(label, [(column, name)])]``."""
    if n <= 4:
        return [("similarity", [(c, SIMILARITY_NAMES[c]) for c in range(n)])]
    panels = [("similarity", [(c, SIMILARITY_NAMES[c]) for c in range(4)])]
    n_shape = None if n_shape is None else int(np.asarray(n_shape).reshape(-1)[0])
    if n_shape is None or not 0 <= n_shape <= n - 4:
        panels.append(("AAM parameters", [(c, f"col {c}") for c in range(4, min(n, 14))]))
        return panels
    if n_shape:
        panels.append(("shape", [(4 + i, f"p{i + 1}") for i in range(min(6, n_shape))]))
    n_app = n - 4 - n_shape
    if n_app:
        panels.append(("appearance", [(4 + n_shape + i, f"lambda{i + 1}")
                                      for i in range(min(4, n_app))]))
    return panels

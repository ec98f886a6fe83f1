"""Decoding video and audio with PyAV into arrays with timestamps; image folders as video.

Timestamps are integer microseconds relative to the first frame. Frames are RGB uint8
(H, W, 3). Audio is a :class:`~facegraph.nodes.common.Waveform` (float32 (n, channels)).

Damage and truncation. FFmpeg's decoders conceal damaged data instead of failing, so a
truncated or corrupt file decodes "successfully" into fewer or broken frames. The video readers
here look at the flags FFmpeg sets on what it read (``packet.is_corrupt``, ``frame.is_corrupt``,
no log parsing) and

- raise :class:`InputError` when the **last** frame is damaged (a file cut short ends in a
  partial frame: of 40 cuts of a GRID clip between 2% and 99.5% of its length, 39 show this;
  the 40th cut only trailing data and all 75 frames decode whole), or when more than
  ``max(2, 1%)`` of the frames so far are damaged (a corrupt file);
- otherwise report each damaged frame through ``warn`` (GRID s1 ``sgib8n`` has one damaged
  frame, 46, and is still usable).

A file cut exactly at a packet boundary cannot be told from a shorter file (MPEG program
streams carry no frame count); MP4 files declare their frame count and are checked against it.

FFmpeg's log stays off (PyAV's default): routing it into Python deadlocks with threaded codecs
(PyAV issues #751, #909).
"""

from __future__ import annotations

import os
import re
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np

from facegraph.nodes.common import SPILL_BYTES, Waveform
from facegraph.runtime import InputError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def _open(path):
    import av  # deferred: heavy (CONTRIBUTING.md, "Imports")
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a media file")
    try:
        return av.open(str(path))
    except Exception as exc:  # PyAV raises several types for unreadable containers
        raise InputError(f"{path}: cannot open as video/audio ({exc})") from None


def _natural_key(p):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def image_files(folder):
    """The image files of ``folder`` (PNG, JPEG, PPM, BMP, TIFF), in natural sort order
    (``2.png`` before ``10.png``). Raises :class:`InputError` when there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS),
                   key=_natural_key)
    if not files:
        raise InputError(f"{folder}: no image files ({', '.join(IMAGE_EXTENSIONS)})")
    return files


def read_image(path):
    """One image file as RGB uint8 (H, W, 3) (OpenCV decodes it)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: cannot decode as an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def iter_image_frames(folder, start=0, stop=None, fps=25.0):
    """Yield ``(t_us, rgb)`` for the images of a folder as frames at ``fps`` frames/s.

    All images must have the same size (an :class:`InputError` names the first that differs).
    """
    files = image_files(folder)[start:stop]
    if not files:
        raise InputError(f"{folder}: no frames in the requested range [{start}, {stop})")
    size = None
    for i, f in enumerate(files):
        rgb = read_image(f)
        if size is None:
            size = rgb.shape
        elif rgb.shape != size:
            raise InputError(f"{f}: image size {rgb.shape[1]}x{rgb.shape[0]} differs from the "
                             f"first image's {size[1]}x{size[0]}")
        yield int(round((start + i) * 1e6 / fps)), rgb


def iter_video_frames(path, start=0, stop=None, fps=None, warn=None):
    """Yield ``(t_us, rgb)`` per decoded frame, ``rgb`` uint8 (H, W, 3).

    Parameters
    ----------
    path : str or Path
        A video file (anything FFmpeg reads) or a folder of images (see
        :func:`iter_image_frames`).
    start, stop : int
        Frame range ``[start, stop)`` (decoding starts at the beginning; frames before ``start``
        are decoded and dropped).
    fps : float or None
        Frame rate for an image folder (default 25); ignored for video files.
    warn : callable or None
        ``warn(message)`` for a damaged frame the file survives (default ``warnings.warn``).

    Timestamps are the frame's presentation time relative to the first frame, in integer
    microseconds. Raises :class:`InputError` naming the file on a missing video stream, no
    frames, a truncated or corrupt file (see the module docstring).
    """
    yield from _frame_source(Path(path), start, stop, fps, warn)[1]


def _frame_source(path, start, stop, fps, warn):
    """``(fps, iterator of (t_us, rgb))`` of a video file (opened once: its rate comes from
    the decoding container) or an image folder (``fps``, default 25)."""
    if path.is_dir():
        fps = float(fps or 25.0)
        return fps, iter_image_frames(path, start, stop, fps)
    opened = _open_video(path, warn)
    return opened[2].rate, _file_frames(opened, start, stop)


def _open_video(path, warn):
    """``(container, stream, decoder)`` of a video file, opened once: the decoder's ``rate``
    is the file's frame rate (what :func:`read_video` returns without opening it again: an
    MPEG program stream's probe costs about 4 ms)."""
    warn = warn or (lambda m: warnings.warn(m, stacklevel=3))
    container = _open(path)
    try:
        if not container.streams.video:
            raise InputError(f"{path}: has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if os.environ.get("FACEGRAPH_WORKERS", "").isdigit():  # e.g. one per Dask worker
            stream.codec_context.thread_count = int(os.environ["FACEGRAPH_WORKERS"])
    except BaseException:
        container.close()
        raise
    rate = float(stream.average_rate or stream.guessed_rate or 25)
    return container, stream, _VideoDecoder(path, rate, warn)


def _file_frames(opened, start, stop):
    """Yield ``(t_us, rgb)`` of an :func:`_open_video` file, and close it."""
    container, stream, decoder = opened
    path = decoder.path
    try:
        try:
            yield from decoder.frames(container.demux(stream), start, stop)
        except InputError:
            raise
        except Exception as exc:
            what = "truncated or corrupt video" if decoder.count else "video decoding failed"
            raise InputError(f"{path}: {what} at frame {decoder.count} ({exc})") from None
        if not decoder.stopped:
            _check_complete(path, decoder.count, int(stream.frames or 0), stop)
    finally:
        container.close()


class _VideoDecoder:
    """The frames of one video stream with their timestamps, damage checked (module docstring).

    The newest frame is held back until the next one shows it was not the last: only the last
    frame's damage is fatal.
    """

    def __init__(self, path, rate, warn):
        self.path, self.rate, self.warn = path, rate, warn
        self.count = 0        # frames converted so far
        self.damaged = 0
        self.stopped = False  # ended at ``stop``, not at the end of the file
        self._t0 = None
        # one reformatter for all the frames: ``frame.to_ndarray(format=...)`` makes a new
        # one (a new swscale context) per frame; the same pixels in 40% of the time (GRID
        # 360x288: 250 -> 100 us a frame)
        from av.video.reformatter import VideoReformatter  # deferred: heavy (CONTRIBUTING.md)
        self._to_rgb = VideoReformatter()

    def _convert(self, frame):
        i = self.count
        t = (float(frame.pts * frame.time_base)
             if frame.pts is not None and frame.time_base is not None else i / self.rate)
        self._t0 = t if self._t0 is None else self._t0
        self.count = i + 1
        rgb = self._to_rgb.reformat(frame, format="rgb24").to_ndarray()
        return int(round((t - self._t0) * 1e6)), rgb

    def _damaged(self, i):
        self.damaged += 1
        if self.damaged > max(2, 0.01 * self.count):
            raise InputError(f"{self.path}: corrupt video: {self.damaged} damaged frames in the "
                             f"first {self.count}")
        self.warn(f"{self.path}: frame {i} is damaged (decoded with concealment)")

    def frames(self, packets, start, stop):
        held, held_bad = None, False
        for packet in packets:
            bad_packet = bool(packet.is_corrupt)
            for frame in packet.decode():
                if held is not None:
                    i = self.count
                    if stop is not None and i >= stop:
                        self.stopped = True
                        return
                    t, rgb = self._convert(held)
                    if held_bad:
                        self._damaged(i)
                    if i >= start:
                        yield t, rgb
                held, held_bad = frame, bool(frame.is_corrupt or bad_packet)
        if held is None:
            return
        if held_bad:
            raise InputError(f"{self.path}: truncated or corrupt video: the last frame read "
                             f"(frame {self.count}) is damaged")
        if stop is None or self.count < stop:
            i = self.count
            t, rgb = self._convert(held)
            if i >= start:
                yield t, rgb


def _check_complete(path, n, declared, stop):
    """:class:`InputError` when no frame decoded, or fewer than the container declares."""
    if n == 0:
        raise InputError(f"{path}: video has no frames")
    if declared and n < declared and (stop is None or n < stop):
        raise InputError(f"{path}: truncated video: the container declares {declared} "
                         f"frames but only {n} decode")


def _start_s(stream):
    if stream.start_time is None or stream.time_base is None:
        return 0.0
    return float(stream.start_time * stream.time_base)


def video_info(path, fps=None):
    """``{"fps", "width", "height", "has_audio", "n_frames", "video_start_s",
    "audio_start_s"}`` of a video file or image folder.

    ``n_frames`` is the count the container declares (0 when it declares none, as MPEG
    program streams do); for an image folder, the number of images. The start times (seconds
    of file time; ``audio_start_s`` is ``None`` without audio) tell where the first frame sits
    against the sound.
    """
    path = Path(path)
    if path.is_dir():
        files = image_files(path)
        h, w = read_image(files[0]).shape[:2]
        return {"fps": float(fps or 25.0), "width": w, "height": h, "has_audio": False,
                "n_frames": len(files), "video_start_s": 0.0, "audio_start_s": None}
    container = _open(path)
    try:
        if not container.streams.video:
            raise InputError(f"{path}: has no video stream")
        s = container.streams.video[0]
        a = container.streams.audio[0] if container.streams.audio else None
        return {"fps": float(s.average_rate or s.guessed_rate or 25),
                "width": s.codec_context.width, "height": s.codec_context.height,
                "has_audio": a is not None, "n_frames": int(s.frames or 0),
                "video_start_s": _start_s(s), "audio_start_s": _start_s(a) if a else None}
    finally:
        container.close()


def read_video(path, start=0, stop=None, fps=None, warn=None):
    """Decode a whole video (or image folder).

    Returns
    -------
    frames : np.ndarray [shape=(T, H, W, 3), dtype=uint8]  RGB
    t_us : np.ndarray [shape=(T,), dtype=int64]
    fps : float
    """
    path = Path(path)
    fps, pairs = _frame_source(path, start, stop, fps, warn)
    ts, frames = [], []
    for t, f in pairs:
        ts.append(t)
        frames.append(f)
    if not frames:
        raise InputError(f"{path}: no frames in the requested range [{start}, {stop})")
    return np.stack(frames), np.asarray(ts, dtype=np.int64), fps


def has_audio(path):
    """True when ``path`` is a media file with at least one audio stream."""
    path = Path(path)
    if path.is_dir():
        return False
    container = _open(path)
    try:
        return bool(container.streams.audio)
    finally:
        container.close()


def read_audio(path, sr=None, mono=False, spill_dir=None):
    """Decode the first audio stream of any file PyAV reads (WAV, FLAC, MP3, a video with sound).

    Parameters
    ----------
    path : str or Path
    sr : int > 0 or None
        Resample to this rate (FFmpeg's resampler); ``None`` keeps the file's own rate.
    mono : bool
        Mix down to one channel.
    spill_dir : str or Path or None
        Past :data:`SPILL_BYTES` of samples, decode into a file here and return them as a
        read-only ``np.memmap`` (the file is unlinked at once), so an hour of sound (1.3 GB of
        44.1 kHz stereo float32) does not sit in memory. ``None``: in memory.

    Returns
    -------
    Waveform
        ``samples`` float32 (n, channels) in [-1, 1], channels 1 or 2.
    """
    import av  # deferred: heavy (CONTRIBUTING.md, "Imports")
    if sr is not None and (not isinstance(sr, (int, np.integer)) or sr <= 0):
        raise InputError(f"{path}: sr must be a positive integer, got {sr!r}")
    container = _open(path)
    try:
        if not container.streams.audio:
            raise InputError(f"{path}: has no audio stream")
        stream = container.streams.audio[0]
        rate = int(sr or stream.codec_context.sample_rate)
        channels = 1 if mono else min(stream.codec_context.channels, 2)
        resampler = av.AudioResampler(format="flt", layout="stereo" if channels == 2 else "mono",
                                      rate=rate)
        parts = _SampleSink(channels, spill_dir)
        try:
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    parts.add(out.to_ndarray().reshape(-1, channels))
            for out in resampler.resample(None):
                parts.add(out.to_ndarray().reshape(-1, channels))
            samples = parts.samples()
        except Exception as exc:
            parts.discard()
            raise InputError(f"{path}: audio decoding failed ({exc})") from None
        if not len(samples):
            raise InputError(f"{path}: audio stream has no samples")
        return Waveform(samples, rate, str(path))
    finally:
        container.close()


# SPILL_BYTES (facegraph.nodes.common): decoded sound beyond it goes to a file when a spill_dir
# is given (kept small: the blocks held before the switch stay in the allocator, part of the peak)


class _SampleSink:
    """Decoded float32 sample blocks: kept in memory, or appended to a file in ``folder``
    once they pass SPILL_BYTES and read back as a memmap (see :func:`read_audio`)."""

    def __init__(self, channels, folder):
        self.channels, self.folder = channels, folder
        self.parts, self.bytes, self.file, self.path = [], 0, None, None

    def add(self, block):
        block = np.asarray(block, np.float32)
        if self.file is not None:
            self.file.write(block.tobytes())
            return
        self.parts.append(block)
        self.bytes += block.nbytes
        if self.folder is not None and self.bytes > SPILL_BYTES:
            Path(self.folder).mkdir(parents=True, exist_ok=True)
            fd, self.path = tempfile.mkstemp(dir=self.folder, prefix=".audio.")
            self.file = os.fdopen(fd, "wb")
            for b in self.parts:
                self.file.write(b.tobytes())
            self.parts = []

    def samples(self):
        if self.file is None:
            return (np.concatenate(self.parts) if self.parts
                    else np.zeros((0, self.channels), np.float32))
        self.file.close()
        self.file = None
        n = os.path.getsize(self.path) // (4 * self.channels)
        try:
            return np.memmap(self.path, np.float32, "r", shape=(n, self.channels))
        finally:
            os.unlink(self.path)

    def discard(self):
        if self.file is not None:
            self.file.close()
            self.file = None
            os.unlink(self.path)

"""Decoding video and audio with PyAV into arrays with timestamps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facegraph.nodes.common import Waveform
from facegraph.runtime import InputError


def _open(path):
    import av
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        return av.open(str(path))
    except Exception as exc:  # PyAV raises several types for unreadable containers
        raise InputError(f"{path}: cannot open as video/audio ({exc})") from None


def iter_video_frames(path, start=0, stop=None):
    """Yield ``(t_us, rgb)`` per decoded frame, ``rgb`` uint8 (H, W, 3).

    Timestamps are the frame's presentation time relative to the first frame, in integer
    microseconds. Raises :class:`InputError` naming the file on a missing video stream or a
    decoding error.
    """
    container = _open(path)
    try:
        if not container.streams.video:
            raise InputError(f"{path}: has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        fps = float(stream.average_rate or stream.guessed_rate or 25)
        t0 = None
        i = 0
        try:
            for frame in container.decode(stream):
                if stop is not None and i >= stop:
                    break
                if frame.pts is not None and frame.time_base is not None:
                    t = float(frame.pts * frame.time_base)
                else:
                    t = i / fps
                t0 = t if t0 is None else t0
                if i >= start:
                    yield int(round((t - t0) * 1e6)), frame.to_ndarray(format="rgb24")
                i += 1
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"{path}: video decoding failed at frame {i} ({exc})") from None
        if i == 0:
            raise InputError(f"{path}: video has no frames")
    finally:
        container.close()


def video_info(path):
    """``{"fps", "width", "height", "has_audio"}`` of a video file."""
    container = _open(path)
    try:
        if not container.streams.video:
            raise InputError(f"{path}: has no video stream")
        s = container.streams.video[0]
        return {"fps": float(s.average_rate or s.guessed_rate or 25),
                "width": s.codec_context.width, "height": s.codec_context.height,
                "has_audio": bool(container.streams.audio)}
    finally:
        container.close()


def read_video(path, start=0, stop=None):
    """Decode a whole video.

    Returns
    -------
    frames : np.ndarray [shape=(T, H, W, 3), dtype=uint8]  RGB
    t_us : np.ndarray [shape=(T,), dtype=int64]
    fps : float
    """
    fps = video_info(path)["fps"]
    ts, frames = [], []
    for t, f in iter_video_frames(path, start, stop):
        ts.append(t)
        frames.append(f)
    if not frames:
        raise InputError(f"{path}: no frames in the requested range [{start}, {stop})")
    return np.stack(frames), np.asarray(ts, dtype=np.int64), fps


def read_audio(path):
    """Decode the first audio stream of any file PyAV reads (WAV, FLAC, MP3, a video with sound).

    Returns
    -------
    Waveform
        ``samples`` float32 (n, channels) in [-1, 1], at the file's own rate.
    """
    import av
    container = _open(path)
    try:
        if not container.streams.audio:
            raise InputError(f"{path}: has no audio stream")
        stream = container.streams.audio[0]
        sr = stream.codec_context.sample_rate
        channels = stream.codec_context.channels
        resampler = av.AudioResampler(format="flt", layout="stereo" if channels >= 2 else "mono",
                                      rate=sr)
        parts = []
        try:
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    parts.append(out.to_ndarray().reshape(-1, min(channels, 2)))
            for out in resampler.resample(None):
                parts.append(out.to_ndarray().reshape(-1, min(channels, 2)))
        except Exception as exc:
            raise InputError(f"{path}: audio decoding failed ({exc})") from None
        if not parts:
            raise InputError(f"{path}: audio stream has no samples")
        samples = np.concatenate(parts).astype(np.float32)
        return Waveform(samples, int(sr), str(path))
    finally:
        container.close()

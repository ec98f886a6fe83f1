"""Capture nodes: video and audio files, image folders, corpora, landmark sets, a camera.

Sources yield one packet (a length-1 chunk) per frame; the batch scheduler concatenates them
into one chunk, the streaming scheduler passes them on as they come. A paced source sleeps
until each frame's time (wall clock from the first packet), so a file replays in real time;
only when streaming (``ctx.mode == "stream"``): in batch mode the whole stream becomes one
chunk anyway, and the streaming scheduler's value phase runs sources in batch mode (a paced
video reader feeding its audio value would otherwise sleep through the clip first).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from facegraph.nodes.common import Waveform
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value

from . import corpus as C
from . import media
from ._util import Pacer, in_path, warner
from .pts import read_pts
from .writers import read_track


class ReadVideo(Node):
    """Decode a video file (GRID .mpg, MP4, anything FFmpeg reads) or a folder of images into a
    stream of RGB frames, and its sound into an Audio value. Timestamps start at 0 at the first
    frame read; the audio is cut (or led with silence) to start at that frame too, so both stay
    in sync."""

    type_name = "io.read_video"
    version = "1"
    outputs = {
        "frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB; meta fps, source, frame_size"),
        "audio": value("Audio", "the file's first audio stream (None when it has none)",
                       optional=True),
    }
    params = {
        "path": Param("path", doc="video file or image folder"),
        "paced": Param(bool, False, doc="replay at the file's frame rate (real time)"),
        "start": Param(int, 0, range=(0, None), doc="first frame to read"),
        "stop": Param(int, None, range=(1, None), doc="frame to stop before (default: the end)"),
        "fps": Param(float, None, range=(0.1, 1000.0),
                     doc="frame rate of an image folder (default 25; files use their own)"),
        "audio": Param(bool, True, doc="decode the audio stream into the audio output"),
    }

    def setup(self, values):
        self.path = in_path(self, "path")
        info = media.video_info(self.path, self.p["fps"])
        self.fps = info["fps"]
        start, stop = self.p["start"], self.p["stop"]
        if stop is not None and stop <= start:
            raise InputError(f"{self.ctx.node_id}: stop ({stop}) must be greater than start "
                             f"({start})")
        self.meta = {"fps": self.fps, "source": str(self.path),
                     "frame_size": (info["height"], info["width"]),
                     "period_us": int(round(1e6 / self.fps)), "start_frame": start}
        self.audio = None
        if self.p["audio"] and info["has_audio"]:
            w = media.read_audio(self.path, spill_dir=self.ctx.cache_dir or None)
            # sample 0 of the output is the first frame read (streams may start apart)
            lead = info["video_start_s"] - info["audio_start_s"]
            a = int(round((lead + start / self.fps) * w.sr))
            b = None if stop is None else int(round((lead + stop / self.fps) * w.sr))
            samples = w.samples[max(a, 0):b]
            if a < 0:  # the sound starts after the picture: silence until it does
                samples = np.concatenate([np.zeros((-a, samples.shape[1]), np.float32), samples])
            self.audio = Waveform(samples, w.sr, w.source)

    def generate(self):
        pacer = Pacer() if self.paced() and self.ctx.mode == "stream" else None
        t_first = None
        for t, rgb in media.iter_video_frames(self.path, self.p["start"], self.p["stop"],
                                              fps=self.fps, warn=warner(self)):
            t_first = t if t_first is None else t_first
            t -= t_first
            if pacer is not None:
                pacer.wait(t)
            yield {"frames": Chunk(rgb[None], np.array([t], np.int64), self.meta)}

    def finish(self):
        return {"audio": self.audio}


class ReadAudio(Node):
    """Decode the first audio stream of any file (WAV, FLAC, MP3, a video with sound)."""

    type_name = "io.read_audio"
    version = "1"
    outputs = {"audio": value("Audio", "samples float32 (n, channels) in [-1, 1] and sr")}
    params = {
        "path": Param("path", doc="audio or video file"),
        "sr": Param(int, None, range=(1000, 384000), doc="resample to this rate, Hz "
                                                          "(default: the file's own)"),
        "mono": Param(bool, False, doc="mix down to one channel"),
    }

    def finish(self):
        return {"audio": media.read_audio(in_path(self, "path"), sr=self.p["sr"],
                                          mono=self.p["mono"],
                                          spill_dir=self.ctx.cache_dir or None)}


class ReadCorpus(Node):
    """A corpus in the GRID layout (video/, align/, landmarks/<clip>/): clips with their video,
    transcript, word alignment and sparse landmarks; subsets by name, count or split."""

    type_name = "io.read_corpus"
    version = "1"
    outputs = {"corpus": value("Corpus", "clips sorted by name")}
    params = {
        "root": Param("path", "data:grid_s1", doc="corpus folder"),
        "clips": Param(list, None, doc="clip names to keep (default: all)"),
        "count": Param(int, None, range=(1, None), doc="keep the first N clips (sorted)"),
        "split": Param(str, "all", choices=C.SPLITS,
                       doc="the shared train/held-out split (every 10th sorted clip held out)"),
    }

    def finish(self):
        return {"corpus": C.read_grid_corpus(in_path(self, "root"), clips=self.p["clips"],
                                             count=self.p["count"], split=self.p["split"])}


class ReadLandmarks(Node):
    """Read iBUG .pts landmarks: one file, or a folder of them (one packet per file; files
    named by frame number, like GRID's 0015.pts, are placed at that frame's time)."""

    type_name = "io.read_landmarks"
    version = "1"
    outputs = {
        "landmarks": Port("Landmarks", doc="float64 (T, n_points, 2), 0-based pixels"),
        "frame_index": value("Array", "int64 (T,) the frame number of each packet"),
    }
    params = {
        "path": Param("path", doc=".pts file or folder of .pts files"),
        "fps": Param(float, 25.0, range=(0.1, 1000.0), doc="frame rate that maps frame "
                                                            "numbers to times"),
        "n_points": Param(int, 68, range=(1, None), doc="points expected per file"),
        "image_size": Param(list, None, doc="[height, width]: points outside are an error"),
    }

    def setup(self, values):
        path = in_path(self, "path")
        if path.is_dir():
            files = sorted(path.glob("*.pts"), key=media._natural_key)
            if not files:
                raise InputError(f"{path}: no .pts files")
        elif path.is_file():
            files = [path]
        else:
            raise InputError(f"{path}: no such file or folder")
        numbered = all(f.stem.isdigit() for f in files)
        self.index = np.array([int(f.stem) if numbered else i for i, f in enumerate(files)],
                              np.int64)
        size = self.p["image_size"]
        if size is not None and (len(size) != 2 or min(size) <= 0):
            raise InputError(f"{self.ctx.node_id}: image_size must be [height, width], got {size}")
        self.points = np.stack([read_pts(f, self.p["n_points"], size) for f in files])
        self.meta = {"fps": self.p["fps"], "source": str(path), "frame_index": self.index.tolist()}
        if size is not None:
            self.meta["frame_size"] = tuple(int(s) for s in size)

    def generate(self):
        t = np.round(self.index * 1e6 / self.p["fps"]).astype(np.int64)
        for k in range(len(t)):
            yield {"landmarks": Chunk(self.points[k:k + 1], t[k:k + 1], self.meta)}

    def finish(self):
        return {"frame_index": self.index}


class ReadTrack(Node):
    """Replay a track file (NPZ or CSV, as io.write_track writes) as streams: landmarks,
    params and converged flags, whichever the file holds."""

    type_name = "io.read_track"
    version = "1"
    outputs = {
        "landmarks": Port("Landmarks", doc="float64 (T, n, 2) 0-based pixels"),
        "params": Port("AAMParams", doc="float64 (T, n_params)"),
        "converged": Port("Flags", doc="bool (T,)"),
    }
    params = {
        "path": Param("path", doc="track file (.npz or .csv)"),
        "paced": Param(bool, False, doc="release packets in real time"),
    }

    def setup(self, values):
        self.track = read_track(in_path(self, "path"))
        t = self.track["timestamps_us"]
        self.meta = {"source": str(in_path(self, "path"))}
        if len(t) > 1:
            self.meta["period_us"] = int(np.median(np.diff(t)))
            self.meta["fps"] = 1e6 / self.meta["period_us"]
        if "frame_size" in self.track:
            self.meta["frame_size"] = tuple(int(v) for v in self.track["frame_size"])
        for key in ("n_shape", "n_app"):  # the AAMParams layout, when the writer knew it
            if key in self.track:
                self.meta[key] = int(self.track[key])

    def generate(self):
        pacer = Pacer() if self.paced() and self.ctx.mode == "stream" else None
        t = self.track["timestamps_us"]
        ports = [k for k in self.outputs if k in self.track]
        for k in range(len(t)):
            if pacer is not None:
                pacer.wait(t[k])
            yield {p: Chunk(self.track[p][k:k + 1], t[k:k + 1], self.meta) for p in ports}


class Camera(Node):
    """Frames from a camera (cv2.VideoCapture(index)), timestamped by the wall clock from the
    first frame. Live by nature (paced)."""

    type_name = "io.camera"
    version = "1"
    outputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB; meta fps, frame_size")}
    params = {
        "index": Param(int, 0, range=(0, None), doc="camera number (0: the first camera)"),
        "fps": Param(float, None, range=(1.0, 240.0), doc="frame rate to ask the camera for"),
        "width": Param(int, None, range=(16, None), doc="frame width to ask for"),
        "height": Param(int, None, range=(16, None), doc="frame height to ask for"),
        "max_frames": Param(int, None, range=(1, None), doc="stop after this many frames"),
    }

    def paced(self):
        return True

    def setup(self, values):
        self.cap = cv2.VideoCapture(self.p["index"])
        if not self.cap.isOpened():
            self.cap.release()
            self.cap = None
            raise InputError(f"{self.ctx.node_id}: camera {self.p['index']} cannot be opened "
                             f"(no camera on this machine, or it is in use)")
        for prop, name in ((cv2.CAP_PROP_FPS, "fps"), (cv2.CAP_PROP_FRAME_WIDTH, "width"),
                           (cv2.CAP_PROP_FRAME_HEIGHT, "height")):
            if self.p[name]:
                self.cap.set(prop, self.p[name])
        fps = self.cap.get(cv2.CAP_PROP_FPS) or self.p["fps"] or 30.0
        self.meta = {"fps": float(fps), "source": f"camera:{self.p['index']}",
                     "period_us": int(round(1e6 / fps))}

    def generate(self):
        t0 = None
        n = 0
        while self.p["max_frames"] is None or n < self.p["max_frames"]:
            ok, bgr = self.cap.read()
            if not ok:
                if n == 0:
                    raise InputError(f"{self.ctx.node_id}: camera {self.p['index']} opened but "
                                     f"delivers no frames")
                self.ctx.warn(f"camera {self.p['index']} stopped after {n} frames")
                return
            now = time.monotonic()
            t0 = now if t0 is None else t0
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            meta = dict(self.meta, frame_size=rgb.shape[:2])
            yield {"frames": Chunk(rgb[None], np.array([int(round((now - t0) * 1e6))]), meta)}
            n += 1

    def close(self):
        cap = getattr(self, "cap", None)
        if cap is not None:
            cap.release()
            self.cap = None

"""Output nodes: MP4 video with sound, per-frame tracks (NPZ/CSV) and their plots, numbered PNG
frames.

Each writes as its input arrives (one chunk in batch, one packet at a time when streaming) and
moves finished files into place atomically; its value output is the path it wrote.
"""

from __future__ import annotations

import tempfile

import numpy as np

from facegraph.runtime import InputError, Node, Param, Port, value
from facegraph.runtime.chunked import Spill

from . import writers as W
from ._util import out_path


class WriteVideo(Node):
    """Write a frame stream (and an optional Audio value) as MP4: H.264 (yuv420p) + AAC.
    Frames are encoded as they arrive, so it works in streaming mode; the file appears when the
    stream ends."""

    type_name = "io.write_video"
    version = "1"
    inputs = {
        "frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB"),
        "audio": value("Audio", "sound for the file (all of it is written)", optional=True),
    }
    outputs = {"path": value("File", "the MP4 written")}
    params = {
        "path": Param("outpath", doc="MP4 file to write"),
        "fps": Param(float, None, range=(0.1, 1000.0),
                     doc="frame rate (default: the stream's fps, else 25)"),
        "crf": Param(int, 18, range=(0, 51), doc="x264 quality: lower is better and larger"),
        "preset": Param(str, "veryfast", choices=("ultrafast", "superfast", "veryfast", "faster",
                                                  "fast", "medium", "slow"),
                        doc="x264 speed preset"),
        "tune": Param(str, None, choices=("zerolatency", "film", "animation"),
                      doc="x264 tuning: zerolatency for live streams (even per-frame cost)"),
    }
    stateful = True

    def setup(self, values):
        self.audio = values.get("audio")
        self.writer = None

    def process(self, chunks):
        c = chunks["frames"]
        if c is None or len(c) == 0:
            return {}
        if self.writer is None:
            fps = self.p["fps"] or c.meta.get("fps") or 25.0
            # with sound, stream time 0 is the sound's start: frames dropped at the start of
            # a live stream leave a gap instead of pulling the picture ahead of the sound
            self.writer = W.Mp4Writer(out_path(self, "path"), float(fps), self.audio,
                                      t0_us=0 if self.audio is not None else None,
                                      crf=self.p["crf"], preset=self.p["preset"],
                                      tune=self.p["tune"])
        self.writer.write(c.data, c.t_us, check=self.ctx.check_cancelled)
        return {}

    def finish(self):
        if self.writer is None:
            raise InputError(f"{self.ctx.node_id}: no frames arrived, nothing to write to "
                             f"{self.p['path']}")
        self.ctx.check_cancelled()
        # a stream stopped early (Ctrl-C) keeps the frames that arrived and their sound only
        path = self.writer.close(cut=self.ctx.stopping)
        self.writer = None
        return {"path": str(path)}

    def close(self):
        if getattr(self, "writer", None) is not None:
            self.writer.abort()
            self.writer = None


class _TrackSink(Node):
    """Shared by the track writers: collects the landmarks / params / converged streams."""

    inputs = {
        "landmarks": Port("Landmarks", doc="float (T, n, 2) 0-based pixels", optional=True),
        "params": Port("AAMParams", doc="float (T, n_params)", optional=True),
        "converged": Port("Flags", doc="bool (T,)", optional=True),
    }
    stateful = True

    def setup(self, values):
        # each stream goes to a scratch file as it arrives (read back as a memmap at the end),
        # so an hour-long track does not grow the process's memory
        scratch = self.ctx.cache_dir or tempfile.gettempdir()
        self.spills = {k: Spill(scratch) for k in self.stream_inputs()}
        self.frame_size = None
        self.layout = {}

    def process(self, chunks):
        for k, c in chunks.items():
            if c is None:
                continue
            self.spills[k].add(c)
            if self.frame_size is None and c.meta.get("frame_size"):
                self.frame_size = np.asarray(c.meta["frame_size"], np.int64)
            if k == "params":  # the AAMParams layout, so a reader can split the columns
                for key in ("n_shape", "n_app"):
                    if c.meta.get(key) is not None:
                        self.layout[key] = np.int64(c.meta[key])
        return {}

    def collect(self):
        """The track dict of everything received (an InputError when it cannot be one)."""
        whole = {k: s.chunk() for k, s in self.spills.items()}
        got = [k for k, c in whole.items() if c is not None]
        if not ("landmarks" in got or "params" in got):
            raise InputError(f"{self.ctx.node_id}: connect 'landmarks' or 'params' (nothing "
                             f"to write to {self.p['path']})")
        track = {k: np.asarray(whole[k].data) for k in got}
        times = {k: whole[k].t_us for k in got}
        t = times[got[0]]
        for k in got[1:]:
            if len(times[k]) != len(t) or np.any(times[k] != t):
                raise InputError(f"{self.ctx.node_id}: inputs {got[0]!r} and {k!r} have "
                                 f"different timestamps ({len(t)} and {len(times[k])} packets)")
        track["timestamps_us"] = t
        if self.frame_size is not None:
            track["frame_size"] = self.frame_size
        track.update(self.layout)
        return track


    def close(self):
        for spill in getattr(self, "spills", {}).values():
            spill.discard()


class WriteTrack(_TrackSink):
    """Write per-frame landmarks / parameters / convergence flags as a track NPZ (``landmarks``
    (T, n, 2) 0-based pixels, ``params``, ``timestamps_us``, ``converged``) and optionally CSV
    (always when the path ends in .csv; the NPZ then goes beside it)."""

    type_name = "io.write_track"
    version = "1"
    outputs = {"path": value("File", "the track file written (path as given)")}
    params = {
        "path": Param("outpath", doc="track file: .npz, or .csv for CSV plus an NPZ beside"),
        "csv": Param(bool, False, doc="also write CSV beside the NPZ"),
    }

    def finish(self):
        track = self.collect()
        path = out_path(self, "path")
        if path.suffix.lower() == ".csv":
            W.write_track_csv(path, track)
            W.write_track(path.with_suffix(".npz"), track)
        else:
            W.write_track(path, track)
            if self.p["csv"]:
                W.write_track_csv(path.with_suffix(".csv"), track)
        return {"path": str(path)}


class PlotTrack(_TrackSink):
    """Plot a track over time as a PNG: parameters, the mouth opening of 68-point landmarks,
    frames that did not converge shaded."""

    type_name = "io.plot_track"
    version = "1"
    outputs = {"path": value("File", "the PNG written")}
    params = {
        "path": Param("outpath", doc="PNG file to write"),
        "columns": Param(list, None, doc="parameter columns to draw in one panel (default: similarity, shape and appearance panels)"),
        "title": Param(str, None, doc="plot title"),
    }

    def finish(self):
        path = W.plot_track(out_path(self, "path"), self.collect(), self.p["columns"],
                            self.p["title"])
        return {"path": str(path)}


class WritePng(Node):
    """Write a frame stream as numbered PNG files in a folder (000000.png, 000001.png, ...)."""

    type_name = "io.write_png"
    version = "1"
    inputs = {"frames": Port("Frames", doc="uint8 (T, H, W, 3) RGB")}
    outputs = {"path": value("File", "the folder written")}
    params = {
        "path": Param("outpath", doc="folder to write into (created)"),
        "pattern": Param(str, "{:06d}.png", doc="file name pattern, formatted with the number"),
        "start": Param(int, 0, range=(0, None), doc="number of the first file"),
    }
    stateful = True

    def setup(self, values):
        try:
            self.p["pattern"].format(0)
        except (IndexError, KeyError, ValueError) as exc:
            raise InputError(f"{self.ctx.node_id}: bad pattern {self.p['pattern']!r} "
                             f"({exc})") from None
        self.n = self.p["start"]

    def process(self, chunks):
        c = chunks["frames"]
        if c is not None and len(c):
            W.write_pngs(out_path(self, "path"), c.data, self.n, self.p["pattern"])
            self.n += len(c)
        return {}

    def finish(self):
        if self.n == self.p["start"]:
            raise InputError(f"{self.ctx.node_id}: no frames arrived, nothing written to "
                             f"{self.p['path']}")
        return {"path": str(out_path(self, "path"))}

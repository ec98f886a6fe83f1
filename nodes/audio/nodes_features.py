"""Nodes of the audio family: framing and per-frame features (thin adapters over features.py).

Every feature node maps an ``AudioBlocks`` chunk (one 40 ms window per video frame) to a
``Features`` chunk with the same timestamps. Each window carries all the samples its features
need, so a stream fed one packet at a time gives the same numbers as a whole clip; formant
tracking keeps its state between chunks (``stateful``) and deltas declare their context.
"""

from __future__ import annotations

import numpy as np

from facegraph.nodes.common import SoundReader
from facegraph.runtime import Chunk, InputError, Node, Param, Port, value

from . import features as F

BATCH_FRAMES = 250  # windows framed at once in batch mode (10 s at 25 fps; 640 KB at 16 kHz)


class AudioFrames(Node):
    """Cut a recording into windows centred on the video frames' instants (frame t at t/fps s),
    mono, resampled to ``sr``; zero-padded at the ends."""

    type_name = "audio.frames"
    version = "1"
    inputs = {"audio": value("Audio", "the recording (any rate, any channel count)")}
    outputs = {"blocks": Port("AudioBlocks", doc="float32 (T, window) samples per video frame")}
    params = {
        "sr": Param(int, F.DEFAULT_SR, range=(1000, 192000), doc="analysis rate, Hz"),
        "fps": Param(float, F.DEFAULT_FPS, range=(1.0, 240.0), doc="video frame rate, frames/s"),
        "window_s": Param(float, F.DEFAULT_WINDOW_S, range=(0.005, 1.0),
                          doc="window length, seconds"),
        "n_frames": Param(int, None, range=(1, None),
                          doc="frames to emit (the video's frame count); default from duration"),
        "offset_s": Param(float, 0.0, doc="time of the first audio sample after video frame 0, s"),
        "block": Param(int, 0, range=(0, None),
                       doc="packets per chunk; 0: BATCH_FRAMES (250) at a time in batch, 1 "
                           "when streaming"),
        "paced": Param(bool, False, doc="release packets in real time (playback)"),
        "capture_block_s": Param(float, 0.010, range=(0.0, 1.0),
                                 doc="streaming: samples enter the framing ring buffer in "
                                     "blocks of this many seconds, as from a sound card "
                                     "(0: frame the whole recording at once)"),
    }

    def setup(self, values):
        audio = values.get("audio")
        if audio is None:
            raise InputError(f"{self.ctx.node_id}: input 'audio' is not connected")
        sr = self.p["sr"]
        # read by windows as the frames are cut: a long recording is never copied whole
        self.y = SoundReader(audio, sr, what=f"{self.ctx.node_id}: audio")
        self.n_frames = self.p["n_frames"] or F.n_video_frames(len(self.y), sr, self.p["fps"])
        self.t_us = F.frame_times_us(self.n_frames, self.p["fps"])
        self.meta = {"sr": sr, "fps": self.p["fps"], "window": int(round(self.p["window_s"] * sr)),
                     "period_us": int(round(1e6 / self.p["fps"])),
                     "source": getattr(audio, "source", "")}

    def _windows(self):
        """Yield arrays of consecutive windows: :data:`BATCH_FRAMES` at a time in batch; in
        streaming mode as the ring buffer completes them while the samples arrive in capture
        blocks."""
        p = self.p
        step = int(round(p["capture_block_s"] * p["sr"]))
        if self.ctx.mode != "stream" or step <= 0:  # a block at a time: an hour's windows
            for first in range(0, self.n_frames, BATCH_FRAMES):  # are never all in memory
                yield F.frame_audio(self.y, p["sr"], fps=p["fps"], first=first,
                                    n_frames=min(BATCH_FRAMES, self.n_frames - first),
                                    window_s=p["window_s"], offset_s=p["offset_s"])
            return
        framer = F.AudioFramer(p["sr"], fps=p["fps"], window_s=p["window_s"],
                               offset_s=p["offset_s"])
        done = 0
        for i in range(0, len(self.y), step):
            w = framer.push(self.y.read(i, i + step))[:self.n_frames - done]
            done += len(w)
            if len(w):
                yield w
            if done >= self.n_frames:
                return
        yield framer.flush(self.n_frames)

    def generate(self):
        block = self.p["block"] or (1 if self.ctx.mode == "stream" else self.n_frames)
        t = 0
        for windows in self._windows():
            for i in range(0, len(windows), block):
                part = windows[i:i + block]
                yield {"blocks": Chunk(part, self.t_us[t:t + len(part)], self.meta)}
                t += len(part)


class _FeatureNode(Node):
    """Shared adapter: AudioBlocks chunk -> Features chunk of kind ``kind``."""

    kind = ""
    inputs = {"blocks": Port("AudioBlocks", doc="float32 (T, window) samples; meta sr")}
    outputs = {"features": Port("Features", doc="float32 (T, D) per-frame features")}

    def options(self):
        return {k: v for k, v in self.p.items()}

    def compute(self, frames, sr):
        return F.frame_features(frames, self.kind, sr=sr, **self.options())

    def process(self, chunks):
        c = chunks["blocks"]
        sr = c.meta.get("sr")
        if not sr:
            raise InputError(f"{self.ctx.node_id}: input 'blocks' has no 'sr' in its meta "
                             f"(connect it to audio.frames)")
        names = F.feature_names(self.kind, **self.options())
        if len(c) == 0:
            data = np.zeros((0, len(names)), np.float32)
        else:
            data = self.compute(np.asarray(c.data), sr)
        meta = {"kind": self.kind, "names": names, "sr": sr, "fps": c.meta.get("fps"),
                "period_us": c.meta.get("period_us"), "source": c.meta.get("source", "")}
        return {"features": Chunk(data, c.t_us, meta)}


_LPC_PARAMS = {
    "order": Param(int, 12, range=(2, 48), doc="LPC order (poles)"),
    "preemph": Param(float, 0.97, range=(0.0, 0.99), doc="pre-emphasis coefficient"),
    "window": Param(str, "hamming", choices=("hamming", "hann", "blackman", "boxcar"),
                    doc="analysis window"),
}


class MFCC(_FeatureNode):
    """Mel-frequency cepstral coefficients per frame (librosa filterbank + DCT); optionally
    of the spectrum warped by a recording's vocal-tract-length warp (``speech.vtln_warp``)."""

    type_name = "audio.mfcc"
    version = "2"
    kind = "mfcc"
    inputs = {**_FeatureNode.inputs,
              "warp": value("Number", "scale the spectrum's frequency axis by this (< 1: "
                                      "formants moved down; speech.vtln_warp)", optional=True)}
    params = {
        "n_mfcc": Param(int, 13, range=(1, 128), doc="coefficients"),
        "n_mels": Param(int, 40, range=(4, 256), doc="mel bands"),
        "fmin": Param(float, 0.0, range=(0.0, None), doc="lowest mel band edge, Hz"),
        "fmax": Param(float, None, range=(0.0, None), doc="highest band edge, Hz (sr/2)"),
    }

    def setup(self, values):
        warp = values.get("warp")
        if warp is not None and not (isinstance(warp, (int, float)) and warp > 0):
            raise InputError(f"{self.ctx.node_id}: input 'warp' must be a number > 0, "
                             f"got {warp!r}")
        self.warp = 1.0 if warp is None else float(warp)

    def options(self):
        return dict(super().options(), warp=getattr(self, "warp", 1.0))


class LPC(_FeatureNode):
    """LPC coefficients a1..ap per frame (Burg, librosa.lpc; pre-emphasis, window)."""

    type_name = "audio.lpc"
    kind = "lpc"
    params = dict(_LPC_PARAMS)


class LSF(_FeatureNode):
    """Line spectral frequencies per frame (radians in (0, pi)) from the LPC polynomial."""

    type_name = "audio.lsf"
    kind = "lsf"
    params = dict(_LPC_PARAMS)


class Formants(_FeatureNode):
    """Formant frequencies F1..Fn and bandwidths B1..Bn (Hz) from the LPC roots, tracked over
    time (causal continuity; the tracker state carries across chunks)."""

    type_name = "audio.formants"
    kind = "formants"
    stateful = True
    params = dict(_LPC_PARAMS, **{
        "n_formants": Param(int, 4, range=(1, 6), doc="formants to track"),
        "bandwidths": Param(bool, True, doc="append the bandwidths B1..Bn"),
    })

    def setup(self, values):
        self.state = None

    def compute(self, frames, sr):
        out, self.state = F.formants(frames, sr, state=self.state, return_state=True,
                                     **self.options())
        return out


class Energy(_FeatureNode):
    """Log energy per frame, dB re full scale."""

    type_name = "audio.energy"
    kind = "energy"
    params = {}


class Deltas(Node):
    """Append (or output only) regression deltas over 5 frames; context (2, 2)."""

    type_name = "audio.deltas"
    inputs = {"features": Port("Features", doc="float32 (T, D)")}
    outputs = {"features": Port("Features", doc="float32 (T, 2D) [x, dx], or (T, D) dx")}
    params = {"append": Param(bool, True, doc="output [x, dx] rather than dx alone")}
    context = (2, 2)

    def process(self, chunks):
        c = chunks["features"]
        core = c.core
        d = F.deltas_valid(np.asarray(c.data), width=5)
        names = list(c.meta.get("names") or [f"x{i}" for i in range(d.shape[1])])
        dnames = [f"d_{n}" for n in names]
        if self.p["append"]:
            data, names = np.concatenate([np.asarray(core.data, np.float32), d], 1), names + dnames
        else:
            data, names = d, dnames
        return {"features": Chunk(data, core.t_us, dict(c.meta, names=names))}

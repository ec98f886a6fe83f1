"""Capture and output speed: decoding GRID video, encoding MP4 with sound, drawing overlays.

    python benchmarks/run.py io [--quick]
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

FIGURES = ["io_decode_fps", "io_decode_mp4_fps", "io_encode_fps", "io_overlay_fps",
           "io_corpus_read_s"]


def _best_rate(fn, n_items, repeats):
    """Items per second of the fastest of ``repeats`` runs (the least disturbed by other load)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n_items / best


def run(quick=False):
    from facegraph.nodes.io import draw, media
    from facegraph.nodes.io.corpus import read_clip_landmarks, read_grid_corpus
    from facegraph.nodes.io.writers import write_mp4
    from facegraph.runtime.paths import data_root

    root = data_root()
    clip = root / "grid_s1" / "video" / "bbaf2n.mpg"
    repeats = 2 if quick else 5
    frames, _, fps = media.read_video(clip)
    audio = media.read_audio(clip)
    out = {}

    out["io_decode_fps"] = {
        "value": _best_rate(lambda: media.read_video(clip), len(frames), repeats),
        "unit": "frames/s",
        "note": "GRID .mpg 360x288 MPEG-1 to RGB arrays (PyAV, damage checks on)",
        "aim": ">= 500"}

    n_mp4 = 120 if quick else 480
    mp4 = root / "talking_face" / "franck.mp4"
    out["io_decode_mp4_fps"] = {
        "value": _best_rate(lambda: media.read_video(mp4, stop=n_mp4), n_mp4, max(1, repeats // 2)),
        "unit": "frames/s", "note": f"talking_face H.264 360x288, first {n_mp4} frames to RGB"}

    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "bench.mp4"
        out["io_encode_fps"] = {
            "value": _best_rate(lambda: write_mp4(target, frames, fps, audio), len(frames),
                                repeats),
            "unit": "frames/s",
            "note": "360x288 H.264 (libx264 veryfast, crf 18) + AAC 44.1 kHz stereo, atomic",
            "aim": ">= 100 (4x real time)"}

    corpus = read_grid_corpus(root / "grid_s1", clips=["bbaf2n"])
    lm = read_clip_landmarks(corpus.clips[0])
    pts = np.repeat(lm[0][None], len(frames), axis=0)
    from scipy.spatial import Delaunay
    tri = Delaunay(lm[0]).simplices
    out["io_overlay_fps"] = {
        "value": _best_rate(lambda: draw.draw_landmarks(frames, pts, tri), len(frames), repeats),
        "unit": "frames/s", "note": "68 dots + Delaunay mesh edges on 360x288 frames (cv2)"}

    t0 = time.perf_counter()
    c = read_grid_corpus(root / "grid_s1")
    n_lm = sum(len(read_clip_landmarks(x, image_size=None)) for x in c.clips[:30 if quick else 300])
    out["io_corpus_read_s"] = {
        "value": time.perf_counter() - t0, "unit": "s",
        "note": f"index GRID s1 (300 clips, .align transcripts) + read {n_lm} .pts files"}
    load = os.getloadavg()[0]
    for fig in out.values():  # the machine is shared: say how busy it was
        fig["note"] += f"; load avg {load:.1f} on {os.cpu_count()} cores"
    return out

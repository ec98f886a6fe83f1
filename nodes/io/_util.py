"""Small helpers the io node modules share (not a node module: not registered)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from facegraph.runtime.paths import resolve_input_path


def in_path(node, name):
    """A ``Param("path")`` value as a Path. The graph loader resolves paths already; this also
    resolves ``data:...`` for nodes run directly (``run_node``, notebooks)."""
    value = node.p[name]
    if value is None:
        return None
    return resolve_input_path(str(value), None, node.ctx.data_root or None)


def out_path(node, name):
    """A ``Param("outpath")`` value as a Path (relative to the working directory)."""
    return Path(node.p[name]).expanduser()


def warner(node):
    """``warn(message)`` through the run's events, or ``None`` (Python warnings) outside a run."""
    return node.ctx.warn if node.ctx.emit is not None else None


class Pacer:
    """Sleep until each packet's time: wall clock from the first packet plus its timestamp."""

    def __init__(self):
        self.t0_wall = None
        self.t0_us = None

    def wait(self, t_us):
        now = time.monotonic()
        if self.t0_wall is None:
            self.t0_wall, self.t0_us = now, int(t_us)
            return
        delay = self.t0_wall + (int(t_us) - self.t0_us) / 1e6 - now
        if delay > 0:
            time.sleep(delay)


def period_us(chunk, default=40000):
    """The packet period of a stream chunk: meta ``period_us``, else 1/fps, else the median step."""
    p = chunk.meta.get("period_us")
    if p:
        return int(p)
    if chunk.meta.get("fps"):
        return int(round(1e6 / float(chunk.meta["fps"])))
    if len(chunk) > 1:
        return int(np.median(np.diff(chunk.t_us)))
    return default


def match_times(t_want, t_have, tol_us):
    """For each time in ``t_want``, the index of the nearest time in ``t_have`` (sorted) within
    ``tol_us``, or -1. Both int64 microseconds; returns int (len(t_want),)."""
    t_want = np.asarray(t_want, np.int64)
    t_have = np.asarray(t_have, np.int64)
    if len(t_have) == 0:
        return np.full(len(t_want), -1)
    right = np.clip(np.searchsorted(t_have, t_want), 0, len(t_have) - 1)
    left = np.clip(right - 1, 0, len(t_have) - 1)
    pick = np.where(np.abs(t_have[left] - t_want) <= np.abs(t_have[right] - t_want), left, right)
    return np.where(np.abs(t_have[pick] - t_want) <= tol_us, pick, -1)

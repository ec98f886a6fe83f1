"""iBUG ``.pts`` landmark files (1-based pixel coordinates on disk, 0-based in memory)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from facegraph.runtime import InputError
from facegraph.runtime.files import sweep_stale_temps, temp_prefix


def read_pts(path, n_points=68, image_size=None):
    """Read an iBUG ``.pts`` file.

    Parameters
    ----------
    path : str or Path
    n_points : int or None
        The number of points expected; ``None`` accepts any.
    image_size : (height, width) or None
        When given, points outside the image (by more than 10% of its size) are an error.

    Returns
    -------
    points : np.ndarray [shape=(n_points, 2), dtype=float64]
        x, y in 0-based pixels.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read landmark file ({exc.strerror})") from None
    lines = [ln.strip() for ln in text.splitlines()]
    try:
        start, end = lines.index("{"), lines.index("}")
    except ValueError:
        raise InputError(f"{path}: not a .pts file (no '{{ ... }}' block)") from None
    declared = None
    for ln in lines[:start]:
        if ln.startswith("n_points"):
            try:
                declared = int(ln.split(":")[1])
            except (IndexError, ValueError):
                raise InputError(f"{path}: bad n_points line {ln!r}") from None
    rows = [ln for ln in lines[start + 1:end] if ln]
    try:
        pts = np.array([[float(v) for v in r.split()[:2]] for r in rows], dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: a point is not two numbers") from None
    if pts.ndim != 2 or (len(pts) and pts.shape[1] != 2):
        raise InputError(f"{path}: every point needs an x and a y")
    if declared is not None and declared != len(pts):
        raise InputError(f"{path}: header says n_points: {declared} but has {len(pts)} points")
    if n_points is not None and len(pts) != n_points:
        raise InputError(f"{path}: expected {n_points} points, found {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"{path}: landmarks contain NaN or infinite values")
    pts -= 1.0  # iBUG files are 1-based
    if image_size is not None:
        h, w = image_size
        margin = 0.1 * max(h, w)
        if (pts[:, 0].min() < -margin or pts[:, 1].min() < -margin
                or pts[:, 0].max() > w + margin or pts[:, 1].max() > h + margin):
            raise InputError(f"{path}: landmarks lie outside the {w}x{h} image")
    return pts


def write_pts(path, points):
    """Write ``points`` (n, 2), 0-based, as an iBUG ``.pts`` file (1-based), atomically."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise InputError(f"{path}: points must have shape (n, 2), got {points.shape}")
    body = "\n".join(f"{x + 1:.3f} {y + 1:.3f}" for x, y in points)
    text = f"version: 1\nn_points: {len(points)}\n{{\n{body}\n}}\n"
    atomic_write_text(path, text)


def _current_umask():
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def temp_beside(path, suffix=""):
    """``(fd, name)`` of a new temporary file in ``path``'s folder (created), with the
    permissions a plain ``open`` would give (``mkstemp`` alone makes it private, 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_temps(path)  # left by a writer that was killed (the name carries its pid)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path), suffix=suffix, dir=path.parent)
    os.chmod(tmp, 0o666 & ~_UMASK)
    return fd, tmp


def atomic_write_text(path, text):
    """Write ``text`` to ``path`` by writing aside and renaming, so readers never see half a file."""
    fd, tmp = temp_beside(path)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise

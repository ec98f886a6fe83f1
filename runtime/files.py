"""Atomic writes: a reader sees the old file or folder, or the new one, never half of either."""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
import uuid
from pathlib import Path


@contextlib.contextmanager
def atomic_folder(folder):
    """Write a folder atomically: yields an empty temporary folder beside ``folder``; when the
    block ends without an error it replaces ``folder`` (an existing one is moved aside first and
    removed after the swap); on an error it is removed and ``folder`` is left as it was.

    >>> with atomic_folder("models/x") as tmp:          # doctest: +SKIP
    ...     np.savez(tmp / "arrays.npz", a=a)
    ...     (tmp / "manifest.json").write_text(text)
    """
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        yield tmp
        old = None
        if folder.exists():
            old = folder.with_name(f".{folder.name}.old.{os.getpid()}.{uuid.uuid4().hex[:6]}")
            os.replace(folder, old)
        os.replace(tmp, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def sha256_file(path):
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks (model and track checksums)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()

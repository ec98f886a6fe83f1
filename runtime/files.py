"""Atomic writes: a reader sees the old file or folder, or the new one, never half of either
and never nothing; concurrent writers all succeed (the last one wins)."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import glob
import hashlib
import os
import shutil
import tempfile
import threading
from pathlib import Path


# --- the atomic folder writer --------------------------------------------------------------
# Written by hand: neither ``os`` nor a maintained library exposes renameat2(RENAME_EXCHANGE),
# the only way to replace a non-empty folder without a moment where it is missing.

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
_libc = None
_exchange_broken = False
_fallback_lock = threading.Lock()


def _exchange(a, b):
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``). False when the system
    or the file system cannot; raises OSError for other failures (e.g. ``b`` missing)."""
    global _libc, _exchange_broken
    if _exchange_broken:
        return False
    if _libc is None:
        try:
            _libc = ctypes.CDLL(None, use_errno=True)
            _libc.renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int,
                                        ctypes.c_char_p, ctypes.c_uint]
        except (OSError, AttributeError):
            _exchange_broken = True
            return False
    if _libc.renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b),
                       _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        _exchange_broken = True
        return False
    raise OSError(err, os.strerror(err), str(b))


def _swap_in(tmp, folder):
    """Put ``tmp`` at ``folder``; returns the path now holding the old folder (or None)."""
    for _ in range(100):
        try:
            os.rename(tmp, folder)  # no folder yet (or an empty one): a plain rename
            return None
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
                raise
        try:
            if _exchange(tmp, folder):
                return tmp
        except FileNotFoundError:
            continue  # removed meanwhile: rename again
        break
    # No atomic exchange here (not Linux, or a file system without it): writers in this process
    # and others take turns through a lock file; a reader may see the folder missing briefly.
    import fcntl
    with _fallback_lock, open(folder.parent / f".{folder.name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        old = folder.with_name(f".{folder.name}.old.{os.getpid()}.{threading.get_ident()}")
        if folder.exists():
            os.replace(folder, old)
        os.replace(tmp, folder)
        return old if old.exists() else None


@contextlib.contextmanager
def atomic_folder(folder):
    """Write a folder atomically and safely under concurrent writers.

    Yields an empty temporary folder beside ``folder``; when the block ends without an error
    it takes ``folder``'s place in one atomic step (the old folder is then removed); on an error
    it is removed and ``folder`` is left as it was. Two processes writing the same folder both
    succeed: the last swap wins and a reader sees one complete folder or the other.

    >>> with atomic_folder("models/x") as tmp:          # doctest: +SKIP
    ...     (tmp / "a.json").write_text(text)
    """
    folder = Path(folder).absolute()
    folder.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_temps(folder)
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(folder) + "new.", dir=folder.parent))
    try:
        yield tmp
        old = _swap_in(tmp, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# --- temporary files of writers that died -------------------------------------------------
# A process killed while writing (SIGKILL, a Dask worker's death, os._exit after Ctrl-C) cannot
# remove its temporary file. Temporary names carry the writer's pid, ``.NAME.PID.xxxx``, so the
# next writer of the same target, or the process that ran the killed ones, removes those whose
# process is gone. (A pid is only meaningful on this machine: on a cluster sharing a file system,
# run the sweep where the writers ran.)

def temp_prefix(path):
    """The prefix of this process's temporary files for ``path``: ``.NAME.PID.``."""
    return f".{Path(path).name}.{os.getpid()}."


def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def sweep_stale_temps(path):
    """Remove the temporary files and folders beside ``path`` (``.NAME.PID.*``) whose writing
    process no longer exists. Returns the paths removed."""
    path = Path(path)
    removed = []
    head = f".{path.name}."
    try:
        siblings = list(path.parent.glob(glob.escape(head) + "*"))
    except OSError:
        return removed
    for p in siblings:
        pid = p.name[len(head):].split(".", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except OSError:
            pass  # another sweeper got there first
    return removed


def sha256_file(path):
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks (model and track checksums)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()

"""The batch scheduler's on-disk cache of value outputs, keyed by node signature.

A node's **signature** is a SHA-256 over its type and version, its parameters (except ``paced``,
which only changes when packets are released), the contents of
its input files (``Param("path")``: the bytes of a file; for a folder, the names, sizes and
modification times of everything under it) and, for each input, the producer's signature and
port. Change one parameter and only that node and what depends on it get new signatures.

An entry is a folder ``<cache root>/<sig[:2]>/<sig>/`` holding ``manifest.json`` and one
sub-folder per value output, written by the port type's codec (``types.add(..., save=, load=)``,
looked up along the type's ancestors) or by the built-in codec: numpy arrays and JSON-able data
(dicts, lists, numbers, strings, with numpy arrays anywhere inside) as ``value.json`` plus
``arrays.npz`` (loaded with ``allow_pickle=False``). Entries are written with
:func:`facegraph.runtime.files.atomic_folder`, so a crash never leaves a half-written entry and
two processes computing the same node do not clash. Stream outputs are not cached: a node whose stream output is needed
runs again. Nodes that write files (``Param("outpath")``) count as cached only while those files
still exist.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from .errors import FacegraphError
from .files import atomic_folder
from .paths import cache_root

CACHE_FORMAT = 1
_digest_memo = {}
_memo_lock = threading.Lock()


# --- signatures ----------------------------------------------------------------------------

def path_digest(path) -> str:
    """Content digest of an input: file bytes (SHA-256), or for a folder its entries' relative
    names, sizes and mtimes. Memoised per (path, size, mtime) within the process."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return "missing"
    key = (str(p), st.st_size, st.st_mtime_ns, p.is_dir())
    with _memo_lock:
        if key in _digest_memo:
            return _digest_memo[key]
    h = hashlib.sha256()
    if p.is_dir():
        _hash_folder(h, str(p), "")
        digest = "dir:" + h.hexdigest()
    else:
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        digest = "file:" + h.hexdigest()
    with _memo_lock:
        _digest_memo[key] = digest
    return digest


def _hash_folder(h, folder, rel):
    """Hash the relative names, sizes and mtimes of the files under ``folder`` in ``os.walk``'s
    top-down order (a folder's files sorted, then its sub-folders sorted; symbolic links to
    folders not followed), with ``os.scandir`` and string paths: the data folder's 2,100 files
    took 0.2 s through ``os.walk`` and ``pathlib``, a third of a warm run."""
    try:
        with os.scandir(folder) as it:
            entries = list(it)
    except OSError:
        return
    files, dirs = [], []
    for e in entries:
        try:
            is_dir = e.is_dir()
        except OSError:
            is_dir = False
        (dirs if is_dir else files).append(e)
    for e in sorted(files, key=lambda e: e.name):
        try:
            s = os.stat(e.path)
        except OSError:
            continue
        h.update(f"{rel}{e.name}\0{s.st_size}\0{s.st_mtime_ns}\n".encode())
    for e in sorted(dirs, key=lambda e: e.name):
        if not e.is_symlink():
            _hash_folder(h, e.path, f"{rel}{e.name}/")


def _canonical(v):
    try:
        return json.dumps(v, sort_keys=True, separators=(",", ":"), default=str)
    except (TypeError, ValueError):
        return repr(v)


def signatures(graph, salt=""):
    """``{node id: hex signature}`` for every node of a validated graph."""
    sigs = {}
    for nid in graph.order():
        spec = graph.nodes[nid]
        params = {k: v for k, v in spec.params.items() if k != "paced"}  # timing only
        for name, path in spec.input_paths.items():
            params[name] = {"name": Path(path).name, "digest": path_digest(path)}
        body = {
            "format": CACHE_FORMAT, "type": spec.type, "version": str(spec.cls.version),
            "params": params, "salt": salt,
            "in": {port: [sigs[src], sport] for port, (src, sport) in sorted(spec.inputs.items())},
        }
        sigs[nid] = hashlib.sha256(_canonical(body).encode()).hexdigest()
    return sigs


# --- the built-in codec --------------------------------------------------------------------

class NotCacheable(Exception):
    """A value that neither its type's codec nor the built-in codec can store."""


class StaleEntry(FacegraphError):
    """A cache entry that looked complete but could not be read (written by another version
    of a codec, or damaged on disk): it has been removed, and the run computes it again."""


class _Skip(Exception):
    """Why a cache entry is not written (the node then runs again next time)."""


def _encode(v, arrays):
    if isinstance(v, np.ndarray):
        if v.dtype.hasobject:
            raise NotCacheable("a numpy array of Python objects")
        key = f"a{len(arrays)}"
        arrays[key] = v
        return {"__array__": key}
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, (list, tuple)):
        return [_encode(x, arrays) for x in v]
    if isinstance(v, dict):
        if not all(isinstance(k, str) for k in v):
            raise NotCacheable("a dict with non-string keys")
        if "__array__" in v:
            raise NotCacheable("a dict with the reserved key '__array__'")
        return {k: _encode(x, arrays) for k, x in v.items()}
    raise NotCacheable(f"a {type(v).__name__} (give its port type a codec: "
                       "types.add(name, parent, save=fn(obj, folder), load=fn(folder)))")


def _decode(v, arrays):
    if isinstance(v, dict):
        if set(v) == {"__array__"}:
            return arrays[v["__array__"]]
        return {k: _decode(x, arrays) for k, x in v.items()}
    if isinstance(v, list):
        return [_decode(x, arrays) for x in v]
    return v


def save_builtin(obj, folder):
    arrays = {}
    tree = _encode(obj, arrays)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "value.json").write_text(json.dumps(tree))
    if arrays:
        np.savez(folder / "arrays.npz", **arrays)


def load_builtin(folder):
    folder = Path(folder)
    tree = json.loads((folder / "value.json").read_text())
    arrays = {}
    if (folder / "arrays.npz").exists():
        with np.load(folder / "arrays.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    return _decode(tree, arrays)


def codec_for(types, type_name):
    """``(name, save, load)``: the nearest ancestor's codec, else the built-in one."""
    if type_name in types:
        for t in types.ancestors(type_name):
            pt = types[t]
            if pt.save is not None and pt.load is not None:
                return t, pt.save, pt.load
    return "builtin", save_builtin, load_builtin


# --- the store -----------------------------------------------------------------------------

class Cache:
    """Value outputs on disk under ``root``, one entry per node signature."""

    def __init__(self, root, types):
        self.root = Path(root)
        self.types = types

    def entry(self, sig) -> Path:
        return self.root / sig[:2] / sig

    def valid(self, sig, spec) -> bool:
        """An entry exists for ``sig`` and the node's output files (if any) still exist."""
        manifest = self.entry(sig) / "manifest.json"
        if not manifest.exists():
            return False
        try:
            m = json.loads(manifest.read_text())
        except (OSError, ValueError):
            return False
        wanted = [n for n, p in spec.cls.outputs.items() if p.kind == "value"]
        if not m.get("complete") or any(n not in m.get("outputs", {}) for n in wanted):
            return False
        return all(Path(p).exists() for p in spec.output_paths.values())

    def load(self, sig, spec, port):
        """The cached value of ``spec``'s output ``port``; raises :class:`StaleEntry` (after
        removing the entry) when it cannot be read, so the caller computes it again."""
        entry = self.entry(sig)
        try:
            m = json.loads((entry / "manifest.json").read_text())
            codec = m["outputs"][port]["codec"]
            if codec == "builtin":
                load = load_builtin
            else:
                _, _, load = codec_for(self.types, codec)
            return load(entry / port)
        except Exception as exc:
            shutil.rmtree(entry, ignore_errors=True)
            raise StaleEntry(f"the cached output {port!r} of node {spec.id!r} ({entry}) could "
                             f"not be read ({exc}); computing it again") from exc

    def save(self, sig, spec, values, seconds=0.0):
        """Store a node's value outputs; returns None, or the reason it could not (the entry
        is then not written at all, so the node runs again next time)."""
        final = self.entry(sig)
        if final.exists():
            return None
        try:
            with atomic_folder(final) as tmp:
                outputs = {}
                for port, p in spec.cls.outputs.items():
                    if p.kind != "value":
                        continue
                    if port not in values:
                        raise _Skip(f"output {port!r} was not produced")
                    out_type = spec.cls.output_type(port, spec.params, self.types)
                    codec, save, _ = codec_for(self.types, out_type)
                    if values[port] is None:  # an optional output left empty: no codec needed
                        codec, save = "builtin", save_builtin
                    try:
                        save(values[port], tmp / port)
                    except NotCacheable as exc:
                        raise _Skip(f"output {port!r} holds {exc}") from None
                    except Exception as exc:  # a broken codec must not fail the run
                        raise _Skip(f"output {port!r}: codec {codec!r} failed: "
                                    f"{type(exc).__name__}: {exc}") from None
                    outputs[port] = {"codec": codec, "type": out_type}
                manifest = {"format": CACHE_FORMAT, "node": spec.id, "type": spec.type,
                            "version": str(spec.cls.version), "outputs": outputs,
                            "output_paths": spec.output_paths, "seconds": seconds,
                            "created": time.time(), "complete": True}
                (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1, default=str))
        except _Skip as why:  # the entry is not written at all
            return str(why)
        return None

    def clear(self):
        shutil.rmtree(self.root, ignore_errors=True)


# --- memo: values computed inside nodes ----------------------------------------------------

MEMO_FORMAT = 1


def memo_key(key) -> str:
    """Hex SHA-256 of a memo key (JSON-able: dicts, lists, strings, numbers; paths as strings)."""
    try:
        text = json.dumps({"memo": MEMO_FORMAT, "key": key}, sort_keys=True,
                          separators=(",", ":"), default=_key_default)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"memo key {key!r} is not JSON-able ({exc})") from None
    return hashlib.sha256(text.encode()).hexdigest()


def _key_default(v):
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"{type(v).__name__} in a memo key")


def memo(key, fn, *, root=None, save=None, load=None, refresh=False):
    """``fn()``, computed once and kept in the cache: the one cache for values a node (or a
    library function, a benchmark) computes for itself, e.g. a sample model or per-clip features.

    Parameters
    ----------
    key : JSON-able
        Everything the value depends on, including a version to bump when ``fn`` changes
        (``{"what": "audio_features", "v": 2, "clip": name, "file": path_digest(p), ...}``).
    fn : callable
        ``fn()`` -> the value.
    root : path, optional
        The cache root (``--cache``); default :func:`facegraph.runtime.paths.cache_root`.
    save, load : callable, optional
        ``save(value, folder)`` and ``load(folder)``; default the built-in codec (numpy arrays
        and JSON-able data). A model kind passes ``lambda m, f: m.save(f)`` and ``cls.load``.
    refresh : bool
        Compute again and replace the stored value.

    An entry is ``<root>/memo/<h[:2]>/<h>/`` (``key.json`` + ``value/``), written atomically;
    an entry that cannot be read is computed again. While one thread or process computes a
    key, others asking for the same key wait for it and then load its value.
    """
    entry = memo_entry(key, root)
    if not refresh:
        got = memo_load(key, root=root, load=load)
        if got is not None:
            return got
    entry.parent.mkdir(parents=True, exist_ok=True)
    # One computation per key at a time (threads and processes): the others wait, then load.
    with open(entry.parent / f".{entry.name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not refresh:
            got = memo_load(key, root=root, load=load)
            if got is not None:
                return got
        value = fn()
        memo_store(key, value, root=root, save=save)
        return value


def memo_entry(key, root=None) -> Path:
    """The folder of ``key``'s memo entry (it may not exist)."""
    h = memo_key(key)
    return cache_root(root) / "memo" / h[:2] / h


def memo_load(key, *, root=None, load=None):
    """The stored value of ``key``, or None when there is none (or it cannot be read: a stale
    or damaged entry counts as none). For callers that compute several values at once;
    otherwise use :func:`memo`."""
    entry = memo_entry(key, root)
    if (entry / "key.json").is_file():
        try:
            return (load or load_builtin)(entry / "value")
        except Exception:
            pass
    return None


def memo_store(key, value, *, root=None, save=None):
    """Store ``value`` as ``key``'s memo entry (atomically); True when stored, False when the
    value cannot be stored (it is then simply not cached)."""
    try:
        with atomic_folder(memo_entry(key, root)) as tmp:
            (save or save_builtin)(value, tmp / "value")
            (tmp / "key.json").write_text(json.dumps(key, indent=1, sort_keys=True,
                                                     default=_key_default))
    except (NotCacheable, OSError):
        return False
    return True

"""The one model layer: every trained model on disk is a folder written and read through here.

How to use it (a model kind in a node family)::

    from facegraph.runtime.models import ModelFolder, read_model, write_model

    class UnitIndex(ModelFolder):
        model_kind = "unit_index"       # what the manifest says this folder holds
        format_version = 2              # bump when the layout changes; old folders are refused

        def save(self, folder):
            return write_model(folder, self.model_kind, self.format_version,
                               arrays={"X": self.X_}, fields={"k": self.k, "phones": self.phones_})

        @classmethod
        def load(cls, folder):
            m = read_model(folder, cls.model_kind, cls.format_version)
            self = cls(k=m.field("k", int))
            self.X_ = m.array("X", ndim=2)
            self.phones_ = m.field("phones", list)
            return self

A folder holds ``manifest.json`` and the files it lists (``arrays.npz`` for ``arrays=``, plus
any a ``files=`` callback writes). The manifest::

    {"facegraph_model": 1, "kind": "unit_index", "format_version": 2,
     "built_by": {"facegraph": "0.1.0"}, "created": "2026-...Z",
     "fields": {...the kind's own JSON fields...},
     "files": {"arrays.npz": {"sha256": "...", "bytes": 123}},
     "checksum": "<SHA-256 of every other key of the manifest, canonical JSON>"}

so every file *and* every field is covered: editing ``fields.levels[2].scale`` by hand is
reported as a checksum mismatch, not silently used. :func:`read_model` raises
:class:`InputError` naming the file and the field for every malformed manifest (missing,
wrong type, wrong kind, newer or older format, checksum mismatch) and never unpickles;
:meth:`StoredModel.field` and :meth:`StoredModel.array` do the same for the kind's own fields
and arrays.

:func:`facegraph.runtime.files.atomic_folder` is the one atomic folder writer (the cache uses it too): the new
folder is written beside the old one and swapped in with one ``renameat2(RENAME_EXCHANGE)``,
so concurrent writers never lose a write or fail, and a reader never sees the folder missing
(it sees the old folder or the new one; :func:`read_model` retries when the folder was
swapped while it read).

Generic nodes: ``model.load`` (:class:`LoadAnyModel`) loads any model folder by its kind (its
output port has the type registered for that kind: ``kind: "aam"`` feeds an ``AAMModel``
input, ``kind: "voice_network"`` a ``VoiceNetwork`` one) and ``model.save``
(:class:`SaveAnyModel`) writes any model. :class:`LoadModel` and :class:`SaveModel` are the
node bases behind them, which a family may still subclass with one class attribute
(``model_class``) and its port. :func:`model_codec` gives a port type's cache codec and
records the class as its kind's (``types.add("AAMModel", "Model", ..., **model_codec(AAM))``).
"""

from __future__ import annotations

import datetime
import hashlib
import io
import json
from pathlib import Path
from typing import ClassVar

import numpy as np

from .errors import InputError
from .files import atomic_folder, sha256_file
from .node import Node, Param, value
from .paths import resolve_input_path

__all__ = ["ModelFolder", "EstimatorFolder", "StoredModel", "write_model", "read_model", "read_manifest",
           "manifest_checksum", "LoadModel", "SaveModel", "LoadAnyModel", "SaveAnyModel",
           "model_codec", "model_kinds", "model_type", "LAYOUT_VERSION", "MANIFEST", "ARRAYS"]

LAYOUT_VERSION = 1          # the manifest's own layout ("facegraph_model")
MANIFEST = "manifest.json"
ARRAYS = "arrays.npz"
_REQUIRED_KEYS = {"facegraph_model": int, "kind": str, "format_version": int,
                  "fields": dict, "files": dict, "checksum": str}
_READ_RETRIES = 5


# --- the protocol --------------------------------------------------------------------------

class ModelFolder:
    """What a model kind provides (a mixin; it holds no state).

    ``model_kind`` names the kind in the manifest, ``format_version`` is the integer version of
    its layout (bump it when the arrays or fields change meaning). ``save(folder)`` writes the
    folder (through :func:`write_model`) and returns it; ``load(folder)`` (a classmethod) reads
    it back (through :func:`read_model`).
    """

    model_kind: ClassVar[str] = ""
    format_version: ClassVar[int] = 1

    def save(self, folder):  # pragma: no cover - the protocol
        raise NotImplementedError

    @classmethod
    def load(cls, folder):  # pragma: no cover - the protocol
        raise NotImplementedError


class EstimatorFolder(ModelFolder):
    """:class:`ModelFolder` for a scikit-learn-style estimator: ``save``/``load`` from the class's
    declared ``_PARAMS`` (``__init__`` parameters, kept under ``fields.params``) and ``_ARRAYS``
    (learned array attributes), plus whatever :meth:`_fields` adds and :meth:`_set_fields` reads
    back. The estimator provides ``_check_fitted()``."""

    _PARAMS: ClassVar[tuple] = ()
    _ARRAYS: ClassVar[tuple] = ()

    def _fields(self):
        """The kind's own JSON fields beside ``params``."""
        return {}

    def _set_fields(self, m):
        """Set the learned attributes :meth:`_fields` saved, from a :class:`StoredModel`."""

    def save(self, folder):
        """Write the model folder (``manifest.json`` + ``arrays.npz``) atomically."""
        self._check_fitted()
        return write_model(folder, self.model_kind, self.format_version,
                           arrays={k: getattr(self, k) for k in self._ARRAYS},
                           fields={"params": {k: getattr(self, k) for k in self._PARAMS},
                                   **self._fields()},
                           built_by={"module": type(self).__module__})

    @classmethod
    def load(cls, folder):
        """Read a folder written by :meth:`save` (:class:`InputError` naming the file and the
        field or array for anything missing, malformed, changed or from another format)."""
        m = read_model(folder, cls.model_kind, cls.format_version,
                       min_version=cls.format_version)
        obj = cls(**{k: m.field(f"params.{k}") for k in cls._PARAMS})
        for k in cls._ARRAYS:
            setattr(obj, k, m.array(k))
        obj._set_fields(m)
        return obj


# --- writing -------------------------------------------------------------------------------

def _canonical(obj):
    # NaN and infinities are written as Python's json does (NaN, Infinity), so that a field
    # such as an unbounded clamp round-trips.
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def manifest_checksum(manifest):
    """SHA-256 of every key of ``manifest`` except ``checksum`` (canonical JSON)."""
    body = {k: v for k, v in manifest.items() if k != "checksum"}
    return hashlib.sha256(_canonical(body).encode()).hexdigest()


def _jsonable(v, where):
    """Plain JSON types of ``v`` (numpy scalars and arrays become numbers and lists)."""
    if isinstance(v, dict):
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise InputError(f"{where}: key {k!r} is not a string")
            out[k] = _jsonable(x, f"{where}.{k}")
        return out
    if isinstance(v, (list, tuple)):
        return [_jsonable(x, f"{where}[{i}]") for i, x in enumerate(v)]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist(), where)
    if isinstance(v, np.generic):
        return v.item()
    if v is None or isinstance(v, (str, int, float, bool)):
        return v
    if isinstance(v, Path):
        return str(v)
    raise InputError(f"{where}: a {type(v).__name__} cannot be stored in a manifest")


def _version():
    try:
        from importlib.metadata import version
        return version("facegraph")
    except Exception:
        return "unknown"


def write_model(folder, kind, format_version, *, arrays=None, fields=None, files=None,
                built_by=None):
    """Write a model folder atomically (see the module docstring for the layout).

    Parameters
    ----------
    folder : path
    kind : str
    format_version : int
    arrays : dict of str -> np.ndarray, optional
        Saved to ``arrays.npz`` (no object arrays: loaded with ``allow_pickle=False``).
    fields : dict, optional
        The kind's JSON fields (numpy values are converted).
    files : callable, optional
        ``files(tmp_folder)`` writes further files; every file it leaves is checksummed.
    built_by : dict, optional
        Added to ``built_by`` (what built the model: module, options, ...).

    Returns
    -------
    folder : Path
    """
    if not isinstance(format_version, int) or isinstance(format_version, bool):
        raise TypeError(f"format_version must be an int, got {format_version!r}")
    folder = Path(folder)
    fields = _jsonable(dict(fields or {}), "fields")
    with atomic_folder(folder) as tmp:
        if arrays:
            bad = [k for k, a in arrays.items() if np.asarray(a).dtype.hasobject]
            if bad:
                raise InputError(f"{folder}: arrays {bad} hold Python objects (not storable)")
            np.savez(tmp / ARRAYS, **{k: np.asarray(a) for k, a in arrays.items()})
        if files is not None:
            files(tmp)
        listed = {}
        for p in sorted(tmp.rglob("*")):
            if p.is_file():
                rel = p.relative_to(tmp).as_posix()
                listed[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
        if MANIFEST in listed:
            raise InputError(f"{folder}: a model file may not be called {MANIFEST}")
        manifest = {
            "facegraph_model": LAYOUT_VERSION, "kind": str(kind),
            "format_version": format_version,
            "built_by": _jsonable({"facegraph": _version(), **(built_by or {})}, "built_by"),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "fields": fields, "files": listed,
        }
        manifest["checksum"] = manifest_checksum(manifest)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return folder


# --- reading -------------------------------------------------------------------------------

def _type_name(v):
    return {str: "a string", int: "an integer", float: "a number", bool: "a boolean",
            list: "a list", dict: "an object", type(None): "null"}.get(type(v), type(v).__name__)


def _is(v, want):
    if want is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if want is int:
        return isinstance(v, int) and not isinstance(v, bool)
    return isinstance(v, want)


def read_manifest(folder, kind=None, max_version=None, min_version=1):
    """The checked manifest (a dict) of a model folder; raises :class:`InputError` naming the
    file and the field for anything malformed (the files' checksums are checked by
    :func:`read_model`)."""
    folder = Path(folder)
    mpath = folder / MANIFEST
    if not folder.is_dir():
        raise InputError(f"{folder}: no model folder here")
    try:
        text = mpath.read_text()
    except FileNotFoundError:
        raise InputError(f"{mpath}: missing (not a model folder)") from None
    except OSError as exc:
        raise InputError(f"{mpath}: cannot be read ({exc})") from None
    return _check_manifest(mpath, text, kind, max_version, min_version)


def _check_manifest(mpath, text, kind, max_version, min_version):
    try:
        m = json.loads(text)
    except ValueError as exc:
        raise InputError(f"{mpath}: not valid JSON ({exc})") from None
    if not isinstance(m, dict):
        raise InputError(f"{mpath}: expected a JSON object, got {_type_name(m)}")
    if "facegraph_model" not in m and ("format" in m or "arrays" in m):
        raise InputError(f"{mpath}: a model folder in an older facegraph layout; rebuild it")
    for key, want in _REQUIRED_KEYS.items():
        if key not in m:
            raise InputError(f"{mpath}: field {key!r} is missing")
        if not _is(m[key], want):
            raise InputError(f"{mpath}: field {key!r} must be {_type_name(want())}, got "
                             f"{_type_name(m[key])} {m[key]!r}")
    if m["facegraph_model"] > LAYOUT_VERSION:
        raise InputError(f"{mpath}: field 'facegraph_model' is {m['facegraph_model']}, newer "
                         f"than this facegraph reads ({LAYOUT_VERSION}); upgrade facegraph")
    if m["checksum"] != manifest_checksum(m):
        raise InputError(f"{mpath}: checksum mismatch: the manifest's fields were changed after "
                         "the model was saved (or the file is corrupt); rebuild the model")
    if kind is not None and m["kind"] != kind:
        raise InputError(f"{mpath}: field 'kind' is {m['kind']!r}, expected a {kind!r} model")
    v = m["format_version"]
    if max_version is not None and v > max_version:
        raise InputError(f"{mpath}: field 'format_version' is {v}, newer than this facegraph "
                         f"reads for {m['kind']!r} models ({max_version}); upgrade facegraph")
    if v < min_version:
        raise InputError(f"{mpath}: field 'format_version' is {v}, older than this facegraph "
                         f"reads for {m['kind']!r} models ({min_version}); rebuild the model")
    for name, info in m["files"].items():
        where = f"{mpath}: field 'files.{name}'"
        if name.startswith("/") or ".." in name.split("/") or "\\" in name:
            raise InputError(f"{where}: not a plain relative file name")
        if not isinstance(info, dict) or not isinstance(info.get("sha256"), str):
            raise InputError(f"{where}: expected an object with a 'sha256' string")
    return m


class StoredModel:
    """A model folder as read by :func:`read_model`: checked manifest, checked files.

    Attributes
    ----------
    folder : Path
    manifest : dict        the whole manifest
    kind : str
    format_version : int
    fields : dict          the kind's own fields
    arrays : dict          name -> np.ndarray from ``arrays.npz`` (empty without one)

    Other files are read with :meth:`file_bytes` (checked bytes, not paths: the folder may be
    replaced by another writer after it was read).
    """

    def __init__(self, folder, manifest, arrays, blobs=None):
        self.folder = Path(folder)
        self.manifest = manifest
        self.kind = manifest["kind"]
        self.format_version = manifest["format_version"]
        self.fields = manifest["fields"]
        self.arrays = arrays
        self._blobs = blobs or {}

    def file_bytes(self, name):
        """The bytes of a listed file other than ``arrays.npz`` (as checked when read)."""
        if name not in self._blobs:
            raise InputError(f"{self.folder / name}: not a file of this model "
                             f"(not listed in {MANIFEST})")
        return self._blobs[name]

    def file_names(self):
        """The listed files other than ``arrays.npz``, sorted."""
        return sorted(self._blobs)

    def field(self, path, want=None, default=...):
        """A field of ``fields`` by dotted path (``"levels[2].scale"``), checked against
        ``want`` (a type or a tuple of types; ``float`` accepts integers). Raises
        :class:`InputError` naming the manifest and the field when it is missing (and no
        ``default`` is given) or of the wrong type."""
        cur = self.fields
        where = "fields"
        for part in _split_path(path):
            where = f"{where}[{part}]" if isinstance(part, int) else f"{where}.{part}"
            ok = (isinstance(cur, list) and isinstance(part, int) and -len(cur) <= part < len(cur)
                  ) or (isinstance(cur, dict) and isinstance(part, str) and part in cur)
            if not ok:
                if default is not ...:
                    return default
                raise InputError(f"{self.folder / MANIFEST}: field {where!r} is missing")
            cur = cur[part]
        wants = want if isinstance(want, tuple) else (want,)
        if want is not None and not any(_is(cur, w) for w in wants):
            names = " or ".join(_type_name(w()) for w in wants)
            raise InputError(f"{self.folder / MANIFEST}: field {where!r} must be {names}, got "
                             f"{_type_name(cur)} {cur!r}")
        return cur

    def array(self, name, ndim=None, dtype=None):
        """An array of ``arrays.npz``; :class:`InputError` naming the file and the array when it
        is missing or has the wrong number of dimensions. ``dtype`` converts."""
        if name not in self.arrays:
            raise InputError(f"{self.folder / ARRAYS}: array {name!r} is missing")
        a = self.arrays[name]
        if ndim is not None and a.ndim != ndim:
            raise InputError(f"{self.folder / ARRAYS}: array {name!r} has {a.ndim} dimensions "
                             f"(shape {a.shape}), expected {ndim}")
        return a if dtype is None else a.astype(dtype, copy=False)


def _split_path(path):
    out = []
    for part in str(path).replace("]", "").split("."):
        name, *idx = part.split("[")
        if name:
            out.append(name)
        out.extend(int(i) for i in idx)
    return out


def read_model(folder, kind=None, max_version=None, *, min_version=1):
    """Read and check a model folder written by :func:`write_model`.

    Checks the manifest (see :func:`read_manifest`), that ``kind`` matches and the format
    version is within ``[min_version, max_version]``, every listed file's SHA-256, and loads
    ``arrays.npz`` (``allow_pickle=False``). A folder replaced by another writer while it was
    read is read again. Returns a :class:`StoredModel`.
    """
    folder = Path(folder)
    mpath = folder / MANIFEST
    for attempt in range(_READ_RETRIES):
        m = read_manifest(folder, kind, max_version, min_version)
        try:
            return StoredModel(folder, m, *_read_files(folder, m))
        except InputError:
            # A concurrent writer may have swapped the folder between the manifest and the
            # files: only a manifest that did not change makes the error real.
            try:
                same = _canonical(json.loads(mpath.read_text())) == _canonical(m)
            except (OSError, ValueError):
                same = False
            if same:
                raise
            if attempt == _READ_RETRIES - 1:
                raise


def _read_files(folder, m):
    """``(arrays, blobs)``: every listed file read once into memory and checked there, so what
    is returned is what was checked even if another writer replaces the folder meanwhile."""
    blobs = {}
    for name, info in m["files"].items():
        p = folder / name
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise InputError(f"{p}: listed in {MANIFEST} but missing") from None
        except OSError as exc:
            raise InputError(f"{p}: cannot be read ({exc})") from None
        if hashlib.sha256(data).hexdigest() != info["sha256"]:
            raise InputError(f"{p}: checksum mismatch (the file is corrupt or was changed after "
                             "the model was saved)")
        blobs[name] = data
    arrays = {}
    if ARRAYS in blobs:
        try:
            with np.load(io.BytesIO(blobs.pop(ARRAYS)), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:
            raise InputError(f"{folder / ARRAYS}: cannot read the arrays ({exc})") from None
    return arrays, blobs


# --- generic nodes and codecs ---------------------------------------------------------------

_KINDS: dict = {}  # model kind -> class: every model port type's codec (model_codec) adds one


def model_codec(model_class):
    """``{"save": ..., "load": ...}`` for ``types.add(name, parent, doc, **model_codec(cls))``:
    the batch cache stores a value of this port type as its model folder. Also records
    ``cls`` as the class of its ``model_kind``, for ``model.load``."""
    kind = getattr(model_class, "model_kind", "")
    if kind:
        _KINDS[kind] = model_class
    return {"save": lambda obj, folder: obj.save(folder), "load": model_class.load}


def model_kinds():
    """``{kind: class}`` of every model kind a loaded plugin registered a port type for."""
    return dict(_KINDS)


def model_type(types, kind):
    """The port type name registered (with :func:`model_codec`) for model ``kind``, or None."""
    cls = _KINDS.get(kind)
    if cls is not None:
        for name in types.names():
            if types[name].load == cls.load:
                return name
    return None


def _only(ports, what, cls):
    if len(ports) != 1:
        raise TypeError(f"{cls.__name__}: a model {what} node declares exactly one {what} port")
    return next(iter(ports))


class LoadModel(Node):
    """Base of a family's model-loading node: set ``model_class`` (a :class:`ModelFolder`),
    ``type_name`` and one value output. Loads the folder in ``path``."""

    model_class: ClassVar[type] = None
    params = {"path": Param("path", doc="the model folder (manifest.json + its files)")}

    def finish(self):
        port = _only(self.outputs, "output", type(self))
        try:
            return {port: self.model_class.load(self.input_path("path"))}
        except InputError as exc:
            raise InputError(f"{self.ctx.node_id}: {exc}") from None

    def input_path(self, name):
        """The resolved path of a ``Param("path")`` (``data:`` and ``~`` expanded)."""
        return resolve_input_path(str(self.p[name]), None, self.ctx.data_root or None)


class SaveModel(Node):
    """Base of a family's model-saving node: set ``type_name`` and one value input (the model);
    writes it to ``path`` and outputs the folder."""

    outputs = {"path": value("File", "the model folder written")}
    params = {"path": Param("outpath", doc="model folder to write")}

    def finish(self):
        port = _only(self.inputs, "input", type(self))
        model = self.values.get(port)
        if model is None or not callable(getattr(model, "save", None)):
            raise InputError(f"{self.ctx.node_id}: input {port!r}: no model to save")
        path = Path(self.p["path"]).expanduser()
        model.save(path)
        return {"path": str(path)}


class LoadAnyModel(LoadModel):
    """Load any model folder by its kind (``aam``, ``voice_network``, ``unit_index``, ...): the
    folder must hold that kind, and the output has the port type registered for it, so the
    graph is type-checked as if the family's own load node were used."""

    type_name = "model.load"
    version = "1"
    outputs = {"model": value("Model", "the model; its type is the one registered for 'kind' "
                                       "(e.g. AAMModel for aam)")}
    params = {"path": Param("path", doc="the model folder (manifest.json + its files)"),
              "kind": Param(str, doc="the kind the folder must hold (its manifest's 'kind')")}

    @classmethod
    def output_type(cls, port, params, types):
        return model_type(types, params.get("kind")) or super().output_type(port, params, types)

    def finish(self):
        kind = self.p["kind"]
        self.model_class = _KINDS.get(kind)
        if self.model_class is None:
            raise InputError(f"{self.ctx.node_id}: unknown model kind {kind!r}; known: "
                             f"{', '.join(sorted(_KINDS)) or 'none'}")
        return super().finish()


class SaveAnyModel(SaveModel):
    """Write any model as its model folder (atomic; overwrites)."""

    type_name = "model.save"
    version = "1"
    inputs = {"model": value("Model", "the model (any model type)")}

"""The node API: what a node type declares and the methods a scheduler calls.

A node type is a subclass of :class:`Node` with class attributes::

    class Scale(Node):
        '''Multiply a stream of arrays by a constant.'''   # the docstring is the node's doc
        type_name = "demo.scale"
        version = "1"
        inputs = {"x": Port("Array")}                      # a stream port (the default)
        outputs = {"y": Port("Array")}
        params = {"factor": Param(float, default=2.0, range=(0, None), doc="multiplier")}

        def process(self, chunks):
            x = chunks["x"]
            return {"y": x.replace(data=x.data * self.p["factor"])}

Kinds of port (DESIGN.md "Nodes and ports"): a **stream** carries one packet per timestamp and
arrives as :class:`Chunk` objects (arrays with a leading time axis plus ``t_us`` timestamps,
int64 microseconds); a **value** is computed once per run (a model, a corpus) and arrives in
:meth:`Node.setup`.

The life of a node in one run (batch and streaming alike):

1. ``__init__(params, ctx)``: ``self.p`` holds validated parameters with defaults filled in.
2. ``setup(values)``: once, with the node's value inputs (a dict, port name -> object).
3. For a **source** (stream outputs, no stream inputs): ``generate()`` yields dicts of chunks.
   For a node with **stream inputs**: ``process(chunks)`` once per chunk: chunks of bounded
   size in batch mode (:mod:`facegraph.runtime.chunked`; :func:`run_node` passes the whole
   stream as one chunk), one packet at a time when streaming. It returns a dict of output chunks
   (stream outputs only; it may omit an output for a chunk it drops).
4. ``finish()``: once after the last chunk (or straight after setup for a node without stream
   inputs); returns the node's value outputs as a dict. A *source*'s value outputs (a video
   file's sound track) must not depend on ``generate()`` having run: the streaming scheduler
   may get them from ``setup`` + ``finish`` alone before the stream starts, and batch mode
   calls a source's ``finish`` before its ``generate`` (once, on the same instance), so that
   nodes taking them as values can be set up before the first packet.
5. ``close()``: always, even after an error.

Context: a node that needs ``b`` frames before and ``a`` frames after each output frame sets
``context = (b, a)``. Every chunk it receives then carries ``b`` leading and ``a`` trailing
context packets (``chunk.pad == (b, a)``), and it returns ``len(chunk) - b - a`` packets: the
scheduler pads streams at their ends by repeating the first and last packet, in both modes, so
batch and streaming give the same numbers, and the streaming scheduler delays the node by ``a``.

A node whose context depends on its parameters sets ``self.context`` in ``__init__``; schedulers
read the instance's ``context`` (the class attribute is the default).

State: a stateful node (tracking) keeps state on ``self`` between chunks; it sets
``stateful = True`` so schedulers never split or reorder its chunks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Iterator, Optional, Sequence

import numpy as np

from .cache import memo

REQUIRED = object()  # a Param default meaning "must be given"

# Parameter types by name, as written in JSON Schema and in ``facegraph nodes``.
PARAM_TYPES = {
    int: "integer", float: "number", bool: "boolean", str: "string", list: "array",
    dict: "object", "path": "string", "outpath": "string", "any": None,
}


@dataclass(frozen=True)
class Port:
    """An input or output port.

    Parameters
    ----------
    type : str
        A registered port type name (``"Frames"``, ``"AAMModel"``, ...).
    kind : {"stream", "value"}
        A stream carries one packet per timestamp; a value is computed once per run.
    doc : str
        What the port carries, with shapes and units.
    optional : bool
        An input that may be left unconnected (the node then gets ``None``).
    """

    type: str
    kind: str = "stream"
    doc: str = ""
    optional: bool = False

    def __post_init__(self):
        if self.kind not in ("stream", "value"):
            raise ValueError(f"Port kind must be 'stream' or 'value', not {self.kind!r}")


def value(type, doc="", optional=False):
    """Shorthand for ``Port(type, kind="value", ...)``."""
    return Port(type, "value", doc, optional)


@dataclass(frozen=True)
class Param:
    """A named node parameter.

    Parameters
    ----------
    type : type or str
        ``int``, ``float``, ``bool``, ``str``, ``list``, ``dict``, ``"any"``, ``"path"`` (an input
        file or folder: resolved against the graph file's folder, or the data root when it starts
        with ``data:``; its contents take part in cache signatures) or ``"outpath"`` (a file the
        node writes: resolved against the working directory).
    default : object
        ``REQUIRED`` when the graph must give it. ``None`` is a legal default for any type.
    range : (lo, hi)
        Bounds for numbers; either may be ``None``.
    closed : {"both", "left", "right", "neither"}
        Which bounds of ``range`` are allowed values themselves (default: both).
    nullable : bool
        ``None`` is allowed even though the default is not ``None`` (with a ``None`` default it
        always is).
    choices : sequence
        The allowed values.
    names : sequence
        For a ``"path"`` parameter: values that are names rather than paths (kept as they are,
        not resolved or checked for existence), e.g. built-in model names beside model folders.
    doc : str
        One line: what it does, its unit.
    """

    type: Any
    default: Any = REQUIRED
    range: Optional[tuple] = None
    choices: Optional[Sequence] = None
    doc: str = ""
    closed: str = "both"
    nullable: bool = False
    names: Optional[Sequence] = None

    def __post_init__(self):
        if self.closed not in ("both", "left", "right", "neither"):
            raise ValueError(f"Param closed must be both, left, right or neither, not "
                             f"{self.closed!r}")

    @property
    def range_text(self):
        """The range in interval notation, e.g. ``(0, 1]``."""
        lo, hi = self.range
        left = "[" if self.closed in ("both", "left") else "("
        right = "]" if self.closed in ("both", "right") else ")"
        return f"{left}{lo}, {hi}{right}"

    @property
    def required(self):
        return self.default is REQUIRED

    def check(self, value):
        """Return ``(value, None)`` with the value coerced, or ``(None, message)``."""
        if value is None and not self.required and (self.default is None or self.nullable):
            return None, None
        t = self.type
        if t in ("path", "outpath"):
            t = str
        if t == "any":
            pass
        elif t is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return None, f"expected a number, got {_describe(value)}"
            value = float(value)
            if math.isnan(value):
                return None, "expected a number, got NaN"
        elif t is int:
            if isinstance(value, bool) or not (isinstance(value, int) or (
                    isinstance(value, float) and value.is_integer())):
                return None, f"expected an integer, got {_describe(value)}"
            value = int(value)
        elif t is bool:
            if not isinstance(value, bool):
                return None, f"expected true or false, got {_describe(value)}"
        elif t is str:
            if not isinstance(value, str):
                return None, f"expected a string, got {_describe(value)}"
        elif t is list:
            if not isinstance(value, (list, tuple)):
                return None, f"expected a list, got {_describe(value)}"
            value = list(value)
        elif t is dict:
            if not isinstance(value, dict):
                return None, f"expected an object, got {_describe(value)}"
        if self.range is not None:
            lo, hi = self.range
            lo_ok = self.closed in ("both", "left")
            hi_ok = self.closed in ("both", "right")
            if ((lo is not None and (value < lo or (value == lo and not lo_ok)))
                    or (hi is not None and (value > hi or (value == hi and not hi_ok)))):
                return None, f"{value!r} is out of range {self.range_text}"
        if self.choices is not None and value not in self.choices:
            return None, f"{value!r} is not one of {list(self.choices)}"
        return value, None


def _describe(value):
    return f"{type(value).__name__} {value!r}"[:80]


@dataclass
class Chunk:
    """A piece of a stream: ``len(t_us)`` packets.

    Attributes
    ----------
    data : np.ndarray [shape=(T, ...)] or list of length T
        The packets, stacked along a leading time axis.
    t_us : np.ndarray [shape=(T,), dtype=int64]
        Timestamps in integer microseconds, increasing.
    meta : dict
        Facts about the whole stream that do not change per packet (``fps``, ``sr``, frame size,
        a source file name, ...). Producers set it; consumers read it.
    pad : (int, int)
        Context packets at the start and end of ``data`` that the receiving node must not
        output (see the module docstring).
    """

    data: Any
    t_us: np.ndarray
    meta: dict = field(default_factory=dict)
    pad: tuple = (0, 0)

    def __post_init__(self):
        self.t_us = np.asarray(self.t_us, dtype=np.int64).reshape(-1)
        if len(self.data) != len(self.t_us):
            raise ValueError(
                f"Chunk: data has {len(self.data)} packets but t_us has {len(self.t_us)}")

    def __len__(self):
        return len(self.t_us)

    def replace(self, **changes):
        """A copy with some fields changed (``pad`` resets unless given)."""
        changes.setdefault("pad", (0, 0))
        return replace(self, **changes)

    def __getitem__(self, index):
        """Packets ``index`` (a slice or an int array) as a new chunk."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        data = self.data[index] if isinstance(self.data, np.ndarray) else (
            self.data[index] if isinstance(index, slice) else [self.data[i] for i in index])
        return Chunk(data, self.t_us[index], self.meta)

    @staticmethod
    def concat(chunks):
        """One chunk from several consecutive ones (meta from the first)."""
        chunks = [c for c in chunks if c is not None]
        if not chunks:
            raise ValueError("Chunk.concat of no chunks")
        if len(chunks) == 1:
            return chunks[0].replace()
        if isinstance(chunks[0].data, np.ndarray):
            data = np.concatenate([c.data for c in chunks], axis=0)
        else:
            data = [d for c in chunks for d in c.data]
        return Chunk(data, np.concatenate([c.t_us for c in chunks]), chunks[0].meta)

    @property
    def core(self):
        """The packets this chunk's receiver must output (``pad`` stripped)."""
        b, a = self.pad
        return self[slice(b, len(self) - a)] if (b or a) else self


@dataclass
class RunContext:
    """What a node may know about the run it is part of.

    Attributes
    ----------
    node_id : str
    mode : {"batch", "stream"}
    data_root : str
        The resolved data root (``--data``, ``FACEGRAPH_DATA``, or ``../shared/data``).
    cache_dir : str
        A folder the node may use for its own scratch files.
    cache_root : str
        The run's cache root (``--cache``, ``FACEGRAPH_CACHE``, else the user's cache folder);
        :meth:`memo` stores there. Empty: :func:`facegraph.runtime.paths.cache_root`.
    emit : callable
        ``emit(event_name, **fields)`` reports progress and other events.
    cancellation : Cancellation or None
        The run's stop and cancel flags (:mod:`facegraph.runtime.cancel`): read them through
        :attr:`cancelled` and :attr:`stopping`.
    """

    node_id: str = "node"
    mode: str = "batch"
    data_root: str = ""
    cache_dir: str = ""
    emit: Any = None
    cache_root: str = ""
    cancellation: Any = None

    @property
    def cancelled(self):
        """True once the run is cancelled (Ctrl-C, SIGTERM): long loops stop and write nothing
        (raise via :meth:`check_cancelled`)."""
        return self.cancellation is not None and self.cancellation.cancel.is_set()

    @property
    def stopping(self):
        """True when the run is asked to end early but gracefully (a streaming run's first
        Ctrl-C): sinks finish their files with what arrived (an MP4 cut to its last frame)."""
        c = self.cancellation
        return c is not None and (c.stop.is_set() or c.cancel.is_set())

    def check_cancelled(self):
        """Raise :class:`facegraph.runtime.errors.Cancelled` when the run is cancelled."""
        if self.cancelled:
            self.cancellation.check(f"node {self.node_id!r}")

    def memo(self, key, fn, save=None, load=None):
        """``fn()``, computed once per ``key`` and kept in the run's cache (across runs and
        processes); see :func:`facegraph.runtime.cache.memo` for ``key``, ``save``, ``load``."""
        return memo(key, fn, root=self.cache_root or None, save=save, load=load)

    def progress(self, done, total, what=""):
        """Report progress on long work (``done`` of ``total`` units). Raises Cancelled once
        the run is cancelled, so every loop that reports progress also stops promptly."""
        self.check_cancelled()
        if self.emit is not None:
            self.emit("progress", node=self.node_id, done=done, total=total, what=what)

    def warn(self, message):
        """Report a warning that names this node."""
        if self.emit is not None:
            self.emit("warning", node=self.node_id, message=message)


class Node:
    """Base class of every node type. See the module docstring for the contract."""

    type_name: ClassVar[str] = ""
    version: ClassVar[str] = "1"
    inputs: ClassVar[dict] = {}
    outputs: ClassVar[dict] = {}
    params: ClassVar[dict] = {}
    context: ClassVar[tuple] = (0, 0)
    stateful: ClassVar[bool] = False

    def __init__(self, params=None, ctx=None):
        self.p = dict(params or {})
        for name, spec in self.params.items():
            if name not in self.p:
                if spec.required:
                    raise ValueError(f"{self.type_name}: parameter {name!r} is required")
                self.p[name] = spec.default
        self.ctx = ctx or RunContext(node_id=self.type_name)

    # --- the methods a node type overrides -------------------------------------------------
    def setup(self, values):
        """Receive the value inputs (port name -> object), once per run."""
        self.values = values

    def generate(self) -> Iterator[dict]:
        """Sources only: yield dicts of output chunks, in time order."""
        raise NotImplementedError(f"{self.type_name} is not a source")

    def process(self, chunks) -> dict:
        """Nodes with stream inputs: map input chunks to output chunks."""
        raise NotImplementedError(f"{self.type_name} has no process()")

    def finish(self) -> dict:
        """Return the value outputs, after the last chunk."""
        return {}

    def close(self):
        """Release resources; always called."""

    def paced(self) -> bool:
        """Sources only: True when packets must be released in real time (camera, playback)."""
        return bool(self.p.get("paced", False))

    # --- introspection used by the registry, validation, schema and docs ------------------
    @classmethod
    def inputs_used(cls, params):
        """The input ports this node reads with these (resolved) parameters; default: all.
        The schedulers compute nothing only an unread input would need, so a node that picks
        one of two inputs by a parameter (``speech.map_voice``'s ``map``) does not cost the
        other's training."""
        return set(cls.inputs)

    @classmethod
    def output_type(cls, port, params, types):
        """The port type of output ``port`` with these (resolved) parameters; default: the
        declared one. A node whose output type depends on a parameter (``model.load``'s
        ``kind``) returns a subtype of its declared type; validation and the batch cache's
        codec use it."""
        return cls.outputs[port].type

    @classmethod
    def stream_inputs(cls):
        return [n for n, p in cls.inputs.items() if p.kind == "stream"]

    @classmethod
    def stream_outputs(cls):
        return [n for n, p in cls.outputs.items() if p.kind == "stream"]

    @classmethod
    def is_source(cls):
        return not cls.stream_inputs() and bool(cls.stream_outputs())

    @classmethod
    def doc(cls):
        return (cls.__doc__ or "").strip()

    @classmethod
    def describe(cls):
        """A JSON-able description: ports, parameters, doc."""
        def port(p):
            return {"type": p.type, "kind": p.kind, "doc": p.doc, "optional": p.optional}

        def param(p):
            t = p.type if isinstance(p.type, str) else PARAM_TYPES.get(p.type, str(p.type))
            d = {"type": t, "doc": p.doc, "required": p.required}
            if not p.required:
                d["default"] = p.default
            if p.range is not None:
                d["range"] = list(p.range)
                if p.closed != "both":
                    d["closed"] = p.closed
            if p.choices is not None:
                d["choices"] = list(p.choices)
            return d

        return {
            "type": cls.type_name, "version": cls.version, "doc": cls.doc(),
            "inputs": {k: port(v) for k, v in cls.inputs.items()},
            "outputs": {k: port(v) for k, v in cls.outputs.items()},
            "params": {k: param(v) for k, v in cls.params.items()},
            "context": list(cls.context), "stateful": cls.stateful,
        }


def pad_step(chunk: Chunk) -> int:
    """The timestamp step that edge padding extrapolates with: the stream's declared period
    (``meta["period_us"]``, which every built-in source sets), else the step between the
    chunk's first two packets, else 40 ms."""
    if chunk.meta.get("period_us"):
        return int(chunk.meta["period_us"])
    return int(chunk.t_us[1] - chunk.t_us[0]) if len(chunk) > 1 else 40000


def pad_side(chunk: Chunk, n: int, side: str) -> Chunk:
    """One stream end's padding for a node with context: ``n`` copies of ``chunk``'s first
    packet (``side="before"``, timestamps :func:`pad_step` apart before it) or of its last
    (``side="after"``, after it), as a chunk of ``n`` packets.

    The one padding rule of every scheduler (:func:`pad_edges` for a whole stream, the chunked
    batch window and the streaming window), so a node with context computes the same numbers
    in batch and in streaming mode.
    """
    if len(chunk) == 0:
        raise ValueError("cannot pad an empty chunk")
    step = pad_step(chunk)
    if side == "before":
        i, t = 0, chunk.t_us[0] - step * np.arange(n, 0, -1)
    elif side == "after":
        i, t = len(chunk) - 1, chunk.t_us[-1] + step * np.arange(1, n + 1)
    else:
        raise ValueError(f"side must be 'before' or 'after', got {side!r}")
    data = (chunk.data[np.full(n, i)] if isinstance(chunk.data, np.ndarray)
            else [chunk.data[i]] * n)
    return Chunk(data, t, chunk.meta)


def pad_edges(chunk: Chunk, before: int, after: int) -> Chunk:
    """``chunk`` with its first packet repeated ``before`` times in front and its last packet
    ``after`` times behind (:func:`pad_side`), ``pad`` set: a whole stream as a node with
    context ``(before, after)`` gets it."""
    if not (before or after):
        return chunk
    whole = Chunk.concat([c for c in (pad_side(chunk, before, "before"), chunk,
                                      pad_side(chunk, after, "after")) if len(c)])
    return whole.replace(pad=(before, after))


def run_node(node_cls, params=None, inputs=None, ctx=None):
    """Run one node in batch mode outside any graph; returns its outputs.

    For libraries, notebooks and tests: ``inputs`` maps port names to chunks (streams) or objects
    (values). Each stream input is one whole chunk; context padding is applied as the batch
    scheduler does. Returns a dict of output chunks (streams) and objects (values).
    """
    inputs = dict(inputs or {})
    node = node_cls(params or {}, ctx or RunContext(node_id=node_cls.type_name))
    outputs = {}
    try:
        node.setup({k: inputs.get(k) for k, p in node_cls.inputs.items() if p.kind == "value"})
        if node_cls.is_source():
            parts = {}
            for out in node.generate():
                for k, c in out.items():
                    parts.setdefault(k, []).append(c)
            outputs.update({k: Chunk.concat(v) for k, v in parts.items()})
        elif any(inputs.get(k) is not None for k in node_cls.stream_inputs()):
            # a node whose stream inputs are all optional and unconnected gets no process()
            # call, as in streaming mode: it works from its values alone
            b, a = node.context  # an instance may set its own (from its parameters)
            chunks = {k: (pad_edges(inputs[k], b, a) if inputs.get(k) is not None else None)
                      for k in node_cls.stream_inputs()}
            outputs.update(node.process(chunks) or {})
        outputs.update(node.finish() or {})
    finally:
        node.close()
    return outputs

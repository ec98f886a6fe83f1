"""Batch mode in bounded memory: a graph's stream segments run chunk by chunk.

A **segment** is a set of nodes joined by stream connections (a video reader, the tracker, the
overlay and the writer of ``track_video.json``). The batch scheduler runs each segment as one
task: its sources are read ``chunk`` packets at a time and every chunk flows through the
segment's nodes at once, in dependency order, so a segment holds a few chunks per connection
whatever the input's length, instead of whole streams.

The chunks a node gets follow the same rules as a whole-stream batch call and as streaming,
so the numbers are identical:

- **Context.** A node with ``context = (b, a)`` gets chunks carrying ``b`` packets before and
  ``a`` after the ones it must output (``chunk.pad``): real neighbours inside the stream, the
  first and last packet repeated at its ends (:func:`facegraph.runtime.node.pad_side`, as
  :func:`facegraph.runtime.pad_edges` and streaming pad them);
  it lags ``a`` packets behind its input.
- **State.** One node instance sees its chunks in time order (a tracker warm-starts across
  chunk boundaries exactly as across packets).
- **Several stream inputs** are cut by time, not joined packet by packet: a chunk holds each
  input's packets up to the time every input has reached (its *watermark*: a source's last
  timestamp (a source yields each timestamp's packets on all its ports together, as the
  streaming scheduler also assumes), a node's last input packet processed), so a node that
  matches its inputs itself
  (``io.overlay`` with sparse landmarks) sees every packet of every input, as in a whole-stream
  call. An input with no packets in a chunk's time span comes as an empty chunk.

Stream outputs that something needs whole after the run (a target's stream,
``keep_streams``) are spilled to a file in the cache's ``spill`` folder as they arrive and come
back as a read-only ``np.memmap`` (see :class:`Spill`), not held in memory.

Written here rather than by reusing the streaming scheduler: that one runs a thread per node
and joins packets one timestamp at a time; this runs a segment in one thread, a chunk at a
time, with the numpy work vectorised over the chunk.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from .node import Chunk, pad_side

DEFAULT_CHUNK = 25  # packets per chunk: 1 s of 25 fps video, 7.8 MB of 360x288 RGB frames


def segments(graph, nodes):
    """The stream segments among ``nodes`` (node ids): lists of node ids in graph order, each
    the nodes connected to one another by stream connections. Nodes without stream ports are
    in no segment."""
    nodes = set(nodes)
    parent = {n: n for n in nodes if graph.nodes[n].cls.stream_inputs()
              or graph.nodes[n].cls.stream_outputs()}

    def root(n):
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n
    for n in parent:
        for port, (src, sport) in graph.nodes[n].inputs.items():
            if src in parent and graph.nodes[src].cls.outputs[sport].kind == "stream":
                parent[root(n)] = root(src)
    groups = {}
    for n in graph.order():
        if n in parent:
            groups.setdefault(root(n), []).append(n)
    return list(groups.values())


def internal_values(graph, segment):
    """Value connections inside a segment from a node that is not a source: ``(producer,
    consumer)`` pairs. The producer's value exists only after its whole stream, so such a
    segment cannot run chunk by chunk (a source's values come first from ``setup`` +
    ``finish``, as in streaming)."""
    members = set(segment)
    return [(src, n) for n in segment for port, (src, sport) in graph.nodes[n].inputs.items()
            if src in members and graph.nodes[src].cls.outputs[sport].kind == "value"
            and not graph.nodes[src].cls.is_source()]


class Spill:
    """A stream output collected whole without holding it in memory: array packets are
    appended to a file as they arrive and read back as a read-only ``np.memmap`` (the file is
    unlinked at once: the mapping keeps it until the chunk is dropped); packets that are not
    arrays (lists of objects) are kept as they are."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.file = self.path = None
        self.shape = self.dtype = None
        self.items, self.ts, self.meta = [], [], None

    def add(self, chunk):
        if self.meta is None:
            self.meta = dict(chunk.meta)
        self.ts.append(np.asarray(chunk.t_us))
        data = chunk.data
        if isinstance(data, np.ndarray) and (self.shape is None or (
                data.shape[1:] == self.shape and data.dtype == self.dtype)) and not self.items:
            if self.file is None:
                self.folder.mkdir(parents=True, exist_ok=True)
                fd, self.path = tempfile.mkstemp(dir=self.folder, prefix=".spill.")
                self.file = os.fdopen(fd, "wb")
                self.shape, self.dtype = data.shape[1:], data.dtype
            self.file.write(np.ascontiguousarray(data).tobytes())
        else:  # not arrays, or packets of changing shape: keep them (after any spilled ones)
            self.items.extend(self._spilled_list())
            self.items.extend(list(data))

    def _spilled_list(self):
        if self.file is None:
            return []
        arr = self._close()
        return list(arr) if arr is not None else []

    def _close(self):
        if self.file is None:
            return None
        self.file.close()
        self.file = None
        n = os.path.getsize(self.path) // max(1, int(np.prod(self.shape, dtype=np.int64))
                                                * self.dtype.itemsize)
        arr = (np.memmap(self.path, self.dtype, "r", shape=(n,) + tuple(self.shape)) if n
               else np.zeros((0,) + tuple(self.shape), self.dtype))
        os.unlink(self.path)
        return arr

    def chunk(self):
        """The whole stream as one chunk (None when nothing arrived)."""
        if self.meta is None:
            return None
        t = np.concatenate(self.ts)
        arr = self._close()
        data = arr if not self.items else (list(arr) if arr is not None else []) + self.items
        return Chunk(data, t, self.meta)

    def discard(self):
        if self.file is not None:
            self.file.close()
            self.file = None
            os.unlink(self.path)


class _Input:
    """One stream input of a node in a segment: the packets buffered and the input's
    watermark (every packet with ``t_us <= mark`` has arrived; ``inf`` once it has ended)."""

    __slots__ = ("chunks", "mark", "like")

    def __init__(self):
        self.chunks, self.mark, self.like = [], -math.inf, None

    def put(self, chunk):
        if len(chunk):
            self.chunks.append(chunk)
            self.like = chunk

    def take(self, upto):
        """The buffered packets with ``t_us <= upto`` as one chunk (possibly empty), or None
        when this input never had a packet."""
        if self.like is None:
            return None
        if not self.chunks:
            return self.like[0:0]
        whole = Chunk.concat(self.chunks) if len(self.chunks) > 1 else self.chunks[0]
        k = len(whole) if upto == math.inf else int(np.searchsorted(whole.t_us, upto, "right"))
        self.chunks = [whole[k:]] if k < len(whole) else []
        return whole[0:k] if k < len(whole) or whole.pad != (0, 0) else whole


class _Stage:
    """One node of a segment: its instance, inputs, context window and timing."""

    def __init__(self, run, nid, node):
        self.run, self.nid, self.node = run, nid, node
        self.spec = run.graph.nodes[nid]
        cls = self.spec.cls
        used = cls.inputs_used(self.spec.params)
        self.inputs = {p: _Input() for p in cls.stream_inputs()
                       if p in self.spec.inputs and p in used}
        self.before, self.after = node.context  # the instance's (it may depend on its params)
        self.left = self.pending = None  # context: packets already output / not yet output
        self.mark = -math.inf  # this node's outputs are complete up to here
        self.seconds = 0.0
        self.ended = False

    def call(self, chunks):
        t0 = time.perf_counter()
        try:
            out = self.node.process(chunks) or {}
        except Exception as exc:
            raise self.run.wrap(self.spec, exc) from exc
        finally:
            self.seconds += time.perf_counter() - t0
        self.run.check_stream(self.spec, out)
        return out

    def advance(self):
        """Process every packet the inputs allow; returns the output chunks (port -> list)."""
        if self.ended or not self.inputs:
            return {}
        upto = min(i.mark for i in self.inputs.values())
        if upto == -math.inf:
            return {}
        if self.before or self.after:
            out = self._advance_window(upto)
        else:
            chunks = {p: i.take(upto) for p, i in self.inputs.items()}
            out = {}
            if any(c is not None and len(c) for c in chunks.values()):
                full = {p: None for p in self.spec.cls.stream_inputs()}
                full.update(chunks)
                out = self.call(full)
            self.mark = upto
        if upto == math.inf:
            self.ended = True
        return out

    def _advance_window(self, upto):
        (port, inp), = self.inputs.items()
        new = inp.take(upto)
        if new is not None and len(new):
            self.pending = new if self.pending is None else Chunk.concat([self.pending, new])
        ended = upto == math.inf
        pend = self.pending
        if pend is None or not len(pend):
            self.mark = upto if ended else self.mark
            return {}
        n_out = len(pend) if ended else len(pend) - self.after
        if n_out <= 0:
            return {}
        b, a = self.before, self.after
        if self.left is None:  # the stream's start: the first packet repeated
            self.left = pad_side(pend, b, "before")
        core = pend[0:n_out]
        right = pad_side(pend, a, "after") if ended else pend[n_out:n_out + a]
        parts = [c for c in (self.left, core, right) if len(c)]
        whole = Chunk.concat(parts)
        out = self.call({port: Chunk(whole.data, whole.t_us, whole.meta, pad=(b, a))})
        done = Chunk.concat([c for c in (self.left, core) if len(c)])
        self.left = done[len(done) - b:] if b else done[0:0]
        self.pending = pend[n_out:]
        self.mark = math.inf if ended else int(core.t_us[-1])
        return out


class SegmentRun:
    """Runs one stream segment of a batch graph chunk by chunk (see the module docstring).

    Parameters
    ----------
    graph : Graph
    segment : list of str
        Node ids in graph order.
    make_node : callable
        ``make_node(node id) -> (instance, value inputs)``: the scheduler's instantiation.
    chunk : int
        Packets per chunk (at most) read from each source.
    keep : set of (node id, port)
        Stream outputs to collect whole (spilled to ``spill_dir``).
    wrap, check_stream : callables
        The scheduler's error wrapping and output checks.
    cancelled : callable
        Raises when the run is cancelled (checked between chunks).
    finished : dict
        Node id -> value outputs of sources whose ``finish`` ``make_node`` already called
        (it is not called again).
    """

    def __init__(self, graph, segment, make_node, chunk, keep, spill_dir, wrap, check_stream,
                 cancelled, finished=None):
        self.graph, self.segment = graph, segment
        self.make_node, self.chunk = make_node, max(1, int(chunk))
        self.keep, self.spill_dir = keep, spill_dir
        self.wrap, self.check_stream, self.cancelled = wrap, check_stream, cancelled
        self.members = set(segment)
        self.finished = finished if finished is not None else {}
        self.rest = {}  # source -> {port: Chunk} it yielded beyond a chunk, for the next pull

    def run(self):
        """Returns ``(values, streams, seconds)``: per node its value outputs from ``finish``,
        the kept streams ``(node id, port) -> Chunk``, and per node its seconds."""
        graph = self.graph
        stages, spills, values = {}, {k: Spill(self.spill_dir) for k in self.keep}, {}
        try:
            for n in self.segment:
                node = self.make_node(n)
                stages[n] = _Stage(self, n, node)
            self.fanout = {}  # (producer, port) -> [(consumer stage, consumer port)]
            for n, st in stages.items():
                for port, (src, sport) in graph.nodes[n].inputs.items():
                    if port in st.inputs and src in stages:
                        self.fanout.setdefault((src, sport), []).append((st, port))
            sources = [n for n in self.segment if graph.nodes[n].cls.is_source()]
            gens = {n: stages[n].node.generate() for n in sources}
            order = [n for n in self.segment if n not in gens]
            while gens:
                self.cancelled()
                n = min(gens, key=lambda s: stages[s].mark)  # the source furthest behind
                t0 = time.perf_counter()
                out, more = self._pull(n, gens[n])
                stages[n].seconds += time.perf_counter() - t0
                if not more:
                    gens.pop(n).close()
                    stages[n].mark = math.inf
                self._send(n, stages[n], out, spills)
                for m in order:
                    self._send(m, stages[m], stages[m].advance(), spills)
            for m in order:  # a segment whose inputs never start (all sources skipped)
                if not stages[m].ended:
                    for inp in stages[m].inputs.values():
                        inp.mark = math.inf
                    self._send(m, stages[m], stages[m].advance(), spills)
            for n in self.segment:
                self.cancelled()
                st = stages[n]
                if n in self.finished:
                    values[n] = self.finished[n]
                    continue
                t0 = time.perf_counter()
                try:
                    values[n] = st.node.finish() or {}
                except Exception as exc:
                    raise self.wrap(st.spec, exc) from exc
                st.seconds += time.perf_counter() - t0
            streams = {k: s.chunk() for k, s in spills.items()}
        except BaseException:
            for s in spills.values():
                s.discard()
            raise
        finally:
            for n, st in stages.items():
                try:
                    st.node.close()
                except Exception:  # an error closing one node must not hide the first error
                    pass
        return values, {k: c for k, c in streams.items() if c is not None}, {
            n: st.seconds for n, st in stages.items()}

    def _pull(self, n, gen):
        """Up to ``chunk`` packets from a source: ``({port: Chunk}, more)``. What a source
        yields beyond that at once (a whole recording as one chunk) is cut by time and kept
        for the next pulls, so what flows through the segment stays bounded."""
        spec = self.graph.nodes[n]
        parts = {p: [c] for p, c in self.rest.pop(n, {}).items()}
        count, more = max((len(v[0]) for v in parts.values()), default=0), True
        while count < self.chunk:
            try:
                out = next(gen)
            except StopIteration:
                more = False
                break
            except Exception as exc:
                raise self.wrap(spec, exc) from exc
            self.check_stream(spec, out)
            for port, c in out.items():
                if c is not None and len(c):
                    parts.setdefault(port, []).append(c)
            count = max((sum(len(c) for c in v) for v in parts.values()), default=count + 1)
        whole = self._join(parts)
        longest = max(whole.values(), key=len, default=None)
        if longest is not None and len(longest) > self.chunk:
            cut = longest.t_us[self.chunk - 1]  # each port's packets up to the same time
            rest = {}
            for p, c in whole.items():
                k = int(np.searchsorted(c.t_us, cut, "right"))
                if k < len(c):
                    whole[p], rest[p] = c[0:k], c[k:]
            self.rest[n] = rest
        return whole, more or bool(self.rest.get(n))

    @staticmethod
    def _join(parts):
        return {p: Chunk.concat(v) for p, v in parts.items()}

    def _send(self, n, st, out, spills):
        """A node's output chunks to its consumers and to the spills; the consumers'
        watermarks move to the node's."""
        for port, c in out.items():
            if c is None or not len(c):
                continue
            if self.graph.nodes[n].cls.is_source():  # a source yields each timestamp's
                st.mark = max(st.mark, int(c.t_us[-1]))  # packets on all its ports at once
            if (n, port) in spills:
                spills[(n, port)].add(c)
            for cst, cport in self.fanout.get((n, port), ()):
                cst.inputs[cport].put(c)
        for port in self.graph.nodes[n].cls.stream_outputs():
            for cst, cport in self.fanout.get((n, port), ()):
                cst.inputs[cport].mark = st.mark

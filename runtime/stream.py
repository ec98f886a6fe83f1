"""The streaming scheduler: packets through bounded queues, one thread per stream node.

``StreamScheduler(env).run(graph)``:

1. **Values first.** The nodes that compute the value inputs of stream nodes (and everything
   they depend on), plus the graph's pure-value branches, run through the batch scheduler, so
   they come from the on-disk cache when present.
2. **Then packets.** Every node with a stream port gets a thread and an inbox (a bounded
   ``queue.Queue``: a full inbox blocks its producers, which is the back-pressure). A source
   yields chunks; each is split into packets (chunks of length 1) with int64 microsecond
   timestamps. A node with several stream inputs joins packets by timestamp (a packet whose
   timestamp another input has passed can never be matched: it is dropped and counted). A node
   with ``context = (b, a)`` sees a sliding window of ``b + 1 + a`` packets with the stream ends
   padded by repeating the first and last packet, by the one rule batch mode pads with
   (:func:`facegraph.runtime.node.pad_side`), so both modes give the same numbers; it is
   thereby delayed by ``a`` packets.
3. **Paced sources** (``node.paced()``: a camera, real-time playback) release each packet at its
   timestamp against the wall clock, which starts once the first packet has gone through the
   whole graph (a warm-up: first calls are slow, and would cost frames). A flow limiter admits at most ``max_in_flight`` packets of
   a paced source into the graph at once (a packet leaves when every packet derived from it has
   been processed by the graph); a packet that comes due while the graph is still busy is dropped
   rather than queued, so latency stays bounded instead of growing. Every drop is counted and
   reported (event ``drop``). Free-running sources run as fast as back-pressure allows.
4. **Errors.** A node's ``"on_error"`` key in the graph file: ``"fail"`` (default) stops the
   run and raises :class:`NodeError` naming the node and the packet's timestamp; ``"skip"``
   reports the packet (event ``error`` with ``skipped: true``) and goes on.
5. **Stopping.** End of input: sources send an end marker downstream, nodes flush their context,
   call ``finish`` and pass the marker on. :meth:`StreamScheduler.stop` or Ctrl-C stops the
   sources and lets the graph drain the same way (a second Ctrl-C or ``drain_timeout`` aborts).
   Every blocking queue operation has a timeout that checks the stop flags, a consumer that
   finished early (a join whose other input ended) marks its inbox closed so producers discard
   instead of blocking, and ``close`` is always called. No thread is left behind.
6. **Statistics** per node in ``result.stats``: packets in, packets out, drops, skipped errors,
   mean and 95th-percentile latency (wall time from the source releasing a packet to this node
   finishing with it).
"""

from __future__ import annotations

import gc
import math
import queue
import threading
import time
from collections import deque

import numpy as np

from .batch import BatchScheduler, RunResult, _wrap_error, check_outputs
from .errors import Cancelled
from .events import NullEvents, observed
from .node import Chunk, pad_side, run_node

_END = object()  # the end-of-stream marker on a port
_TIMEOUT = 0.05  # seconds: how often blocked threads look at the stop flags


class _Abort(Exception):
    """Raised inside node threads when the run is aborted."""


class _Packet:
    __slots__ = ("chunk", "born", "origins")

    def __init__(self, chunk, born, origins):
        self.chunk, self.born, self.origins = chunk, born, origins


class _Inbox:
    __slots__ = ("q", "closed")

    def __init__(self, size):
        self.q = queue.Queue(size)
        self.closed = False


def _split(chunk):
    """A chunk as packets (chunks of length 1); a length-1 chunk is passed as it is."""
    n = len(chunk)
    if n == 1:
        return [chunk.replace() if chunk.pad != (0, 0) else chunk]
    data, t = chunk.data, chunk.t_us
    if isinstance(data, np.ndarray):
        return [Chunk(data[i:i + 1], t[i:i + 1], chunk.meta) for i in range(n)]
    return [Chunk([data[i]], t[i:i + 1], chunk.meta) for i in range(n)]


class LatencySummary:
    """Latencies of any number of packets in constant memory: count, mean, max and a
    logarithmic histogram (40 bins per decade, 1 us .. 1000 s) for percentiles, so a run of
    millions of packets holds a few KiB, not a list that grows (a percentile is within one
    bin: 6%).

    Written by hand: numpy's histogram wants the samples at once, and a streaming quantile
    sketch from a library would be a new dependency for one number."""

    BINS_PER_DECADE = 40
    LO = 1e-6  # seconds
    N_BINS = 9 * BINS_PER_DECADE + 1  # the last bin holds everything above 1000 s

    __slots__ = ("n", "total", "max", "counts")

    def __init__(self):
        self.n, self.total, self.max = 0, 0.0, 0.0
        self.counts = np.zeros(self.N_BINS, np.int64)

    def add(self, seconds):
        self.n += 1
        self.total += seconds
        if seconds > self.max:
            self.max = seconds
        k = 0 if seconds <= self.LO else int(math.log10(seconds / self.LO) * self.BINS_PER_DECADE)
        self.counts[min(k, self.N_BINS - 1)] += 1

    def percentile(self, q):
        """The ``q``-th percentile in seconds (the upper edge of its bin, at most the max)."""
        if not self.n:
            return 0.0
        k = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.n))
        edge = self.LO * 10 ** ((k + 1) / self.BINS_PER_DECADE)
        return min(edge, self.max)

    def mean(self):
        return self.total / self.n if self.n else 0.0


class _Stats:
    __slots__ = ("packets", "out", "drops", "errors", "latency")

    def __init__(self):
        self.packets = self.out = self.drops = self.errors = 0
        self.latency = LatencySummary()

    def as_dict(self):
        lat = self.latency
        return {"packets": self.packets, "out": self.out, "drops": self.drops,
                "errors": self.errors,
                "latency_mean_ms": lat.mean() * 1000.0,
                "latency_p95_ms": lat.percentile(95) * 1000.0,
                "latency_max_ms": lat.max * 1000.0}


class StreamScheduler:
    """Runs validated graphs in streaming mode (see the module docstring).

    Parameters
    ----------
    env : Environment
    events : Events, optional
    use_cache, cache_dir : as for :class:`BatchScheduler` (the value phase).
    queue_size : int
        Packets an inbox holds per stream input before its producers block.
    max_in_flight : int
        Flow limiter: packets of one paced source inside the graph at once.
    drain_timeout : float
        Seconds to let the graph drain after a stop request before aborting.
    """

    def __init__(self, env, events=None, use_cache=True, cache_dir=None, queue_size=8,
                 max_in_flight=1, drain_timeout=10.0):
        self.env = env
        self.events = observed(events if events is not None else NullEvents(), env, "stream")
        self.batch = BatchScheduler(env, self.events, use_cache, cache_dir)
        self.queue_size = queue_size
        self.max_in_flight = max_in_flight
        self.drain_timeout = drain_timeout
        # the run's flags, shared with every node's context (ctx.stopping, ctx.cancelled)
        self._stopping = self.batch.cancellation.stop  # graceful: sources end, the graph drains
        self._abort = self.batch.cancellation.cancel  # hard: every thread leaves at once

    def stop(self):
        """Ask a running graph to stop: sources end, the rest drains and finishes."""
        self._stopping.set()

    # --- partition --------------------------------------------------------------------------
    @staticmethod
    def partition(graph):
        """``(value_phase, live)``: the node ids the batch scheduler runs first (everything a
        stream node's value inputs depend on, and pure-value branches), and the node ids that run
        live, in order (nodes with stream ports, the value nodes downstream of them, and every
        stream producer of a live node). A source that also yields a value, like a video reader
        with its sound track, is in both: its values come first from ``setup`` + ``finish``
        alone (or the cache), then it runs live for its stream."""
        streaming = {n for n, s in graph.nodes.items()
                     if s.cls.stream_inputs() or s.cls.stream_outputs()}
        feeders = {src for n in streaming for port, (src, sport) in graph.nodes[n].inputs.items()
                   if graph.nodes[src].cls.outputs[sport].kind == "value"}
        value_phase = graph.upstream(feeders)
        for n in graph.order():  # pure value nodes not downstream of any stream node
            if n not in streaming and graph.upstream([n]).isdisjoint(streaming):
                value_phase.add(n)
        live = {n for n in graph.nodes if n not in value_phase}
        todo = list(live)
        while todo:  # stream producers of live nodes are live too
            n = todo.pop()
            for port, (src, sport) in graph.nodes[n].inputs.items():
                if graph.nodes[src].cls.outputs[sport].kind == "stream" and src not in live:
                    live.add(src)
                    todo.append(src)
        return value_phase, [n for n in graph.order() if n in live]

    # --- run ----------------------------------------------------------------------------------
    def run(self, graph) -> RunResult:
        self._stopping.clear()
        self._abort.clear()
        value_phase, live = self.partition(graph)
        result = self._value_phase(graph, value_phase, live)
        result.interrupted = False
        if not live:
            return result
        self._graph, self._result = graph, result
        self._stats = {n: _Stats() for n in live}
        self._errors = []  # (node id, NodeError)
        self._lock = threading.Lock()
        self._refs, self._in_flight = {}, {}
        streaming = [n for n in live if graph.nodes[n].cls.stream_inputs()
                     or graph.nodes[n].cls.stream_outputs()]
        self._wire(graph, streaming, set(live))
        nodes = {}
        try:
            self._setup_nodes(graph, streaming, nodes)
            self._run_threads(graph, streaming, nodes)
        finally:
            for n, node in nodes.items():
                if getattr(node, "_fg_closed", False):
                    continue
                try:
                    node.close()
                except Exception as exc:
                    self.events.emit("warning", node=n, message=f"close failed: {exc}")
        if self._errors:
            raise self._errors[0][1]
        for n in live:  # value nodes downstream of stream nodes (e.g. writing a trained model)
            if n not in self._inbox:
                self._run_value_node(graph, n)
        result.stats = {n: s.as_dict() for n, s in self._stats.items() if n in self._inbox}
        result.interrupted = self._stopping.is_set()
        return result

    def _value_phase(self, graph, value_phase, live):
        """The batch run of the value phase (from the cache when present)."""
        if not value_phase:
            return RunResult(graph)
        targets = [n for n in value_phase
                   if graph.nx.out_degree(n) == 0 or any(
                       c not in value_phase and port in graph.nodes[c].cls.inputs_used(
                           graph.nodes[c].params) for c, port, _ in graph.consumers(n))]
        # a node in both phases runs live for its streams; its values come from the batch phase
        targets = [n for n in targets if n not in live or any(
            p.kind == "value" for p in graph.nodes[n].cls.outputs.values())]
        both = [n for n in live if n in value_phase]  # live sources that also yield values
        return self.batch.run(graph, targets=targets, values_only=both)

    def _wire(self, graph, streaming, live_set):
        """Inboxes for the stream nodes and, per (node, port), its live stream consumers."""
        self._inbox = {n: _Inbox(self.queue_size * max(1, len(graph.nodes[n].cls.stream_inputs())))
                       for n in streaming}
        self._fanout = {}  # (node, port) -> [(consumer id, consumer port)]
        for n in streaming:
            for c, cport, sport in graph.consumers(n):
                if c in live_set and graph.nodes[n].cls.outputs[sport].kind == "stream":
                    self._fanout.setdefault((n, sport), []).append((c, cport))

    def _setup_nodes(self, graph, streaming, nodes):
        """Instantiate and set up every stream node before any packet flows (into ``nodes``)."""
        self._paced = set()
        for n in streaming:
            spec = graph.nodes[n]
            node = spec.cls(spec.params, self.batch.context(spec, graph, mode="stream"))
            nodes[n] = node
            self.events.emit("node_start", node=n, type=spec.type)
            try:
                node.setup(self._values_for(n))
            except Exception as exc:
                raise _wrap_error(spec, exc) from exc
            if spec.cls.is_source() and node.paced():
                self._paced.add(n)
                self._in_flight[n] = 0
        self._track = bool(self._paced)

    def _run_threads(self, graph, streaming, nodes):
        threads = []
        # Everything set up so far (models, the libraries' modules) goes out of the cyclic
        # collector's sight while packets flow: a full collection then scans only what the
        # stream allocates (measured: 85-170 ms for one over everything, under load: a
        # dropped live frame). No gc.collect() first: it takes as long, here, before Ctrl-C
        # is handled.
        gc.freeze()
        self._started = {}
        try:
            for n in streaming:
                target = self._source if graph.nodes[n].cls.is_source() else self._worker
                t = threading.Thread(target=self._guard, args=(target, n, nodes[n]),
                                     name=f"facegraph:{n}", daemon=True)
                threads.append(t)
                self._started[n] = time.perf_counter()
                t.start()
            self._join_with_sigint(threads)
        finally:
            gc.unfreeze()

    def _run_value_node(self, graph, n):
        spec, result = graph.nodes[n], self._result
        self.events.emit("node_start", node=n, type=spec.type)
        t0 = time.perf_counter()
        try:
            out = run_node(spec.cls, spec.params, self._values_for(n),
                           self.batch.context(spec, graph, mode="stream"))
        except Exception as exc:
            raise _wrap_error(spec, exc) from exc
        result.values.update({(n, p): v for p, v in out.items()})
        result.seconds[n] = time.perf_counter() - t0
        result.executed.append(n)
        self.events.emit("node_done", node=n, type=spec.type, cached=False,
                         seconds=round(result.seconds[n], 6))

    def _values_for(self, n):
        spec, out = self._graph.nodes[n], {}
        used = spec.cls.inputs_used(spec.params)
        for port, (src, sport) in spec.inputs.items():
            if spec.cls.inputs[port].kind == "value" and port in used:
                key = (src, sport)
                if key not in self._result.values:
                    self._result.values[key] = self.batch.cache.load(
                        self._result.signatures[src], self._graph.nodes[src], sport)
                out[port] = self._result.values[key]
        return out

    def _join_with_sigint(self, threads):
        """Wait for the node threads. Ctrl-C (SIGINT) and SIGTERM only bump a counter that the
        wait loop reads, so no KeyboardInterrupt is raised half-way through the scheduler's own
        code: the first stops the sources (the graph drains), the second aborts."""
        self._sigints = 0

        def on_signal(count):
            self._sigints = count
        with self.batch.cancellation.signals(on_signal):
            self._join(threads)

    def _join(self, threads, abort_grace=5.0):
        drain_deadline = abort_deadline = None
        seen = 0
        while True:
            alive = [t for t in threads if t.is_alive()]
            if not alive:
                return
            try:
                alive[0].join(0.1)
            except KeyboardInterrupt:  # no handler of ours (not the main thread)
                self._sigints = getattr(self, "_sigints", 0) + 1
            if getattr(self, "_sigints", 0) > seen:
                seen = self._sigints
                if seen >= 2:
                    self._abort.set()  # second Ctrl-C: leave now
                self._stopping.set()
                self.events.emit("warning", node=None, message="interrupted: stopping")
            now = time.perf_counter()
            if self._stopping.is_set() and drain_deadline is None:
                drain_deadline = now + self.drain_timeout
            if drain_deadline is not None and now > drain_deadline:
                self._abort.set()
            if self._abort.is_set() and abort_deadline is None:
                abort_deadline = now + abort_grace
            if abort_deadline is not None and now > abort_deadline:
                names = [t.name for t in threads if t.is_alive()]
                if names:  # stuck inside a node's own code; daemon threads die with us
                    self.events.emit("warning", node=None,
                                     message=f"threads still busy after stopping: {names}")
                return

    # --- threads ----------------------------------------------------------------------------
    def _guard(self, target, n, node):
        spec = self._graph.nodes[n]
        try:
            target(n, node, spec)
            if not self._abort.is_set():
                self._finish(n, node, spec)
        except (_Abort, Cancelled):  # the run is aborted; a long node noticed ctx.cancelled
            pass
        except Exception as exc:  # fail policy, or a setup/finish error
            err = exc if getattr(exc, "node_id", None) == n else _wrap_error(spec, exc)
            with self._lock:
                self._errors.append((n, err))
            self.events.emit("error", node=n, message=str(err), t_us=getattr(err, "t_us", None))
            self._abort.set()
        finally:
            inbox = self._inbox.get(n)
            if inbox is not None:
                inbox.closed = True
                self._drain(inbox)
            try:
                node.close()
            except Exception as exc:
                self.events.emit("warning", node=n, message=f"close failed: {exc}")
            node._fg_closed = True

    def _finish(self, n, node, spec):
        out = node.finish() or {}
        check_outputs(spec, out, connected={sp for _, _, sp in self._graph.consumers(n)},
                      emit=self.events.emit)
        for p, port in spec.cls.outputs.items():
            if port.kind == "value" and (p in out or port.optional):
                self._result.values[(n, p)] = out.get(p)
        for p in spec.cls.stream_outputs():
            for c, cport in self._fanout.get((n, p), ()):
                self._put(c, (cport, _END), ())
        secs = time.perf_counter() - self._started[n]
        self._result.executed.append(n)
        self._result.seconds[n] = secs
        self.events.emit("node_done", node=n, type=spec.type, cached=False,
                         seconds=round(secs, 6), **self._stats[n].as_dict())

    def _drain(self, inbox):
        while True:
            try:
                item = inbox.q.get_nowait()
            except queue.Empty:
                return
            if item[1] is not _END and self._track:
                self._release(item[1].origins)

    def _put(self, consumer, item, origins):
        inbox = self._inbox[consumer]
        while True:
            if inbox.closed:
                if item[1] is not _END and self._track:
                    self._release(origins)
                return
            try:
                inbox.q.put(item, True, _TIMEOUT)
                return
            except queue.Full:
                if self._abort.is_set():
                    raise _Abort() from None

    def _emit(self, n, out, born, origins):
        """Send a node's output chunks downstream, packet by packet; returns how many packets
        were sent (one per consumer). The flow limiter's references for all of them are taken
        before the first is sent, so a fast consumer cannot release the origin early."""
        st = self._stats[n]
        sends = []
        for port, chunk in out.items():
            if chunk is None:
                continue
            targets = self._fanout.get((n, port))
            if not targets:
                continue
            for pkt in _split(chunk):
                st.out += 1
                packet = _Packet(pkt, born, origins)
                sends.extend((c, (cport, packet)) for c, cport in targets)
        if self._track and origins and sends:
            self._acquire(origins, len(sends))
        for c, item in sends:
            self._put(c, item, origins)
        return len(sends)

    # reference counts of packets in flight, for the flow limiter
    def _acquire(self, origins, k):
        with self._lock:
            for o in origins:
                self._refs[o] = self._refs.get(o, 0) + k

    def _release(self, origins):
        with self._lock:
            for o in origins:
                left = self._refs.get(o, 0) - 1
                if left <= 0:
                    self._refs.pop(o, None)
                    self._in_flight[o[0]] -= 1
                else:
                    self._refs[o] = left

    def _source(self, n, node, spec):
        st = self._stats[n]
        paced = n in self._paced
        consumers = sum(len(self._fanout.get((n, p), ())) for p in spec.cls.stream_outputs())
        gen = node.generate()
        seq, t_first, clock = 0, None, None
        try:
            while not self._stopping.is_set():
                if self._abort.is_set():
                    raise _Abort()
                try:
                    out = next(gen)
                except StopIteration:
                    break
                except Exception as exc:
                    if spec.on_error == "skip":  # a broken generator cannot resume: end here
                        self._skipped(n, st, exc, None)
                        break
                    raise _wrap_error(spec, exc) from exc
                check_outputs(spec, out, stream_only=True)
                # one packet per timestamp across the source's ports
                by_t = {}
                for port, chunk in out.items():
                    if chunk is None:
                        continue
                    for pkt in _split(chunk):
                        by_t.setdefault(int(pkt.t_us[0]), {})[port] = pkt
                for t in sorted(by_t):
                    if paced:
                        if t_first is None:  # the clock starts (again after the warm-up)
                            t_first, clock = t, time.perf_counter()
                        due = clock + (t - t_first) / 1e6
                        delay = due - time.perf_counter()
                        if delay > 0 and self._stopping.wait(delay):
                            return
                        with self._lock:
                            busy = self._in_flight[n] >= self.max_in_flight
                            if not busy and consumers:
                                self._in_flight[n] += 1
                        if busy:
                            st.drops += 1
                            self.events.emit("drop", node=n, t_us=t)
                            continue
                    st.packets += 1
                    born = time.perf_counter()
                    origins = ((n, seq),) if paced and consumers else ()
                    seq += 1
                    sent = self._emit(n, by_t[t], born, origins)
                    if origins and not sent:  # admitted, but nothing downstream took it
                        with self._lock:
                            self._in_flight[n] -= 1
                    st.latency.add(time.perf_counter() - born)
                    if origins and seq == 1 and sent:
                        # Warm-up: the first packet goes through the whole graph before the
                        # clock starts (first calls set up encoders, allocate, import lazily:
                        # 50-150 ms at once here), so it drops no frame; the next packet is
                        # released when it is done, the ones after it in real time from there.
                        if not self._settle(n):
                            return
                        t_first = None
        finally:
            gen.close()

    def _settle(self, n, timeout=30.0):
        """Wait until no packet of paced source ``n`` is in the graph; False when stopping."""
        end = time.perf_counter() + timeout
        while self._in_flight[n] and time.perf_counter() < end:
            if self._abort.is_set():
                raise _Abort()
            if self._stopping.wait(0.001):
                return False
        return True

    def _skipped(self, n, st, exc, t_us):
        st.errors += 1
        spec = self._graph.nodes[n]
        err = _wrap_error(spec, exc, t_us)
        self.events.emit("error", node=n, t_us=t_us, message=str(err), skipped=True)

    def _worker(self, n, node, spec):
        _Worker(self, n, node, spec).run()


class _Worker:
    """One stream node's thread: read its inbox, join its inputs by timestamp, keep its context
    window, process, send the outputs on."""

    def __init__(self, sched, n, node, spec):
        self.sched, self.n, self.node, self.spec = sched, n, node, spec
        self.st = sched._stats[n]
        self.inbox = sched._inbox[n]
        self.ports = [p for p in spec.cls.stream_inputs() if p in spec.inputs]
        self.missing = {p: None for p in spec.cls.stream_inputs() if p not in spec.inputs}
        self.before, self.after = node.context  # the instance's (it may depend on its params)
        self.window = deque() if (self.before or self.after) else None
        self.buffers = {p: deque() for p in self.ports}
        self.ended = set()

    def process(self, chunks, born, origins, t_us):
        sched, spec = self.sched, self.spec
        try:
            out = self.node.process(chunks) or {}
        except Exception as exc:
            if spec.on_error != "skip":
                raise _wrap_error(spec, exc, t_us) from exc
            sched._skipped(self.n, self.st, exc, t_us)
            out = {}
        check_outputs(spec, out, stream_only=True)
        sched._emit(self.n, out, born, origins)

    def feed(self, pkts):
        """One joined set of input packets (port -> _Packet)."""
        sched, st = self.sched, self.st
        st.packets += 1
        born = min(p.born for p in pkts.values())
        origins = tuple(o for p in pkts.values() for o in p.origins) if sched._track else ()
        t_us = int(next(iter(pkts.values())).chunk.t_us[0])
        chunks = {p: k.chunk for p, k in pkts.items()}
        if self.window is None:
            if self.missing:
                chunks.update(self.missing)
            self.process(chunks, born, origins, t_us)
        else:
            self.push_window(chunks, born, origins, t_us)
        if sched._track and origins:
            sched._release(origins)
        st.latency.add(time.perf_counter() - born)

    def push_window(self, chunks, born, origins, t_us):
        window = self.window  # the packets (port -> 1-packet chunk) of the node's context
        if not window:  # the stream's first packet: its start padded as pad_edges pads it
            pads = {p: pad_side(c, self.before, "before") for p, c in chunks.items()}
            window.extend({p: c[k] for p, c in pads.items()} for k in range(self.before))
        window.append(chunks)
        if len(window) == self.before + 1 + self.after:
            self.process_window(born, origins)

    def process_window(self, born, origins):
        frames = list(self.window)
        chunks = {p: Chunk.concat([f[p] for f in frames]).replace(pad=(self.before, self.after))
                  for p in frames[0]}
        t_us = int(next(iter(chunks.values())).t_us[self.before])
        if self.missing:
            chunks.update(self.missing)
        self.process(chunks, born, origins, t_us)
        self.window.popleft()

    def flush_window(self):
        if not self.window:
            return
        pads = {p: pad_side(c, self.after, "after") for p, c in self.window[-1].items()}
        for j in range(self.after):
            self.window.append({p: c[j] for p, c in pads.items()})
            if len(self.window) == self.before + 1 + self.after:
                self.process_window(time.perf_counter(), ())

    def run(self):
        sched, inbox = self.sched, self.inbox
        if not self.ports:  # every stream input is optional and unconnected: nothing to do
            return
        single = len(self.ports) == 1
        while True:
            if sched._abort.is_set():
                raise _Abort()
            try:
                port, pkt = inbox.q.get(True, _TIMEOUT)
            except queue.Empty:
                continue
            if single:
                if pkt is _END:
                    break
                self.feed({port: pkt})
                continue
            if pkt is _END:
                self.ended.add(port)
            else:
                self.buffers[port].append(pkt)
            self.join()
            if any(p in self.ended and not self.buffers[p] for p in self.ports):
                break  # no further joined packet is possible
        if self.window is not None:
            self.flush_window()
        inbox.closed = True
        sched._drain(inbox)
        if sched._track:  # packets left waiting for a partner that will never come
            for p in self.ports:
                for pkt in self.buffers[p]:
                    sched._release(pkt.origins)

    def join(self):
        """Feed every set of packets with one timestamp on all inputs; drop the ones that can
        never be matched (the other inputs have moved past them)."""
        sched, buffers, ports = self.sched, self.buffers, self.ports
        while all(buffers[p] for p in ports):
            heads = {p: int(buffers[p][0].chunk.t_us[0]) for p in ports}
            t_max = max(heads.values())
            if all(t == t_max for t in heads.values()):
                self.feed({p: buffers[p].popleft() for p in ports})
                continue
            for p in ports:
                while buffers[p] and int(buffers[p][0].chunk.t_us[0]) < t_max:
                    dropped = buffers[p].popleft()
                    self.st.drops += 1
                    sched.events.emit("drop", node=self.n, port=p,
                                      t_us=int(dropped.chunk.t_us[0]), reason="unmatched")
                    if sched._track:
                        sched._release(dropped.origins)

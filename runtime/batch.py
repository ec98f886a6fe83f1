"""The batch scheduler: streams in chunks of bounded size, value outputs cached on disk.

``BatchScheduler(env).run(graph)`` pulls from the graph's sinks (or the ``targets`` given):

1. every node gets a signature (:func:`facegraph.runtime.cache.signatures`);
2. walking from the targets upstream, a node is **cached** when nothing needs its stream
   outputs and the cache holds an entry for its signature (for a node that writes files, while
   those files still exist), **run** when a running node or a target needs an output it cannot
   load, and **skipped** otherwise; so a fully cached graph executes nothing;
3. the nodes to run execute in dependency order on a thread pool (independent branches in
   parallel: numpy, OpenCV and PyAV release the GIL); nodes joined by stream connections (a
   *segment*) run together, chunk by chunk (:mod:`facegraph.runtime.chunked`: same context
   and state rules as one whole-stream call, so memory does not grow with the input), a node
   without streams exactly as :func:`facegraph.runtime.node.run_node` runs it; a ``paced``
   parameter is switched off (batch mode never waits for the wall clock), and value outputs
   are stored in the cache.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field

from .cache import Cache, StaleEntry, signatures
from .cancel import Cancellation
from .chunked import DEFAULT_CHUNK, SegmentRun, internal_values, segments
from .errors import Cancelled, FacegraphError, NodeError
from .events import NullEvents, observed
from .node import RunContext, run_node
from .paths import cache_root, data_root


@dataclass
class RunResult:
    """What a run produced.

    Attributes
    ----------
    values : dict
        ``(node id, port) -> object`` for every value output computed or loaded.
    streams : dict
        ``(node id, port) -> Chunk`` for stream outputs still held (targets' streams).
    executed, cached : list of str
        Node ids that ran, and that came from the cache.
    seconds : dict
        Node id -> seconds it took (0 for cached nodes).
    """

    graph: object
    values: dict = field(default_factory=dict)
    streams: dict = field(default_factory=dict)
    executed: list = field(default_factory=list)
    cached: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    signatures: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)  # streaming: per-node statistics

    def outputs(self, node_id):
        """Port -> value or chunk for one node's outputs that this run holds."""
        out = {p: v for (n, p), v in self.values.items() if n == node_id}
        out.update({p: c for (n, p), c in self.streams.items() if n == node_id})
        return out

    def summary(self):
        """A JSON-able digest: executed/cached nodes and the sinks' value outputs (scalars,
        and lists of strings such as the several files one sink writes)."""
        from .events import _jsonable
        sinks = {}
        for nid in self.graph.sinks():
            vals = {p: v for p, v in self.outputs(nid).items()
                    if isinstance(v, (str, int, float, bool)) or v is None
                    or (isinstance(v, list) and all(isinstance(x, str) for x in v))}
            if vals:
                sinks[nid] = vals
        return _jsonable({"graph": self.graph.name, "executed": self.executed,
                          "cached": self.cached, "seconds": self.seconds, "outputs": sinks,
                          "stats": self.stats})


def unpaced(spec):
    """A node's parameters for a batch run: ``paced`` (real-time release) is off, since batch
    mode processes whole recordings as fast as it can. ``paced`` never changes a node's results,
    so it is not part of cache signatures either."""
    if spec.params.get("paced") and "paced" in spec.cls.params:
        return {**spec.params, "paced": False}
    return spec.params


def source_values(node_cls, params, inputs, ctx):
    """A source's value outputs without its stream: ``setup``, ``finish``, ``close``.

    The node contract says a source's value outputs (a video file's sound track, say) must not
    depend on its stream having been generated, so they are known before the stream starts.
    """
    node = node_cls(params, ctx)
    try:
        node.setup({k: inputs.get(k) for k, p in node_cls.inputs.items() if p.kind == "value"})
        out = node.finish() or {}
    finally:
        node.close()
    return {k: v for k, v in out.items() if node_cls.outputs.get(k, None) is not None
            and node_cls.outputs[k].kind == "value"}


def check_outputs(spec, out, stream_only=False, connected=None, emit=None):
    """A node's returned outputs against its declaration. Raises NodeError naming the node for
    a stream output that is not a Chunk, or a required value output left out that something
    downstream takes (``connected``: the node's output ports that are wired, default all);
    an undeclared output name is reported (``emit("warning", ...)``) and ignored."""
    from .node import Chunk

    def fail(what):
        raise NodeError(f"node {spec.id!r} ({spec.type}): {what}", spec.id)
    if not isinstance(out, dict):
        fail(f"returned {type(out).__name__}, expected a dict of port -> output")
    for p, v in out.items():
        port = spec.cls.outputs.get(p)
        if port is None:
            if emit is not None:
                emit("warning", node=spec.id, message=f"returned an output {p!r} it does not "
                     f"declare (outputs: {', '.join(spec.cls.outputs) or 'none'}); ignored")
            continue
        if port.kind == "stream" and v is not None and not isinstance(v, Chunk):
            fail(f"stream output {p!r} is a {type(v).__name__}, expected a Chunk")
    if not stream_only:
        for p, port in spec.cls.outputs.items():
            if (port.kind == "value" and not port.optional and p not in out
                    and (connected is None or p in connected)):
                fail(f"did not return its value output {p!r} from finish()")


def _wrap_error(spec, exc, t_us=None):
    """A :class:`NodeError` naming the node for any exception a node raised (a cancellation
    stays a :class:`Cancelled`)."""
    if isinstance(exc, Cancelled) or (isinstance(exc, NodeError) and exc.node_id == spec.id):
        return exc
    what = str(exc) if isinstance(exc, FacegraphError) else f"{type(exc).__name__}: {exc}"
    if isinstance(exc, MemoryError):
        what += (" (batch mode runs streams in chunks of FACEGRAPH_CHUNK packets, but a node "
                 "may hold what it collects, and a stream segment with a value connection "
                 "inside it holds whole streams; --mode stream runs packet by packet)")
    at = f" at packet t={t_us} us" if t_us is not None else ""
    err = NodeError(f"node {spec.id!r} ({spec.type}){at}: {what}", spec.id, t_us)
    err.__cause__ = exc
    return err


class BatchScheduler:
    """Runs validated graphs in batch mode.

    Parameters
    ----------
    env : Environment
        From :func:`facegraph.runtime.load_environment`.
    events : Events, optional
    use_cache : bool
        ``False`` (``--no-cache``) runs every needed node and stores nothing.
    cache_dir : path, optional
        Default :func:`facegraph.runtime.paths.cache_root`.
    workers : int, optional
        Threads for independent branches (default: the CPU count, at most 4).
    chunk : int, optional
        Packets per chunk in stream segments (:mod:`facegraph.runtime.chunked`; default
        ``$FACEGRAPH_CHUNK`` or 25). ``0`` holds each whole stream as one chunk (the first
        design: memory grows with the input).
    """

    def __init__(self, env, events=None, use_cache=True, cache_dir=None, workers=None,
                 chunk=None):
        self.env = env
        self.events = observed(events if events is not None else NullEvents(), env, "batch")
        self.use_cache = use_cache
        self.cache = Cache(cache_root(cache_dir), env.types)
        self.workers = workers or max(1, min(4, os.cpu_count() or 1))
        env_chunk = os.environ.get("FACEGRAPH_CHUNK", "")
        self.chunk = int(chunk) if chunk is not None else (
            int(env_chunk) if env_chunk.isdigit() else DEFAULT_CHUNK)
        self.cancellation = Cancellation()  # shared by every node context of a run

    def context(self, spec, graph, mode="batch"):
        work = self.cache.root / "work" / spec.type
        return RunContext(node_id=spec.id, mode=mode, data_root=str(data_root(graph.data)),
                          cache_dir=str(work), cache_root=str(self.cache.root),
                          emit=self.events.emit, cancellation=self.cancellation)

    def plan(self, graph, sigs, targets):
        """``{node id: "run" | "cached" | "skip"}`` and the ports each node must provide."""
        state, need = {}, {n: set() for n in graph.nodes}
        targets = set(targets)
        for nid in reversed(graph.order()):
            spec = graph.nodes[nid]
            if nid not in targets and not need[nid]:
                state[nid] = "skip"
                continue
            stream_needed = any(spec.cls.outputs[p].kind == "stream" for p in need[nid])
            if (self.use_cache and not stream_needed
                    and self.cache.valid(sigs[nid], spec)):
                state[nid] = "cached"
                continue
            state[nid] = "run"
            used = spec.cls.inputs_used(spec.params)
            for port, (src, sport) in spec.inputs.items():
                if port in used:
                    need[src].add(sport)
        return state, need

    def run(self, graph, targets=None, keep_streams=False, values_only=()) -> RunResult:
        """Run ``graph`` (or only what ``targets`` need); raises NodeError on a node failure and
        :class:`Cancelled` after Ctrl-C / SIGTERM (the first one reaches running nodes through
        ``ctx.cancelled``; a second one raises KeyboardInterrupt at once).

        ``values_only``: sources whose value outputs are computed by ``setup`` + ``finish``
        alone, without generating their stream, when nothing here needs that stream (the
        streaming scheduler's value phase: a live camera or file replay is not drained twice).
        """
        for attempt in range(3):  # an unreadable cache entry is removed, then planned again
            try:
                return self._run_once(graph, targets, keep_streams, values_only)
            except StaleEntry as why:
                if attempt == 2:
                    raise FacegraphError(str(why)) from why
                self.events.emit("warning", node=None, message=str(why))

    def _run_once(self, graph, targets, keep_streams, values_only):
        self.cancellation.clear()
        run = _BatchRun(self, graph, targets, keep_streams, values_only)
        with self.cancellation.signals(self._on_signal):
            run.drive()
        # targets' cached values are part of the result (small: paths, numbers, models)
        for nid in run.targets:
            if run.state.get(nid) == "cached":
                for p, port in graph.nodes[nid].cls.outputs.items():
                    if port.kind == "value":
                        run.value_of(nid, p)
        run.result.executed.sort(key=graph.order().index)
        return run.result

    def _on_signal(self, count):
        if count >= 2:  # a second Ctrl-C: do not wait for nodes to notice
            raise KeyboardInterrupt
        self.cancellation.cancel.set()
        self.events.emit("warning", node=None, message="interrupted: cancelling the running "
                         "nodes (Ctrl-C again to leave at once)")


class _BatchRun:
    """One batch run: the plan, the values and streams held, and the thread pool loop."""

    def __init__(self, sched, graph, targets, keep_streams, values_only):
        self.sched, self.graph, self.keep_streams = sched, graph, keep_streams
        self.targets = list(targets) if targets is not None else graph.sinks()
        sigs = signatures(graph)
        self.state, need = sched.plan(graph, sigs, self.targets)
        self.values_only = {n for n in values_only if graph.nodes[n].cls.is_source() and not any(
            graph.nodes[n].cls.outputs[p].kind == "stream" for p in need[n])}
        self.result = RunResult(graph, signatures=sigs)
        self.run_nodes = [n for n in graph.order() if self.state[n] == "run"]
        self.lock = threading.Lock()
        # the units the pool runs: a stream segment chunk by chunk, or one node
        self.units, self.unit_of, self.chunked = [], {}, set()
        whole = []  # nodes run the old way: each stream whole (see chunked.internal_values)
        for seg in segments(graph, [n for n in self.run_nodes if n not in self.values_only]):
            if sched.chunk and not internal_values(graph, seg):
                self._add_unit(tuple(seg))
                self.chunked.add(tuple(seg))
            else:
                whole.extend(seg)
        for n in self.run_nodes:
            if n not in self.unit_of:
                self._add_unit((n,))
        self.stream_refs = {}  # (nid, port) -> number of running consumers still to read it
        for n in whole:
            for port, (src, sport) in graph.nodes[n].inputs.items():
                if graph.nodes[src].cls.outputs[sport].kind == "stream":
                    self.stream_refs[(src, sport)] = self.stream_refs.get((src, sport), 0) + 1
        for nid in graph.order():
            if self.state[nid] == "cached":
                self.result.cached.append(nid)
                self.result.seconds[nid] = 0.0
                sched.events.emit("node_done", node=nid, type=graph.nodes[nid].type,
                                  cached=True, seconds=0.0)

    def _add_unit(self, unit):
        self.units.append(unit)
        for n in unit:
            self.unit_of[n] = unit

    def value_of(self, src, sport):
        key = (src, sport)
        with self.lock:
            if key not in self.result.values:
                self.result.values[key] = self.sched.cache.load(
                    self.result.signatures[src], self.graph.nodes[src], sport)
            return self.result.values[key]

    def execute_unit(self, unit):
        """Run one unit (in a pool thread); returns ``{node id: seconds}``."""
        if unit in self.chunked:
            return self.execute_segment(unit)
        return {unit[0]: self.execute(unit[0])}

    def execute_segment(self, seg):
        """Run a stream segment chunk by chunk (:mod:`facegraph.runtime.chunked`); returns
        ``{node id: seconds}``."""
        sched, graph = self.sched, self.graph
        sched.cancellation.check()
        members = set(seg)
        # a member source's values that members take (a video's sound for its writer) come
        # from its setup + finish before its stream (the node contract allows it), so the
        # segment reads the file once
        early = {n: None for n in seg if graph.nodes[n].cls.is_source() and any(
            graph.nodes[c].cls.inputs[cp].kind == "value" and c in members
            for c, cp, _ in graph.consumers(n))}
        for n in seg:
            sched.events.emit("node_start", node=n, type=graph.nodes[n].type)

        def make_node(n):
            spec = graph.nodes[n]
            node = spec.cls(unpaced(spec), sched.context(spec, graph))
            inputs = self._inputs(n)
            try:
                node.setup({k: inputs.get(k) for k, p in spec.cls.inputs.items()
                            if p.kind == "value"})
                if n in early:
                    early[n] = node.finish() or {}
            except Exception as exc:
                node.close()
                raise _wrap_error(spec, exc) from exc
            if n in early:
                with self.lock:
                    self.result.values.update({(n, p): v for p, v in early[n].items()
                                               if spec.cls.outputs.get(p, None) is not None
                                               and spec.cls.outputs[p].kind == "value"})
            return node
        keep = {(n, p) for n in seg for p in graph.nodes[n].cls.stream_outputs()
                if self.keep_streams or n in self.targets}
        checked = set()

        def check_stream(spec, out):  # an undeclared output is reported once per node
            check_outputs(spec, out, stream_only=True,
                          emit=None if spec.id in checked else sched.events.emit)
            checked.add(spec.id)
        run = SegmentRun(graph, list(seg), make_node, sched.chunk, keep,
                         sched.cache.root / "spill", _wrap_error, check_stream,
                         sched.cancellation.check, finished=early)
        values, streams, seconds = run.run()
        for n in seg:
            spec = graph.nodes[n]
            out = dict(values[n])
            check_outputs(spec, out, connected={sp for _, _, sp in graph.consumers(n)},
                          emit=sched.events.emit)
            out.update({p: c for (m, p), c in streams.items() if m == n})
            self.store(n, spec, out, seconds[n])
            sched.events.emit("node_done", node=n, type=spec.type, cached=False,
                              seconds=round(seconds[n], 6))
        return seconds

    def _inputs(self, nid):
        """A node's value inputs (loaded from the cache when needed) and stream inputs held."""
        spec = self.graph.nodes[nid]
        used = spec.cls.inputs_used(spec.params)  # an input the node does not read stays unset
        return {port: (self.value_of(src, sport) if spec.cls.inputs[port].kind == "value"
                       else self.result.streams.get((src, sport)))
                for port, (src, sport) in spec.inputs.items() if port in used}

    def execute(self, nid):
        """Run one node (in a pool thread); returns its seconds."""
        sched, graph, spec = self.sched, self.graph, self.graph.nodes[nid]
        sched.cancellation.check()
        inputs = self._inputs(nid)
        sched.events.emit("node_start", node=nid, type=spec.type)
        t0 = time.perf_counter()
        ctx = sched.context(spec, graph)
        try:
            if nid in self.values_only:
                out = source_values(spec.cls, unpaced(spec), inputs, ctx)
            else:
                out = run_node(spec.cls, unpaced(spec), inputs, ctx)
        except Cancelled:
            raise
        except Exception as exc:
            raise _wrap_error(spec, exc) from exc
        seconds = time.perf_counter() - t0
        check_outputs(spec, out, connected={sp for _, _, sp in graph.consumers(nid)},
                      emit=sched.events.emit)
        self.store(nid, spec, out, seconds)
        sched.events.emit("node_done", node=nid, type=spec.type, cached=False,
                          seconds=round(seconds, 6))
        return seconds

    def store(self, nid, spec, out, seconds):
        """Keep a node's outputs (values cached on disk), release streams no one still needs."""
        values = {p: out.get(p) for p, port in spec.cls.outputs.items()
                  if port.kind == "value" and (p in out or port.optional)}
        streams = {p: out[p] for p, port in spec.cls.outputs.items()
                   if port.kind == "stream" and p in out}
        # stream-only nodes that feed others have nothing worth storing
        if self.sched.use_cache and (values or self.graph.nx.out_degree(nid) == 0):
            why = self.sched.cache.save(self.result.signatures[nid], spec, values, seconds)
            if why:
                self.sched.events.emit("warning", node=nid, message=f"not cached: {why}")
        with self.lock:
            self.result.values.update({(nid, p): v for p, v in values.items()})
            self.result.streams.update({(nid, p): c for p, c in streams.items()})
            for port, key in spec.inputs.items():
                if key in self.stream_refs:
                    self.stream_refs[key] -= 1
                    if (self.stream_refs[key] == 0 and not self.keep_streams
                            and key[0] not in self.targets):
                        self.result.streams.pop(key, None)

    def drive(self, grace=3.0):
        """Run the units (stream segments, single nodes) in dependency order on the pool,
        independent branches in parallel. On cancellation: start nothing more, give running
        nodes ``grace`` seconds to notice ``ctx.cancelled``, then raise Cancelled (a node still
        busy is left to the process exit)."""
        cancel = self.sched.cancellation.cancel
        deps = {u: {self.unit_of[src] for n in u for src, _ in self.graph.nodes[n].inputs.values()
                    if self.state[src] == "run"} - {u} for u in self.units}
        ready = [u for u in self.units if not deps[u]]
        futures, error = {}, None
        pool = ThreadPoolExecutor(max_workers=self.sched.workers, thread_name_prefix="facegraph")
        try:
            while (ready and error is None and not cancel.is_set()) or futures:
                while ready and error is None and not cancel.is_set():
                    u = ready.pop(0)
                    futures[pool.submit(self.execute_unit, u)] = u
                done, _ = wait(list(futures), timeout=0.1, return_when=FIRST_COMPLETED)
                if cancel.is_set():
                    break
                for f in done:
                    error = self._collect(futures.pop(f), f, error, deps, ready)
            if cancel.is_set():
                for f in futures:
                    f.cancel()
                wait(list(futures), timeout=grace)
                raise Cancelled("interrupted: the run was cancelled; no partial output written")
        finally:
            pool.shutdown(wait=not cancel.is_set(), cancel_futures=True)
        if error is not None:
            raise error

    def _collect(self, u, f, error, deps, ready):
        """A finished future: the first error, or the unit's dependants made ready."""
        exc = f.exception()
        if exc is not None:
            if error is None:
                if not isinstance(exc, StaleEntry):  # run() reports those and plans again
                    self.sched.events.emit("error", node=getattr(exc, "node_id", None) or u[0],
                                           message=str(exc))
                return exc
            return error
        for n, secs in f.result().items():
            self.result.executed.append(n)
            self.result.seconds[n] = secs
        for m in self.units:
            if u in deps[m]:
                deps[m].discard(u)
                if not deps[m]:
                    ready.append(m)
        return error


def run_graph(graph, env, **options):
    """Shorthand: ``BatchScheduler(env, **options).run(graph)``."""
    return BatchScheduler(env, **options).run(graph)

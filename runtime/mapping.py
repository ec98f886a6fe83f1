"""Running one graph once per item of a list (clips, speakers), locally or on Dask.

The mapped item is a graph parameter. Say which, and the items, in the graph file::

    "params": {"clip": "bbaf2n"},
    "map": {"clip": ["bbaf2n", "bbal6n", "bbas1s"]}

or with ``"stem:data:grid_s1/video/*.mpg"`` (file names without suffix) or ``"glob:PATTERN"``
(full paths), or on the command line: ``--map clip=bbaf2n,bbal6n``, ``--map clip=@list.txt``
(one item per line), ``--map 'clip=stem:data:grid_s1/video/b*.mpg'``.

Items run one after another (``executor="local"``) or as one task per item on Dask
(``executor="dask"``): an embedded ``distributed.LocalCluster`` on 127.0.0.1 (two worker
processes, no dashboard) unless ``scheduler="tcp://host:port"`` names a running one. Each item
shares the on-disk cache, so upstream values that do not depend on the item (a model) are built
once and loaded by every other item. A failing item is reported (event ``item_done`` with
``ok: false``) and the others finish.
"""

from __future__ import annotations

import glob as _glob
import os
import time
import uuid
from pathlib import Path

from .errors import Cancelled, FacegraphError, InputError
from .graphfile import GraphDoc, JsonObject, parse_cli_value
from .paths import resolve_input_path


def parse_map_option(text):
    """``"name=a,b,c"`` (or ``name=@file``, ``name=glob:...``, ``name=stem:...``)."""
    if "=" not in text:
        raise InputError(f"--map {text!r}: expected name=item1,item2,... ")
    name, spec = text.split("=", 1)
    name = name.strip()
    if spec.startswith(("glob:", "stem:")):
        return name, spec
    if spec.startswith("@"):
        try:
            lines = Path(spec[1:]).read_text().splitlines()
        except OSError as exc:
            raise InputError(f"--map {name}: cannot read item list {spec[1:]}: {exc}") from None
        return name, [parse_cli_value(s.strip()) for s in lines if s.strip()]
    return name, [parse_cli_value(s.strip()) for s in spec.split(",") if s.strip()]


def expand_items(spec, base_dir, data=None):
    """The list of items a map spec stands for."""
    if isinstance(spec, list):
        return list(spec)
    how, _, pattern = spec.partition(":")
    full = resolve_input_path(pattern, base_dir, data)
    paths = sorted(_glob.glob(str(full)))
    if not paths:
        raise InputError(f"map {spec!r}: no file matches {full}")
    return [Path(p).stem for p in paths] if how == "stem" else paths


def map_request(gdoc: GraphDoc, cli_map=None):
    """``(name, items, from_cli)`` for a mapped run, or ``None`` for a single run."""
    if cli_map:
        name, spec = parse_map_option(cli_map)
        return name, expand_items(spec, Path.cwd(), gdoc.data), True
    spec = gdoc.doc.get("map")
    if isinstance(spec, dict) and len(spec) == 1:
        (name, items), = spec.items()
        return name, expand_items(items, gdoc.base_dir, gdoc.data), False
    return None


def item_doc(gdoc: GraphDoc, name, item, from_cli):
    """The graph document for one item: the mapped parameter set to ``item``."""
    doc = JsonObject(gdoc.doc.items())
    doc.pop("map", None)
    sets = [s for s in gdoc.sets if s[0] != name]
    if from_cli:
        sets.append((name, item))
    else:
        doc["params"] = {**(doc.get("params") or {}), name: item}
    return GraphDoc(doc, gdoc.path, sets, gdoc.data, gdoc.cwd)


def run_item(gdoc, env, events, use_cache=True, cache_dir=None, workers=None, mode="batch"):
    """Validate and run one item's graph; returns a JSON-able summary, never raises for the
    item's own failures (``ok: false`` and ``message``)."""
    from .batch import BatchScheduler
    from .validate import build_graph
    t0 = time.perf_counter()
    try:
        graph = build_graph(gdoc, env)
        if mode == "stream":
            from .stream import StreamScheduler
            res = StreamScheduler(env, events=events, use_cache=use_cache,
                                  cache_dir=cache_dir).run(graph)
        else:
            res = BatchScheduler(env, events=events, use_cache=use_cache, cache_dir=cache_dir,
                                 workers=workers).run(graph)
        out = {"ok": True, "message": "", **res.summary()}
    except Cancelled:  # Ctrl-C ends the whole mapped run, not just this item
        raise
    except FacegraphError as exc:
        out = {"ok": False, "message": str(exc), "error": type(exc).__name__}
    except Exception as exc:  # a runtime bug in one item must not stop the others
        out = {"ok": False, "message": f"{type(exc).__name__}: {exc}", "error": type(exc).__name__}
    out["seconds_total"] = round(time.perf_counter() - t0, 4)
    return out


_WORKER_ENVS = {}  # a worker process's plugin environments, by spec


def _dask_task(doc, path, sets, data, env_spec, use_cache, cache_dir, cwd, mode):
    """One item on a Dask worker: rebuild the plugin environment, run, return the summary and
    the item's events (the client re-emits them)."""
    import json
    from .events import NullEvents
    from .plugins import load_spec
    key = json.dumps(env_spec, sort_keys=True, default=str)
    env = _WORKER_ENVS.get(key)
    if env is None:  # loading the plugins once per worker process, not once per item
        env = _WORKER_ENVS[key] = load_spec(env_spec)
    events = NullEvents()
    # command-line values and outpaths are relative to the submitting process's directory
    gdoc = GraphDoc(JsonObject(doc.items()), Path(path) if path else None, list(sets), data, cwd)
    out = run_item(gdoc, env, events, use_cache, cache_dir, workers=1, mode=mode)
    out["events"] = events.log
    out["worker_pid"] = os.getpid()
    return out


def _check_reachable(address):
    """Fail fast (InputError) when nothing listens at a ``tcp://host:port`` scheduler address."""
    import socket
    from urllib.parse import urlsplit
    u = urlsplit(address if "://" in address else f"tcp://{address}")
    if u.scheme != "tcp" or not u.hostname or not u.port:
        return  # another protocol: let distributed decide
    try:
        socket.create_connection((u.hostname, u.port), timeout=3).close()
    except OSError as exc:
        raise InputError(f"cannot reach the Dask scheduler at {address}: {exc}") from None


# One core per worker process: the cluster has a worker per core, so a worker's own threads
# (OpenBLAS, OpenCV's parallel loops, x264 and FFmpeg's decoder, process_map) would only fight
# the other workers (measured: with them, 2 workers made each item 2.3x slower, not 1x).
WORKER_ENV = {"FACEGRAPH_WORKERS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "MKL_NUM_THREADS": "1", "OPENCV_FOR_THREADS_NUM": "1"}


def local_cluster(n_workers=2, dashboard=False):
    """An embedded Dask cluster on the loopback interface only. ``dashboard``: the scheduler's
    dashboard at http://127.0.0.1:8787 (or the next free port); otherwise no HTTP server
    listens at all (distributed starts one on the scheduler and each worker even without a
    dashboard: they are stopped), and worker log noise at shutdown is silenced."""
    from distributed import LocalCluster
    cluster = LocalCluster(host="127.0.0.1", processes=True, n_workers=n_workers,
                           threads_per_worker=1, scheduler_port=0, silence_logs=40,
                           dashboard_address="127.0.0.1:8787" if dashboard else "127.0.0.1:0",
                           worker_dashboard_address=None, env=dict(WORKER_ENV))
    if not dashboard:
        _stop_http(cluster.scheduler)
    return cluster


class EarlyCluster:
    """An embedded cluster started in a background thread as soon as the command line asks
    for one (``--map ... --executor dask``): its worker processes spawn, import facegraph and
    load the plugins (:func:`_warm_worker`) while this process loads its own plugins and reads
    and checks the graph. Those seconds were serial before every item, on 1 worker as on 2,
    and they bounded the speed-up of 2 workers over 1.

    :meth:`get` waits for the cluster (re-raising its start-up error); :meth:`close` closes
    whatever was started (also when the run never got to use it)."""

    def __init__(self, dashboard=False):
        import threading
        self.cluster = self.client = self.error = self.closer = None
        self.thread = threading.Thread(target=self._start, args=(dashboard,),
                                       name="facegraph:cluster", daemon=True)
        self.thread.start()

    def _start(self, dashboard):
        from distributed import Client
        try:
            self.cluster = local_cluster(dashboard=dashboard)
            self.client = Client(self.cluster)
            self.client.register_plugin(_quiet_worker_plugin())
            self.client.run(_warm_worker)
        except BaseException as exc:  # re-raised in the main thread by get()
            self.error = exc

    def get(self):
        """``(cluster, client)``."""
        self.thread.join()
        if self.error is not None:
            raise self.error
        return self.cluster, self.client

    def close(self, wait=True):
        """Close what was started. ``wait=False``: in a background thread (not a daemon, so
        the process still waits for it before it exits), for a run that ends before it used
        the cluster: its error is reported at once, not after the cluster's start and close.
        Closing again does nothing."""
        import threading
        if self.closer is not None:
            return
        if wait:  # here, in the caller's thread, as it always was (Ctrl-C, the end of a run)
            self.closer = threading.current_thread()
            self._close()
            return
        self.closer = threading.Thread(target=self._close, name="facegraph:cluster-close")
        self.closer.start()

    def _close(self):
        self.thread.join()
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            _close_quietly(self.cluster)
        self.cluster = self.client = None


def _warm_worker():
    """On a fresh worker: the default plugin environment, as the first item would load it."""
    import json
    from .plugins import default_environment
    env = default_environment()
    _WORKER_ENVS.setdefault(json.dumps(env.spec(), sort_keys=True, default=str), env)


def _stop_http(server):
    http = getattr(server, "http_server", None)
    if http is not None:
        http.stop()


def _quiet_worker_plugin():
    """A worker plugin: no HTTP server on the worker (nothing asked for one), and no tracebacks
    from its heartbeat when the cluster shuts down under it (``CommClosedError``)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class QuietWorker(WorkerPlugin):
        name = "facegraph-quiet-worker"

        def setup(self, worker):
            import logging
            _stop_http(worker)
            logging.getLogger("distributed").setLevel(logging.CRITICAL)
    return QuietWorker()


def _output_paths(docs, env):
    """Every output path of the items' graphs (for sweeping writers' leftovers)."""
    from .validate import check_graph
    paths = set()
    for d in docs:
        try:
            graph, _ = check_graph(d, env)
        except FacegraphError:
            continue
        for spec in (graph.nodes.values() if graph is not None else ()):
            paths.update(spec.output_paths.values())
    return paths


def sweep_outputs(paths):
    """Remove the temporary files killed writers left beside ``paths`` (see
    :func:`facegraph.runtime.files.sweep_stale_temps`)."""
    from .files import sweep_stale_temps
    for p in paths:
        for q in (Path(p), Path(p).with_suffix(".csv")):
            sweep_stale_temps(q)


def run_mapped(gdoc, env, name, items, from_cli=False, executor="local", scheduler=None,
               events=None, use_cache=True, cache_dir=None, workers=None, mode="batch",
               dashboard=False, early=None):
    """Run the graph once per item; returns a list of per-item summaries (with ``item``).

    On Dask, every exit path (success, a worker killed, Ctrl-C) ends by removing the
    temporary files that killed writers left beside the items' outputs. ``early``: an
    :class:`EarlyCluster` already starting (the embedded cluster to use; closed here)."""
    from .events import NullEvents
    events = events if events is not None else NullEvents()
    docs = [item_doc(gdoc, name, item, from_cli) for item in items]
    results = []
    if executor == "local" and not scheduler:
        for item, d in zip(items, docs):
            out = run_item(d, env, events, use_cache, cache_dir, workers, mode)
            out["item"] = item
            events.emit("item_done", item=item, ok=out["ok"], message=out["message"])
            results.append(out)
        return results
    if executor not in ("dask", "local"):
        raise InputError(f"unknown executor {executor!r}: use local or dask")
    from distributed import Client
    early = early if early is not None and not scheduler else None
    # on the embedded cluster (this machine, these files), items whose graph has problems
    # fail here, at once, without a worker: a graph invalid for every item does not wait for
    # the cluster to start (a remote cluster's workers may see files this machine does not)
    checked = {i: None if scheduler else _invalid(d, env) for i, d in enumerate(docs)}
    todo = [i for i, bad in checked.items() if bad is None]
    done = {}
    try:
        if not todo:
            pass
        elif scheduler:
            _check_reachable(scheduler)
            try:
                client = Client(scheduler, timeout="10s")
            except OSError as exc:
                raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        else:
            early = early or EarlyCluster(dashboard)
            _, client = early.get()
        if todo:
            try:
                done = dict(zip(todo, _run_on_dask(client, [items[i] for i in todo],
                                                   [docs[i] for i in todo], env, events,
                                                   use_cache, cache_dir, mode)))
            finally:
                if early is None:
                    client.close()
    finally:
        if early is not None:
            early.close(wait=bool(todo))
        # workers killed (by Dask, by the OS, by the cluster closing after Ctrl-C) leave their
        # temporary files; their processes are gone now, so those files can go too
        if todo:
            sweep_outputs(_output_paths(docs, env))
    for i, bad in checked.items():
        if bad is not None:
            bad["item"] = items[i]
            events.emit("item_done", item=items[i], ok=False, message=bad["message"])
            done[i] = bad
    return [done[i] for i in range(len(docs))]


def _invalid(gdoc, env):
    """None when an item's graph validates; else its failure summary, as :func:`run_item`'s."""
    from .validate import build_graph
    try:
        build_graph(gdoc, env)
    except FacegraphError as exc:
        return {"ok": False, "message": str(exc), "error": type(exc).__name__,
                "seconds_total": 0.0}
    return None


def _close_quietly(cluster):
    """Close an embedded cluster without shutdown tracebacks from its own loggers."""
    import logging
    log = logging.getLogger("distributed")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        cluster.close()
    finally:
        log.setLevel(level)


def _run_on_dask(client, items, docs, env, events, use_cache, cache_dir, mode):
    """One Dask task per item; per-item summaries in item order, worker events re-emitted."""
    from distributed import as_completed
    tag = uuid.uuid4().hex[:8]
    futures = {}
    for i, (item, d) in enumerate(zip(items, docs)):
        f = client.submit(_dask_task, dict(d.doc), str(d.path) if d.path else None,
                          d.sets, d.data, env.spec(), use_cache,
                          str(cache_dir) if cache_dir else None, os.getcwd(), mode,
                          key=f"facegraph-{tag}-{i}", pure=False)
        futures[f] = (i, item)
    by_index = {}
    for f in as_completed(list(futures)):
        i, item = futures[f]
        try:
            out = f.result()
        except Exception as exc:  # the worker died or the task could not run
            out = {"ok": False, "message": f"{type(exc).__name__}: {exc}",
                   "error": type(exc).__name__, "events": []}
        for rec in out.pop("events", []):
            fields = {k: v for k, v in rec.items() if k not in ("event", "t")}
            events.emit(rec["event"], item=item, **fields)
        out["item"] = item
        events.emit("item_done", item=item, ok=out["ok"], message=out["message"])
        by_index[i] = out
    return [by_index[i] for i in sorted(by_index)]

"""The ``facegraph`` command.

    facegraph --version
    facegraph run GRAPH --help          the graph's own parameters, their defaults and docs
    facegraph run GRAPH [--set k=v ...] [--mode batch|stream] [--executor local|dask]
                        [--scheduler ADDR] [--map name=a,b,c] [--events FILE] [--no-cache]
                        [--max-in-flight N]
                        [--data DIR] [--cache DIR] [--json]
    facegraph validate GRAPH [--set k=v ...] [--json]
    facegraph nodes [TYPE] [--json]
    facegraph schema
    facegraph dot GRAPH [--set k=v ...]
    facegraph plugins [--json]
    facegraph cache [--clear]

Exit codes: 0 success; 1 a graph with problems, a failing node or item; 2 bad input (a graph
file that cannot be read or parsed, a bad option, a node rejecting its input with InputError);
130 interrupted (Ctrl-C). Errors print one
clear message, never a traceback (set ``FACEGRAPH_DEBUG=1`` to see one for a node's error).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
import warnings
from pathlib import Path

from .errors import Cancelled, FacegraphError, GraphError, InputError, NodeError


def _env():
    from .plugins import default_environment
    return default_environment()


def _load(args, env):
    from .graphfile import load_graph_doc
    if getattr(args, "data", None):  # node code asking paths.data_root() (and Dask workers) see it
        os.environ["FACEGRAPH_DATA"] = os.path.abspath(os.path.expanduser(args.data))
    return load_graph_doc(args.graph, sets=args.set or [], data=getattr(args, "data", None),
                          migrations=env.migrations)


def _print(obj):
    print(json.dumps(obj, indent=2, default=str))


def cmd_validate(args):
    from .validate import Problem, check_graph
    env = _env()
    try:
        gdoc = _load(args, env)
        graph, problems = check_graph(gdoc, env)
    except InputError as exc:
        problems = [Problem("bad_file", None, None, "", str(exc), "")]
    if args.json:
        _print([p.to_dict() for p in problems])
    elif problems:
        print(f"{args.graph}: {len(problems)} problem(s)")
        for p in problems:
            print(f"  [{p.code}] {p.path}: {p.message}")
            if p.hint:
                print(f"      hint: {p.hint}")
    else:
        print(f"{args.graph}: valid ({len(graph.nodes)} nodes, {graph.nx.number_of_edges()} "
              f"connections, mode {graph.mode})")
    return 1 if problems else 0


def _one_blas_thread():
    """BLAS on one thread in this process, unless the user chose otherwise
    (``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS``/``MKL_NUM_THREADS`` set): the products here are
    small and many (a fit, a render a frame), the parallelism comes from node threads and worker
    processes, and OpenBLAS's spare thread spins between the calls: it took a whole core in a
    paced ``clone_live`` and stalled a node thread for 50-100 ms about once a second (dropped
    frames). Batch and stream then also sum in the same order, as the Dask and process_map
    workers (runtime.mapping.WORKER_ENV) already do. numpy's BLAS is loaded by now
    (threadpoolctl); the environment covers scipy's, loaded later, and child processes."""
    keys = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    if any(os.environ.get(k) for k in keys):
        return
    os.environ.update(dict.fromkeys(keys, "1"))
    from threadpoolctl import threadpool_limits
    threadpool_limits(1, user_api="blas")


def cmd_run(args):
    from .mapping import EarlyCluster
    _one_blas_thread()
    if getattr(args, "data", None):  # before the workers start: they inherit the environment
        os.environ["FACEGRAPH_DATA"] = os.path.abspath(os.path.expanduser(args.data))
    # the embedded cluster's workers start while this process loads plugins and the graph
    early = (EarlyCluster(args.dashboard) if args.map and args.executor == "dask"
             and not args.scheduler else None)
    try:
        return _cmd_run(args, early)
    except Exception as exc:
        if early is not None and not isinstance(exc, Cancelled):
            early.close(wait=False)  # the error is reported now, the cluster closes meanwhile
        raise
    finally:
        if early is not None:
            early.close()


def _cmd_run(args, early):
    from .events import Events
    from .mapping import map_request, run_mapped
    from .validate import build_graph
    env = _env()
    gdoc = _load(args, env)
    # keep=False: events go to the file and the terminal only, so a long stream's drops and
    # progress do not pile up in memory
    events = Events(path=args.events, tty=None if not args.quiet else False, keep=False)
    t0 = time.perf_counter()
    mode = args.mode or gdoc.doc.get("mode") or "batch"
    events.emit("run_start", graph=str(args.graph), mode=mode, executor=args.executor,
                pid=os.getpid())
    ok = False
    try:
        request = map_request(gdoc, args.map)
        if request is not None:
            name, items, from_cli = request
            results = run_mapped(gdoc, env, name, items, from_cli, executor=args.executor,
                                 scheduler=args.scheduler, events=events,
                                 use_cache=not args.no_cache, cache_dir=args.cache, mode=mode,
                                 dashboard=args.dashboard, early=early)
            failed = [r for r in results if not r["ok"]]
            ok = not failed
            if args.json:
                _print(results)
            else:
                for r in results:
                    state = "ok" if r["ok"] else "FAILED"
                    detail = (f"{len(r.get('executed', []))} ran, {len(r.get('cached', []))} "
                              "cached") if r["ok"] else " ".join(
                        line.strip() for line in r["message"].splitlines()[:2])
                    print(f"{r['item']}: {state} ({detail})")
                    _print_outputs(r.get("outputs") or {})
                print(f"{len(results) - len(failed)} of {len(results)} items ok")
                for r in failed:
                    print(f"\nitem {r['item']} failed:\n{r['message']}", file=sys.stderr)
            return 0 if ok else 1
        graph = build_graph(gdoc, env)
        if mode == "stream":
            from .stream import StreamScheduler
            result = StreamScheduler(env, events=events, use_cache=not args.no_cache,
                                     cache_dir=args.cache,
                                     max_in_flight=_max_in_flight(args, gdoc)).run(graph)
        else:
            from .batch import BatchScheduler
            result = BatchScheduler(env, events=events, use_cache=not args.no_cache,
                                    cache_dir=args.cache).run(graph)
        ok = True
        summary = result.summary()
        if args.json:
            _print(summary)
        else:
            secs = time.perf_counter() - t0
            print(f"{graph.name}: {len(result.executed)} node(s) ran, {len(result.cached)} "
                  f"cached, {secs:.2f} s")
            _print_outputs(summary["outputs"])
            for nid, st in (result.stats or {}).items():
                print(f"  {nid:<16} packets {st['packets']:>6}  drops {st['drops']:>5}  "
                      f"errors {st['errors']:>3}  latency mean {st['latency_mean_ms']:.2f} ms  "
                      f"p95 {st['latency_p95_ms']:.2f} ms")
        if getattr(result, "interrupted", False):
            print("facegraph: interrupted (the graph drained and stopped)", file=sys.stderr)
            return 130
        return 0
    finally:
        events.emit("run_done", ok=ok, seconds=round(time.perf_counter() - t0, 4))
        events.close()


def _print_outputs(outputs):
    """The value outputs of a run's sink nodes (the paths it wrote), one ``node.port = v`` line
    each; nothing for outputs that are off (None)."""
    for nid, outs in outputs.items():
        for port, v in outs.items():
            if isinstance(v, list):
                for i, x in enumerate(v):
                    print(f"  {nid}.{port}[{i}] = {x}")
            elif v is not None:
                print(f"  {nid}.{port} = {v}")


def graph_help(path, data=None):
    """The text of ``facegraph run GRAPH --help``: the graph's doc and each graph parameter with
    its default and what it sets (the docs of the node parameters that refer to it)."""
    from .graphfile import _WHOLE, _TOKEN, load_graph_doc
    env = _env()
    doc = load_graph_doc(path, data=data, migrations=env.migrations).doc
    params = doc.get("params") if isinstance(doc.get("params"), dict) else {}
    uses = {name: [] for name in params}
    for nid, ndoc in (doc.get("nodes") or {}).items():
        if not isinstance(ndoc, dict) or not isinstance(ndoc.get("params"), dict):
            continue
        cls = env.nodes.get(ndoc.get("type"))
        described = cls.describe()["params"] if cls is not None else {}
        for pname, raw in ndoc["params"].items():
            if not isinstance(raw, str):
                continue
            names = {m.group(1) for m in [_WHOLE.match(raw)] if m} or {
                t.group(1) or t.group(2) for t in _TOKEN.finditer(raw)} - {None}
            spec = described.get(pname)
            for name in names & set(uses):
                uses[name].append((f"{nid}.{pname}", spec))
    lines = [f"{doc.get('name') or Path(path).stem}: {doc.get('doc', '')}".rstrip(": "), "",
             f"usage: facegraph run {path} [--set NAME=VALUE ...] [run options: "
             "facegraph run --help]", "", "graph parameters (--set NAME=VALUE):"]
    width = max((len(n) for n in params), default=0)
    for name, default in params.items():
        lines.append(f"  {name:<{width}}  default {json.dumps(default)}")
        for where, spec in uses[name]:
            what = ""
            if spec is not None:
                limits = (f", one of {spec['choices']}" if "choices" in spec else "") + (
                    f", range {spec['range']}" if "range" in spec else "")
                what = f" ({spec['type']}{limits})" + (f": {spec['doc']}" if spec["doc"] else "")
            lines.append(f"  {'':<{width}}    sets {where}{what}")
        if not uses[name]:
            lines.append(f"  {'':<{width}}    (used inside other graph parameters)")
    lines += ["", "node parameters: --set NODE.PARAM=VALUE (see `facegraph nodes TYPE`); values "
              "are JSON when they parse, else literal text"]
    return "\n".join(lines)


class _RunHelp(argparse.Action):
    """``run --help``: with a graph before it, that graph's parameters; else the options."""

    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        graph = getattr(namespace, "graph", None)
        if not graph:
            parser.print_help()
            parser.exit()
        try:
            text = graph_help(graph, getattr(namespace, "data", None))
        except FacegraphError as exc:
            parser.exit(2, f"facegraph: error: {exc}\n")
        print(text)
        parser.exit()


def cmd_nodes(args):
    env = _env()
    if args.type:
        cls = env.nodes.get(args.type)
        if cls is None:
            close = env.nodes.closest(args.type)
            raise InputError(f"unknown node type {args.type!r}" +
                             (f"; did you mean {', '.join(close)}?" if close else ""))
        d = cls.describe()
        d["plugin"] = env.nodes.provider.get(args.type)
        if args.json:
            _print(d)
            return 0
        print(f"{d['type']} (version {d['version']}, plugin {d['plugin']})")
        if d["doc"]:
            print("\n  " + d["doc"].replace("\n", "\n  ") + "\n")
        for kind in ("inputs", "outputs"):
            print(f"  {kind}:")
            for k, p in d[kind].items():
                opt = " (optional)" if p["optional"] else ""
                print(f"    {k:<14} {p['type']} {p['kind']}{opt}  {p['doc']}")
        print("  params:")
        for k, p in d["params"].items():
            extra = "required" if p["required"] else f"default {json.dumps(p['default'], default=str)}"
            if "range" in p:
                closed = p.get("closed", "both")
                lo, hi = p["range"]
                extra += (f", range {'[' if closed in ('both', 'left') else '('}{lo}, {hi}"
                          f"{']' if closed in ('both', 'right') else ')'}")
            if "choices" in p:
                extra += f", one of {p['choices']}"
            print(f"    {k:<14} {p['type']}  {extra}  {p['doc']}")
        if any(d["context"]):
            print(f"  context: {d['context'][0]} before, {d['context'][1]} after")
        return 0
    if args.json:
        _print([{**env.nodes[n].describe(), "plugin": env.nodes.provider.get(n)}
                for n in env.nodes.names()])
        return 0
    for n in env.nodes.names():
        doc = env.nodes[n].doc().splitlines()
        print(f"{n:<28} {doc[0] if doc else ''}")
    if env.problems:
        print(f"\n{len(env.problems)} plugin problem(s): see `facegraph plugins`", file=sys.stderr)
    return 0


def cmd_schema(args):
    from .schema import graph_schema
    _print(graph_schema(_env()))
    return 0


def cmd_dot(args):
    from .validate import build_graph
    env = _env()
    sys.stdout.write(build_graph(_load(args, env), env).to_dot())
    return 0


def cmd_plugins(args):
    env = _env()
    counts = {}
    for n in env.nodes.names():
        counts[env.nodes.provider[n]] = counts.get(env.nodes.provider[n], 0) + 1
    if args.json:
        _print({"plugins": [{"name": p, "nodes": counts.get(p, 0)} for p in env.plugins],
                "problems": [vars(p) for p in env.problems]})
        return 0
    for p in env.plugins:
        print(f"{p:<20} {counts.get(p, 0)} node type(s)")
    for p in env.problems:
        print(f"PROBLEM: {p}")
    return 0


def cmd_cache(args):
    from .paths import cache_root
    root = cache_root(args.cache)
    entries, size = 0, 0
    if root.is_dir():
        for manifest in root.glob("??/*/manifest.json"):
            entries += 1
        for f in root.rglob("*"):
            if f.is_file():
                size += f.stat().st_size
    if args.clear:
        import shutil
        shutil.rmtree(root, ignore_errors=True)
        print(f"cleared {root} ({entries} entries, {size / 2**20:.1f} MiB)")
    else:
        print(f"{root}: {entries} entries, {size / 2**20:.1f} MiB")
    return 0


def build_parser():
    ap = argparse.ArgumentParser(prog="facegraph", description="Run and inspect facegraph graphs.")
    ap.add_argument("--version", action="version", version=f"facegraph {_version()}")
    sub = ap.add_subparsers(dest="command", required=True)

    def graph_args(p):
        p.add_argument("graph", help="a graph JSON file")
        p.add_argument("--set", action="append", metavar="K=V",
                       help="override a graph parameter (name=value) or a node parameter "
                            "(node.param=value); values are JSON when they parse, else literal "
                            "text (a $ refers only as exactly $name, or ${name} inside)")
        p.add_argument("--data", metavar="DIR", help="the data root (default $FACEGRAPH_DATA "
                                                     "or ../shared/data)")

    p = sub.add_parser("run", help="run a graph", add_help=False)
    p.add_argument("-h", "--help", action=_RunHelp,
                   help="show this help; after GRAPH: the graph's parameters")
    graph_args(p)
    p.add_argument("--mode", choices=["batch", "stream"],
                   help="default: the graph's 'mode' key, else batch")
    p.add_argument("--executor", choices=["local", "dask"], default="local",
                   help="mapped runs: item by item here, or one Dask task per item")
    p.add_argument("--scheduler", metavar="ADDR", help="join this Dask scheduler (tcp://...)")
    p.add_argument("--dashboard", action="store_true",
                   help="--executor dask: serve the embedded cluster's dashboard on "
                        "http://127.0.0.1:8787 (off by default: then nothing listens for HTTP)")
    p.add_argument("--map", metavar="NAME=ITEMS",
                   help="run once per item: name=a,b,c | name=@file | name=stem:PATTERN")
    p.add_argument("--max-in-flight", type=int, default=None, metavar="N",
                   help="streaming: packets of a paced source inside the graph at once before "
                        "new ones are dropped (default: the graph's meta.max_in_flight, else 1; "
                        "more lets a chain of nodes pipeline, at the cost of latency)")
    p.add_argument("--events", metavar="FILE", help="append JSON-lines events to FILE")
    p.add_argument("--no-cache", action="store_true", help="run every node, store nothing")
    p.add_argument("--cache", metavar="DIR", help="cache folder (default $FACEGRAPH_CACHE, else "
                                                  "$XDG_CACHE_HOME/facegraph or ~/.cache/facegraph)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(fn=cmd_run)

    p = sub.add_parser("validate", help="check a graph without running it")
    graph_args(p)
    p.add_argument("--json", action="store_true", help="print problems as a JSON list")
    p.set_defaults(fn=cmd_validate)

    p = sub.add_parser("nodes", help="list node types, or describe one")
    p.add_argument("type", nargs="?")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_nodes)

    p = sub.add_parser("schema", help="print the JSON Schema of graph files")
    p.set_defaults(fn=cmd_schema)

    p = sub.add_parser("dot", help="print the graph as Graphviz DOT")
    graph_args(p)
    p.set_defaults(fn=cmd_dot)

    p = sub.add_parser("cache", help="show (or --clear) the on-disk cache")
    p.add_argument("--cache", metavar="DIR", help="cache folder (default $FACEGRAPH_CACHE, else "
                                                  "$XDG_CACHE_HOME/facegraph or ~/.cache/facegraph)")
    p.add_argument("--clear", action="store_true", help="delete every cached value")
    p.set_defaults(fn=cmd_cache)

    p = sub.add_parser("plugins", help="list loaded plugins and plugin problems")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_plugins)
    return ap


def _version():
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("facegraph")
    except PackageNotFoundError:  # run from a checkout that is not installed
        return "unknown (not installed)"


def _max_in_flight(args, gdoc):
    """``--max-in-flight``, else the graph's ``meta.max_in_flight``, else 1."""
    if args.max_in_flight is not None:
        return max(1, args.max_in_flight)
    meta = gdoc.doc.get("meta") or {}
    value = meta.get("max_in_flight", 1) if isinstance(meta, dict) else 1
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise GraphError(f"{gdoc.path}: meta.max_in_flight must be a whole number >= 1, "
                         f"got {value!r}")
    return value


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings from nodes (a damaged frame, a fallback) as one plain line, not Python's
    two-line form with a source line."""
    print(f"facegraph: warning: {message}", file=file or sys.stderr)


def main(argv=None):
    code = _main(argv)
    if code == 130 and argv is None:
        _exit_now_if_busy()
    return code


def _exit_now_if_busy():
    """After a cancellation, a node that did not check ``ctx.cancelled`` may still be running
    in a worker thread, and Python's exit would wait for it: leave at once instead (its output
    is written aside and never renamed into place; stale temporary files are swept by the next
    writer of the same file)."""
    import threading
    busy = [t for t in threading.enumerate()
            if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    if busy:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)


def _main(argv=None):
    args = build_parser().parse_args(argv)
    if not os.environ.get("FACEGRAPH_DEBUG"):
        warnings.showwarning = _show_warning
    try:
        return args.fn(args)
    except Cancelled:
        print("facegraph: interrupted (cancelled; nothing partial was written)", file=sys.stderr)
        return 130
    except GraphError as exc:
        print(f"facegraph: {exc}", file=sys.stderr)
        return 1
    except NodeError as exc:
        print(f"facegraph: error: {exc}", file=sys.stderr)
        if os.environ.get("FACEGRAPH_DEBUG") and exc.__cause__ is not None:
            traceback.print_exception(exc.__cause__)
        return 2 if isinstance(exc.__cause__, InputError) else 1
    except InputError as exc:
        print(f"facegraph: error: {exc}", file=sys.stderr)
        return 2
    except FacegraphError as exc:
        print(f"facegraph: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("facegraph: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())

"""Validation before anything runs: every problem at once, without cascades.

Each :class:`Problem` has a ``code``, the node id, the port or parameter, a JSON path into the
graph file (``nodes.fit.in.frames``), a message and a hint. Codes:

``unknown_key``, ``bad_graph`` (top-level shape), ``unknown_type``, ``unknown_node``,
``unknown_port``, ``type_mismatch``, ``kind_mismatch``, ``missing_input``, ``two_producers``,
``cycle``, ``unknown_param``, ``missing_param``, ``bad_param``, ``malformed_reference``,
``unknown_reference``, ``missing_file``, ``bad_path`` (a ``data:`` path leaving the data root),
``unknown_set``, ``bad_map``.

No cascades: a node of unknown type yields one problem; edges to and from it are not checked
(its ports are unknown), and a node whose parameters fail is still wired and checked.
"""

from __future__ import annotations

import difflib
from dataclasses import asdict, dataclass

import networkx as nx

from .errors import GraphError, InputError
from .graph import Graph, NodeSpec
from .graphfile import GraphDoc, RefError, apply_sets, substitute
from .paths import resolve_input_path

TOP_KEYS = {"facegraph", "name", "doc", "mode", "params", "map", "nodes", "meta", "$schema"}
NODE_KEYS = {"type", "in", "params", "on_error", "doc"}
ON_ERROR = ("fail", "skip")
MODES = ("batch", "stream")


@dataclass
class Problem:
    code: str
    node: str | None
    where: str | None  # the port or parameter
    path: str  # JSON path in the graph file
    message: str
    hint: str = ""

    def to_dict(self):
        return asdict(self)

    def __str__(self):
        text = f"{self.path}: {self.message}"
        return text + (f" (hint: {self.hint})" if self.hint else "")


def _closest(name, names, n=3):
    return difflib.get_close_matches(name, sorted(names), n=n, cutoff=0.5)


def _did_you_mean(name, names, what):
    close = _closest(name, names)
    if close:
        return "did you mean " + " or ".join(repr(c) for c in close) + "?"
    return f"{what}: {', '.join(sorted(names)) or '(none)'}"


def check_graph(gdoc: GraphDoc, env):
    """Validate a graph document against an environment.

    Returns ``(graph, problems)``: a :class:`Graph` when there are no problems, else ``None``.
    """
    doc, problems = gdoc.doc, []

    def add(code, node, where, path, message, hint=""):
        problems.append(Problem(code, node, where, path, message, hint))

    mode, nodes_doc = _check_top(doc, add)
    if nodes_doc is None:
        return None, problems
    resolved_params, lookup, node_sets = _graph_params(doc, gdoc, add)
    _check_map(doc, lookup.gparams, add)
    specs = {}
    for nid, ndoc in nodes_doc.items():
        spec = _check_node(nid, ndoc, env, node_sets, lookup, gdoc, add)
        if spec is not None:
            specs[nid] = spec
    g, missing = _wire(nodes_doc, specs, env, add)
    for nid, port, p in missing:  # hints once the wiring is known (no self or cycle hints)
        add("missing_input", nid, port, f"nodes.{nid}.in.{port}",
            f"{specs[nid].cls.type_name} needs input {port!r} ({p.type} {p.kind})",
            _producers_hint(env, specs, p, nid, g))
    _check_cycles(g, add)
    if problems:
        return None, problems
    graph = Graph(name=gdoc.name, nodes=specs, nx=g, doc=doc.get("doc", ""), mode=mode,
                  params=resolved_params, path=gdoc.path, data=gdoc.data)
    return graph, []


def _check_top(doc, add):
    """Top-level keys, mode, the shape of ``nodes`` and ``params``: ``(mode, nodes or None)``."""
    for key in doc:
        if key not in TOP_KEYS:
            add("unknown_key", None, key, key, f"unknown top-level key {key!r}",
                _did_you_mean(key, TOP_KEYS, "top-level keys"))
    for key in getattr(doc, "duplicates", {}):
        add("bad_graph", None, key, key, f"top-level key {key!r} is given more than once")
    mode = doc.get("mode", "batch")
    if mode not in MODES:
        add("bad_graph", None, "mode", "mode", f"mode must be one of {list(MODES)}, not {mode!r}")
    nodes_doc = doc.get("nodes")
    if not isinstance(nodes_doc, dict) or not nodes_doc:
        add("bad_graph", None, "nodes", "nodes",
            "'nodes' must be a non-empty object of node id -> node", "see docs: graph files")
        return mode, None
    if doc.get("params") is not None and not isinstance(doc.get("params"), dict):
        add("bad_graph", None, "params", "params", "'params' must be an object of name -> value")
    for nid in getattr(nodes_doc, "duplicates", {}):
        add("bad_graph", nid, None, f"nodes.{nid}", f"node id {nid!r} is used more than once",
            "node ids must be unique")
    return mode, nodes_doc


class _Lookup:
    """Graph-parameter lookup for node parameters: a parameter that failed to resolve was
    reported once already, so references to it raise a silent ``reported`` RefError."""

    def __init__(self, gparams, bad):
        self.gparams, self.bad = gparams, bad

    def __call__(self, name):
        if name in self.bad:
            raise RefError("reported", "")
        return self.gparams.lookup(name)


def _graph_params(doc, gdoc, add):
    """``--set`` items and graph parameters: every one must resolve (unknown references, loops).
    Returns ``(resolved values, lookup, node_sets)``."""
    gparams, node_sets, set_problems = apply_sets(doc, gdoc.sets)
    for code, key, message, hint in set_problems:
        add(code, None, key, f"--set {key}", message, hint)
    resolved_params, bad = {}, set()
    for name in gparams.raw:
        try:
            resolved_params[name] = gparams.lookup(name).value
        except RefError as e:
            bad.add(name)
            add(e.code, None, name, f"params.{name}", e.message, e.hint)
    return resolved_params, _Lookup(gparams, bad), node_sets


def _unknown_type_hint(tname, env):
    hint = _did_you_mean(tname, env.nodes.names(), "registered types")
    prefix = tname.split(".")[0]
    broken = [p for p in env.problems if p.plugin.startswith(prefix)
              or prefix in p.distribution.replace("-", "_").replace(".", "_").split("_")]
    if broken:
        hint += "; it may come from a plugin that failed to load: " + "; ".join(
            str(p) for p in broken)
    elif env.problems:
        hint += f"; {len(env.problems)} plugin problem(s): see `facegraph plugins`"
    return hint


def _check_node(nid, ndoc, env, node_sets, lookup, gdoc, add):
    """One node's id, keys, type and parameters: its NodeSpec (inputs not wired yet), or None
    when its type is unknown (then nothing about its ports is checked: no cascade)."""
    npath = f"nodes.{nid}"
    if "." in nid or not nid:
        add("bad_graph", nid, None, npath, f"node id {nid!r} must be non-empty without '.'",
            "ports are referred to as node.port")
    if not isinstance(ndoc, dict):
        add("bad_graph", nid, None, npath, "a node is an object with a 'type'")
        return None
    for key in ndoc:
        if key not in NODE_KEYS:
            add("unknown_key", nid, key, f"{npath}.{key}", f"unknown node key {key!r}",
                _did_you_mean(key, NODE_KEYS, "node keys"))
    tname = ndoc.get("type")
    if not isinstance(tname, str):
        add("bad_graph", nid, "type", f"{npath}.type", "the node has no 'type' string")
        return None
    cls = env.nodes.get(tname)
    if cls is None:
        add("unknown_type", nid, "type", f"{npath}.type", f"unknown node type {tname!r}",
            _unknown_type_hint(tname, env))
        return None
    on_error = ndoc.get("on_error", "fail")
    if on_error not in ON_ERROR:
        add("bad_param", nid, "on_error", f"{npath}.on_error",
            f"on_error must be one of {list(ON_ERROR)}, not {on_error!r}")
    params, input_paths, output_paths = _check_params(
        nid, cls, ndoc.get("params", {}), node_sets, lookup, gdoc, add)
    return NodeSpec(nid, tname, cls, params, {}, on_error, input_paths, output_paths)


def _wire(nodes_doc, specs, env, add):
    """Connect the nodes' ``in`` references: ``(networkx graph, missing inputs)`` where missing
    inputs are ``(node, port, Port)`` of required inputs nothing connects."""
    g = nx.DiGraph()
    g.add_nodes_from(specs)
    missing = []
    for nid, spec in specs.items():
        ins = nodes_doc[nid].get("in", {})
        ipath = f"nodes.{nid}.in"
        if not isinstance(ins, dict):  # one problem: not also "missing input" for each port
            add("bad_graph", nid, "in", ipath, "'in' must be an object of port -> \"node.port\"")
            continue
        for port, dups in getattr(ins, "duplicates", {}).items():
            add("two_producers", nid, port, f"{ipath}.{port}",
                f"input {port!r} is given {len(dups)} producers: {', '.join(map(str, dups))}",
                "an input takes exactly one producer; add a node that merges them")
        for port, ref in ins.items():
            edge = _check_edge(nid, spec.cls, port, ref, ins, nodes_doc, specs, env, add)
            if edge is None:
                continue
            src, sport = edge
            spec.inputs[port] = edge
            if g.has_edge(src, nid):
                g[src][nid]["ports"].append((sport, port))
            else:
                g.add_edge(src, nid, ports=[(sport, port)])
        missing += [(nid, port, p) for port, p in spec.cls.inputs.items()
                    if not p.optional and port not in ins]
    return g, missing


def _check_edge(nid, cls, port, ref, ins, nodes_doc, specs, env, add):
    """One ``in`` entry: ``(source node, source port)`` when it is a valid connection, else
    None (with its problem reported, or none when the source's own problem is reported)."""
    ppath = f"nodes.{nid}.in.{port}"
    if port not in cls.inputs:
        add("unknown_port", nid, port, ppath, f"{cls.type_name} has no input {port!r}",
            _did_you_mean(port, cls.inputs, "its inputs"))
        return None
    if isinstance(ref, list):
        if len(ref) > 1:
            if port not in getattr(ins, "duplicates", {}):
                add("two_producers", nid, port, ppath,
                    f"input {port!r} is given {len(ref)} producers: {', '.join(map(str, ref))}",
                    "an input takes exactly one producer; add a node that merges them")
            return None
        ref = ref[0] if ref else None
    if not isinstance(ref, str) or ref.count(".") != 1 or not all(ref.split(".")):
        add("malformed_reference", nid, port, ppath,
            f"input {port!r}: expected \"node.port\", got {ref!r}")
        return None
    src, sport = ref.split(".")
    if src not in nodes_doc:
        add("unknown_node", nid, port, ppath, f"input {port!r} refers to node {src!r}, "
            "which is not in the graph", _did_you_mean(src, nodes_doc, "nodes"))
        return None
    if src not in specs:
        return None  # that node's own problem is reported already
    scls = specs[src].cls
    if sport not in scls.outputs:
        add("unknown_port", nid, port, ppath,
            f"node {src!r} ({scls.type_name}) has no output {sport!r}",
            _did_you_mean(sport, scls.outputs, "its outputs"))
        return None
    out_p, in_p = scls.outputs[sport], cls.inputs[port]
    out_t = scls.output_type(sport, specs[src].params, env.types)
    if not env.types.is_subtype(out_t, in_p.type):
        add("type_mismatch", nid, port, ppath,
            f"{src}.{sport} produces {out_t} but {nid}.{port} takes {in_p.type}",
            f"{out_t} is below {' < '.join(env.types.ancestors(out_t)[1:]) or 'nothing'}"
            f"; {in_p.type} takes {in_p.type} or its subtypes")
        return None
    if out_p.kind != in_p.kind:
        add("kind_mismatch", nid, port, ppath,
            f"{src}.{sport} is a {out_p.kind} but {nid}.{port} takes a {in_p.kind}",
            "streams carry one packet per timestamp, values are computed once per run")
        return None
    return src, sport


def _check_cycles(g, add):
    for comp in nx.strongly_connected_components(g):
        if len(comp) > 1 or any(g.has_edge(n, n) for n in comp):
            try:
                cyc = [u for u, _ in nx.find_cycle(g.subgraph(comp), source=min(comp))]
                first = cyc.index(min(cyc))  # deterministic: start at the smallest id
                cyc = cyc[first:] + cyc[:first]
            except nx.NetworkXNoCycle:  # pragma: no cover
                cyc = sorted(comp)
            names = " -> ".join(cyc + [cyc[0]])
            add("cycle", cyc[0], None, f"nodes.{cyc[0]}.in",
                f"the graph has a cycle: {names}", "a graph must be acyclic; break one connection")


def _producers_hint(env, specs, port, node, g):
    """Outputs that could feed ``node``'s unconnected ``port``: of the right kind and type, and
    neither the node itself nor anything downstream of it (that would make a cycle)."""
    below = {node} | (nx.descendants(g, node) if node in g else set())
    fits = [f"{nid}.{o}" for nid, s in specs.items() if nid not in below
            for o, op in s.cls.outputs.items()
            if op.kind == port.kind and env.types.is_subtype(op.type, port.type)]
    if fits:
        return "connect it, e.g. to " + ", ".join(fits[:4])
    return f"add a node producing {port.type}"


def _check_params(nid, cls, pdoc, node_sets, lookup, gdoc, add):
    """Resolve, type-check and range-check one node's parameters."""
    base = f"nodes.{nid}.params"
    params_ok = isinstance(pdoc, dict)
    if not params_ok:  # one problem: not also "missing parameter" for each required one
        add("bad_graph", nid, "params", base, "'params' must be an object of name -> value")
        pdoc = {}
    given = {k: (v, False) for k, v in pdoc.items()}
    for (node, name), v in node_sets.items():
        if node == nid:
            given[name] = (v, True)
    params, input_paths, output_paths = {}, {}, {}
    for name, (raw, cli) in given.items():
        path = f"{base}.{name}" if not cli else f"--set {nid}.{name}"
        spec = cls.params.get(name)
        if spec is None:
            add("unknown_param", nid, name, path, f"{cls.type_name} has no parameter {name!r}",
                _did_you_mean(name, cls.params, "its parameters"))
            continue
        try:
            r = substitute(raw, lookup)
        except RefError as e:
            if e.code != "reported":
                add(e.code, nid, name, path, e.message, e.hint)
            continue
        value, err = spec.check(r.value)
        if err:
            add("bad_param", nid, name, path, f"parameter {name!r}: {err}",
                spec.doc or "")
            continue
        if spec.type == "path" and value in (spec.names or ()):
            params[name] = value  # a name, not a path
            continue
        if spec.type in ("path", "outpath") and isinstance(value, str):
            from_cli = cli or r.from_cli
            if spec.type == "path":
                try:
                    p = resolve_input_path(value, gdoc.work_dir if from_cli else gdoc.base_dir,
                                           gdoc.data)
                except InputError as exc:  # data: outside the data root
                    add("bad_path", nid, name, path, f"parameter {name!r}: {exc}",
                        "data: paths are relative to the data root and stay inside it")
                    continue
                if not p.exists():
                    add("missing_file", nid, name, path, f"parameter {name!r}: input "
                        f"{value!r} does not exist (looked for {p})",
                        "data: paths are under the data root (--data, FACEGRAPH_DATA); other "
                        "relative paths are relative to the graph file")
                    continue
                input_paths[name] = str(p)
            else:
                try:
                    p = resolve_input_path(value, gdoc.work_dir, gdoc.data)
                except InputError as exc:
                    add("bad_path", nid, name, path, f"parameter {name!r}: {exc}")
                    continue
                output_paths[name] = str(p)
            value = str(p)
        params[name] = value
    for name, spec in cls.params.items():
        if name not in given:
            if spec.required and params_ok:
                add("missing_param", nid, name, f"{base}.{name}",
                    f"{cls.type_name} needs parameter {name!r}", spec.doc or "")
            else:
                params[name] = spec.default
    return params, input_paths, output_paths


def _check_map(doc, gparams, add):
    spec = doc.get("map")
    if spec is None:
        return
    if not isinstance(spec, dict) or len(spec) != 1:
        add("bad_map", None, "map", "map", "'map' must be an object with one graph parameter "
            "name -> a list of items (or \"glob:PATTERN\" / \"stem:PATTERN\")")
        return
    (name, items), = spec.items()
    if name not in gparams.raw:
        add("bad_map", None, name, f"map.{name}", f"map: {name!r} is not a graph parameter",
            "the mapped parameter must be declared under 'params' (its value is the default)")
    if not (isinstance(items, list) or (isinstance(items, str) and
                                        items.split(":", 1)[0] in ("glob", "stem"))):
        add("bad_map", None, name, f"map.{name}",
            "map items must be a list or a \"glob:PATTERN\" / \"stem:PATTERN\" string")


def build_graph(gdoc: GraphDoc, env) -> Graph:
    """The validated :class:`Graph`, or :class:`GraphError` listing every problem."""
    graph, problems = check_graph(gdoc, env)
    if problems:
        where = gdoc.path or gdoc.name
        text = "\n".join(f"  [{p.code}] {p}" for p in problems)
        raise GraphError(f"{where}: {len(problems)} problem(s):\n{text}", problems)
    return graph

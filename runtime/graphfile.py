"""Graph files: reading, format migrations, graph parameters, ``--set`` overrides, references.

The format (version 1)::

    {
      "facegraph": 1,
      "name": "track_video", "doc": "one line", "mode": "batch",
      "params": {"video": "data:grid_s1/video/bbaf2n.mpg", "out": "out/${name}.mp4"},
      "map": {"clip": ["bbaf2n", "bbal6n"]},
      "nodes": {
        "src":   {"type": "io.read_video", "params": {"path": "$video"}},
        "fit":   {"type": "aam.fit", "in": {"frames": "src.frames"}, "on_error": "skip"}
      }
    }

- ``"$name"`` (the whole string) is graph parameter ``name`` with its JSON type; ``"${name}"``
  inside a longer string interpolates it; ``"$$"`` is a literal ``$``. Graph parameters may refer
  to other graph parameters.
- ``--set name=value`` overrides graph parameter ``name``; ``--set node.param=value`` overrides
  one node parameter. Values are parsed as JSON when they parse, else taken as strings. A value
  is literal text (``--set text="it costs $3.50"``) but for a whole-string ``$name`` (another
  graph parameter) and ``${name}`` interpolations (``--set 'out=out/${clip}.mp4'``).
- Relative input paths (``Param("path")``) resolve against the graph file's folder, ``data:...``
  against the data root, and values that came from the command line against the working
  directory. Output paths (``Param("outpath")``) resolve against the working directory.

Version 0 (the first draft of the format) wrote ``{"facegraph": 0, "nodes": [{"id": ..., "type":
..., "inputs": {...}, "params": {...}}]}``: nodes as a list with ``id`` fields and ``inputs``
instead of ``in``. :func:`migrate` upgrades it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from .errors import GraphError, InputError

FORMAT_VERSION = 1
FORMAT_KEY = "facegraph"


class JsonObject(dict):
    """A JSON object that remembers keys given more than once (``duplicates``: key -> values),
    so validation can report "two producers for one input" instead of silently keeping one."""

    duplicates: dict

    def __init__(self, pairs=()):
        super().__init__()
        self.duplicates = {}
        for k, v in pairs:
            if k in self:
                self.duplicates.setdefault(k, [self[k]]).append(v)
            self[k] = v


#: Graph files are small (the largest shipped one is a few KiB); anything bigger is refused
#: unread rather than loaded into memory (``/dev/zero`` as a graph file).
MAX_GRAPH_BYTES = 4 << 20
#: Deepest nesting a graph needs is about 6 (nodes.<id>.params.<name>.[list]...); a parameter
#: may hold a small nested structure, so allow some room, but refuse pathological depth before
#: anything recurses over it (reference substitution, validation, the cache signature).
MAX_DEPTH = 32


def _depth_exceeded(doc, limit):
    """The JSON path of the first container nested deeper than ``limit``, else None
    (iterative: a deep document must not exhaust Python's stack here either)."""
    stack = [(doc, 1, "")]
    while stack:
        value, depth, path = stack.pop()
        items = (value.items() if isinstance(value, dict) else enumerate(value)
                 if isinstance(value, list) else ())
        for k, v in items:
            if isinstance(v, (dict, list)):
                sub = f"{path}.{k}" if path else str(k)
                if depth + 1 > limit:
                    return sub
                stack.append((v, depth + 1, sub))
    return None


def parse_json_text(text, source="<string>"):
    """Parse JSON; a syntax error becomes an :class:`InputError` naming file, line and column,
    and nesting deeper than :data:`MAX_DEPTH` one clear InputError (never a RecursionError)."""
    try:
        doc = json.loads(text, object_pairs_hook=JsonObject)
    except json.JSONDecodeError as exc:
        lines = text.splitlines()
        line = lines[exc.lineno - 1] if 0 < exc.lineno <= len(lines) else ""
        raise InputError(f"{source}:{exc.lineno}:{exc.colno}: malformed JSON: {exc.msg}\n"
                         f"    {line}\n    {' ' * (exc.colno - 1)}^") from None
    except RecursionError:
        raise InputError(f"{source}: JSON nested too deeply (a graph needs at most "
                         f"{MAX_DEPTH} levels)") from None
    check_depth(doc, source)
    return doc


def check_depth(doc, source="graph"):
    """InputError when ``doc`` nests deeper than :data:`MAX_DEPTH` (naming the JSON path)."""
    where = _depth_exceeded(doc, MAX_DEPTH)
    if where is not None:
        raise InputError(f"{source}: JSON nested deeper than {MAX_DEPTH} levels at "
                         f"{where[:200]} (a graph needs far fewer)")


def read_graph_file(path):
    """The JSON document of a graph file (not yet migrated or validated)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_GRAPH_BYTES + 1)  # never more: /dev/zero, a video given by mistake
        if len(data) > MAX_GRAPH_BYTES:
            raise InputError(f"{path}: not a graph file: larger than {MAX_GRAPH_BYTES >> 20} MiB")
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise InputError(f"graph file not found: {path}") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a folder, not a graph file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read graph file {path}: {exc}") from None
    doc = parse_json_text(text, str(path))
    if not isinstance(doc, dict):
        raise InputError(f"{path}: a graph file is a JSON object, not {type(doc).__name__}")
    return doc


# --- migrations ----------------------------------------------------------------------------

def _migrate_0_to_1(doc):
    """Version 0 -> 1: nodes as a list with ``id`` -> an object keyed by id; ``inputs`` -> ``in``."""
    nodes = doc.get("nodes", [])
    if isinstance(nodes, list):
        new = JsonObject()
        for i, n in enumerate(nodes):
            if not isinstance(n, dict) or not isinstance(n.get("id"), str):
                raise InputError(f"version-0 graph: nodes[{i}] has no string 'id'")
            n = JsonObject(n.items())
            node_id = n.pop("id")
            if node_id in new:
                new.duplicates.setdefault(node_id, [new[node_id]]).append(n)
            if "inputs" in n:
                n["in"] = n.pop("inputs")
            new[node_id] = n
        nodes = new
    out = JsonObject(doc.items())
    out["nodes"] = nodes
    out[FORMAT_KEY] = 1
    return out


#: Format migrations: version -> function(doc) returning the doc in version + 1.
MIGRATIONS = {0: _migrate_0_to_1}


def migrate(doc, source="graph", extra=None):
    """Upgrade ``doc`` to :data:`FORMAT_VERSION`; newer or invalid versions are an InputError.

    ``extra`` holds plugin migrations (``{(version, plugin): fn}``, hook
    ``facegraph_migrations``), applied after the runtime's own step from that version.
    """
    version = doc.get(FORMAT_KEY)
    if version is None:
        raise InputError(f"{source}: not a facegraph graph: the top-level key "
                         f"'{FORMAT_KEY}' (the format version, currently {FORMAT_VERSION}) "
                         "is missing")
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise InputError(f"{source}: '{FORMAT_KEY}' must be a format version number, "
                         f"got {version!r}")
    if version > FORMAT_VERSION:
        raise InputError(f"{source}: graph format version {version} is newer than this "
                         f"facegraph supports (up to {FORMAT_VERSION}); upgrade facegraph")
    while version < FORMAT_VERSION:
        doc = MIGRATIONS[version](doc)
        for (v, _plugin), fn in sorted((extra or {}).items(), key=lambda kv: str(kv[0])):
            if v == version:
                doc = fn(doc) or doc
        version += 1
        doc[FORMAT_KEY] = version
    return doc


# --- values from the command line ----------------------------------------------------------

def parse_cli_value(text):
    """A ``--set`` value: JSON when it parses (``3``, ``true``, ``[1, 2]``), else the string.

    Strings are literal: every ``$`` is escaped as ``$$`` except in a whole-string ``$name``
    reference and in ``${name}`` interpolations (``--set 'out=out/${clip}.mp4'`` in mapped
    runs), so a shell user's ``"it costs $3.50"`` or ``"pay $x"`` is that text.
    """
    try:
        value = json.loads(text)
    except ValueError:
        value = text
    except RecursionError:
        raise InputError(f"--set value nested too deeply ({text[:40]}...)") from None
    try:
        return _literal(value)
    except RecursionError:
        raise InputError(f"--set value nested too deeply ({text[:40]}...)") from None


def _literal(value):
    if isinstance(value, str):
        return value if _WHOLE.match(value) else _LOOSE_DOLLAR.sub("$$", value)
    if isinstance(value, list):
        return [_literal(v) for v in value]
    if isinstance(value, dict):
        return {k: _literal(v) for k, v in value.items()}
    return value


def parse_set(item):
    """``"name=value"`` -> ``("name", value)``; raises InputError when there is no ``=``."""
    if "=" not in item:
        raise InputError(f"--set {item!r}: expected name=value or node.param=value")
    key, text = item.split("=", 1)
    key = key.strip()
    if not key:
        raise InputError(f"--set {item!r}: empty name")
    return key, parse_cli_value(text)


# --- references ----------------------------------------------------------------------------

_NAME = r"[A-Za-z_][A-Za-z0-9_]*"
_WHOLE = re.compile(rf"^\$({_NAME})$")
_TOKEN = re.compile(rf"\$\$|\$\{{({_NAME})\}}|\$({_NAME})|\$")
_LOOSE_DOLLAR = re.compile(rf"\$(?!\{{{_NAME}\}})")   # a $ that does not open ${name}


class RefError(Exception):
    """A reference problem: ``code`` is ``malformed_reference`` or ``unknown_reference``."""

    def __init__(self, code, message, hint=""):
        super().__init__(message)
        self.code, self.message, self.hint = code, message, hint


@dataclass
class Resolved:
    """A value with references substituted; ``from_cli`` when any part came from ``--set``."""

    value: object
    from_cli: bool = False


def substitute(value, lookup):
    """Replace references in ``value`` (recursively through lists and dicts).

    ``lookup(name) -> Resolved`` raises RefError for unknown names. Returns a Resolved.
    """
    if isinstance(value, str):
        m = _WHOLE.match(value)
        if m:
            return lookup(m.group(1))
        if "$" not in value:
            return Resolved(value)
        from_cli = False
        parts, pos = [], 0
        for tok in _TOKEN.finditer(value):
            parts.append(value[pos:tok.start()])
            pos = tok.end()
            if tok.group(0) == "$$":
                parts.append("$")
                continue
            name = tok.group(1) or tok.group(2)
            if not name:
                raise RefError("malformed_reference",
                               f"malformed reference in {value!r} at position {tok.start()}",
                               "write $name, ${name} inside text, or $$ for a literal $")
            r = lookup(name)
            if isinstance(r.value, (dict, list)):
                raise RefError("malformed_reference",
                               f"${{{name}}} is a {type(r.value).__name__} and cannot be "
                               f"interpolated into the string {value!r}",
                               f"use the whole-string form \"${name}\"")
            from_cli = from_cli or r.from_cli
            parts.append(r.value if isinstance(r.value, str) else json.dumps(r.value))
        parts.append(value[pos:])
        return Resolved("".join(parts), from_cli)
    if isinstance(value, list):
        rs = [substitute(v, lookup) for v in value]
        return Resolved([r.value for r in rs], any(r.from_cli for r in rs))
    if isinstance(value, dict):
        rs = {k: substitute(v, lookup) for k, v in value.items()}
        return Resolved({k: r.value for k, r in rs.items()}, any(r.from_cli for r in rs.values()))
    return Resolved(value)


@dataclass
class GraphParams:
    """The graph-level parameters after ``--set`` overrides, resolved lazily with cycle checks."""

    raw: dict
    cli: set = field(default_factory=set)
    _done: dict = field(default_factory=dict)

    def lookup(self, name, _stack=()):
        if name in self._done:
            return self._done[name]
        if name not in self.raw:
            import difflib
            close = difflib.get_close_matches(name, list(self.raw), n=3, cutoff=0.5)
            hint = (f"did you mean {', '.join('$' + c for c in close)}?" if close else
                    f"graph parameters: {', '.join(sorted(self.raw)) or '(none)'}")
            raise RefError("unknown_reference", f"${name} is not a graph parameter", hint)
        if name in _stack:
            chain = " -> ".join("$" + s for s in (*_stack, name))
            raise RefError("malformed_reference", f"graph parameters refer to each other in a "
                           f"loop: {chain}", "break the loop")
        r = substitute(self.raw[name], lambda n: self.lookup(n, (*_stack, name)))
        r = Resolved(r.value, r.from_cli or name in self.cli)
        self._done[name] = r
        return r


def apply_sets(doc, sets):
    """Split ``--set`` items into graph-parameter and node-parameter overrides.

    Returns ``(graph_params: GraphParams, node_sets: {(node, param): value}, problems)`` where
    problems are ``(code, key, message, hint)`` tuples for keys matching neither.
    """
    raw = dict(doc.get("params") or {}) if isinstance(doc.get("params"), dict) else {}
    nodes = doc.get("nodes") if isinstance(doc.get("nodes"), dict) else {}
    cli, node_sets, problems = set(), {}, []
    for key, value in sets:
        if key in raw or ("." not in key and key not in nodes):
            if key not in raw:
                problems.append(("unknown_set", key, f"the graph has no parameter {key!r}",
                                 f"graph parameters: {', '.join(sorted(raw)) or '(none)'}"
                                 "; node parameters are set as node.param=value"))
                continue
            raw[key] = value
            cli.add(key)
        else:
            node, _, param = key.partition(".")
            if node not in nodes or not param:
                problems.append(("unknown_set", key, f"no graph parameter {key!r} and no "
                                 f"node {node!r}",
                                 f"nodes: {', '.join(sorted(nodes))}"))
                continue
            node_sets[(node, param)] = value
    return GraphParams(raw, cli), node_sets, problems


@dataclass
class GraphDoc:
    """A graph file read and migrated, with its command-line overrides (not yet validated)."""

    doc: dict
    path: Path | None = None
    sets: list = field(default_factory=list)
    data: str | None = None  # --data
    cwd: str | None = None  # the working directory command-line values and outpaths use

    @property
    def work_dir(self) -> Path:
        return Path(self.cwd) if self.cwd else Path.cwd()

    @property
    def base_dir(self) -> Path:
        return self.path.parent.resolve() if self.path else self.work_dir

    @property
    def name(self):
        return self.doc.get("name") or (self.path.stem if self.path else "graph")


def load_graph_doc(path_or_doc, sets=(), data=None, migrations=None) -> GraphDoc:
    """Read (a path) or take (a dict) a graph document, migrate it, attach ``--set`` items.

    ``sets`` holds ``(key, value)`` pairs or ``"key=value"`` strings.
    """
    sets = [parse_set(s) if isinstance(s, str) else tuple(s) for s in sets]
    for key, value in sets:
        check_depth([value], f"--set {key}")
    if isinstance(path_or_doc, dict):
        doc, path = JsonObject(path_or_doc.items()), None
        source = "graph"
        check_depth(doc, source)
    else:
        path = Path(path_or_doc)
        doc, source = read_graph_file(path), str(path)
    doc = migrate(doc, source, migrations)
    return GraphDoc(doc, path, sets, data)


__all__ = ["FORMAT_VERSION", "GraphDoc", "GraphError", "GraphParams", "JsonObject", "MIGRATIONS",
           "RefError", "Resolved", "apply_sets", "load_graph_doc", "migrate", "parse_cli_value",
           "parse_json_text", "parse_set", "read_graph_file", "substitute"]

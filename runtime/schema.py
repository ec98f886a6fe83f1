"""A JSON Schema for graph files, generated from the installed registry (``facegraph schema``).

Editors that understand JSON Schema (VS Code: ``"$schema"`` or ``json.schemas``) then complete
node types, ports and parameters, and flag unknown ones.
"""

from __future__ import annotations

from .graphfile import FORMAT_VERSION
from .node import PARAM_TYPES
from .validate import MODES, ON_ERROR

_REF = {"type": "string", "pattern": r"^\$[A-Za-z_][A-Za-z0-9_]*$",
        "description": "a graph parameter: $name"}


def param_schema(p):
    t = p.type if isinstance(p.type, str) and p.type not in PARAM_TYPES else PARAM_TYPES.get(p.type)
    s = {}
    if t:
        s["type"] = t
    if p.type == "path":
        s["description"] = "input path (relative to the graph file; data:... under the data root)"
    if p.type == "outpath":
        s["description"] = "output path (relative to the working directory)"
    if p.doc:
        s["description"] = p.doc + (f" ({s['description']})" if "description" in s else "")
    if p.range is not None:
        lo, hi = p.range
        if lo is not None:
            s["minimum" if p.closed in ("both", "left") else "exclusiveMinimum"] = lo
        if hi is not None:
            s["maximum" if p.closed in ("both", "right") else "exclusiveMaximum"] = hi
    if p.choices is not None:
        s["enum"] = list(p.choices)
    if not p.required:
        s["default"] = p.default
        if (p.default is None or p.nullable) and "type" in s:
            s["type"] = [s["type"], "null"]
    return {"anyOf": [s, _REF]} if s.get("type") != "string" else s


def node_schema(cls):
    port_ref = {"type": "string", "pattern": r"^[^.]+\.[^.]+$"}
    ins = {k: {**port_ref, "description": f"{p.type} {p.kind}" + (f": {p.doc}" if p.doc else "")}
           for k, p in cls.inputs.items()}
    required_in = [k for k, p in cls.inputs.items() if not p.optional]
    required_params = [k for k, p in cls.params.items() if p.required]
    body = {
        "type": "object",
        "description": cls.doc().splitlines()[0] if cls.doc() else cls.type_name,
        "properties": {
            "type": {"const": cls.type_name},
            "doc": {"type": "string"},
            "on_error": {"enum": list(ON_ERROR)},
            "in": {"type": "object", "properties": ins, "additionalProperties": False,
                   **({"required": required_in} if required_in else {})},
            "params": {"type": "object",
                       "properties": {k: param_schema(p) for k, p in cls.params.items()},
                       "additionalProperties": False,
                       **({"required": required_params} if required_params else {})},
        },
        "required": ["type"] + (["in"] if required_in else []) + (
            ["params"] if required_params else []),
        "additionalProperties": False,
    }
    return body


def graph_schema(env):
    """The JSON Schema (draft 2020-12) of a graph file for the node types in ``env``."""
    names = env.nodes.names()
    defs = {f"node:{n}": node_schema(env.nodes[n]) for n in names}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://facegraph.invalid/graph.schema.json",
        "title": "facegraph graph file",
        "type": "object",
        "required": ["facegraph", "nodes"],
        "properties": {
            "$schema": {"type": "string", "description": "this schema, for editors"},
            "facegraph": {"const": FORMAT_VERSION, "description": "the format version"},
            "name": {"type": "string"},
            "doc": {"type": "string"},
            "mode": {"enum": list(MODES)},
            "params": {"type": "object", "description": "graph parameters: name -> value"},
            "map": {"type": "object", "maxProperties": 1, "minProperties": 1,
                    "additionalProperties": {"anyOf": [
                        {"type": "array"},
                        {"type": "string", "pattern": "^(glob|stem):"}]}},
            "meta": {"type": "object"},
            "nodes": {"type": "object", "minProperties": 1,
                      "propertyNames": {"pattern": r"^[^.]+$"},
                      "additionalProperties": {
                          "oneOf": [{"$ref": f"#/$defs/node:{n}"} for n in names]} if names
                      else {"type": "object"}},
        },
        "additionalProperties": False,
        "$defs": {**defs, "nodeTypes": {"enum": names}},
    }

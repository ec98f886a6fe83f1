"""One contract over every registered node type (scikit-learn's ``test_common`` idea): each
type's declared ports, parameters and documentation go through the validator, and every node
class the built-in families define is registered through the plugin hooks."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

import facegraph.nodes
from facegraph.runtime import Node, Param, Port, default_environment, value
from facegraph.runtime.graphfile import GraphDoc
from facegraph.runtime.node import PARAM_TYPES, REQUIRED
from facegraph.runtime.schema import graph_schema
from facegraph.runtime.validate import check_graph

ENV = default_environment()
NODE_TYPES = ENV.nodes.names()


def contract_problems(cls, env):
    """What is wrong with a node type's declarations (empty: it keeps the contract)."""
    out, name = [], cls.type_name
    if not (cls.__doc__ or "").strip():
        out.append(f"{name}: no docstring")
    if not (isinstance(cls.version, str) and cls.version):
        out.append(f"{name}: version must be a non-empty string")
    for kind, ports in (("input", cls.inputs), ("output", cls.outputs)):
        for pname, port in ports.items():
            if port.type not in env.types:
                out.append(f"{name}: {kind} {pname!r}: unknown type {port.type!r}")
            elif not (port.doc.strip() or env.types[port.type].doc.strip()):
                out.append(f"{name}: {kind} {pname!r}: no doc")
            if kind == "output" and port.optional and port.kind == "stream":
                out.append(f"{name}: output {pname!r}: only value outputs may be optional")
    for pname, param in cls.params.items():
        where = f"{name}: param {pname!r}"
        if not param.doc.strip():
            out.append(f"{where}: no doc")
        if param.type not in PARAM_TYPES:
            out.append(f"{where}: type {param.type!r} is not one of {list(PARAM_TYPES)}")
            continue
        if param.range is not None:
            lo, hi = param.range
            if lo is not None and hi is not None and lo > hi:
                out.append(f"{where}: empty range {param.range}")
        if param.default is not REQUIRED and param.default is not None:
            _, problem = param.check(param.default)
            if problem:
                out.append(f"{where}: default {param.default!r}: {problem}")
    b, a = cls.context
    if not (isinstance(b, int) and isinstance(a, int) and b >= 0 and a >= 0):
        out.append(f"{name}: context {cls.context!r} is not two counts >= 0")
    if out:
        return out
    # The validator on a graph of this node alone: the only problems are the inputs that must
    # be connected and the parameters that must be given, each named.
    doc = {"facegraph": 1, "name": "contract", "nodes": {"n": {"type": name}}}
    graph, problems = check_graph(GraphDoc(doc), env)
    got = {(p.code, p.where) for p in problems}
    want = {("missing_input", n) for n, p in cls.inputs.items() if not p.optional}
    want |= {("missing_param", n) for n, p in cls.params.items() if p.required}
    out += [f"{name}: validator: {p}" for p in problems if (p.code, p.where) not in want]
    out += [f"{name}: validator did not report {w}" for w in sorted(want - got)]
    return out


def test_the_built_in_families_load_without_problems():
    assert not ENV.problems, [str(p) for p in ENV.problems]
    assert {"io", "aam", "retarget", "audio", "speech", "text", "render"} <= set(ENV.plugins)


def test_every_node_class_of_the_families_is_registered():
    defined = set()
    for fam in pkgutil.iter_modules(facegraph.nodes.__path__):
        if not fam.ispkg:
            continue
        pkg = importlib.import_module(f"facegraph.nodes.{fam.name}")
        for mod in pkgutil.iter_modules(pkg.__path__):
            module = importlib.import_module(f"{pkg.__name__}.{mod.name}")
            for _, obj in inspect.getmembers(module, inspect.isclass):
                if issubclass(obj, Node) and obj.__module__ == module.__name__ \
                        and obj.type_name:
                    defined.add(obj.type_name)
    assert len(defined) > 40
    assert defined <= set(NODE_TYPES), sorted(defined - set(NODE_TYPES))


@pytest.mark.parametrize("type_name", NODE_TYPES)
def test_node_type_contract(type_name):
    assert contract_problems(ENV.nodes[type_name], ENV) == []


def test_the_contract_catches_bad_declarations():
    class Bad(Node):
        type_name = "bad.node"
        version = 2
        inputs = {"x": Port("Array")}
        outputs = {"y": Port("Array", optional=True), "v": value("Json", "a value")}
        params = {"k": Param(int, 50, range=(0, 10)), "p": Param(float, REQUIRED, doc="p")}

    got = contract_problems(Bad, ENV)
    assert "bad.node: no docstring" in got
    assert "bad.node: version must be a non-empty string" in got
    assert "bad.node: input 'x': no doc" not in got  # the type's doc stands in
    assert "bad.node: output 'y': only value outputs may be optional" in got
    assert "bad.node: param 'k': no doc" in got
    assert any(g.startswith("bad.node: param 'k': default 50") and "range" in g for g in got)

    class Unregistered(Node):
        """Documented, but the validator does not know it."""
        type_name = "bad.unregistered"
        params = {"p": Param(float, REQUIRED, doc="p")}

    got = contract_problems(Unregistered, ENV)
    assert any("unknown node type 'bad.unregistered'" in g for g in got)


def test_schema_covers_every_node_type():
    text = str(graph_schema(ENV))
    missing = [t for t in NODE_TYPES if f"'{t}'" not in text]
    assert not missing, missing

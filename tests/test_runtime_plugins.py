"""pluggy as the one extension surface: hooks are called through ``pm.hook``, only marked
implementations run, unknown hook names are reported, and the lifecycle hooks observe both
schedulers (datasette's rule: every hook has a ``test_hook_<name>`` and is documented)."""

from __future__ import annotations

import inspect
import re
import types as pytypes
from pathlib import Path

import pytest
import runtime_testnodes

from facegraph.runtime import NodeError, hookimpl, load_environment
from facegraph.runtime import hookspecs
from facegraph.runtime.batch import BatchScheduler
from facegraph.runtime.events import Events
from facegraph.runtime.graphfile import load_graph_doc
from facegraph.runtime.stream import StreamScheduler
from facegraph.runtime.validate import build_graph

ROOT = Path(__file__).resolve().parent.parent
SPECS = sorted(n for n, f in inspect.getmembers(hookspecs, inspect.isfunction)
               if n.startswith("facegraph_"))


class Observer:
    """Records every lifecycle call (the thread-safe list append is enough here)."""

    def __init__(self, fail=False):
        self.calls, self.fail = [], fail

    @hookimpl
    def facegraph_before_node_run(self, node_id, node_type, mode):
        self.calls.append(("before", node_id, node_type, mode))
        if self.fail:
            raise RuntimeError("observer broken on purpose")

    @hookimpl
    def facegraph_after_node_run(self, node_id, mode, seconds):  # a subset of the arguments
        self.calls.append(("after", node_id, mode, seconds))

    @hookimpl
    def facegraph_on_node_error(self, node_id, node_type, mode, error):
        self.calls.append(("error", node_id, node_type, mode, error))


def _env(*plugins):
    return load_environment(extra_plugins=[("testnodes", runtime_testnodes), *plugins],
                            use_entry_points=False)


def _chain(n=5):
    return {"facegraph": 1, "name": "chain", "nodes": {
        "src": {"type": "test.counter", "params": {"n": n}},
        "scale": {"type": "test.scale", "in": {"x": "src.x"}, "params": {"factor": 2.0}},
        "sum": {"type": "test.sum", "in": {"x": "scale.y"}}}}


def _failing():
    return {"facegraph": 1, "name": "failing", "nodes": {
        "src": {"type": "test.counter", "params": {"n": 5}},
        "boom": {"type": "test.fail", "in": {"x": "src.x"}, "params": {"at_us": 80000}}}}


def _run(env, doc, scheduler, tmp_path, events=None):
    graph = build_graph(load_graph_doc(doc), env)
    cls = BatchScheduler if scheduler == "batch" else StreamScheduler
    return cls(env, events=events or Events(tty=False), cache_dir=tmp_path / "cache").run(graph)


def test_every_hook_is_documented_and_tested():
    guide = (ROOT / "docs" / "plugins.md").read_text()
    tests = "\n".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    for name in SPECS:
        args = ", ".join(inspect.signature(getattr(hookspecs, name)).parameters)
        assert f"{name}({args})" in guide, f"docs/plugins.md does not document {name}({args})"
        assert re.search(rf"def test_hook_{name}(_\w+)?\(", tests), f"no test_hook_{name}"
        assert (getattr(hookspecs, name).__doc__ or "").strip(), f"{name} has no docstring"


def test_only_marked_functions_are_called():
    calls = []
    plugin = pytypes.ModuleType("unmarked_plugin")

    def facegraph_register_nodes(registry):  # not marked @hookimpl: never called
        calls.append("called")

    plugin.facegraph_register_nodes = facegraph_register_nodes
    env = _env(("unmarked", plugin))
    assert calls == [] and "unmarked" in env.plugins and not env.problems


def test_a_marked_function_with_an_unknown_hook_name_is_reported():
    class Typo:
        @hookimpl
        def facegraph_register_node(self, registry):  # missing "s"
            raise AssertionError("never called")

    env = _env(("typo", Typo()))
    assert "typo" not in env.plugins
    assert any("facegraph_register_node" in p.error and "no such hook" in p.error
               for p in env.problems), [str(p) for p in env.problems]


def test_an_argument_the_spec_lacks_is_a_plugin_problem():
    class Wrong:
        @hookimpl
        def facegraph_register_nodes(self, registry, extra):
            raise AssertionError("never called")

    env = _env(("wrong", Wrong()))
    assert "wrong" not in env.plugins and any("extra" in p.error for p in env.problems)


def test_hook_facegraph_register_types():
    class Types:
        @hookimpl
        def facegraph_register_types(self, types):
            types.add("Spectrum", parent="Array", doc="test spectra (T, F)")

    env = _env(("types", Types()))
    assert "Spectrum" in env.types and env.types.is_subtype("Spectrum", "Array")


def test_hook_facegraph_register_nodes():
    env = _env()
    assert env.nodes.provider["test.scale"] == "testnodes"
    module = pytypes.ModuleType("more_nodes")
    exec("from facegraph.runtime import Node, Port\n"
         "class Echo(Node):\n"
         "    '''Pass a stream through.'''\n"
         "    type_name = 'more.echo'\n"
         "    inputs = {'x': Port('Array')}\n"
         "    outputs = {'x': Port('Array')}\n"
         "    def process(self, chunks):\n"
         "        return chunks\n"
         "class Helper:\n"
         "    pass\n", module.__dict__)

    class More:
        @hookimpl
        def facegraph_register_nodes(self, registry):
            registry.add_module(module)  # every Node subclass the module defines

    env = _env(("more", More()))
    assert env.nodes.provider["more.echo"] == "more" and "more" in env.plugins


@pytest.mark.parametrize("scheduler", ["batch", "stream"])
def test_hook_facegraph_before_node_run(scheduler, tmp_path):
    obs = Observer()
    _run(_env(("obs", obs)), _chain(), scheduler, tmp_path)
    before = [c for c in obs.calls if c[0] == "before"]
    assert sorted(c[1] for c in before) == ["scale", "src", "sum"]
    assert {(c[1], c[2]) for c in before} >= {("scale", "test.scale"), ("sum", "test.sum")}
    assert {c[3] for c in before} == {scheduler}
    # a second batch run takes everything from the cache: nothing runs, nothing is observed
    if scheduler == "batch":
        obs.calls.clear()
        _run(_env(("obs", obs)), _chain(), scheduler, tmp_path)
        assert [c for c in obs.calls if c[0] == "before"] == []


@pytest.mark.parametrize("scheduler", ["batch", "stream"])
def test_hook_facegraph_after_node_run(scheduler, tmp_path):
    obs = Observer()
    res = _run(_env(("obs", obs)), _chain(), scheduler, tmp_path)
    after = {c[1]: c for c in obs.calls if c[0] == "after"}
    assert set(after) == {"src", "scale", "sum"}
    assert all(c[2] == scheduler and c[3] >= 0 for c in after.values())
    order = [c[1] for c in obs.calls]
    assert order.index("sum") > order.index("src")  # before and after, in run order
    assert res.values[("sum", "total")] is not None


@pytest.mark.parametrize("scheduler", ["batch", "stream"])
def test_hook_facegraph_on_node_error(scheduler, tmp_path):
    obs = Observer()
    with pytest.raises(NodeError):
        _run(_env(("obs", obs)), _failing(), scheduler, tmp_path)
    errors = [c for c in obs.calls if c[0] == "error"]
    assert len(errors) == 1
    _, node_id, node_type, mode, error = errors[0]
    assert (node_id, node_type, mode) == ("boom", "test.fail", scheduler)
    assert isinstance(error, NodeError) and error.node_id == "boom" and "boom" in str(error)
    assert not [c for c in obs.calls if c[0] == "after" and c[1] == "boom"]


def test_a_failing_observer_is_a_warning_not_a_failed_run(tmp_path):
    events = Events(tty=False)
    res = _run(_env(("obs", Observer(fail=True))), _chain(), "batch", tmp_path, events)
    assert res.values[("sum", "total")] is not None
    warnings = [e["message"] for e in events.log if e["event"] == "warning"]
    assert any("facegraph_before_node_run" in w and "broken on purpose" in w for w in warnings)


def test_no_observer_no_wrapping(tmp_path):
    events = Events(tty=False)
    sched = BatchScheduler(_env(), events=events, cache_dir=tmp_path)
    assert sched.events is events  # zero cost when no plugin observes

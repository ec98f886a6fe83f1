"""Plugin discovery and the node registry.

Plugins are loaded one entry point at a time, so a plugin that fails to import or to register
is reported (which package, what error) and skipped instead of taking the whole program down.

Environment:

``FACEGRAPH_DISABLE_PLUGINS``
    Comma-separated entry-point names (or distribution names) not to load.
``FACEGRAPH_STRICT_PLUGINS``
    When set to ``1``, a broken plugin is fatal (raises :class:`PluginError`).
``FACEGRAPH_PLUGINS``
    Comma-separated extra plugin modules to load without an installed entry point
    (``module`` or ``name=module``), e.g. a plugin under development.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import os
import traceback
from dataclasses import dataclass, field
from typing import Any
from importlib.metadata import entry_points

import pluggy

from . import hookspecs
from .errors import PluginError
from .markers import PROJECT
from .node import Node, Port
from .types import TypeRegistry, register_builtin_types

ENTRY_POINT_GROUP = "facegraph.plugins"


@dataclass
class PluginProblem:
    plugin: str
    distribution: str
    error: str
    detail: str = ""

    def __str__(self):
        return f"plugin {self.plugin!r} (from {self.distribution}) was skipped: {self.error}"


class NodeRegistry:
    """Node types by dotted name, with the plugin that provided each."""

    def __init__(self, types: TypeRegistry):
        self.types = types
        self._nodes: dict[str, type] = {}
        self.provider: dict[str, str] = {}
        self.problems: list = []  # PluginProblem for modules or node types that failed
        self._current_plugin = "?"

    def report_problem(self, where, exc):
        """Record that part of the current plugin (``where``) failed; fatal when strict."""
        problem = PluginProblem(self._current_plugin, where, f"{type(exc).__name__}: {exc}",
                                traceback.format_exc(limit=4))
        if _strict():
            raise PluginError(str(problem) + " (FACEGRAPH_STRICT_PLUGINS is set)") from exc
        self.problems.append(problem)

    def add(self, node_cls):
        """Register a :class:`Node` subclass under its ``type_name``."""
        name = getattr(node_cls, "type_name", "")
        if not (isinstance(node_cls, type) and issubclass(node_cls, Node)):
            raise PluginError(f"{node_cls!r} is not a subclass of facegraph.runtime.Node")
        if not name or "." not in name:
            raise PluginError(f"{node_cls.__name__}: type_name must be a dotted name, got {name!r}")
        for kind, ports in (("input", node_cls.inputs), ("output", node_cls.outputs)):
            for pname, port in ports.items():
                if not isinstance(port, Port):
                    raise PluginError(f"{name}: {kind} {pname!r} is not a Port")
                if port.type not in self.types:
                    raise PluginError(
                        f"{name}: {kind} port {pname!r} has unknown type {port.type!r}")
        if name in self._nodes and self._nodes[name] is not node_cls:
            raise PluginError(
                f"node type {name!r} is provided twice: by {self.provider[name]!r} "
                f"and by {self._current_plugin!r}")
        self._nodes[name] = node_cls
        self.provider[name] = self._current_plugin
        return node_cls

    def add_module(self, *modules):
        """Register every :class:`Node` subclass with a ``type_name`` that ``modules`` define
        (not those they import); a class that fails to register is reported (through
        ``report_problem``) and the others still register."""
        for module in modules:
            for _, obj in inspect.getmembers(module, inspect.isclass):
                if (issubclass(obj, Node) and obj.__module__ == module.__name__
                        and getattr(obj, "type_name", "")):
                    try:
                        self.add(obj)
                    except Exception as exc:
                        self.report_problem(f"{module.__name__}.{obj.__name__}", exc)

    def __contains__(self, name):
        return name in self._nodes

    def __getitem__(self, name):
        return self._nodes[name]

    def get(self, name, default=None):
        return self._nodes.get(name, default)

    def names(self):
        return sorted(self._nodes)

    def closest(self, name, n=3):
        """Registered names closest to ``name`` (for "did you mean ...")."""
        return difflib.get_close_matches(name, self.names(), n=n, cutoff=0.5)


@dataclass
class Environment:
    """Everything the plugins registered: types, node types, migrations, problems."""

    types: TypeRegistry
    nodes: NodeRegistry
    migrations: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)
    plugins: list = field(default_factory=list)  # names loaded
    extra: list = field(default_factory=list)  # (name, module name, folder) of direct plugins

    entry_points: bool = True  # whether the facegraph.plugins entry points were loaded
    hook: Any = None  # pluggy's hook relay: ``env.hook.facegraph_<name>(**kwargs)``

    def spec(self):
        """What another process (a Dask worker) needs to load the same plugins."""
        return {"extra": list(self.extra), "entry_points": self.entry_points}


def _disabled():
    raw = os.environ.get("FACEGRAPH_DISABLE_PLUGINS", "")
    return {s.strip() for s in raw.split(",") if s.strip()}


def _env_plugins():
    out = []
    for item in os.environ.get("FACEGRAPH_PLUGINS", "").split(","):
        item = item.strip()
        if item:
            name, _, mod = item.rpartition("=")
            out.append((name or mod, mod))
    return out


def load_spec(spec) -> Environment:
    """The environment :meth:`Environment.spec` describes (in another process)."""
    import sys
    extra = []
    for name, modname, folder in (spec or {}).get("extra", []):
        if folder and folder not in sys.path:
            sys.path.insert(0, folder)
        extra.append((name, modname))
    known = {m for _, m in _env_plugins()}
    return load_environment(extra_plugins=[e for e in extra if e[1] not in known],
                            use_entry_points=(spec or {}).get("entry_points", True))


def _strict():
    return os.environ.get("FACEGRAPH_STRICT_PLUGINS", "") not in ("", "0", "false", "no")


def load_environment(extra_plugins=(), use_entry_points=True) -> Environment:
    """Discover and load plugins; return the registries they filled.

    Parameters
    ----------
    extra_plugins : iterable of (name, module or object)
        Plugins registered directly (tests, embedding applications).
    use_entry_points : bool
        Load the ``facegraph.plugins`` entry points (the built-in families register this way too).
    """
    pm = pluggy.PluginManager(PROJECT)
    pm.add_hookspecs(hookspecs)
    types = TypeRegistry()
    register_builtin_types(types)
    env = Environment(types=types, nodes=NodeRegistry(types), entry_points=use_entry_points)
    disabled = _disabled()

    candidates = []  # (name, distribution, loader)
    if use_entry_points:
        for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
            dist = getattr(ep.dist, "name", None) or "?"
            if ep.name in disabled or dist in disabled:
                continue
            candidates.append((ep.name, dist, ep.load))
    extra_plugins = list(extra_plugins) + _env_plugins()
    for name, obj in extra_plugins:
        if name in disabled:
            continue
        modname = obj if isinstance(obj, str) else getattr(obj, "__name__", None)
        folder = None
        if not isinstance(obj, str) and getattr(obj, "__file__", None):
            folder = os.path.dirname(os.path.abspath(obj.__file__))
            if "." in modname:  # a package module: the folder holding the top package
                for _ in modname.split(".")[1:]:
                    folder = os.path.dirname(folder)
        if modname:
            env.extra.append((name, modname, folder))
        candidates.append((name, "(registered directly)",
                           (lambda o=obj: importlib.import_module(o) if isinstance(o, str) else o)))

    loaded = []
    for name, dist, loader in candidates:
        try:
            plugin = loader()
            pm.register(plugin, name=name)  # only @hookimpl-marked functions become hooks
            loaded.append((name, dist, plugin))
        except Exception as exc:  # a broken plugin must not take the others down
            _problem(env, name, dist, exc)
    for name, dist, plugin in list(loaded):
        unknown = _unknown_hooks(pm, plugin)
        if unknown:
            _problem(env, name, dist, PluginError(
                f"@hookimpl on {unknown} but facegraph has no such hook(s); known: "
                f"{sorted(h for h in dir(pm.hook) if h.startswith('facegraph_'))}"))
            loaded.remove((name, dist, plugin))
            pm.unregister(plugin)

    # Each stage for every plugin before the next (types first, so nodes may use types from
    # any plugin), and plugin by plugin, so one that raises is reported and unregistered.
    for stage, kwargs in (("facegraph_register_types", {"types": types}),
                          ("facegraph_register_nodes", {"registry": env.nodes}),
                          ("facegraph_migrations", {"migrations": env.migrations})):
        for name, dist, plugin in list(loaded):
            env.nodes._current_plugin = name
            others = [p for n, _, p in loaded if p is not plugin]
            try:
                pm.subset_hook_caller(stage, remove_plugins=others)(**kwargs)
            except Exception as exc:
                _problem(env, name, dist, exc)
                loaded.remove((name, dist, plugin))
                pm.unregister(plugin)
    env.plugins = [n for n, _, _ in loaded]
    env.problems.extend(env.nodes.problems)
    env.hook = pm.hook
    return env


def _unknown_hooks(pm, plugin):
    """Names of ``plugin``'s hook implementations that match no facegraph hook spec."""
    return sorted(caller.name for caller in pm.get_hookcallers(plugin) or []
                  if caller.spec is None)


def _problem(env, name, dist, exc):
    problem = PluginProblem(name, dist, f"{type(exc).__name__}: {exc}",
                            traceback.format_exc(limit=4))
    if _strict():
        raise PluginError(str(problem) + " (FACEGRAPH_STRICT_PLUGINS is set)") from exc
    env.problems.append(problem)


_default_env = None


def default_environment(refresh=False) -> Environment:
    """The process-wide environment from the installed entry points (loaded once)."""
    global _default_env
    if _default_env is None or refresh:
        _default_env = load_environment()
    return _default_env

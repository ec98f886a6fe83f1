"""The hook specifications: facegraph's one extension surface.

A plugin is a module (or object) with functions marked ``@hookimpl`` named after these specs,
advertised through the entry-point group ``facegraph.plugins``::

    [project.entry-points."facegraph.plugins"]
    myplugin = "myplugin.plugin"

The runtime calls every hook through pluggy (``pm.hook.<name>(**kwargs)``): a function that is
not marked ``@hookimpl`` is never called, an implementation may take any subset of a spec's
arguments by name, an argument the spec does not have is an error, and a marked function whose
name matches no spec is reported as a plugin problem. The built-in families register through
these same hooks.

Registration hooks run once per process, plugin by plugin (a plugin that raises is reported
and skipped). Lifecycle hooks observe runs: they are called by both schedulers, from the thread
that runs the node (so possibly concurrently for independent nodes), and an observer that raises
is reported as a warning event, never a failed run.
"""

from .markers import hookspec


@hookspec
def facegraph_register_types(types):
    """Add port types to ``types`` (a :class:`facegraph.runtime.types.TypeRegistry`).

    Called before ``facegraph_register_nodes``, for every plugin, so node types may use types
    that other plugins define. Call ``types.add(name, parent="Any", doc=..., save=..., load=...)``.
    """


@hookspec
def facegraph_register_nodes(registry):
    """Add node types: ``registry.add(NodeClass)`` for one :class:`Node` subclass, or
    ``registry.add_module(module)`` for every one a module defines."""


@hookspec
def facegraph_migrations(migrations):
    """Add graph-file migrations: ``migrations[(from_version, plugin_name)] = fn(graph_dict)``.

    Reserved for plugins whose node types were renamed; the runtime registers its own format
    migrations in :mod:`facegraph.runtime.graphfile`.
    """


@hookspec
def facegraph_before_node_run(node_id, node_type, mode):
    """A node is about to run (``mode``: ``"batch"`` or ``"stream"``).

    Batch: before the node runs (a node whose outputs come from the cache does not run and
    gets no lifecycle call). Stream: before the node's ``setup``, once per run.
    """


@hookspec
def facegraph_after_node_run(node_id, node_type, mode, seconds):
    """A node finished without error after ``seconds`` (wall clock; streaming: from setup to
    ``finish``)."""


@hookspec
def facegraph_on_node_error(node_id, node_type, mode, error):
    """A node failed; ``error`` is the :class:`facegraph.runtime.NodeError` the run reports
    (its message names the node and, when streaming, the packet). Called before the run stops;
    packets skipped under ``on_error: "skip"`` are not node failures and are not reported here.
    """

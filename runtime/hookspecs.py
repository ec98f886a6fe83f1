"""The hook specifications: facegraph's one documented extension surface.

A plugin is a module (or object) with functions marked ``@hookimpl`` named after these specs,
advertised through the entry-point group ``facegraph.plugins``::

    [project.entry-points."facegraph.plugins"]
    myplugin = "myplugin.plugin"

An implementation may take any subset of a spec's arguments, by name.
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
    """Add node types: call ``registry.add(NodeClass)`` for each subclass of ``Node``."""


@hookspec
def facegraph_migrations(migrations):
    """Add graph-file migrations: ``migrations[(from_version, plugin_name)] = fn(graph_dict)``.

    Reserved for plugins whose node types were renamed; the runtime registers its own format
    migrations in :mod:`facegraph.runtime.graphfile`.
    """

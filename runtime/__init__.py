"""facegraph's engine: node API, types, plugins, graphs and schedulers. It knows nothing about faces.

The public surface for plugin authors::

    from facegraph.runtime import Node, Port, Param, Chunk, value, hookimpl, REQUIRED
"""

from .errors import FacegraphError, GraphError, InputError, NodeError, PluginError
from .markers import hookimpl, hookspec
from .node import REQUIRED, Chunk, Node, Param, Port, RunContext, pad_edges, run_node, value
from .plugins import default_environment, load_environment
from .types import TypeRegistry

__all__ = [
    "Chunk", "FacegraphError", "GraphError", "InputError", "Node", "NodeError", "Param",
    "PluginError", "Port", "REQUIRED", "RunContext", "TypeRegistry", "default_environment",
    "hookimpl", "hookspec", "load_environment", "pad_edges", "run_node", "value",
]

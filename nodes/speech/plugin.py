"""Registers the ``speech`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.common import register_face_types
from facegraph.nodes.speech import nodes_linear, nodes_motion, nodes_network, nodes_vtln
from facegraph.runtime import hookimpl


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    for module in (nodes_network, nodes_linear, nodes_motion):
        module.register_types(types)


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_linear, nodes_motion, nodes_network, nodes_vtln)

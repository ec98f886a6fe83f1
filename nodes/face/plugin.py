"""Registers the ``face`` family's node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.common import register_face_types
from facegraph.nodes.face import nodes_face, nodes_live
from facegraph.runtime import hookimpl


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_face)
    registry.add_module(nodes_live)

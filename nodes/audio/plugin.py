"""Registers the ``audio`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.audio import nodes_cca, nodes_features
from facegraph.nodes.common import register_face_types
from facegraph.runtime import hookimpl


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_cca, nodes_features)

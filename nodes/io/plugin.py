"""Registers the ``io`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.common import register_face_types
from facegraph.nodes.io import nodes_draw, nodes_read, nodes_write
from facegraph.runtime import hookimpl
from facegraph.runtime.models import LoadAnyModel, SaveAnyModel


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_draw, nodes_read, nodes_write)
    registry.add(LoadAnyModel)   # the runtime's generic model nodes (port type Model: common)
    registry.add(SaveAnyModel)

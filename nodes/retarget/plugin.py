"""Registers the ``retarget`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.common import register_face_types
from facegraph.nodes.retarget import nodes_retarget, nodes_sources
from facegraph.nodes.retarget.mapping import Retargeting
from facegraph.runtime import hookimpl
from facegraph.runtime.models import model_codec


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    types.add("Retargeting", parent="Model",
              doc="an expression-cloning map from a source AAM to a target AAM "
                  "(facegraph.nodes.retarget.Retargeting)",
              **model_codec(Retargeting))


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_retarget, nodes_sources)

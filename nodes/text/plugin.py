"""Registers the ``text`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.common import register_face_types
from facegraph.nodes.text import nodes_text
from facegraph.nodes.text.unitsel import UnitIndex
from facegraph.runtime import hookimpl
from facegraph.runtime.models import model_codec


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    types.add("UnitIndex", parent="Model",
              doc="unit-selection index: phone instances with contexts, visual similarity",
              **model_codec(UnitIndex))


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_text)

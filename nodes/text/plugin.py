"""Registers the ``text`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.common import register_face_types
from facegraph.nodes.text import nodes_text
from facegraph.runtime import hookimpl


def _save_units(units, folder):
    units.save(folder)


def _load_units(folder):
    from facegraph.nodes.text.unitsel import UnitIndex
    return UnitIndex.load(folder)


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    types.add("UnitIndex", parent="Model",
              doc="unit-selection index: phone instances with contexts, visual similarity",
              save=_save_units, load=_load_units)


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_text)

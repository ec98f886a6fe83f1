"""Registers the ``detect`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.common import register_face_types
from facegraph.nodes.detect import nodes_detect
from facegraph.runtime import hookimpl


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    types.add("Confidence", parent="Array",
              doc="a per-frame detector score, float64 (T,) (NaN where nothing was found)")
    types.add("Boxes", parent="Array", doc="per-frame face boxes x, y, w, h, float64 (T, 4)")


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_detect)

"""Registers the ``speech`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes._discover import register_family
from facegraph.nodes.common import register_face_types
from facegraph.runtime import hookimpl


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    from facegraph.nodes.speech.nodes_network import register_types as _network_types
    _network_types(types)
    from facegraph.nodes.speech.nodes_linear import register_types as _linear_types
    _linear_types(types)
    from facegraph.nodes.speech.nodes_motion import register_types as _motion_types
    _motion_types(types)


@hookimpl
def facegraph_register_nodes(registry):
    register_family(registry, "facegraph.nodes.speech")

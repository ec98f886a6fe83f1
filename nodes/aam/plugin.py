"""Registers the ``aam`` family's port types and node types (entry point ``facegraph.plugins``)."""

from facegraph.nodes.aam import nodes_3d, nodes_aam
from facegraph.nodes.aam.corpus import load_tracks, save_tracks
from facegraph.nodes.aam.model import AAM
from facegraph.nodes.common import register_face_types
from facegraph.runtime import hookimpl
from facegraph.runtime.models import model_codec


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    types.add("AAMModel", parent="Model", doc="an Active Appearance Model (facegraph.nodes.aam.AAM)",
              **model_codec(AAM))
    types.add("CorpusTracks", doc="per-clip AAM tracks: {clip: {params, landmarks, converged, "
              "timestamps_us, residual}}", save=save_tracks, load=load_tracks)


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_3d, nodes_aam)

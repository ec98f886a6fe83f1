"""Registers the ``aam`` family's port types and node types (entry point ``facegraph.plugins``)."""

from pathlib import Path

from facegraph.nodes.aam import nodes_3d, nodes_aam
from facegraph.nodes.common import register_face_types
from facegraph.runtime import hookimpl


def _save_model(aam, folder):
    aam.save(Path(folder) / "aam")


def _load_model(folder):
    from facegraph.nodes.aam.model import AAM
    return AAM.load(Path(folder) / "aam")


def _save_tracks(tracks, folder):
    from facegraph.nodes.aam.corpus import save_tracks
    save_tracks(tracks, Path(folder) / "tracks")


def _load_tracks(folder):
    from facegraph.nodes.aam.corpus import load_tracks
    return load_tracks(Path(folder) / "tracks")


@hookimpl
def facegraph_register_types(types):
    register_face_types(types)
    types.add("AAMModel", parent="Model", doc="an Active Appearance Model (facegraph.nodes.aam.AAM)",
              save=_save_model, load=_load_model)
    types.add("CorpusTracks", doc="per-clip AAM tracks: {clip: {params, landmarks, converged, "
              "timestamps_us, residual}}", save=_save_tracks, load=_load_tracks)


@hookimpl
def facegraph_register_nodes(registry):
    registry.add_module(nodes_3d, nodes_aam)

"""The ``aam`` node family: Active Appearance Models (shape and appearance PCA, piecewise-affine
warps, rendering, project-out inverse-compositional fitting, tracking, bootstrapping).

The library surface (docs/CONTRACTS.md, "aam")::

    from facegraph.nodes.aam import AAM, build_aam, track_corpus, sample_model
"""

from .fit import Fitter, Tracker, track
from .image import detect_faces
from .model import AAM, DEFAULTS, build_aam
from ..geometry import (ReferenceFrame, apply_similarity, fit_similarity, generalized_procrustes,
                        invert_similarity, render_into, similarity_basis)
from .shape import pca

__all__ = [
    "AAM", "DEFAULTS", "Fitter", "ReferenceFrame", "Tracker", "apply_similarity", "build_aam",
    "detect_faces", "fit_similarity", "generalized_procrustes", "invert_similarity", "pca",
    "render_into", "similarity_basis", "track",
]

from .corpus import (bootstrap, build_from_corpus, labelled_frames, load_tracks, sample_model,
                     save_tracks, track_clip, track_corpus)

__all__ += ["bootstrap", "build_from_corpus", "labelled_frames", "load_tracks", "sample_model",
            "save_tracks", "track_clip", "track_corpus"]

"""The ``audio`` node family: framing aligned to video, per-frame features, CCA.

Library surface (usable without the runtime)::

    from facegraph.nodes.audio import frame_audio, clip_features, CCA

Node types (``nodes_features.py``, ``nodes_cca.py``): ``audio.frames``, ``audio.mfcc``,
``audio.lpc``, ``audio.lsf``, ``audio.formants``, ``audio.energy``, ``audio.deltas``,
``audio.cca_analysis``.
"""

from .cca import CCA, correlation_vs_frames, first_canonical_correlation, write_figure5
from .features import (KINDS, AudioFramer, clip_features, deltas, energy, feature_names, formants,
                       frame_audio, frame_features, frame_features_many, frame_times_us, lpc,
                       lpc_to_lsf, lsf, lsf_to_lpc, mfcc, n_video_frames, to_mono)

__all__ = [
    "CCA", "correlation_vs_frames", "first_canonical_correlation", "write_figure5", "KINDS",
    "AudioFramer", "clip_features", "deltas", "energy", "feature_names", "formants", "frame_audio",
    "frame_features", "frame_features_many", "frame_times_us", "lpc", "lpc_to_lsf", "lsf",
    "lsf_to_lpc", "mfcc", "n_video_frames", "to_mono",
]

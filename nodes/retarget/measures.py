"""Measurements on iBUG-68 shapes used by the cloning figures and tests."""

from __future__ import annotations

import numpy as np

__all__ = ["inter_ocular", "mouth_opening", "pearson"]

_EYE_R, _EYE_L = slice(36, 42), slice(42, 48)
_UPPER_INNER, _LOWER_INNER = [61, 62, 63], [67, 66, 65]


def inter_ocular(landmarks):
    """Distance between the eye centres: (..., 68, 2) -> (...,), in the landmarks' units."""
    L = np.asarray(landmarks, float)
    return np.linalg.norm(L[..., _EYE_R, :].mean(-2) - L[..., _EYE_L, :].mean(-2), axis=-1)


def mouth_opening(landmarks):
    """Inner-lip opening over the inter-ocular distance: (..., 68, 2) -> (...,), unitless.

    The mean distance of the three upper inner-lip points (61, 62, 63) from the lower ones
    facing them (67, 66, 65).
    """
    L = np.asarray(landmarks, float)
    gap = np.linalg.norm(L[..., _UPPER_INNER, :] - L[..., _LOWER_INNER, :], axis=-1).mean(-1)
    return gap / inter_ocular(L)


def pearson(a, b):
    """Pearson correlation of two 1-D series (NaN when either is constant)."""
    a, b = np.asarray(a, float).ravel(), np.asarray(b, float).ravel()
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else float("nan")

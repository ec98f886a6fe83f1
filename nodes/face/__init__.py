"""The ``face`` node family: face folders (a person's AAM, neutral still, landmarks, build
report), the one face-name convention every graph uses (``grid_s1``, ``woman``, ``man``,
``fgnet`` or a path), and building a face from one unlabelled recording."""

from .build import BUILD_DEFAULTS, MIN_GOOD, build_face, choose_diverse, heldout_error
from .folder import BUILTIN_FACES, Face, load_face, resolve_face

__all__ = ["BUILD_DEFAULTS", "BUILTIN_FACES", "Face", "MIN_GOOD", "build_face", "choose_diverse",
           "heldout_error", "load_face", "resolve_face"]

"""The ``detect`` node family: automatic 68-point landmarks (face detection + landmark
prediction, with a per-frame confidence), behind :class:`LandmarkDetector` so a plugin can
replace the detector. dlib's 68-point model is for non-commercial use only (iBUG 300-W)."""

from .landmarks import (LICENCE_NOTE, REASONS, DlibDetector, Face, HaarDetector, LandmarkDetector,
                        check_face, detect_landmarks, get_detector, largest_face, predictor_path,
                        shape_error)

__all__ = ["DlibDetector", "Face", "HaarDetector", "LICENCE_NOTE", "LandmarkDetector", "REASONS",
           "check_face", "detect_landmarks", "get_detector", "largest_face", "predictor_path",
           "shape_error"]

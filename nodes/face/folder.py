"""The face folder: one person's face as a model kind of the runtime's model layer, and the one
place where a face named in a graph (a built-in name or a path) becomes a model and a still.

A face folder (``kind: "face"``, written by :func:`facegraph.runtime.models.write_model`, so
every file and field is checksummed and the write is atomic)::

    manifest.json     kind, format version, name, what built it, checksums of every file
    aam/              the person's AAM (an AAM model folder)
    still.png         a neutral still of the person: the frame nearest the mean shape, mouth closed
    still.pts         its 68 landmarks (iBUG .pts, 1-based)
    report.json       how it was built (frames used, detections rejected and why, agreement, ...)
    contact.png       a contact sheet of the frames used and some rejected ones

**The face-name convention** (:func:`resolve_face`, used by every graph through ``face.load``):
``grid_s1`` (GRID speaker 1's sample model), ``woman`` (GRID brbk7n), ``man`` (GRID swiz3n),
``fgnet`` (the FGNET talking face), or a path: a face folder, or a bare AAM model folder (which
has no still of its own). A face is drawn over its own still by default.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from facegraph.nodes.aam import sample_model, AAM
from facegraph.nodes.io.media import read_video
from facegraph.nodes.io.pts import read_pts, write_pts
from facegraph.nodes.retarget.targets import build_target, TARGETS
from facegraph.runtime import InputError
from facegraph.runtime.models import MANIFEST, ModelFolder, read_model, write_model
from facegraph.runtime.paths import data_root as default_root, resolve_input_path

__all__ = ["Face", "BUILTIN_FACES", "resolve_face", "load_face", "FACE_KIND", "FACE_FORMAT"]

FACE_KIND = "face"
FACE_FORMAT = 1

# Built-in faces: how each is built (see resolve_face).
BUILTIN_FACES = {
    "grid_s1": "GRID speaker 1 (the sample model, 40 clips' labels); still: frame 0 of bbaf2n",
    "woman": "GRID brbk7n (grid_others), a woman; still: her clip's first frame",
    "man": "GRID swiz3n (grid_others), a man; still: his clip's first frame",
    "fgnet": "the FGNET talking face, a man; still: the video's first frame",
}
_GRID_S1_STILL = "grid_s1/video/bbaf2n.mpg"


class Face(ModelFolder):
    """A person's face: their AAM, a neutral still and its landmarks, and a build report.

    Attributes
    ----------
    aam : facegraph.nodes.aam.AAM
    still : np.ndarray [shape=(H, W, 3), dtype=uint8] or None   RGB
    neutral : np.ndarray [shape=(68, 2)] or None   the still's landmarks, 0-based pixels
    name : str
    report : dict
    contact : np.ndarray [shape=(h, w, 3), dtype=uint8] or None   the contact sheet, RGB
    source : str   where it came from (a built-in name or the folder)
    """

    model_kind = FACE_KIND
    format_version = FACE_FORMAT

    def __init__(self, aam, still=None, neutral=None, *, name="face", report=None, contact=None,
                 source=""):
        self.aam = aam
        self.still = None if still is None else np.ascontiguousarray(still, dtype=np.uint8)
        self.neutral = None if neutral is None else np.asarray(neutral, dtype=np.float64)
        self.name = str(name)
        self.report = dict(report or {})
        self.contact = contact
        self.source = source or self.name

    def save(self, folder):
        """Write the face folder atomically (checksummed by the model layer)."""
        if self.still is None or self.neutral is None:
            raise InputError(f"{folder}: a face folder needs a still and its landmarks")

        def files(tmp):
            self.aam.save(tmp / "aam")
            _write_png(tmp / "still.png", self.still)
            write_pts(tmp / "still.pts", self.neutral)
            (tmp / "report.json").write_text(json.dumps(self.report, indent=1) + "\n")
            if self.contact is not None:
                _write_png(tmp / "contact.png", self.contact)

        return write_model(folder, FACE_KIND, FACE_FORMAT, files=files,
                           fields={"name": self.name, "n_points": int(self.aam.n_points),
                                   "still_size": list(self.still.shape[:2])},
                           built_by={"module": "facegraph.nodes.face"})

    @classmethod
    def load(cls, folder):
        """Read a face folder; :class:`InputError` naming the file for a missing or changed
        file, a newer format, or another kind of model."""
        folder = Path(folder)
        stored = read_model(folder, FACE_KIND, FACE_FORMAT)
        name = stored.field("name", str)
        for needed in ("aam/manifest.json", "still.png", "still.pts"):
            if needed not in stored.manifest["files"]:
                raise InputError(f"{folder / needed}: missing from the face folder "
                                 f"(not listed in {MANIFEST})")
        still = _decode_png(stored.file_bytes("still.png"), folder / "still.png")
        neutral = read_pts(folder / "still.pts", n_points=None)
        report = {}
        if "report.json" in stored.file_names():
            report = json.loads(stored.file_bytes("report.json"))
        return cls(AAM.load(folder / "aam"), still, neutral, name=name, report=report,
                   source=str(folder))

    def __repr__(self):
        return f"Face({self.name!r}, {self.aam!r}, still={None if self.still is None else self.still.shape})"


def _write_png(path, rgb):
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    Path(path).write_bytes(buf.tobytes())


def _decode_png(data, where):
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{where}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_face(folder):
    """A :class:`Face` from a face folder, or from a bare AAM model folder (no still).

    Anything else (a dense model, a voice map, a folder that is no model) is an
    :class:`InputError` naming the manifest and what it holds.
    """
    folder = Path(folder).expanduser()
    mpath = folder / MANIFEST
    if not folder.is_dir():
        raise InputError(f"{folder}: no face folder here (not a folder)")
    if not mpath.is_file():
        raise InputError(f"{mpath}: missing: {folder} is not a face folder or an AAM model "
                         "folder (build one with graphs/build_face.json)")
    try:
        m = json.loads(mpath.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{mpath}: not valid JSON ({exc})") from None
    kind = m.get("kind") if isinstance(m, dict) else None
    old_format = m.get("format") if isinstance(m, dict) else None
    if kind == FACE_KIND:
        return Face.load(folder)
    if kind == "aam" or old_format == "facegraph.aam":  # a bare AAM (either model layout)
        return Face(AAM.load(folder), name=folder.name, source=str(folder))
    what = kind or old_format or "no known model"
    raise InputError(f"{mpath}: holds {what!r}, not a face folder or an AAM model (a face is "
                     "a folder written by graphs/build_face.json, or an AAM folder)")


def _first_frame(video):
    return read_video(video, stop=1)[0][0]


def resolve_face(spec, *, source=None, data_root=None, base_dir=None, cache=None, augment=True,
                 progress=None):
    """The one resolver of the face-name convention: a built-in name or a path -> :class:`Face`.

    Parameters
    ----------
    spec : str, Path or None
        ``grid_s1`` (also ``None``), ``woman``, ``man``, ``fgnet``, or a face / AAM folder
        (``data:`` paths under the data root; relative paths under ``base_dir``, default the
        working directory).
    source : AAM or None
        For ``woman`` and ``man``: the model whose directions help track their short clip
        (see :func:`facegraph.nodes.retarget.targets.build_target`).
    data_root : path or None
    cache : path or None
        The cache root (``--cache``) the built-in faces are kept in (default:
        :func:`facegraph.runtime.paths.cache_root`).
    augment : bool
        For ``woman`` and ``man``: augment their short clip's labels by tracking it.

    Returns
    -------
    Face
        With ``still`` the person's own frame (``None`` only for a bare AAM folder).
    """
    root = Path(data_root) if data_root else default_root()
    name = "grid_s1" if spec is None else str(spec)
    if name == "grid_s1":
        aam = sample_model(root, cache, with_tracks=False)
        still = _first_frame(root / _GRID_S1_STILL)
        return Face(aam, still, _still_landmarks(aam, still), name=name, source=name)
    if name in BUILTIN_FACES:
        aam = build_target(name, source=source, augment=augment, data_root=root, cache=cache,
                           progress=progress)
        still = _first_frame(root / TARGETS[name]["video"])
        return Face(aam, still, _still_landmarks(aam, still), name=name, source=name)
    path = resolve_input_path(name, base_dir, data_root)
    if not path.exists():
        raise InputError(f"face {name!r}: neither a built-in face ({', '.join(BUILTIN_FACES)}) "
                         f"nor an existing folder (looked for {path})")
    return load_face(path)


def _still_landmarks(aam, still):
    """The landmarks of a built-in face's still: the AAM fitted to it from a detection."""
    res = aam.fit_frame(still)
    return res["landmarks"]

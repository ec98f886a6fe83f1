"""Corpora on disk: the GRID layout, word alignments, sparse landmark sets.

GRID layout (``../shared/data/grid_s1``, ``grid_others``)::

    <root>/video/<clip>.mpg
    <root>/align/<clip>.align            word timings, 1/25000 s units (optional)
    <root>/landmarks/<clip>/<frame>.pts  68 points, 1-based, on some frames (optional)

A folder of videos with one landmark folder (``talking_face``: ``franck.mp4`` and
``landmarks/<frame>.pts``) is read as a one-clip corpus the same way.
"""

from __future__ import annotations

import tempfile
import warnings
from collections import namedtuple
from pathlib import Path

import numpy as np

from facegraph.nodes.common import Clip, Corpus, split_clips
from facegraph.nodes.io.media import read_audio, video_info
from facegraph.nodes.io.pts import read_pts
from facegraph.runtime import InputError
from facegraph.runtime.cache import memo
from facegraph.runtime.parallel import cpu_workers, process_map, task_parts
from facegraph.runtime.paths import resolve_input_path

SOUND_SR = 16000  # the corpus sound's rate: pocketsphinx's model rate, and the prosody's
SOUND_VERSION = 1  # bump when corpus_sound's decoding changes (invalidates caches)
ALIGN_UNITS_PER_S = 25000.0  # GRID .align times: 1000 units = one 40 ms video frame
SILENCE = ("sil", "sp")
VIDEO_EXTENSIONS = (".mpg", ".mpeg", ".mp4", ".avi", ".mov", ".mkv", ".webm")
SPLITS = ("all", "train", "heldout")

AlignedWord = namedtuple("AlignedWord", "word start_s end_s")
AlignedWord.__doc__ = "One word of an alignment: the word and its start and end in seconds."

# GRID's grammar: command color preposition letter digit adverb; a clip name spells it.
_GRID_WORDS = [
    {"b": "bin", "l": "lay", "p": "place", "s": "set"},
    {"b": "blue", "g": "green", "r": "red", "w": "white"},
    {"a": "at", "b": "by", "i": "in", "w": "with"},
    {c: c for c in "abcdefghijklmnopqrstuvxyz"},  # 25 letters: GRID has no w
    {"z": "zero", "1": "one", "2": "two", "3": "three", "4": "four", "5": "five", "6": "six",
     "7": "seven", "8": "eight", "9": "nine"},
    {"a": "again", "n": "now", "p": "please", "s": "soon"},
]


def grid_sentence(name):
    """The sentence a GRID clip name spells (``"brbk7n"`` -> ``"bin red by k seven now"``), or
    ``None`` when the name (its part after the last ``_``) does not follow GRID's grammar."""
    code = name.rsplit("_", 1)[-1].lower()
    if len(code) != 6:
        return None
    words = [table.get(ch) for table, ch in zip(_GRID_WORDS, code)]
    return None if None in words else " ".join(words)


def read_align(path, keep_silence=False):
    """Read a GRID ``.align`` file (``start end word`` per line, times in 1/25000 s).

    Parameters
    ----------
    path : str or Path
    keep_silence : bool
        Keep the ``sil`` and ``sp`` entries.

    Returns
    -------
    list of AlignedWord
        ``(word, start_s, end_s)`` in file order, times in seconds.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{path}: cannot read alignment ({exc.strerror})") from None
    words = []
    last_end = 0.0
    for n, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 3:
            raise InputError(f"{path}:{n}: expected 'start end word', got {line!r}")
        try:
            start, end = float(parts[0]) / ALIGN_UNITS_PER_S, float(parts[1]) / ALIGN_UNITS_PER_S
        except ValueError:
            raise InputError(f"{path}:{n}: start and end must be numbers, got {line!r}") from None
        if not (np.isfinite(start) and np.isfinite(end)) or end < start or start < last_end - 1e-9:
            raise InputError(f"{path}:{n}: times must increase ({line!r})")
        last_end = end
        if keep_silence or parts[2] not in SILENCE:
            words.append(AlignedWord(parts[2], start, end))
    return words


def transcript(words):
    """The words of an alignment (without silences) joined by spaces."""
    return " ".join(w.word for w in words if w.word not in SILENCE)


def _find_align(align_dir, name):
    if align_dir is None:
        return None
    for candidate in (name, name.rsplit("_", 1)[-1]):  # grid_others: id2_vcd_swwp2s -> swwp2s
        p = align_dir / f"{candidate}.align"
        if p.is_file():
            return p
    return None


def _scan(root):
    """Clips of a corpus folder, by name, before any subsetting."""
    video_dir = root / "video" if (root / "video").is_dir() else root
    videos = sorted(p for p in video_dir.iterdir()
                    if p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS)
    if not videos:
        raise InputError(f"{root}: no videos ({', '.join(VIDEO_EXTENSIONS)}) in {video_dir}")
    align_dir = root / "align" if (root / "align").is_dir() else None
    lm_root = root / "landmarks" if (root / "landmarks").is_dir() else None
    # One video beside one flat landmark folder (talking_face): that folder is the clip's.
    flat = lm_root is not None and any(lm_root.glob("*.pts"))
    clips = {}
    for v in videos:
        name = v.stem
        if name in clips:
            raise InputError(f"{root}: two videos are named {name!r}")
        align = _find_align(align_dir, name)
        if align is not None:
            text = transcript(read_align(align))
        else:
            text = grid_sentence(name) or ""
        lm = None
        if lm_root is not None:
            if (lm_root / name).is_dir():
                lm = lm_root / name
            elif flat and len(videos) == 1:
                lm = lm_root
        clips[name] = Clip(name, str(v.resolve()), str(align.resolve()) if align else None,
                           str(lm.resolve()) if lm else None, text)
    return clips


def read_grid_corpus(root, clips=None, count=None, split=None):
    """Read a corpus in the GRID layout.

    Parameters
    ----------
    root : str or Path
        The corpus folder (holding ``video/``, optionally ``align/`` and ``landmarks/``), or a
        folder of videos; ``"data:grid_s1"`` is under the data root.
    clips : list of str or None
        Keep only these clip names (an unknown name is an :class:`InputError`).
    count : int >= 1 or None
        Keep the first ``count`` clips (sorted by name) after the other selections.
    split : {"all", "train", "heldout"} or None
        The shared train/held-out split (:func:`facegraph.nodes.common.split_clips`) computed
        over **all** clips of the folder, so a subset never changes which clips are held out.

    Returns
    -------
    Corpus
        Clips sorted by name; each with ``video``, ``align`` (or ``None``), ``landmarks_dir``
        (or ``None``) and ``transcript`` (the ``.align`` words without ``sil``/``sp``; without
        an ``.align``, the sentence a GRID clip name spells, else ``""``).
    """
    root = resolve_input_path(root) if str(root).startswith("data:") else Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such corpus folder")
    found = _scan(root)
    names = sorted(found)
    if split not in (None,) + SPLITS:
        raise InputError(f"split must be one of {list(SPLITS)}, got {split!r}")
    if split in ("train", "heldout"):
        train, heldout = split_clips(names)
        names = train if split == "train" else heldout
    if clips is not None:
        if isinstance(clips, str):
            clips = [clips]
        unknown = [c for c in clips if c not in found]
        if unknown:
            raise InputError(f"{root}: no clips named {unknown[:5]}"
                             + (f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""))
        wanted = set(clips)
        outside = sorted(wanted - set(names))
        if outside:
            raise InputError(f"{root}: clips {outside[:5]} are not in the {split!r} split")
        names = [n for n in names if n in wanted]
    if count is not None:
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise InputError(f"count must be a positive integer, got {count!r}")
        names = names[:count]
    return Corpus(str(root.resolve()), [found[n] for n in names])


def read_clip_landmarks(clip, n_points=68, image_size="auto"):
    """The sparse landmarks of a clip: frame index -> (n_points, 2) 0-based pixels.

    Parameters
    ----------
    clip : Clip or str or Path
        A corpus clip (its ``landmarks_dir``) or a folder of ``<frame>.pts`` files.
    n_points : int
    image_size : "auto", (height, width) or None
        Points outside the image are an error: ``"auto"`` takes the size from the clip's video
        (no check for a bare folder), ``None`` skips the check.

    Returns
    -------
    dict of int -> np.ndarray [shape=(n_points, 2), dtype=float64]
        Sorted by frame index; empty when the clip has no landmarks.
    """
    if isinstance(clip, Clip):
        folder = clip.landmarks_dir
        if image_size == "auto":
            info = video_info(clip.video)
            image_size = (info["height"], info["width"])
        if folder is None:
            return {}
    else:
        folder = clip
        if image_size == "auto":
            image_size = None
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such landmark folder")
    out = {}
    for p in folder.glob("*.pts"):
        try:
            index = int(p.stem)
        except ValueError:
            raise InputError(f"{p}: landmark files must be named by frame number "
                             f"(e.g. 0015.pts)") from None
        out[index] = read_pts(p, n_points=n_points, image_size=image_size)
    return dict(sorted(out.items()))


def stack_landmarks(landmarks):
    """``(frames, points)`` from a frame -> points dict: int64 (K,) and float64 (K, n, 2)."""
    if not landmarks:
        return np.zeros(0, np.int64), np.zeros((0, 0, 2))
    keys = np.array(sorted(landmarks), dtype=np.int64)
    return keys, np.stack([landmarks[k] for k in keys])


def corpus_sound(corpus, clips=None, *, cache=None, progress=None):
    """The clips' sound as mono float32 samples at :data:`SOUND_SR` (16 kHz), decoded once
    (FFmpeg's resampler) and kept in the runtime's cache (memo, keyed by the clips' files as
    they are on disk): the corpus alignment (``text.align_corpus``) and the motion index
    (``speech.build_motion``) of the same clips read the same samples instead of decoding the
    videos twice.

    Parameters
    ----------
    corpus : Corpus
    clips : list of str or None
        The clips (default: all of the corpus).
    cache : path or None
        The cache root (``--cache``; default :func:`facegraph.runtime.paths.cache_root`).
    progress : callable or None
        ``progress(done, total)`` while decoding.

    Returns
    -------
    dict {clip name: np.ndarray [shape=(n,), dtype=float32]}
    """
    by_name = {c.name: c for c in corpus.clips}
    names = list(by_name) if clips is None else list(clips)
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise InputError(f"corpus {corpus.root}: no clips named {unknown[:5]}")
    files = []
    for n in names:
        try:
            st = Path(by_name[n].video).stat()
        except OSError:
            raise InputError(f"{by_name[n].video}: no such video (clip {n})") from None
        files.append([n, str(by_name[n].video), st.st_size, st.st_mtime_ns])
    key = {"what": "io.corpus_sound", "version": SOUND_VERSION, "sr": SOUND_SR,
           "files": sorted(files)}

    def decode():
        parts = task_parts(names, 30)
        if cpu_workers() <= 1 or len(parts) <= 2:
            out = {}
            for i, n in enumerate(names):
                out[n] = _clip_sound(by_name[n].video)
                if progress is not None:
                    progress(i + 1, len(names))
            return out
        # over the cores: decoding is 12 ms a GRID clip of Python-level work per audio frame,
        # which in the caller's process also held up the threads of the nodes beside it (the
        # first run's sample model; measured: a quarter of both cores idle for its first 4 s)
        with tempfile.TemporaryDirectory(prefix="facegraph-sound-") as tmp:
            tasks = [([[n, str(by_name[n].video)] for n in part], str(Path(tmp) / f"{i:03d}.npz"))
                     for i, part in enumerate(parts)]
            tell = None if progress is None else (
                lambda done, total: progress(sum(len(p) for p in parts[:done]), len(names)))
            paths, messages = process_map(_decode_sound_part, tasks, progress=tell)
            out = {}
            for path in paths:
                with np.load(path, allow_pickle=False) as z:
                    out.update({n: z[n] for n in z.files})
        for message in dict.fromkeys(messages):   # each worker warning once
            warnings.warn(message, stacklevel=3)
        return {n: out[n] for n in names}

    return memo(key, decode, root=cache)


def _clip_sound(video):
    """One clip's sound as :data:`SOUND_SR` mono float32 samples (what corpus_sound keeps)."""
    return read_audio(video, sr=SOUND_SR, mono=True).mono()


def _decode_sound_part(videos, out_path):
    """Worker task of :func:`corpus_sound`: :func:`_clip_sound` of ``videos`` (``[clip, video
    path]`` pairs), written to the ``.npz`` file ``out_path``."""
    np.savez(out_path, **{n: _clip_sound(v) for n, v in videos})
    return out_path

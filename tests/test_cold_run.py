"""What the first run does and does not do: the sample model tracks the training clips first
and the held-out ones only when asked for; the unit index keeps the held-out clips out by the
corpus's own split, not by re-splitting whatever clips it was given."""

from __future__ import annotations

import os

import numpy as np
import pytest

from facegraph.nodes.aam.corpus import sample_model
from facegraph.nodes.common import split_clips
from facegraph.nodes.io.corpus import read_grid_corpus
from facegraph.nodes.text.nodes_text import AlignCorpus, BuildUnits
from facegraph.runtime import run_node


def _small_grid(grid_s1, root, n):
    """A data root whose grid_s1 holds the first ``n`` clips of the real one (symlinks)."""
    names = read_grid_corpus(grid_s1).names()[:n]
    for sub, suffix in (("video", ".mpg"), ("align", ".align"), ("landmarks", "")):
        (root / "grid_s1" / sub).mkdir(parents=True)
        for c in names:
            if (grid_s1 / sub / f"{c}{suffix}").exists():
                os.symlink(grid_s1 / sub / f"{c}{suffix}", root / "grid_s1" / sub / f"{c}{suffix}")
    return names


@pytest.mark.slow
def test_sample_model_tracks_held_out_clips_only_when_asked(grid_s1, tmp_path):
    names = _small_grid(grid_s1, tmp_path / "data", 12)
    train, held = split_clips(names)
    cache = tmp_path / "cache"
    aam, tracks = sample_model(tmp_path / "data", cache, n_train=4, clips="train")
    assert list(tracks) == train and len(held) == 1
    entries = {p.parent for p in (cache / "memo").rglob("key.json")}
    aam2, every = sample_model(tmp_path / "data", cache, n_train=4)   # clips="all"
    assert list(every) == names   # corpus order, the held-out clips tracked now
    assert len({p.parent for p in (cache / "memo").rglob("key.json")} - entries) == 1
    for c in train:               # the training clips' tracks came from the cache
        np.testing.assert_array_equal(every[c]["landmarks"], tracks[c]["landmarks"])
    for c in held:
        assert every[c]["landmarks"].shape == (75, 68, 2) and every[c]["converged"].mean() > 0.5
    np.testing.assert_array_equal(aam2.shape_modes, aam.shape_modes)
    alone = sample_model(tmp_path / "data", cache, n_train=4, with_tracks=False)
    np.testing.assert_array_equal(alone.shape_modes, aam.shape_modes)


def test_unit_index_keeps_out_the_corpus_held_out_clips_not_a_resplit(grid_s1, grid_aam,
                                                                       grid_tracks):
    """Tracks of training clips only (as text_to_face's aam.sample gives) + the alignment of
    text.align_corpus naming the corpus's held-out clips: every training clip is indexed (a
    re-split of the 12 tracked clips would drop one of them), a held-out clip never."""
    train, corpus_held = split_clips(read_grid_corpus(grid_s1).names())
    alignment = run_node(AlignCorpus, {"split": "train", "count": 12})["alignment"]
    assert alignment["heldout"] == corpus_held          # of the whole corpus, not of the 12
    held = run_node(AlignCorpus, {"split": "heldout", "count": 2})["alignment"]
    assert set(held["clips"]) == set(corpus_held[:2])
    indexed = set(alignment["clips"])
    assert len(indexed) >= 10 and indexed <= set(train[:12])
    only_train = {c: grid_tracks[c] for c in train[:12]}
    out = run_node(BuildUnits, {}, {"model": grid_aam, "tracks": only_train,
                                    "alignment": alignment})
    assert set(out["units"].clip_names_) == indexed
    both = {**alignment, "clips": {**alignment["clips"], **held["clips"]}}
    tracks = {**only_train, **{c: grid_tracks[c] for c in corpus_held[:2]}}
    out = run_node(BuildUnits, {}, {"model": grid_aam, "tracks": tracks, "alignment": both})
    assert set(out["units"].clip_names_) == indexed     # the held-out clips stay out
    out = run_node(BuildUnits, {"split": "all"}, {"model": grid_aam, "tracks": tracks,
                                                  "alignment": both})
    assert set(out["units"].clip_names_) == indexed | set(corpus_held[:2])


def test_folder_digest_is_os_walks_and_sees_nested_changes(tmp_path):
    """runtime.cache.path_digest of a folder: the relative names, sizes and mtimes in os.walk's
    top-down order (so digests made before the scandir rewrite still match), links to folders
    not followed; a nested file's change changes it."""
    import hashlib
    from pathlib import Path

    from facegraph.runtime import cache

    root = tmp_path / "data"
    (root / "b" / "deep").mkdir(parents=True)
    (root / "a").mkdir()
    for rel, text in (("z.txt", "1"), ("b/x.txt", "22"), ("b/deep/y.txt", "333"),
                      ("a/w.txt", "4444")):
        (root / rel).write_text(text)
    (root / "link").symlink_to(root / "b", target_is_directory=True)

    def walk_digest(p):
        h = hashlib.sha256()
        for r, dirs, files in os.walk(p):
            dirs.sort()
            for name in sorted(files):
                st = Path(r, name).stat()
                h.update(f"{Path(r, name).relative_to(p)}\0{st.st_size}\0{st.st_mtime_ns}\n"
                         .encode())
        return "dir:" + h.hexdigest()

    cache._digest_memo.clear()
    first = cache.path_digest(root)
    assert first == walk_digest(root)
    (root / "b" / "deep" / "y.txt").write_text("changed")
    cache._digest_memo.clear()
    again = cache.path_digest(root)
    assert again != first and again == walk_digest(root)

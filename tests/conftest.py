"""Shared fixtures. Every test reads the real sample data from the data root."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from facegraph.runtime.paths import data_root as _data_root


@pytest.fixture(scope="session")
def data_root() -> Path:
    root = _data_root()
    assert (root / "grid_s1" / "video").is_dir(), f"sample data not found at {root}"
    return root


@pytest.fixture(scope="session")
def grid_s1(data_root) -> Path:
    return data_root / "grid_s1"


# --- aam (issue 3): a small GRID s1 model and its tracks, built once per test session --------
GRID_AAM_TRAIN_CLIPS = 40    # sparse labels of the first 40 training clips (~200 frames)
GRID_TRACKS_TRAIN_CLIPS = 24  # tracked: the first 24 training clips ...
GRID_TRACKS_HELDOUT_CLIPS = 6  # ... and the first 6 held-out clips


@pytest.fixture(scope="session")
def grid_corpus(grid_s1):
    from facegraph.nodes.io.corpus import read_grid_corpus
    return read_grid_corpus(grid_s1)


@pytest.fixture(scope="session")
def grid_aam(grid_corpus, tmp_path_factory):
    """An AAM from the sparse labels of the first 40 GRID s1 training clips (split_clips),
    saved to and loaded back from a session tmp folder."""
    from facegraph.nodes.aam import AAM, build_from_corpus
    from facegraph.nodes.common import split_clips
    train, _ = split_clips(grid_corpus.names())
    folder = tmp_path_factory.mktemp("grid_aam") / "model"
    build_from_corpus(grid_corpus, train[:GRID_AAM_TRAIN_CLIPS]).save(folder)
    return AAM.load(folder)


@pytest.fixture(scope="session")
def grid_tracks(grid_aam, grid_corpus, tmp_path_factory):
    """``{clip: ClipTrack}``: grid_aam's tracks of every frame of the first 24 training clips
    and the first 6 held-out clips (CorpusTracks codec round trip through a tmp folder)."""
    from facegraph.nodes.aam import load_tracks, save_tracks, track_corpus
    from facegraph.nodes.common import split_clips
    train, held = split_clips(grid_corpus.names())
    clips = train[:GRID_TRACKS_TRAIN_CLIPS] + held[:GRID_TRACKS_HELDOUT_CLIPS]
    folder = tmp_path_factory.mktemp("grid_tracks") / "tracks"
    save_tracks(track_corpus(grid_aam, grid_corpus, clips), folder)
    return load_tracks(folder)


@pytest.fixture(scope="session")
def motion_setup(grid_aam, grid_tracks, grid_s1):
    """``(MotionIndex, {clip: (mono 16 kHz samples, 16000)}, train, held)``: the head-motion
    index (speech.build_motion's) of grid_tracks' training clips."""
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.io.media import read_audio
    from facegraph.nodes.speech.motion import MotionIndex
    train, held = split_clips(sorted(p.stem for p in (grid_s1 / "video").glob("*.mpg")))
    train = [c for c in train if c in grid_tracks]
    held = [c for c in held if c in grid_tracks]
    audio = {c: (read_audio(grid_s1 / "video" / f"{c}.mpg", sr=16000, mono=True).mono(), 16000)
             for c in train + held}
    t = grid_tracks
    index = MotionIndex().fit({c: t[c]["params"] for c in train},
                              {c: t[c]["landmarks"] for c in train},
                              {c: audio[c] for c in train}, n_shape=grid_aam.n_shape)
    return index, audio, train, held


@pytest.fixture(scope="session")
def grid_aam_folder(grid_aam, tmp_path_factory):
    """``grid_aam`` saved as a model folder, for graphs that take ``--set model=...``."""
    folder = tmp_path_factory.mktemp("grid_aam_folder") / "aam"
    grid_aam.save(folder)
    return folder


@pytest.fixture
def cli(monkeypatch, tmp_path):
    """``facegraph`` in-process: ``cli("run", graph, "--set", ...)`` returns the exit code; the
    working directory and the cache are the test's tmp folder."""
    from facegraph.runtime.cli import main
    monkeypatch.setenv("FACEGRAPH_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)

    def call(*args):
        return main([str(a) for a in args] + ["--quiet"])
    return call


# --- plugins: the example plugin package, really built and installed (docs/plugins.md) --------
@pytest.fixture(scope="session")
def plugin_site(tmp_path_factory):
    """The example plugin package, pip-installed (built from a copy) into a private folder."""
    tmp = tmp_path_factory.mktemp("plugin")
    src = tmp / "src"
    root = Path(__file__).resolve().parents[1]
    shutil.copytree(root / "examples" / "facegraph-example-plugin", src,
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    site = tmp / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                        "--target", str(site), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert list(site.glob("facegraph_example_plugin-*.dist-info"))
    return site


@pytest.fixture
def procs():
    """The subprocesses a test starts (append them): killed at the end whatever happened."""
    started = []
    yield started
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=60)

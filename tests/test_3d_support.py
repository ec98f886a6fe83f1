"""Shared, cached inputs for the 3D tests (no tests here): the dense 2D+3D model of the
session's ``grid_aam`` (tests/conftest.py), from NRSfM on the sparse labels of the training
clips with the generic-face prior, and a virtual X display."""

from __future__ import annotations

import functools
import os
import shutil
import signal
import subprocess
import time

import numpy as np

from facegraph.runtime.paths import data_root


@functools.lru_cache(maxsize=None)
def grid_corpus():
    from facegraph.nodes.io.corpus import read_grid_corpus
    return read_grid_corpus(data_root() / "grid_s1")


@functools.lru_cache(maxsize=None)
def train_shapes():
    """Sparse labels (N, 68, 2) of the training clips."""
    from facegraph.nodes.aam.nodes_3d import shapes_from_corpus
    return shapes_from_corpus(grid_corpus(), "train")


@functools.lru_cache(maxsize=None)
def small_basis():
    from facegraph.nodes.aam.nrsfm import NRSfM
    X = train_shapes()
    X = X[np.linspace(0, len(X) - 1, 150).round().astype(int)]
    return NRSfM(n_modes=3, prior="regularise").fit(X)


_DENSE = {}


def dense_for(aam):
    """The dense 2D+3D model of ``aam`` (the session's ``grid_aam``) from :func:`small_basis`,
    built once per AAM."""
    from facegraph.nodes.aam.dense import DenseAAM
    if id(aam) not in _DENSE:
        basis = small_basis()
        p = aam.params_from_landmarks(basis.x2d_)[:, 4:4 + aam.n_shape]
        _DENSE[id(aam)] = (aam, DenseAAM.build(aam, basis, shape_params=p, coefs=basis.coefs_))
    return _DENSE[id(aam)][1]


def mean_params(aam):
    """(1, n_params): the mean face at the default similarity."""
    P = np.zeros((1, aam.n_params))
    P[0, :4] = aam.default_similarity
    return P


class Xvfb:
    """A virtual X display for window tests: ``with Xvfb() as display: ...`` sets DISPLAY."""

    def __init__(self, size=(1024, 768)):
        self.size = size
        self.proc = None
        self.old = None

    def __enter__(self):
        exe = shutil.which("Xvfb")
        if exe is None:
            raise RuntimeError("Xvfb is not installed (apt-get install -y xvfb)")
        for number in range(90, 130):
            if os.path.exists(f"/tmp/.X{number}-lock"):
                continue
            self.proc = subprocess.Popen(
                [exe, f":{number}", "-screen", "0", f"{self.size[0]}x{self.size[1]}x24",
                 "-nolisten", "tcp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(50):
                if os.path.exists(f"/tmp/.X11-unix/X{number}") or self.proc.poll() is not None:
                    break
                time.sleep(0.1)
            if self.proc.poll() is None:
                self.old = os.environ.get("DISPLAY")
                os.environ["DISPLAY"] = f":{number}"
                return f":{number}"
        raise RuntimeError("could not start Xvfb")

    def __exit__(self, *exc):
        if self.old is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = self.old
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()

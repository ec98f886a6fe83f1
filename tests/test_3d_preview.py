"""The interactive preview opens a real window (under Xvfb), plays frames, and shows a face."""

from __future__ import annotations

import time

import numpy as np
import pytest

from facegraph.runtime import Chunk, InputError, run_node


@pytest.fixture(scope="module")
def display():
    from test_3d_support import Xvfb
    with Xvfb() as d:
        yield d


@pytest.fixture(scope="module")
def grid(grid_aam):
    from test_3d_support import dense_for, train_shapes
    return grid_aam, dense_for(grid_aam), grid_aam.params_from_landmarks(train_shapes()[:30])


def _skin_fraction(img):
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return ((r > 80) & (r > g) & (g > b)).mean()


def test_window_plays_frames_and_shows_a_face(display, grid):
    from facegraph.nodes.render.preview import PreviewWindow

    aam, dense, params = grid
    w = PreviewWindow(dense, aam, size=(360, 480), fps=100.0)
    try:
        w.open()
        assert type(w.renderer.plotter.ren_win).__name__ == "vtkXOpenGLRenderWindow"
        w.push(params[:10])
        w.push(params[10:])
        w.run(until_drained=True, duration=20)
        assert len(w.frames) == 30 and w.index == 29
        shot = w.screenshot()
        assert shot.shape == (360, 480, 3)
        assert len(np.unique(shot.reshape(-1, 3), axis=0)) > 100   # not all one colour
        assert _skin_fraction(shot) > 0.05                         # face-coloured pixels
        # pause, scrub back to the first frame, move the first shape slider by 3 sd
        w.toggle()
        assert not w.playing
        w._scrub_callback(0)
        w.step()
        first = w.screenshot()
        w._offset_callback(4)(3.0)
        w.step()
        moved = w.screenshot()
        assert w.index == 0 and np.abs(first.astype(int) - moved).sum() > 0
        with pytest.raises(InputError, match="columns"):
            w.push(np.zeros((1, 3)))
        # the window manager's close button (the interactor's exit callback) ends the loop
        w.renderer.plotter.iren.interactor.ExitCallback()
        assert w.step() is False and w.closed
    finally:
        w.close()


def test_preview_node_follows_a_stream(display, grid):
    from facegraph.nodes.render.nodes_3d import Preview

    aam, dense, params = grid
    t0 = time.perf_counter()
    out = run_node(Preview, {"wait": False, "fps": 100.0, "width": 320, "height": 240,
                             "pose": "follow"},
                   {"params": Chunk(params, np.arange(len(params)) * 40000), "model": aam,
                    "dense": dense.to_dict()})
    assert out["path"] is None
    assert time.perf_counter() - t0 < 60


def test_no_display_is_a_clear_error(grid, monkeypatch):
    from facegraph.nodes.render.preview import PreviewWindow

    aam, dense, _ = grid
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(InputError, match="DISPLAY is not set.*--set offscreen=true"):
        PreviewWindow(dense, aam).open()

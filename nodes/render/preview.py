"""An interactive pyvista window that plays AAM parameter frames through a dense 2D+3D model.

Rotate and zoom with the mouse (VTK's trackball camera), ``space`` or the play button toggles
play/pause, one slider per leading shape and appearance parameter adds an offset (in standard
deviations of that parameter) to whatever frame is shown, and a frame scrubber jumps to any
frame received so far (dragging it pauses playback).

The window follows a running stream graph: :meth:`PreviewWindow.push` (thread-safe, any thread)
queues parameter rows; the window's own loop (:meth:`PreviewWindow.run`, or
:meth:`PreviewWindow.start` for a background thread) drains the queue. Every VTK call happens
in the thread that opened the window.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time

import numpy as np

from facegraph.runtime import InputError

from .mesh3d import AppearanceTexture, MeshRenderer, dense_vertices, head_poses, posed

NO_DISPLAY = ("no display to open the preview window on ({why}); run it on a desktop "
              "session (or under xvfb-run), or render offscreen instead: "
              "--set offscreen=true writes the frames to an MP4 file")


def check_display():
    """Raise :class:`InputError` (suggesting offscreen mode) when no window can be opened."""
    if sys.platform.startswith("linux"):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise InputError(NO_DISPLAY.format(why="DISPLAY is not set"))


class PreviewWindow:
    """A preview window for a dense model.

    Parameters
    ----------
    dense : DenseAAM
    aam : facegraph.nodes.aam.AAM
    size : (H, W)
    style : {"textured", "flat", "toon"}
    fps : float
        Playback rate.
    n_shape_sliders, n_app_sliders : int
        Sliders for the leading shape and appearance parameters (+-3 sd).
    loop : bool
        Start again at the first frame after the last (when not following a stream).
    pose : {"front", "follow"}
        Keep the face frontal, or turn it as the tracked head turns
        (:func:`facegraph.nodes.render.mesh3d.head_poses`).
    title : str
    """

    def __init__(self, dense, aam, *, size=(480, 640), style="textured", fps=25.0,
                 n_shape_sliders=3, n_app_sliders=2, loop=True, pose="front",
                 title="facegraph preview"):
        self.dense, self.aam = dense, aam
        self.size = size
        self.style = style
        self.fps = float(fps)
        self.n_shape_sliders = int(min(n_shape_sliders, aam.n_shape))
        self.n_app_sliders = int(min(n_app_sliders, aam.n_app))
        self.loop = loop
        if pose not in ("front", "follow"):
            raise InputError(f"preview: pose must be 'front' or 'follow', got {pose!r}")
        self.pose = pose
        self.title = title
        self._queue = queue.Queue()
        self.frames = np.zeros((0, int(aam.n_params)))
        self.index = 0
        self.playing = True
        self.offsets = np.zeros(int(aam.n_params))
        self.renderer = None
        self._thread = None
        self._closed = threading.Event()
        self._opened = threading.Event()
        self._error = None
        self._texture = AppearanceTexture(aam, pad=dense.uv_pad)
        self._last_tick = None
        self._shown = None

    # -- feeding (any thread) ----------------------------------------------------------------
    def push(self, params):
        """Queue parameter rows (T, n_params) or one row (n_params,)."""
        p = np.atleast_2d(np.asarray(params, float))
        if p.shape[1] != self.frames.shape[1]:
            raise InputError(f"preview: parameter rows have {p.shape[1]} columns, the model "
                             f"{self.frames.shape[1]}")
        self._queue.put(p)

    @property
    def closed(self):
        return self._closed.is_set()

    # -- the window (its own thread) ---------------------------------------------------------
    def open(self):
        """Create the window and its widgets (in the calling thread)."""
        check_display()
        self.renderer = MeshRenderer(self.dense.triangles, self.dense.uv, size=self.size,
                                     style=self.style, off_screen=False)
        row = np.zeros(self.frames.shape[1])
        row[:4] = np.asarray(getattr(self.aam, "default_similarity", np.zeros(4)))[:4]
        self.renderer.update(*self._geometry(row))
        pl = self.renderer.plotter
        pl.title = self.title
        pl.add_key_event("space", self.toggle)
        pl.add_checkbox_button_widget(lambda on: self.set_playing(on), value=True,
                                      position=(10, 10), size=30, color_on="green",
                                      color_off="grey")
        pl.add_text("play", position=(45, 14), font_size=9)
        ns, na = self.n_shape_sliders, self.n_app_sliders
        n = ns + na
        for k in range(n):
            col = 4 + k if k < ns else 4 + self.aam.n_shape + (k - ns)
            name = f"p{k + 1}" if k < ns else f"lambda{k - ns + 1}"
            y = 0.92 - 0.12 * k
            pl.add_slider_widget(self._offset_callback(col), rng=(-3.0, 3.0), value=0.0,
                                 title=name, pointa=(0.76, y), pointb=(0.98, y),
                                 style="modern", fmt="%.1f", title_height=0.02,
                                 interaction_event="always")
        self._scrub = pl.add_slider_widget(self._scrub_callback, rng=(0, 1), value=0,
                                           title="frame", pointa=(0.15, 0.06),
                                           pointb=(0.70, 0.06), style="modern", fmt="%.0f",
                                           interaction_event="always")
        pl.show(interactive_update=True, auto_close=False)
        self._opened.set()
        return self

    def _offset_callback(self, col):
        sd_all = np.concatenate([np.asarray(self.aam.shape_sd, float),
                                 np.asarray(self.aam.app_sd, float)])
        sd = float(sd_all[col - 4])

        def cb(value):
            self.offsets[col] = value * sd
            self._shown = None
        return cb

    def _scrub_callback(self, value):
        i = int(round(value))
        if i != self.index and len(self.frames):
            self.index = min(max(i, 0), len(self.frames) - 1)
            self.playing = False
            self._shown = None

    def toggle(self):
        self.set_playing(not self.playing)

    def set_playing(self, on):
        self.playing = bool(on)
        self._last_tick = time.perf_counter()

    def _geometry(self, row):
        verts = dense_vertices(self.dense, self.aam, row[None])[0]
        if self.pose == "follow":
            verts = posed(verts, head_poses(self.dense, self.aam, row[None], verts[None])[0])
        lam = row[4 + self.aam.n_shape:]
        return verts, self._texture(lam)

    def _drain(self):
        got = []
        while True:
            try:
                got.append(self._queue.get_nowait())
            except queue.Empty:
                break
        if got:
            self.frames = np.concatenate([self.frames] + got)
            rep = self._scrub.GetRepresentation()
            rep.SetMaximumValue(max(len(self.frames) - 1, 1))

    def step(self):
        """Drain the queue, advance playback by the elapsed time, render, handle events.

        Returns False once the window has been closed.
        """
        pl = self.renderer.plotter if self.renderer else None
        if pl is None or pl.render_window is None or self.closed:
            self._closed.set()
            return False
        self._drain()
        now = time.perf_counter()
        if self._last_tick is None:
            self._last_tick = now
        if self.playing and len(self.frames):
            adv = int((now - self._last_tick) * self.fps)
            if adv:
                self._last_tick += adv / self.fps
                nxt = self.index + adv
                if nxt >= len(self.frames):
                    nxt = (nxt % len(self.frames)) if self.loop and self._queue.empty() and \
                        self._follow_done else len(self.frames) - 1
                self.index = nxt
                self._scrub.GetRepresentation().SetValue(self.index)
        else:
            self._last_tick = now
        if len(self.frames) and self._shown != (self.index, self.offsets.tobytes()):
            row = self.frames[self.index] + self.offsets
            self.renderer.update(*self._geometry(row))
            self._shown = (self.index, self.offsets.tobytes())
        pl.update(1, force_redraw=True)
        # the window manager's close button ends the interactor (ExitCallback -> Done)
        iren = getattr(pl.iren, "interactor", None) if pl.iren is not None else None
        done = bool(iren.GetDone()) if iren is not None and hasattr(iren, "GetDone") else False
        if done or pl.render_window is None or getattr(pl, "_closed", False):
            self._closed.set()
            return False
        return True

    _follow_done = True  # set to False while a stream still feeds the window
    _exit_when_drained = False

    def run(self, *, duration=None, until_drained=False):
        """Run the window loop until it is closed (or ``duration`` seconds pass, or, with
        ``until_drained``, every queued frame has been shown once)."""
        t0 = time.perf_counter()
        period = 1.0 / max(self.fps, 1.0)
        while self.step():
            if duration is not None and time.perf_counter() - t0 > duration:
                break
            if (until_drained or self._exit_when_drained) and self._queue.empty() and \
                    self._follow_done and self.index >= len(self.frames) - 1:
                break
            time.sleep(period / 4)

    def screenshot(self):
        """The window's current image (H, W, 3) uint8, widgets included."""
        return self.renderer.plotter.screenshot(return_img=True)

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self._closed.set()

    # -- a background thread ----------------------------------------------------------------
    def start(self):
        """Open the window and run its loop in a daemon thread; returns once it is open (or
        raises what opening raised)."""
        check_display()

        def main():
            try:
                self.open()
                self.run()
            except Exception as exc:  # reported to the caller through wait()/start()
                self._error = exc
                self._opened.set()
            finally:
                self.close()

        self._follow_done = False
        self._thread = threading.Thread(target=main, name="facegraph-preview", daemon=True)
        self._thread.start()
        self._opened.wait(30)
        if self._error is not None:
            raise self._error
        return self

    def end_of_stream(self):
        """No more frames will be pushed (playback may loop from now on)."""
        self._follow_done = True

    def play_out(self, timeout=None):
        """End of stream: let the window's thread show the remaining frames, then close."""
        self._exit_when_drained = True
        self.end_of_stream()
        self.wait(timeout)

    def wait(self, timeout=None):
        """Wait for the window's thread to end (the user closed the window)."""
        if self._thread is not None:
            self._thread.join(timeout)
        if self._error is not None:
            raise self._error

    def stop(self):
        """Ask the window's thread to close the window and wait for it."""
        self._closed.set()
        self.wait(10)

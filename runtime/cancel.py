"""Cancellation: Ctrl-C and SIGTERM reach running nodes through their context.

A run owns a :class:`Cancellation`: two flags that every :class:`~facegraph.runtime.RunContext`
of the run shares. ``stopping`` asks for a graceful end (a streaming run's sources stop and the
graph drains: files are finished with what arrived); ``cancelled`` asks everything to leave now
and write nothing. Long node loops (tracking, building, training, encoding) see it through
``ctx.progress(...)``, which raises :class:`~facegraph.runtime.errors.Cancelled` once the run is
cancelled, or through ``ctx.cancelled`` / ``ctx.check_cancelled()``.

The schedulers install the signal handlers (main thread only) with :meth:`Cancellation.signals`.
"""

from __future__ import annotations

import contextlib
import signal
import threading

from .errors import Cancelled

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Cancellation:
    """The stop and cancel flags of one run, and the signals that set them."""

    def __init__(self):
        self.stop = threading.Event()
        self.cancel = threading.Event()
        self.signals_seen = 0

    def check(self, what="the run"):
        """Raise :class:`Cancelled` when the run is cancelled."""
        if self.cancel.is_set():
            raise Cancelled(f"{what}: cancelled")

    def clear(self):
        self.stop.clear()
        self.cancel.clear()
        self.signals_seen = 0

    @contextlib.contextmanager
    def signals(self, on_signal):
        """Within the block, SIGINT and SIGTERM call ``on_signal(count)`` (1 for the first
        signal, 2 for the second, ...) instead of raising KeyboardInterrupt half-way through
        the scheduler's own code. Outside the main thread it does nothing."""
        previous = {}
        if threading.current_thread() is threading.main_thread():
            def handler(signum, frame):
                self.signals_seen += 1
                on_signal(self.signals_seen)
            for s in SIGNALS:
                try:
                    previous[s] = signal.signal(s, handler)
                except ValueError:  # not the main interpreter
                    pass
        try:
            yield self
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

"""Run events: JSON lines for programs (``--events FILE``), progress lines on a terminal.

Every scheduler reports through one :class:`Events` object by calling ``emit(name, **fields)``.
Event names: ``run_start``, ``node_start``, ``node_done`` (``cached``: true/false, ``seconds``),
``progress`` (``done``, ``total``, ``what``; from ``ctx.progress``), ``warning``, ``drop``
(streaming: a packet the flow limiter dropped), ``error``, ``item_done`` (mapped runs),
``run_done``. Each line also has ``event`` (the name) and ``t`` (seconds since the epoch).

:func:`observed` wraps a scheduler's events so that plugins' lifecycle hooks
(``facegraph_before_node_run``, ``facegraph_after_node_run``, ``facegraph_on_node_error``) see
the same node events.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

from .errors import NodeError


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    return str(v)


class Events:
    """Event sink: writes JSON lines to ``path`` (if given), progress to ``stream``, and keeps
    the events in ``log`` (``keep=True``) for tests and summaries. Thread-safe.

    ``tty=None`` (the default) shows progress bars when ``stream`` is a terminal, and otherwise
    (a log file, a pipe, CI) one plain line per stage of long work (when a node's progress
    ``what`` changes) and per finished node; ``tty=True`` forces the bars, ``tty=False`` shows
    nothing."""

    def __init__(self, path=None, stream=None, tty=None, keep=True, listeners=()):
        self.stream = stream if stream is not None else sys.stderr
        isatty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.tty = isatty if tty is None else bool(tty)
        self.lines = tty is None and not isatty   # plain lines instead of bars
        self._stage = {}
        try:
            self._file = open(path, "a", encoding="utf-8") if path else None
        except OSError as exc:
            from .errors import InputError
            raise InputError(f"cannot write the events file {path}: {exc.strerror}") from None
        self._lock = threading.Lock()
        self.keep = keep
        self.log = []
        self.listeners = list(listeners)
        self._drops = {}
        self._bar_open = False

    def emit(self, name, **fields):
        rec = {"event": name, "t": round(time.time(), 6), **_jsonable(fields)}
        with self._lock:
            if self.keep:
                self.log.append(rec)
            if self._file is not None:
                self._file.write(json.dumps(rec) + "\n")
                self._file.flush()
            if self.tty:
                self._show(rec)
            elif self.lines:
                self._show_line(rec)
        for fn in self.listeners:
            fn(rec)
        return rec

    # --- terminal display --------------------------------------------------------------------
    def _line(self, text, final):
        if self._bar_open and not final:
            self.stream.write("\r\033[K" + text)
        else:
            if self._bar_open:
                self.stream.write("\r\033[K")
            self.stream.write(text + ("\n" if final else ""))
        self._bar_open = not final
        self.stream.flush()

    def _show(self, rec):
        ev = rec["event"]
        if ev == "progress":
            if rec.get("total"):
                frac = min(1.0, rec["done"] / rec["total"])
                bar = "#" * int(frac * 30)
                text = f"[{bar:<30}] {rec['done']}/{rec['total']}"
            else:  # total unknown
                text = f"{rec.get('done')}"
            self._line(f"  {rec.get('node', '')} {text} {rec.get('what', '')}", final=False)
        elif ev == "node_done":
            how = "cached" if rec.get("cached") else f"{rec.get('seconds', 0):.2f} s"
            self._line(f"  {rec['node']:<20} {rec.get('type', ''):<24} {how}", final=True)
        elif ev in ("warning", "error"):
            self._line(f"  {ev}: {rec.get('node', '')}: {rec.get('message', '')}", final=True)
        elif ev == "drop":
            n = self._drops[rec.get("node")] = self._drops.get(rec.get("node"), 0) + 1
            if n == 1 or n % 25 == 0:
                self._line(f"  {rec.get('node')}: {n} packet(s) dropped to keep up", final=True)
        elif ev == "item_done":
            status = "ok" if rec.get("ok") else f"FAILED: {rec.get('message', '')}"
            self._line(f"  item {rec.get('item')}: {status}", final=True)

    def _show_line(self, rec):
        """No terminal: a line when a node starts a new stage of long work, when it finishes
        after running, and for warnings and errors."""
        ev, node = rec["event"], rec.get("node", "")
        if ev == "progress":
            what = rec.get("what", "")
            if self._stage.get(node) != what:
                self._stage[node] = what
                total = f" ({rec['total']})" if rec.get("total") else ""
                self.stream.write(f"  {node}: {what or 'working'}{total}...\n")
                self.stream.flush()
        elif ev == "node_done" and not rec.get("cached"):
            self.stream.write(f"  {node:<20} {rec.get('type', ''):<24} "
                              f"{rec.get('seconds', 0):.2f} s\n")
            self.stream.flush()
        elif ev in ("warning", "error"):
            self.stream.write(f"  {ev}: {node}: {rec.get('message', '')}\n")
            self.stream.flush()

    def count(self, name, **match):
        return sum(1 for r in self.log if r["event"] == name
                   and all(r.get(k) == v for k, v in match.items()))

    def close(self):
        with self._lock:
            if self._bar_open:
                self.stream.write("\n")
                self._bar_open = False
            if self._file is not None:
                self._file.close()
                self._file = None


class NullEvents(Events):
    """Events that go nowhere except ``log``."""

    def __init__(self):
        super().__init__(path=None, stream=sys.stderr, tty=False, keep=True)


# --- plugin observers ---------------------------------------------------------------------

LIFECYCLE_HOOKS = ("facegraph_before_node_run", "facegraph_after_node_run",
                   "facegraph_on_node_error")


class ObservedEvents:
    """An :class:`Events` that also calls the plugins' lifecycle hooks: ``node_start`` ->
    ``facegraph_before_node_run``, ``node_done`` (not cached) -> ``facegraph_after_node_run``,
    ``error`` (not a skipped packet) -> ``facegraph_on_node_error``. Everything else is the
    wrapped object's. Both schedulers wrap their events with :func:`observed`."""

    def __init__(self, events, hook, mode):
        self._events, self._hook, self.mode = events, hook, mode
        self._types = {}

    def __getattr__(self, name):
        return getattr(self._events, name)

    def emit(self, name, **fields):
        rec = self._events.emit(name, **fields)
        node = fields.get("node")
        call = None
        if name == "node_start":
            self._types[node] = fields.get("type")
            call = ("facegraph_before_node_run", {})
        elif name == "node_done" and not fields.get("cached"):
            call = ("facegraph_after_node_run", {"seconds": fields.get("seconds")})
        elif name == "error" and node is not None and not fields.get("skipped"):
            call = ("facegraph_on_node_error",
                    {"error": NodeError(fields.get("message", ""), node, fields.get("t_us"))})
        if call is not None:
            hook, extra = call
            try:
                getattr(self._hook, hook)(node_id=node, mode=self.mode, **extra,
                                          node_type=fields.get("type") or self._types.get(node))
            except Exception as exc:  # an observer must not break the run it observes
                self._events.emit("warning", node=node,
                                  message=f"a plugin's {hook} failed: {type(exc).__name__}: {exc}")
        return rec


def observed(events, env, mode):
    """``events``, wrapped so that plugins' lifecycle hooks see the run (unchanged when no
    plugin implements one, or when it is wrapped already)."""
    hook = getattr(env, "hook", None)
    if hook is None or isinstance(events, ObservedEvents):
        return events
    if not any(getattr(hook, name).get_hookimpls() for name in LIFECYCLE_HOOKS):
        return events
    return ObservedEvents(events, hook, mode)

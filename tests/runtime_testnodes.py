"""Trivial generic node types for the runtime's tests (registered with
``load_environment(extra_plugins=[("testnodes", runtime_testnodes)])``). Face-agnostic on purpose.

``CALLS`` counts how often each node type ran in this process (cache tests).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from facegraph.runtime import Chunk, Node, Param, Port, hookimpl, value

CALLS = Counter()
_lock = threading.Lock()


def _count(name):
    with _lock:
        CALLS[name] += 1


class Counter_(Node):
    """Source: packets 0, 1, 2, ... (float64 (T, 1)), one per chunk, period_us apart."""

    type_name = "test.counter"
    outputs = {"x": Port("Array")}
    params = {"n": Param(int, 10, range=(1, None), doc="packets"),
              "period_us": Param(int, 40000, range=(1, None)),
              "start": Param(float, 0.0),
              "block": Param(int, 1, range=(1, None), doc="packets per chunk yielded"),
              "paced": Param(bool, False, doc="release packets in real time")}

    def generate(self):
        _count(self.type_name)
        n, b = self.p["n"], self.p["block"]
        for i in range(0, n, b):
            k = np.arange(i, min(n, i + b))
            yield {"x": Chunk(self.p["start"] + k[:, None].astype(float),
                              k * self.p["period_us"], {"period_us": self.p["period_us"]})}


class WithValue(Node):
    """Source with a stream and a value (like a video reader with its audio track): packets
    0..n-1 and the value n."""

    type_name = "test.withvalue"
    outputs = {"x": Port("Array"), "n": value("Number")}
    params = {"n": Param(int, 4, range=(1, None)),
              "paced": Param(bool, False, doc="sleep 40 ms per packet, as a file replay does")}

    def generate(self):
        _count(self.type_name)
        for i in range(self.p["n"]):
            if self.p["paced"]:
                time.sleep(0.04)
            yield {"x": Chunk(np.array([[float(i)]]), [i * 40000])}

    def finish(self):
        return {"n": float(self.p["n"])}


class Scale(Node):
    """y = factor * x."""

    type_name = "test.scale"
    inputs = {"x": Port("Array")}
    outputs = {"y": Port("Array")}
    params = {"factor": Param(float, 2.0, range=(-100, 100), doc="multiplier")}

    def process(self, chunks):
        _count(self.type_name)
        x = chunks["x"]
        return {"y": x.replace(data=x.data * self.p["factor"])}


class Add(Node):
    """y = a + b (two streams joined by timestamp)."""

    type_name = "test.add"
    inputs = {"a": Port("Array"), "b": Port("Array")}
    outputs = {"y": Port("Array")}

    def process(self, chunks):
        _count(self.type_name)
        a, b = chunks["a"], chunks["b"]
        assert np.array_equal(a.t_us, b.t_us), "inputs not aligned"
        return {"y": a.replace(data=a.data + b.data)}


class Smooth(Node):
    """Moving average over 2 packets before and 2 after (declared context)."""

    type_name = "test.smooth"
    inputs = {"x": Port("Array")}
    outputs = {"y": Port("Array")}
    context = (2, 2)

    def process(self, chunks):
        _count(self.type_name)
        x = chunks["x"]
        b, a = x.pad
        k = b + a + 1
        # each window summed on its own (not a running cumsum), so the rounding of an output
        # does not depend on how long the chunk is
        avg = np.lib.stride_tricks.sliding_window_view(x.data, k, axis=0).mean(axis=-1)
        return {"y": Chunk(avg, x.t_us[b:len(x) - a], x.meta)}


class Sum(Node):
    """Stream -> value: the total of all packets (a 'training' node)."""

    type_name = "test.sum"
    version = "1"
    inputs = {"x": Port("Array")}
    outputs = {"total": value("Number")}

    def setup(self, values):
        self.total = 0.0

    def process(self, chunks):
        _count(self.type_name)
        self.total += float(np.sum(chunks["x"].data))
        self.ctx.progress(int(chunks["x"].t_us[-1]) // 40000 + 1, 0, "packets")
        return {}

    def finish(self):
        return {"total": self.total}


class Const(Node):
    """A value source: outputs ``value`` (JSON) as a Number/Json value."""

    type_name = "test.const"
    outputs = {"value": value("Json")}
    params = {"value": Param("any", 1.0)}

    def finish(self):
        _count(self.type_name)
        return {"value": self.p["value"]}


class Offset(Node):
    """y = x + offset, offset a value input (from a Number or Json value)."""

    type_name = "test.offset"
    inputs = {"x": Port("Array"), "offset": value("Any")}
    outputs = {"y": Port("Array")}

    def setup(self, values):
        self.offset = float(values["offset"])

    def process(self, chunks):
        _count(self.type_name)
        x = chunks["x"]
        return {"y": x.replace(data=x.data + self.offset)}


class Collect(Node):
    """Stream -> value: the packets as an array (T, ...) and their timestamps."""

    type_name = "test.collect"
    inputs = {"x": Port("Array")}
    outputs = {"data": value("Json")}

    def setup(self, values):
        self.parts, self.ts = [], []

    def process(self, chunks):
        _count(self.type_name)
        self.parts.append(np.asarray(chunks["x"].data))
        self.ts.append(chunks["x"].t_us)
        return {}

    def finish(self):
        if not self.parts:
            return {"data": {"x": np.zeros((0, 1)), "t_us": np.zeros(0, np.int64)}}
        return {"data": {"x": np.concatenate(self.parts), "t_us": np.concatenate(self.ts)}}


class WriteJson(Node):
    """Sink: writes the value input as JSON to ``path`` (atomically); outputs the path."""

    type_name = "test.write"
    inputs = {"value": value("Any")}
    outputs = {"path": value("File")}
    params = {"path": Param("outpath", doc="output file")}

    def setup(self, values):
        self.v = values["value"]

    def finish(self):
        _count(self.type_name)
        v = self.v
        if isinstance(v, dict):
            v = {k: (np.asarray(x).tolist() if isinstance(x, np.ndarray) else x)
                 for k, x in v.items()}
        p = Path(self.p["path"])
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps(v))
        os.replace(tmp, p)
        return {"path": str(p)}


class ReadText(Node):
    """A value from an input file: its text and length."""

    type_name = "test.read"
    outputs = {"text": value("Text")}
    params = {"path": Param("path", doc="input file")}

    def finish(self):
        _count(self.type_name)
        return {"text": Path(self.p["path"]).read_text()}


class Fail(Node):
    """Passes packets through, raises on the packet with timestamp ``at_us`` (or when any
    chunk contains it, in batch)."""

    type_name = "test.fail"
    inputs = {"x": Port("Array")}
    outputs = {"y": Port("Array")}
    params = {"at_us": Param(int, 80000)}

    def process(self, chunks):
        _count(self.type_name)
        x = chunks["x"]
        if self.p["at_us"] in x.t_us:
            raise ValueError(f"bad packet at {self.p['at_us']}")
        return {"y": x}


class Slow(Node):
    """Passes packets through after sleeping ``ms`` per packet."""

    type_name = "test.slow"
    inputs = {"x": Port("Array")}
    outputs = {"y": Port("Array")}
    params = {"ms": Param(float, 60.0, range=(0, None))}

    def process(self, chunks):
        _count(self.type_name)
        time.sleep(self.p["ms"] / 1000.0 * len(chunks["x"]))
        return {"y": chunks["x"]}


class Frames(Node):
    """Source of small images (T, 4, 4, 3) uint8, to check type mismatches."""

    type_name = "test.images"
    outputs = {"img": Port("Image")}
    params = {"n": Param(int, 3)}

    def generate(self):
        for i in range(self.p["n"]):
            yield {"img": Chunk(np.full((1, 4, 4, 3), i, np.uint8), [i * 40000])}


class Opaque(Node):
    """A value the built-in codec cannot store (an object): never cached."""

    type_name = "test.opaque"
    outputs = {"obj": value("Any")}

    def finish(self):
        _count(self.type_name)
        return {"obj": threading.Lock()}


class BadOutput(Node):
    """Returns what it should not: ``mode`` list (a list for a stream), extra (an undeclared
    output), missing (no value output)."""

    type_name = "test.badout"
    inputs = {"x": Port("Array")}
    outputs = {"y": Port("Array"), "total": value("Number")}
    params = {"mode": Param(str, "list", choices=["list", "extra", "missing"])}

    def process(self, chunks):
        x = chunks["x"]
        if self.p["mode"] == "list":
            return {"y": list(x.data)}
        if self.p["mode"] == "extra":
            return {"y": x, "z": x}
        return {"y": x}

    def finish(self):
        return {} if self.p["mode"] == "missing" else {"total": 1.0}


class Optional_(Node):
    """An optional stream input; outputs how many chunks it processed (a value)."""

    type_name = "test.optional"
    inputs = {"x": Port("Array", optional=True)}
    outputs = {"calls": value("Json")}

    def setup(self, values):
        self.calls = 0

    def process(self, chunks):
        self.calls += 1
        return {}

    def finish(self):
        return {"calls": self.calls}


class Busy(Node):
    """A long value computation (``seconds`` of 10 ms steps) that reports progress each step,
    the way building and training nodes do: the run's cancellation reaches it there."""

    type_name = "test.busy"
    outputs = {"value": value("Number")}
    params = {"seconds": Param(float, 60.0, range=(0, None))}

    def finish(self):
        steps = int(self.p["seconds"] * 100)
        for i in range(steps):
            time.sleep(0.01)
            self.ctx.progress(i + 1, steps, "steps")
        return {"value": float(steps)}


class SlowFile(Node):
    """Sink: writes ``text`` to ``path`` the way the io writers do (a temporary file beside it,
    renamed into place), taking ``seconds`` in between: a writer to kill mid-write."""

    type_name = "test.slowfile"
    outputs = {"path": value("File")}
    params = {"path": Param("outpath"), "text": Param(str, "done"),
              "seconds": Param(float, 3.0, range=(0, None))}

    def finish(self):
        from facegraph.nodes.io.pts import temp_beside
        fd, tmp = temp_beside(self.p["path"], ".part")
        with os.fdopen(fd, "w") as f:
            f.write(self.p["text"])
        time.sleep(self.p["seconds"])
        os.replace(tmp, self.p["path"])
        return {"path": self.p["path"]}


class Alloc(Node):
    """Stream -> value: allocates ``gib`` GiB per chunk (as a long stream held whole would)."""

    type_name = "test.alloc"
    inputs = {"x": Port("Array")}
    outputs = {"n": value("Number")}
    params = {"gib": Param(float, 1.0, range=(0, None))}

    def process(self, chunks):
        self.block = np.zeros(int(self.p["gib"] * 2**30), np.uint8)
        return {}

    def finish(self):
        return {"n": 1.0}


NODES = [Alloc, SlowFile, Optional_, BadOutput, Counter_, WithValue, Scale, Add, Smooth, Sum, Const, Offset, Collect, WriteJson, ReadText, Fail,
         Slow, Frames, Opaque, Busy]


@hookimpl
def facegraph_register_types(types):
    types.add("Image", doc="test images (T, H, W, 3) uint8")


@hookimpl
def facegraph_register_nodes(registry):
    for cls in NODES:
        registry.add(cls)

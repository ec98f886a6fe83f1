"""The plugin module named by the entry point: three small node types and the hook that
registers them. docs/plugins.md walks through this file."""

import numpy as np

from facegraph.runtime import InputError, Node, Param, Port, hookimpl, value


def gain(x, *, factor=1.0, offset=0.0):
    """``factor * x + offset``, elementwise (the algorithm, usable without facegraph).

    Parameters
    ----------
    x : np.ndarray [shape=(T, ...)]
    factor, offset : float
    """
    return np.asarray(x) * factor + offset


class Gain(Node):
    """Multiply a stream of arrays by ``factor`` and add ``offset``."""

    type_name = "example.gain"
    version = "1"
    inputs = {"x": Port("Array", doc="any array stream (T, ...)")}
    outputs = {"y": Port("Array", doc="factor * x + offset, same shape")}
    params = {"factor": Param(float, 2.0, range=(-1e6, 1e6), doc="multiplier"),
              "offset": Param(float, 0.0, doc="added after multiplying")}

    def process(self, chunks):
        x = chunks["x"]
        return {"y": x.replace(data=gain(x.data, factor=self.p["factor"],
                                         offset=self.p["offset"]))}


class Smooth(Node):
    """Moving average of a stream over ``2 * radius + 1`` packets (context)."""

    type_name = "example.smooth"
    version = "1"
    inputs = {"x": Port("Array", doc="any array stream (T, ...)")}
    outputs = {"y": Port("Array", doc="the moving average, same shape")}
    params = {"radius": Param(int, 2, range=(0, 100), doc="packets on each side")}

    def __init__(self, params=None, ctx=None):
        super().__init__(params, ctx)
        r = self.p["radius"]
        self.context = (r, r)  # every chunk arrives with r packets of context on each side

    def process(self, chunks):
        x = chunks["x"]
        w = 2 * self.p["radius"] + 1
        data = np.asarray(x.data, dtype=np.float64)
        c = np.cumsum(np.concatenate([np.zeros_like(data[:1]), data]), axis=0)
        y = (c[w:] - c[:-w]) / w  # len(x) - 2 * radius rows: one per packet of x.core
        return {"y": x.core.replace(data=y)}


class Stats(Node):
    """Mean and standard deviation of a whole stream, per column (a value output)."""

    type_name = "example.stats"
    version = "1"
    stateful = True  # sums carried from chunk to chunk: never split or reordered
    inputs = {"x": Port("Array", doc="float (T, D)"),
              "weights": value("Json", "optional per-column weights (D,)", optional=True)}
    outputs = {"stats": value("Json", "{'mean': (D,), 'std': (D,), 'count': int}")}
    params = {"min_count": Param(int, 2, range=(1, None), doc="fewer packets: an error")}

    def setup(self, values):
        super().setup(values)
        self.n, self.s, self.s2 = 0, 0.0, 0.0

    def process(self, chunks):
        x = np.asarray(chunks["x"].data, dtype=np.float64)
        if x.ndim != 2:
            raise InputError(f"{self.ctx.node_id}: input 'x': expected (T, D), got {x.shape}")
        self.n += len(x)
        self.s = self.s + x.sum(axis=0)
        self.s2 = self.s2 + (x ** 2).sum(axis=0)
        return {}

    def finish(self):
        if self.n < self.p["min_count"]:
            raise InputError(f"{self.ctx.node_id}: {self.n} packets, min_count is "
                             f"{self.p['min_count']}")
        mean = self.s / self.n
        std = np.sqrt(np.maximum(self.s2 / self.n - mean ** 2, 0.0))
        if np.any(std == 0):
            self.ctx.warn("some columns are constant (std 0)")
        w = self.values.get("weights")
        if w is not None:
            mean, std = mean * np.asarray(w), std * np.abs(np.asarray(w))
        return {"stats": {"mean": mean, "std": std, "count": self.n}}


@hookimpl
def facegraph_register_nodes(registry):
    for node_cls in (Gain, Smooth, Stats):
        registry.add(node_cls)

"""The plugin module named by the entry point: it registers the package's node types."""

import numpy as np

from facegraph.runtime import Node, Param, Port, hookimpl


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


@hookimpl
def facegraph_register_nodes(registry):
    registry.add(Gain)

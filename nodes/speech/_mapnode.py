"""What the speech map nodes (``speech.map_linear``, ``speech.map_network``, ``speech.map_voice``)
share: context taken from their ``context`` parameter, and the params + landmarks outputs."""

from __future__ import annotations

from facegraph.runtime import Chunk, Node, Port, value


def map_ports(maps):
    """``(inputs, outputs)`` of a map node: the features stream, the map(s) (``{port: value
    port}``) and the optional AAM in; the parameters and landmarks out."""
    inputs = {"features": Port("Features", doc="float32 (T, D) audio features, one row per "
                                               "video frame"),
              **maps,
              "model": value("AAMModel", "the AAM, for the landmarks output", optional=True)}
    outputs = {"params": Port("AAMParams", doc="(T, 4 + n_shape + n_app): the map's p and "
                                               "lambda behind the training's default "
                                               "similarity"),
               "landmarks": Port("Landmarks", doc="(T, n_points, 2) 0-based frame pixels of "
                                                  "the predicted shape (needs 'model')")}
    return inputs, outputs


class VoiceMapNode(Node):
    """Base of the nodes mapping audio features to AAM parameters (ports: :func:`map_ports`).
    Subclasses declare a ``context`` parameter; the instance's ``context`` is ``(c, c)`` from
    it, so the schedulers pad and delay each node by exactly its own context."""

    def __init__(self, params=None, ctx=None):
        super().__init__(params, ctx)
        c = int(self.p["context"])
        self.context = (c, c)

    def _outputs(self, params, t_us, meta):
        """``{"params": ...}``, plus ``"landmarks"`` (0-based frame pixels of the predicted
        shape) when an AAM is connected as ``self.aam``."""
        out = {"params": Chunk(params, t_us, meta)}
        if self.aam is not None:
            size = [int(v) for v in self.aam.frame_size]
            out["landmarks"] = Chunk(self.aam.landmarks(params), t_us, dict(meta, frame_size=size))
        return out

"""What the speech map nodes (``speech.map_linear``, ``speech.map_network``, ``speech.map_voice``)
share: context taken from their ``context`` parameter, and the params + landmarks outputs."""

from __future__ import annotations

from facegraph.runtime import Chunk, Node


class VoiceMapNode(Node):
    """Base of the nodes mapping audio features to AAM parameters. Subclasses declare a
    ``context`` parameter; the instance's ``context`` is ``(c, c)`` from it, so the schedulers
    pad and delay each node by exactly its own context."""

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

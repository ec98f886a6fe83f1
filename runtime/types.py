"""Port types: a small hierarchy under ``Any`` that plugins extend.

A connection from a producer port of type P to a consumer port of type C is legal when P is C
or one of C's descendants (``types.is_subtype(P, C)``).

Value types may carry a *codec*, a pair of functions ``save(obj, folder)`` and
``load(folder) -> obj``, used by the batch scheduler's on-disk cache. Values without a codec
are cached only when they are JSON-able data or numpy arrays (see :mod:`facegraph.runtime.cache`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from .errors import PluginError


@dataclass(frozen=True)
class PortType:
    name: str
    parent: Optional[str]
    doc: str = ""
    save: Optional[Callable] = None
    load: Optional[Callable] = None


class TypeRegistry:
    """The port types known to a run: name -> :class:`PortType`."""

    def __init__(self):
        self._types: dict[str, PortType] = {}
        self.add("Any", parent=None, doc="Anything; every type is an Any.")

    def add(self, name, parent="Any", doc="", save=None, load=None):
        """Register a type ``name`` below ``parent`` (which must exist already).

        Registering the same name again with the same parent is allowed (idempotent);
        a different parent is an error.
        """
        if parent is not None and parent not in self._types:
            raise PluginError(f"type {name!r}: parent type {parent!r} is not registered")
        old = self._types.get(name)
        if old is not None and old.parent != parent:
            raise PluginError(
                f"type {name!r} is registered already below {old.parent!r}, not {parent!r}")
        if old is not None:  # re-registration keeps what it does not restate
            doc, save, load = doc or old.doc, save or old.save, load or old.load
        self._types[name] = PortType(name, parent, doc, save, load)
        return self._types[name]

    def __contains__(self, name):
        return name in self._types

    def __getitem__(self, name) -> PortType:
        return self._types[name]

    def names(self):
        return sorted(self._types)

    def ancestors(self, name):
        """``name`` and its ancestors up to ``Any``, nearest first."""
        out = []
        while name is not None:
            out.append(name)
            name = self._types[name].parent
        return out

    def is_subtype(self, producer, consumer):
        """True when a ``producer``-typed output may feed a ``consumer``-typed input."""
        if producer not in self._types or consumer not in self._types:
            return False
        return consumer in self.ancestors(producer)


def register_builtin_types(types: TypeRegistry):
    """The face-agnostic types the runtime itself uses."""
    types.add("Array", doc="A numpy array (a stream of them: leading time axis).")
    types.add("Table", doc="Rows of named columns: a dict of equal-length 1-D arrays.")
    types.add("Text", doc="A string.")
    types.add("File", doc="A path to a file or folder that a node wrote.")
    types.add("Number", doc="A scalar.")
    types.add("Json", doc="JSON-able data (dicts, lists, numbers, strings).")

"""Parameter constraints declared once, as data (scikit-learn's ``_parameter_constraints``).

An estimator lists, per ``__init__`` parameter, the values it accepts; :func:`validate_params`
checks them when it fits, and :func:`node_params` turns the same table (and the ``__init__``
defaults) into the :class:`facegraph.runtime.Param` declarations of the node that wraps it, so
a graph is checked against exactly what the estimator accepts, before anything runs::

    class Retargeting:
        _parameter_constraints = {"clamp": [Interval(float, 0, None, closed="neither"), None],
                                  "scaling": [Options("sd", "geometric")]}

    class RetargetBuild(Node):
        params = node_params(Retargeting, clamp="clamp to +-clamp standard deviations", ...)

A constraint is an :class:`Interval`, :class:`Options`, :class:`Items` (a fixed-length list,
for Python callers only: no node parameter has that form), a Python type (``bool``, ``str``,
...) or ``None`` (the value ``None`` is allowed).
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from numbers import Integral, Real

from facegraph.runtime import InputError, Param

__all__ = ["Interval", "Options", "Items", "validate_params", "node_param",
           "node_params"]

_CLOSED = ("both", "left", "right", "neither")


@dataclass(frozen=True)
class Interval:
    """Numbers of ``type`` (``int`` or ``float``) between ``lo`` and ``hi`` (``None``: unbounded);
    ``closed`` says which ends are allowed values."""

    type: type
    lo: float | None = None
    hi: float | None = None
    closed: str = "both"

    def __post_init__(self):
        if self.type not in (int, float) or self.closed not in _CLOSED:
            raise ValueError(f"Interval({self.type!r}, closed={self.closed!r})")

    def accepts(self, value):
        kind = Integral if self.type is int else Real
        if isinstance(value, bool) or not isinstance(value, kind) or (
                isinstance(value, float) and math.isnan(value)):
            return False
        lo_in, hi_in = self.closed in ("both", "left"), self.closed in ("both", "right")
        return ((self.lo is None or value > self.lo or (lo_in and value == self.lo))
                and (self.hi is None or value < self.hi or (hi_in and value == self.hi)))

    def __str__(self):
        lo_in, hi_in = self.closed in ("both", "left"), self.closed in ("both", "right")
        if self.hi is None:
            return f"{'>=' if lo_in else '>'} {self.lo}" if self.lo is not None else "a number"
        if self.lo is None:
            return f"{'<=' if hi_in else '<'} {self.hi}"
        return f"in {'[' if lo_in else '('}{self.lo}, {self.hi}{']' if hi_in else ')'}"


class Options:
    """One of the given values."""

    def __init__(self, *values):
        self.values = tuple(values)

    def accepts(self, value):
        return value in self.values

    def __str__(self):
        return f"one of {self.values}"


class Items:
    """A list or tuple of ``n`` values, each accepted by ``constraint`` (e.g. a
    ``(before, after)`` pair, three weights)."""

    def __init__(self, constraint, n):
        self.constraint, self.n = constraint, n

    def accepts(self, value):
        return (isinstance(value, (list, tuple)) and len(value) == self.n
                and all(_accepts(self.constraint, v) for v in value))

    def __str__(self):
        return f"a list of {self.n} values {_describe([self.constraint])}"


def _accepts(constraint, value):
    if constraint is None:
        return value is None
    if isinstance(constraint, type):
        return isinstance(value, constraint) and (constraint is bool or not isinstance(value, bool))
    return constraint.accepts(value)


def _describe(constraints):
    words = []
    for c in constraints:
        words.append("None" if c is None else c.__name__ if isinstance(c, type) else str(c))
    return " or ".join(words)


def validate_params(estimator):
    """Check every parameter listed in ``type(estimator)._parameter_constraints``.

    Raises
    ------
    InputError
        Naming the estimator, the parameter, what it accepts and the value given.
    """
    name = type(estimator).__name__
    for key, constraints in type(estimator)._parameter_constraints.items():
        value = getattr(estimator, key)
        if not any(_accepts(c, value) for c in constraints):
            raise InputError(f"{name}: {key} must be {_describe(constraints)}, got {value!r}")


_PARAM_TYPES = (bool, int, float, str, list, dict)


def node_param(estimator_cls, key, doc, default=...):
    """One :class:`facegraph.runtime.Param` from ``estimator_cls._parameter_constraints[key]``
    (``default``: the ``__init__`` default unless given).

    The node's parameter takes the one constraint (besides None) a Param can express; an
    :class:`Items` form next to it is for Python callers only.
    """
    if default is ...:
        default = inspect.signature(estimator_cls.__init__).parameters[key].default
    constraints = estimator_cls._parameter_constraints[key]
    real = [c for c in constraints if c is not None and not isinstance(c, Items)]
    if len(real) != 1:
        raise ValueError(f"{estimator_cls.__name__}.{key}: a node parameter needs exactly one "
                         f"constraint besides None, got {constraints}")
    c, nullable = real[0], None in constraints
    if isinstance(c, Interval):
        rng = None if c.lo is None and c.hi is None else (c.lo, c.hi)
        return Param(c.type, default, range=rng, closed=c.closed, doc=doc, nullable=nullable)
    if isinstance(c, Options):
        kind = type(c.values[0])
        return Param(kind if kind in _PARAM_TYPES else "any", default, choices=c.values,
                     doc=doc, nullable=nullable)
    if c in _PARAM_TYPES:
        return Param(c, default, doc=doc, nullable=nullable)
    raise ValueError(f"{estimator_cls.__name__}.{key}: no node parameter for {c!r}")


def node_params(estimator_cls, **docs):
    """:class:`facegraph.runtime.Param` declarations derived from an estimator's constraint table
    and ``__init__`` defaults, one per keyword of ``docs`` (parameter name -> one-line doc).

    A doc may be a ``(doc, default)`` pair to give the node another default (e.g. ``None``:
    "keep the fitted value") than the estimator's. A node parameter named otherwise than the
    estimator's (``seed`` for ``random_state``) is declared with :func:`node_param`.
    """
    return {key: node_param(estimator_cls, key, *(doc if isinstance(doc, tuple) else (doc,)))
            for key, doc in docs.items()}

"""The runtime's error types: one base class, so callers can catch everything facegraph raises."""


class FacegraphError(Exception):
    """Base class of every error facegraph raises on purpose (bad input, bad graph, bad plugin)."""


class InputError(FacegraphError, ValueError):
    """Bad user input: a file that cannot be read, a value out of range, NaNs, ...

    The message names the file, node, port or parameter concerned.
    """


class GraphError(FacegraphError):
    """A graph file that cannot be loaded or validated; ``problems`` lists every problem found."""

    def __init__(self, message, problems=()):
        super().__init__(message)
        self.problems = list(problems)


class PluginError(FacegraphError):
    """A plugin that failed to import or to register."""


class NodeError(FacegraphError):
    """A node raised while running; names the node id and, when streaming, the packet."""

    def __init__(self, message, node_id=None, t_us=None):
        super().__init__(message)
        self.node_id = node_id
        self.t_us = t_us


class Cancelled(FacegraphError):
    """The run was cancelled (Ctrl-C, SIGTERM): raised inside a node by ``ctx.progress`` or
    ``ctx.check_cancelled()``, and by the schedulers. The command line exits 130."""

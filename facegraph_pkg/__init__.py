"""facegraph: Active Appearance Model face animation as graphs of plugin nodes.

The engine lives in :mod:`facegraph.runtime`, the built-in node families in
:mod:`facegraph.nodes`.
"""

__version__ = "0.1.0"

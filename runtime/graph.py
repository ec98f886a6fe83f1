"""A validated graph: node instances (type, resolved parameters, wiring) and a networkx DiGraph.

Build one with :func:`facegraph.runtime.validate.build_graph` (which checks everything first).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import networkx as nx


@dataclass
class NodeSpec:
    """One node of a graph.

    Attributes
    ----------
    id : str
    type : str
        The node type's dotted name.
    cls : type
        The :class:`facegraph.runtime.Node` subclass.
    params : dict
        Every parameter, checked, defaults filled in, paths resolved to absolute strings.
    inputs : dict
        Input port -> ``(producer node id, producer port)``.
    on_error : {"fail", "skip"}
        Streaming: what a raising ``process`` does (skip: report the packet and go on).
    input_paths : dict
        Parameter name -> absolute path, for ``Param("path")`` parameters (cache signatures).
    output_paths : dict
        Parameter name -> absolute path, for ``Param("outpath")`` parameters.
    """

    id: str
    type: str
    cls: type
    params: dict
    inputs: dict = field(default_factory=dict)
    on_error: str = "fail"
    input_paths: dict = field(default_factory=dict)
    output_paths: dict = field(default_factory=dict)


@dataclass
class Graph:
    """A validated graph. ``nx`` has one vertex per node id and one edge per connection, with
    edge attributes ``ports`` (a list of ``(producer port, consumer port)``)."""

    name: str
    nodes: dict
    nx: nx.DiGraph
    doc: str = ""
    mode: str = "batch"
    params: dict = field(default_factory=dict)  # graph parameters, resolved
    path: Path | None = None
    data: str | None = None  # the --data override the graph was loaded with

    def order(self):
        """Node ids in a deterministic topological order."""
        return list(nx.lexicographical_topological_sort(self.nx))

    def consumers(self, node_id):
        """``[(consumer id, consumer port, producer port)]`` fed by ``node_id``."""
        out = []
        for _, dst, attrs in self.nx.out_edges(node_id, data=True):
            for sp, dp in attrs["ports"]:
                out.append((dst, dp, sp))
        return out

    def sinks(self):
        """Nodes whose outputs feed nothing: what a run is for."""
        return [n for n in self.order() if self.nx.out_degree(n) == 0]

    def upstream(self, node_ids):
        """``node_ids`` and everything they depend on."""
        out = set(node_ids)
        for n in node_ids:
            out |= nx.ancestors(self.nx, n)
        return out

    def to_dot(self):
        """Graphviz DOT text: one record per node (type and parameters), edges labelled with
        their ports, value connections dashed."""
        lines = [f"digraph {json.dumps(self.name)} {{", "  rankdir=LR;",
                 '  node [shape=box, style="rounded", fontname="Helvetica", fontsize=10];',
                 '  edge [fontname="Helvetica", fontsize=9];']
        for nid in self.order():
            spec = self.nodes[nid]
            shown = {k: v for k, v in spec.params.items()
                     if spec.cls.params.get(k) is None or v != spec.cls.params[k].default}
            label = f"{nid}\\n[{spec.type}]"
            for k, v in list(shown.items())[:6]:
                text = json.dumps(v) if not isinstance(v, str) else v
                if len(text) > 40:
                    text = "..." + text[-37:]
                label += f"\\n{k}={text}"
            label = label.replace('"', '\\"')
            lines.append(f'  {json.dumps(nid)} [label="{label}"];')
        for src, dst, attrs in sorted(self.nx.edges(data=True)):
            for sp, dp in attrs["ports"]:
                kind = self.nodes[src].cls.outputs[sp].kind
                style = ", style=dashed" if kind == "value" else ""
                lines.append(f'  {json.dumps(src)} -> {json.dumps(dst)} '
                             f'[label="{sp} -> {dp}"{style}];')
        lines.append("}")
        return "\n".join(lines) + "\n"

"""ONNX graphs of DRNet's deployed pass (export side: needs the ``onnx`` package, not torch).

DRNet's path through a cell depends on the cell's input (its gates read it), so its pass cannot be one graph chosen
up front: the runtime (:mod:`sb3_modec.runtime.drnet`) runs one graph per cell, each also computing the next cell's
gate logits, so a step is C + 1 ONNX Runtime calls. The weights live once in ``weights.bin`` (external initializers,
as MoDeC's templates); the graphs of a cell read them by names the runtime binds per cell:

* :func:`stem_graph`: ``x_0 = ReLU(stem(concat(state, task)))`` and cell 0's gate logits;
* :func:`cell_graph` for one *used-edge pattern* (the edges whose gate is on and whose source is active: exactly
  what the cell computes): only its active nodes, ``n_j = ReLU(W_j (sum of its used sources) + b_j)``, the output
  ``x + (sum_j n_j) / P``, then the next cell's gate logits (tail ``"gate"``) or the action head (tail ``"head"``);
  node j's weights are ``node{j}.w`` / ``.b`` and the next gate's layers ``gate{i}.w`` / ``.b``;
* :func:`cell_graph` with ``pattern=None``: the generic cell, the dense pass of
  :meth:`sb3_modec.baselines.drnet.cells.DRNetNet._dense_cell` with the used edges as an input (every node runs,
  multiplied by its activity), for a pattern the runtime has no session for.

The numbers are those of the policy's batch-1 ``"deterministic"`` pass (the sums in the same order), up to float
rounding.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Optional

import numpy as np
import onnx
from onnx import helper

from sb3_modec.runtime.graphs import GraphBuilder, WeightLayout, action_head, value_info


def pattern_key(used: Sequence[bool]) -> str:
    """A used-edge pattern as a string of 0 / 1 (edge e at position e)."""
    return "".join("1" if bit else "0" for bit in used)


def cell_file(pattern: Optional[str], tail: str) -> str:
    """File name of a cell graph: ``cell_<tail>_<pattern>.onnx`` (``any`` for the generic one)."""
    return f"cell_{tail}_{pattern or 'any'}.onnx"


def _gate(builder: GraphBuilder, x: str, layers: int, prefix: str) -> None:
    """A gate MLP (ReLU between its layers) on external weights ``{prefix}{i}.w`` / ``.b``, as output ``logits``."""
    for index in range(layers):
        x = builder.gemm(x, builder.external(f"{prefix}{index}.w"), builder.external(f"{prefix}{index}.b"))
        if index < layers - 1:
            x = builder.op("Relu", [x])
    builder.nodes.append(helper.make_node("Identity", [x], ["logits"]))


def stem_graph(layout: WeightLayout, observation_dim: int, num_tasks: int, gate_layers: int) -> onnx.ModelProto:
    """
    The stem and cell 0's gate.

    :return: a model with inputs ``observation`` (1, obs), ``task`` (1, tasks) and outputs ``x`` (1, W),
        ``logits`` (1, E)
    """
    builder = GraphBuilder(layout)
    inputs = builder.op("Concat", ["observation", "task"], axis=1)
    x = builder.op("Relu", [builder.gemm(inputs, builder.external("stem.w"), builder.external("stem.b"))])
    builder.nodes.append(helper.make_node("Identity", [x], ["x"]))
    _gate(builder, "x", gate_layers, "cell0.gate")
    width, edges = layout.shape("stem.w")[1], layout.shape(f"cell0.gate{gate_layers - 1}.w")[1]
    model_inputs = [value_info("observation", [1, observation_dim]), value_info("task", [1, num_tasks])]
    return builder.model(model_inputs, [value_info("x", [1, width]), value_info("logits", [1, edges])], "stem")


NodeBuilder = Callable[[int, str], str]


def _dense_nodes(
    builder: GraphBuilder, node: NodeBuilder, edge_sources: Sequence[int], edge_targets: Sequence[int], num_nodes: int
) -> list[str]:
    """Every node on the sum of its sources weighted by the used edges (input ``used``), times its activity."""
    sources = ["x"]
    for j in range(num_nodes):
        edges = [e for e, target in enumerate(edge_targets) if target == j]
        terms = []
        for e in edges:
            weight = builder.op("Gather", ["used", builder.constant(np.array(e, np.int64), f"edge{e}")])
            terms.append(builder.op("Mul", [weight, sources[edge_sources[e]]]))
        node_input = terms[0] if len(terms) == 1 else builder.op("Sum", terms)
        used = builder.op("Gather", ["used", builder.constant(np.array(edges, np.int64), f"in{j}")])
        sources.append(builder.op("Mul", [builder.op("ReduceMax", [used], keepdims=0), node(j, node_input)]))
    return sources[1:]


def _sparse_nodes(
    builder: GraphBuilder,
    node: NodeBuilder,
    edge_sources: Sequence[int],
    edge_targets: Sequence[int],
    num_nodes: int,
    pattern: Sequence[bool],
) -> list[str]:
    """Only the active nodes, each on the sum of its used sources (in source order, as the sparse cell adds them)."""
    sources: list[Optional[str]] = ["x"]
    outputs = []
    for j in range(num_nodes):
        node_input: Optional[str] = None
        for e, (source, target) in enumerate(zip(edge_sources, edge_targets, strict=True)):
            if target != j or not pattern[e]:
                continue
            src = sources[source]
            if src is None:
                raise ValueError(f"edge {e} of the pattern {pattern_key(pattern)} is used but its source is inactive")
            node_input = src if node_input is None else builder.op("Add", [node_input, src])
        sources.append(None if node_input is None else node(j, node_input))
        if node_input is not None:
            outputs.append(sources[-1])
    return outputs  # type: ignore[return-value]


def cell_graph(
    layout: WeightLayout,
    edge_sources: Sequence[int],
    edge_targets: Sequence[int],
    pattern: Optional[Sequence[bool]],
    tail: str,
    gate_layers: int,
) -> onnx.ModelProto:
    """
    One cell for one used-edge pattern (``None``: the generic cell), then the next gate or the action head.

    :param layout: The weights file's layout (the defaults of the names bound per cell are cell 0's)
    :param edge_sources: Source of each edge (0: the cell input, i: node i - 1)
    :param edge_targets: Node each edge goes into
    :param pattern: The used edges, or ``None`` for the generic cell (input ``used`` (E,) float 0/1)
    :param tail: ``"gate"`` (outputs ``x_next`` and the next cell's ``logits``) or ``"head"`` (output ``action``)
    :param gate_layers: Linear layers of a gate MLP
    :return: a model with input ``x`` (1, W) (and ``used``)
    """
    if tail not in ("gate", "head"):
        raise ValueError(f"tail must be 'gate' or 'head', got {tail!r}")
    width = layout.shape("stem.w")[1]
    num_nodes = max(edge_targets) + 1
    builder = GraphBuilder(layout)

    def node(j: int, node_input: str) -> str:
        weight = builder.external(f"node{j}.w", "cell0.node.w", j)
        bias = builder.external(f"node{j}.b", "cell0.node.b", j)
        return builder.op("Relu", [builder.gemm(node_input, weight, bias)])

    if pattern is None:
        outputs = _dense_nodes(builder, node, edge_sources, edge_targets, num_nodes)
    else:
        outputs = _sparse_nodes(builder, node, edge_sources, edge_targets, num_nodes, pattern)
    if outputs:
        total = outputs[0]
        for output in outputs[1:]:
            total = builder.op("Add", [total, output])
        x_next = builder.op("Add", ["x", builder.op("Div", [total, builder.constant(np.float32(num_nodes), "nodes")])])
    else:
        x_next = builder.op("Identity", ["x"])
    inputs = [value_info("x", [1, width])]
    if pattern is None:
        inputs.append(value_info("used", [len(edge_sources)]))
    if tail == "head":
        mean = builder.gemm(x_next, builder.external("mu.w"), builder.external("mu.b"))
        low, high = layout.arrays["low"], layout.arrays["high"]
        action_head(builder, mean, low, high)
        model_outputs = [value_info("action", [1, layout.shape("mu.w")[1]])]
    else:
        builder.nodes.append(helper.make_node("Identity", [x_next], ["x_next"]))
        for index in range(gate_layers):  # default: cell 0's gate (the runtime binds the next cell's)
            for part in ("w", "b"):
                builder.external(f"gate{index}.{part}", f"cell0.gate{index}.{part}")
        _gate(builder, x_next, gate_layers, "gate")
        edges = layout.shape(f"cell0.gate{gate_layers - 1}.w")[1]
        model_outputs = [value_info("x_next", [1, width]), value_info("logits", [1, edges])]
    name = f"cell_{tail}_{pattern_key(pattern) if pattern is not None else 'any'}"
    return builder.model(inputs, model_outputs, name)

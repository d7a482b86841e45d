"""
The baselines' deployed batch-1 passes as numba-compiled functions (numpy, numba and scipy's BLAS only): the kernels
of :mod:`sb3_modec.runtime.compiled_baselines`.

They read an export's weights file as MoDeC's kernels do (:mod:`sb3_modec.runtime.compiled_pass`: one flat float32
array, a table of ``(offset, rows, cols)`` entries, ``np.dot`` on views lowered to BLAS calls) and compute the
numbers of each method's ONNX Runtime graphs, with nothing dispatched between the products:

* :func:`budgeted_pass`: DS-Net's width gate or RL-AA's high-level policy on ``(state, task, K / N)``, its argmax
  over the configurations feasible at K (the first of equal maxima), then only that configuration's MLP and the
  action head;
* :func:`d2nn_pass`: D2NN's control nodes on ``concat(state, task)``, a module kept where its logit is > 0 (the
  largest logit's where none is), then MoDeC's soft-modular actor on that mask (:func:`compiled_pass.actor_pass`);
* :func:`drnet_pass`: DRNet's stem, then cell by cell the gates on the cell's input (an edge on where its logit is >
  0) and only the used edges and active nodes (:class:`sb3_modec.baselines.drnet.cells.DRNetNet`'s sparse cell).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from sb3_modec.runtime.compiled_pass import (
    LAYERS,
    MODULES,
    SELECTOR_LAYERS,
    actor_pass,
    bounded_action,
    linear,
    mlp,
    row,
    selector_entry,
    selector_input,
    state_task_input,
)

#: ``dims`` entries of :func:`budgeted_pass` and :func:`drnet_pass`
B_OBSERVATION, B_TASKS, B_BUDGETS, B_UNIT_BOUNDS = range(4)
D_CELLS, D_NODES, D_WIDTH, D_GATE_LAYERS = range(4, 8)
NUM_BASELINE_DIMS = 8
#: Table entries every baseline table starts with: the action bounds (low, high)
BOUNDS = 0
#: DRNet's table after the bounds: the stem (weights, bias), the head (weights, bias), then per cell its gate MLP's
#: layers and its nodes (weights, bias each)
DRNET_STEM, DRNET_MU, DRNET_CELLS = 2, 4, 6


@nb.njit(cache=True)
def gate_choice(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    layout: np.ndarray,
    feasible: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    k: int,
    inputs: np.ndarray,
    work: np.ndarray,
) -> int:
    """
    The gate's configuration for K: the argmax of its logits over the configurations feasible at K.

    :param layout: (C + 1, 2) int64: the gate's (first table entry, layers), then each configuration's
    :param feasible: (N, C) bool: configuration c fits the module budget K = row + 1
    :param inputs: float32 work space of observation + tasks + 1 values, the gate's input
    :param work: float32 work space of twice the widest layer
    """
    gate_inputs = row(inputs, 0, dims[B_OBSERVATION] + dims[B_TASKS] + 1)
    selector_input(observation, task, np.float32(k) / np.float32(dims[B_BUDGETS]), gate_inputs)
    logits = mlp(flat, table, layout[0, 0], layout[0, 1], gate_inputs, work)
    best, pick = -np.inf, 0
    for c in range(feasible.shape[1]):
        if feasible[k - 1, c] and logits[0, c] > best:
            best, pick = logits[0, c], c
    return pick


@nb.njit(cache=True)
def configuration_action(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    layout: np.ndarray,
    index: int,
    observation: np.ndarray,
    task: np.ndarray,
    inputs: np.ndarray,
    work: np.ndarray,
    action: np.ndarray,
) -> None:
    """
    Configuration ``index``'s deterministic action: its MLP on ``concat(state, task)`` (the last layer the mean's
    rows), then the action head.

    :param inputs: float32 work space of at least observation + tasks values
    :param action: (1, actions) output
    """
    state_task = row(inputs, 0, dims[B_OBSERVATION] + dims[B_TASKS])
    state_task_input(observation, task, state_task)
    mean = mlp(flat, table, layout[index + 1, 0], layout[index + 1, 1], state_task, work)
    action[0, :] = mean[0, : action.shape[1]]
    bounded_action(flat, table, BOUNDS, dims[B_UNIT_BOUNDS], action)


@nb.njit(cache=True)
def budgeted_pass(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    layout: np.ndarray,
    feasible: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    k: int,
    inputs: np.ndarray,
    work: np.ndarray,
    action: np.ndarray,
) -> int:
    """
    DS-Net's or RL-AA's deployed pass: :func:`gate_choice`, then :func:`configuration_action`; returns the choice.

    :param inputs: float32 work space of observation + tasks + 1 values
    """
    choice = gate_choice(flat, table, dims, layout, feasible, observation, task, k, inputs, work)
    configuration_action(flat, table, dims, layout, choice, observation, task, inputs, work, action)
    return choice


@nb.njit(cache=True)
def control_mask(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    inputs: np.ndarray,
    work: np.ndarray,
    mask: np.ndarray,
) -> None:
    """
    D2NN's mask: its control nodes' logits on ``concat(state, task)`` (their layers where MoDeC's table has pi_ms's),
    a module kept where its logit is > 0, the largest logit's (the first of equal ones) where none is.

    :param inputs: (1, observation + tasks) float32 row
    :param work: float32 work space of twice the widest control layer
    :param mask: (N,) bool output
    """
    state_task_input(observation, task, inputs)
    first = selector_entry(dims[LAYERS], dims[MODULES], 0)
    logits = mlp(flat, table, first, dims[SELECTOR_LAYERS], inputs, work)
    kept = False
    for j in range(mask.shape[0]):
        mask[j] = logits[0, j] > 0
        kept = kept or mask[j]
    if not kept:
        mask[np.argmax(logits[0])] = True


@nb.njit(cache=True)
def d2nn_pass(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    inputs: np.ndarray,
    work: np.ndarray,
    mask: np.ndarray,
    scratch: np.ndarray,
    action: np.ndarray,
) -> None:
    """D2NN's deployed pass: :func:`control_mask`, then the soft-modular actor on it (``scratch``: its work space)."""
    control_mask(flat, table, dims, observation, task, inputs, work, mask)
    actor_pass(flat, table, dims, observation, task, mask, scratch, action)


@nb.njit(cache=True)
def _cell_entry(dims: np.ndarray, cell: int) -> int:
    """Table index of cell ``cell``'s first gate layer; its node ``j``'s weights follow at ``2 * (gate layers + j)``."""
    return DRNET_CELLS + cell * 2 * (dims[D_GATE_LAYERS] + dims[D_NODES])


@nb.njit(cache=True)
def drnet_pass(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    edges: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    inputs: np.ndarray,
    work: np.ndarray,
    scratch: np.ndarray,
    gates: np.ndarray,
    action: np.ndarray,
) -> None:
    """
    DRNet's deployed pass: the stem, then per cell its gates on the cell's input (into ``gates``), each active node
    ``ReLU(W_j (sum of its used edges' sources) + b_j)`` and the cell output ``x + (1 / P) sum_j n_j`` (``x`` itself
    where no node runs); the action head on the last cell's output.

    :param edges: (2, E) int64: each edge's source (0: the cell input, i: node i - 1) and target node
    :param inputs: (1, observation + tasks) float32 row
    :param work: float32 work space of twice the widest gate layer
    :param scratch: float32 work space of ``(P + 3) * W`` values
    :param gates: (C, E) bool output
    :param action: (1, actions) output
    """
    cells, nodes, width = dims[D_CELLS], dims[D_NODES], dims[D_WIDTH]
    # work space: the cell input x (slot 0) and its nodes' outputs (slots 1..P), a node's input, the sum, the next x
    sources = scratch[: (nodes + 1) * width]
    node_input = row(scratch, (nodes + 1) * width, width)
    total = scratch[(nodes + 2) * width : (nodes + 3) * width]
    state_task_input(observation, task, inputs)
    x = row(sources, 0, width)
    linear(flat, table, DRNET_STEM, inputs, x, True)
    active = np.zeros(nodes + 1, np.bool_)
    for cell in range(cells):
        first = _cell_entry(dims, cell)
        logits = mlp(flat, table, first, dims[D_GATE_LAYERS], x, work)
        for e in range(edges.shape[1]):
            gates[cell, e] = logits[0, e] > 0
        active[0] = True
        active[1:] = False
        total[:] = 0.0
        ran = 0
        for node in range(nodes):
            has_input = False
            for e in range(edges.shape[1]):
                source = edges[0, e]
                if edges[1, e] != node or not gates[cell, e] or not active[source]:
                    continue
                values = sources[source * width : (source + 1) * width]
                if has_input:
                    node_input[0, :] += values
                else:
                    node_input[0, :] = values
                    has_input = True
            if not has_input:
                continue
            output = row(sources, (node + 1) * width, width)
            linear(flat, table, first + 2 * (dims[D_GATE_LAYERS] + node), node_input, output, True)
            active[node + 1] = True
            total += output[0]
            ran += 1
        if ran > 0:
            for i in range(width):
                sources[i] = sources[i] + total[i] / np.float32(nodes)
    linear(flat, table, DRNET_MU, x, action, False)
    bounded_action(flat, table, BOUNDS, dims[B_UNIT_BOUNDS], action)

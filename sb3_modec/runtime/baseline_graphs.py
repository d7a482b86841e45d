"""ONNX graphs of the baselines' deployed passes (export side: needs the ``onnx`` package, not torch).

Built with :class:`~sb3_modec.runtime.graphs.GraphBuilder`, weights embedded (each graph is small, or holds its own
slice of the weights). Every graph is batch 1, with inputs ``observation`` (1, obs) and ``task`` (1, tasks):

* :func:`gate_graph`: a one-model baseline's configuration choice (DS-Net's width gate, RL-AA's high-level policy):
  its MLP on ``(state, task, K / N)``, the configurations over the budget masked out, the argmax;
* :func:`mlp_actor_graph`: one configuration's actor (a DS-Net width or an RL-AA actor): an MLP on
  ``concat(state, task)`` whose last layer is the mean head, then the action head;
* :func:`logits_graph`: an MLP on ``concat(state, task)`` giving logits (D2NN's control nodes).

MoDeC's actor templates (:func:`~sb3_modec.runtime.graphs.template_graph`) serve D2NN's soft-modular actor as they are.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper

from sb3_modec.runtime.graphs import GraphBuilder, action_head, value_info

Layers = Sequence[tuple[np.ndarray, np.ndarray]]


def _state_inputs(observation_dim: int, num_tasks: int) -> list[onnx.ValueInfoProto]:
    return [value_info("observation", [1, observation_dim]), value_info("task", [1, num_tasks])]


def gate_graph(layers: Layers, observation_dim: int, num_tasks: int, feasible: np.ndarray) -> onnx.ModelProto:
    """
    The deterministic choice of :meth:`sb3_modec.nets.budget_gate.BudgetGate.select`: the argmax of the gate's logits
    over the configurations feasible at K (the first of equal maxima, as torch's ``argmax``).

    :param layers: The gate MLP's (W (in, out), b (out,)), input-major
    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param feasible: (N, C) bool: configuration c fits the module budget K = row + 1
    :return: a model with inputs ``observation``, ``task``, ``k`` (1,) int64 in 1..N (checked by the runtime) and
        output ``configuration`` (1,) int64
    """
    num_budgets = feasible.shape[0]
    builder = GraphBuilder()
    k_float = builder.op("Cast", ["k"], to=TensorProto.FLOAT)
    column = builder.constant(np.array([1, 1], np.int64), "shape.column")
    fraction = builder.op("Div", [builder.op("Reshape", [k_float, column]), builder.constant(np.float32(num_budgets))])
    logits = builder.mlp(builder.op("Concat", ["observation", "task", fraction], axis=1), layers)
    row = builder.op("Sub", ["k", builder.constant(np.array([1], np.int64), "one")])
    allowed = builder.op("Gather", [builder.constant(np.asarray(feasible, bool), "feasible"), row], axis=0)
    masked = builder.op("Where", [allowed, logits, builder.constant(np.float32(-np.inf), "minus_inf")])
    builder.nodes.append(helper.make_node("ArgMax", [masked], ["configuration"], axis=1, keepdims=0))
    inputs = [*_state_inputs(observation_dim, num_tasks), value_info("k", [1], TensorProto.INT64)]
    return builder.model(inputs, [value_info("configuration", [1], TensorProto.INT64)], "gate")


def mlp_actor_graph(
    layers: Layers, observation_dim: int, num_tasks: int, low: np.ndarray, high: np.ndarray
) -> onnx.ModelProto:
    """
    One configuration's deterministic actor: an MLP on ``concat(state, task)``, its last layer the Gaussian's mean
    (only the mean's rows of the net's output layer: the log std does not act), then the action head.

    :param layers: (W (in, out), b (out,)) of each layer the configuration runs, input-major, the last of action_dim
    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param low: The action space's lower bounds
    :param high: Its upper bounds
    :return: a model with inputs ``observation``, ``task`` and output ``action`` (1, action_dim)
    """
    builder = GraphBuilder()
    mean = builder.mlp(builder.op("Concat", ["observation", "task"], axis=1), layers)
    action_head(builder, mean, np.asarray(low, np.float32), np.asarray(high, np.float32))
    outputs = [value_info("action", [1, int(layers[-1][0].shape[1])])]
    return builder.model(_state_inputs(observation_dim, num_tasks), outputs, "actor")


def logits_graph(layers: Layers, observation_dim: int, num_tasks: int) -> onnx.ModelProto:
    """
    An MLP on ``concat(state, task)``: D2NN's control nodes' keep logits.

    :return: a model with inputs ``observation``, ``task`` and output ``logits`` (1, outputs)
    """
    builder = GraphBuilder()
    logits = builder.mlp(builder.op("Concat", ["observation", "task"], axis=1), layers)
    builder.nodes.append(helper.make_node("Identity", [logits], ["logits"]))
    outputs = [value_info("logits", [1, int(layers[-1][0].shape[1])])]
    return builder.model(_state_inputs(observation_dim, num_tasks), outputs, "logits")

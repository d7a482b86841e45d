"""ONNX graphs of the deployed pass (export side: needs the ``onnx`` package, not torch).

The actor's weights live once in a raw float32 file (:data:`WEIGHTS_FILE`); every actor graph references them as
*external* initializers by name, so that the runtime can hand ONNX Runtime one shared copy
(``SessionOptions.add_initializer``) for any number of graphs. Three kinds of graph:

* the **selector graph**: pi_ms's scores of the N modules from ``(observation, task, k / N)`` (weights embedded);
* a **template** per *count pattern* (the number of selected modules of each layer): the routing network, then one
  ``Gemm`` per selected module on the weights of its *slot*, and index tensors for the routing rows and columns of
  the selected modules. Slots and index tensors are graph *inputs*: the runtime runs one session per template and
  binds, per mask, each slot to the selected module's weights and the index tensors to the mask's (an
  ``IOBinding`` per mask, bound once; no weights are gathered or copied at run time);
* the **generic graph**: the dense masked pass (every module runs, the mask is an input), correct for any mask; the
  runtime uses it only for a mask whose count pattern has no session, and counts those calls.

The numbers are those of :class:`sb3_modec.nets.SoftModularNet`'s sparse pass: the same routing, the same
renormalisation of routing weights over the active source modules, the same bypass of a layer with no module.
Specialised graphs are batch-1 (the deployed pass); the selector and generic graphs take any batch size.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from sb3_modec.nets.deployed_pass import DeployedPlan, MixingStep, deployed_plan, unit_action_bounds

OPSET_VERSION = 17
IR_VERSION = 8
WEIGHTS_FILE = "weights.bin"
GENERIC_NAME = "generic.onnx"


def template_name(counts: Sequence[int]) -> str:
    """File name of the template of a count pattern, e.g. ``actor_4022.onnx``."""
    return "actor_" + "".join(str(int(count)) for count in counts) + ".onnx"


def count_patterns(num_layers: int, num_modules: int) -> Iterable[tuple[int, ...]]:
    """Every count pattern with at least one module: (c_1, ..., c_L), 0 <= c_l <= M, sum >= 1."""
    return (counts for counts in itertools.product(range(num_modules + 1), repeat=num_layers) if sum(counts) > 0)


class WeightLayout:
    """
    Where each named array lies in the weights file (float32, C order, concatenated).

    :param arrays: name -> array, in file order
    """

    def __init__(self, arrays: dict[str, np.ndarray]) -> None:
        self.arrays = {name: np.ascontiguousarray(array, dtype=np.float32) for name, array in arrays.items()}
        self.entries: dict[str, tuple[int, tuple[int, ...]]] = {}
        offset = 0
        for name, array in self.arrays.items():
            self.entries[name] = (offset, tuple(int(d) for d in array.shape))
            offset += array.nbytes
        self.size = offset

    def write(self, path: str) -> None:
        with open(path, "wb") as file:
            for array in self.arrays.values():
                file.write(array.tobytes())

    def shape(self, name: str) -> tuple[int, ...]:
        return self.entries[name][1]


class GraphBuilder:
    """
    Accumulates nodes and initializers with unique names.

    :param layout: Weights of the external file, referenced by :meth:`external`
    """

    def __init__(self, layout: WeightLayout | None = None) -> None:
        self.layout = layout
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: dict[str, onnx.TensorProto] = {}
        #: Inputs the runtime binds per mask (a template's slots and index tensors), by name
        self.bound_inputs: dict[str, onnx.ValueInfoProto] = {}
        self._count = 0

    def name(self, prefix: str) -> str:
        self._count += 1
        return f"{prefix}_{self._count}"

    def constant(self, value: np.ndarray, name: str | None = None) -> str:
        name = name or self.name("c")
        self.initializers[name] = numpy_helper.from_array(np.ascontiguousarray(value), name)
        return name

    def external(
        self, name: str, source: str | None = None, index: int | None = None, shape: Sequence[int] | None = None
    ) -> str:
        """
        An initializer read from the weights file: the array ``source`` (default ``name``), or its ``index``-th
        sub-array along the first axis, optionally with another ``shape`` of the same size.
        """
        assert self.layout is not None
        if name not in self.initializers:
            offset, full_shape = self.layout.entries[source or name]
            sub_shape = full_shape if index is None else full_shape[1:]
            if index is not None:
                offset += index * 4 * int(np.prod(sub_shape))
            shape = tuple(sub_shape if shape is None else shape)
            assert int(np.prod(shape)) == int(np.prod(sub_shape))
            tensor = TensorProto(name=name, data_type=TensorProto.FLOAT, dims=shape)
            tensor.data_location = TensorProto.EXTERNAL
            for key, value in (("location", WEIGHTS_FILE), ("offset", str(offset)), ("length", str(4 * int(np.prod(shape))))):
                entry = tensor.external_data.add()
                entry.key, entry.value = key, value
            self.initializers[name] = tensor
        return name

    def bound_input(self, name: str, shape: Sequence[int], elem_type: int = TensorProto.FLOAT) -> str:
        """An input of the graph that the runtime binds per mask (declared once, however often it is read)."""
        if name not in self.bound_inputs:
            self.bound_inputs[name] = value_info(name, shape, elem_type)
        return name

    def op(self, op_type: str, inputs: list[str], **attributes: object) -> str:
        output = self.name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, inputs, [output], **attributes))
        return output

    def gemm(self, x: str, weight: str, bias: str) -> str:
        return self.op("Gemm", [x, weight, bias])

    def mlp(self, x: str, layers: Sequence[tuple[np.ndarray, np.ndarray]]) -> str:
        """An MLP with ReLU between its layers, its weights embedded: ``layers`` are (W (in, out), b (out,))."""
        for index, (weight, bias) in enumerate(layers):
            x = self.gemm(x, self.constant(weight), self.constant(bias))
            if index < len(layers) - 1:
                x = self.op("Relu", [x])
        return x

    def model(self, inputs: list[onnx.ValueInfoProto], outputs: list[onnx.ValueInfoProto], name: str) -> onnx.ModelProto:
        inputs = [*inputs, *self.bound_inputs.values()]
        graph = helper.make_graph(self.nodes, name, inputs, outputs, list(self.initializers.values()))
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET_VERSION)], producer_name="sb3_modec")
        model.ir_version = IR_VERSION
        return model


def value_info(name: str, shape: Sequence[int | str], elem_type: int = TensorProto.FLOAT) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, elem_type, list(shape))


def selector_graph(layers: list[tuple[np.ndarray, np.ndarray]], observation_dim: int, num_tasks: int) -> onnx.ModelProto:
    """
    pi_ms's scores and its top-K: an MLP with ReLU between its layers on ``concat(observation, task, k_fraction)``.

    :param layers: (W (in, out), b (out,)) of each linear layer, input-major
    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :return: a model with inputs ``observation``, ``task``, ``k_fraction`` (B, 1) float (K / N) and ``k`` (1,) int64,
        and outputs ``scores`` (B, N) and ``indices`` (B, K), the K best-scoring modules
    """
    builder = GraphBuilder()
    x = builder.mlp(builder.op("Concat", ["observation", "task", "k_fraction"], axis=1), layers)
    builder.nodes.append(helper.make_node("Identity", [x], ["scores"]))
    builder.nodes.append(helper.make_node("TopK", ["scores", "k"], ["top_scores", "indices"], axis=-1, largest=1, sorted=1))
    inputs = [
        value_info("observation", ["batch", observation_dim]),
        value_info("task", ["batch", num_tasks]),
        value_info("k_fraction", ["batch", 1]),
        value_info("k", [1], TensorProto.INT64),
    ]
    outputs = [
        value_info("scores", ["batch", int(layers[-1][0].shape[1])]),
        value_info("indices", ["batch", "k"], TensorProto.INT64),
    ]
    return builder.model(inputs, outputs, "pi_ms_top_k")


def state_encoding(builder: GraphBuilder) -> str:
    """f(s, task): the state encoder on the state and the task one-hot (see :mod:`sb3_modec.nets.soft_modular`)."""
    state_and_task = builder.op("Concat", ["observation", "task"], axis=1)
    return builder.gemm(state_and_task, builder.external("enc.w"), builder.external("enc.b"))


def _routing(builder: GraphBuilder, num_layers: int, num_modules: int) -> tuple[str, list[str], str]:
    """The whole routing network (the generic graph's): ReLU(f(s, task)) (B, W), the logits of the L - 1 routing tensors
    (B, M, M) and of the final weights (B, M) (their probabilities condition the later heads)."""
    m = num_modules
    encoded = state_encoding(builder)
    embedding = builder.op("Relu", [builder.op("Mul", [encoded, builder.op("MatMul", ["task", builder.external("task.w")])])])
    hidden = builder.gemm(embedding, builder.external("rh.w"), builder.external("rh.b"))
    routing_input = builder.op("Relu", [hidden])
    routing_logits, flat_probs = [], []
    final = ""
    square = builder.constant(np.array([-1, m, m], dtype=np.int64), "shape.square")
    flat = builder.constant(np.array([-1, m * m], dtype=np.int64), "shape.flat")
    for layer in range(num_layers):
        if layer > 0:
            condition_input = flat_probs[0] if layer == 1 else builder.op("Concat", flat_probs, axis=1)
            condition = builder.gemm(condition_input, builder.external(f"cond{layer}.w"), builder.external(f"cond{layer}.b"))
            routing_input = builder.op("Relu", [builder.op("Mul", [condition, hidden])])
        logits = builder.gemm(routing_input, builder.external(f"head{layer}.w"), builder.external(f"head{layer}.b"))
        if layer < num_layers - 1:
            routing_logits.append(builder.op("Reshape", [logits, square]))
            prob = builder.op("Softmax", [routing_logits[-1]], axis=-1)  # conditions the later heads
            flat_probs.append(builder.op("Reshape", [prob, flat]))
        else:
            final = logits
    return builder.op("Relu", [encoded]), routing_logits, final


def action_head(
    builder: GraphBuilder, mean: str, low: np.ndarray, high: np.ndarray, bounds: tuple[str, str] | None = None
) -> str:
    """
    Deterministic action in the env's bounds from the Gaussian's mean: tanh(mean) unscaled as SB3's
    ``unscale_action`` (``low + (a + 1) (high - low) / 2``, folded into one scale and one shift), then clipped to the
    bounds against float rounding, as the graph's output ``action``. With bounds of [-1, 1] the action is tanh(mean)
    itself (:func:`~sb3_modec.nets.deployed_pass.action_head_kernels` counts the operators).

    :param builder: The graph
    :param mean: The mean's tensor
    :param low: The action space's lower bounds
    :param high: Its upper bounds
    :param bounds: Names of initializers holding ``(low, high)`` for the clip (default: embedded constants)
    """
    action = builder.op("Tanh", [mean])
    if not unit_action_bounds(low, high):
        half_range = builder.constant(((high - low) / 2).astype(np.float32), "half_range")
        middle = builder.constant((low + (high - low) / 2).astype(np.float32), "middle")
        unscaled = builder.op("Add", [builder.op("Mul", [action, half_range]), middle])
        low_name, high_name = bounds or (builder.constant(low.astype(np.float32)), builder.constant(high.astype(np.float32)))
        action = builder.op("Max", [builder.op("Min", [unscaled, high_name]), low_name])
    builder.nodes.append(helper.make_node("Identity", [action], ["action"]))
    return action


def _head(builder: GraphBuilder, latent: str) -> str:
    """The actor's action head, mu's weights and the bounds read from the weights file (:func:`action_head`)."""
    assert builder.layout is not None
    mean = builder.gemm(latent, builder.external("mu.w"), builder.external("mu.b"))
    low, high = builder.layout.arrays["low"], builder.layout.arrays["high"]
    bounds = None if unit_action_bounds(low, high) else (builder.external("low"), builder.external("high"))
    return action_head(builder, mean, low, high, bounds)


def _template_routing(builder: GraphBuilder, plan: DeployedPlan, encoded: str) -> list[dict[str, str]]:
    """
    The routing heads a template's plan needs (none, or heads 0 .. H - 1), each as the forms its mixing and the
    later heads read: ``"logits"`` ((M, M), or (1, M) for the final head) and ``"probs"`` (their softmax).
    """
    heads: list[dict[str, str]] = []
    if plan.routing_heads == 0:
        return heads
    m = plan.num_modules
    task_embedding = builder.op("MatMul", ["task", builder.external("task.w")])
    embedding = builder.op("Relu", [builder.op("Mul", [encoded, task_embedding])])
    hidden = builder.gemm(embedding, builder.external("rh.w"), builder.external("rh.b"))
    routing_input = builder.op("Relu", [hidden])
    flat_probs: list[str] = []
    for head in range(plan.routing_heads):
        if head > 0:
            condition_input = flat_probs[0] if head == 1 else builder.op("Concat", flat_probs, axis=1)
            condition = builder.gemm(condition_input, builder.external(f"cond{head}.w"), builder.external(f"cond{head}.b"))
            routing_input = builder.op("Relu", [builder.op("Mul", [condition, hidden])])
        logits = builder.gemm(routing_input, builder.external(f"head{head}.w"), builder.external(f"head{head}.b"))
        mixing, later = plan.steps[head].mixing, head < plan.routing_heads - 1
        forms = {"logits": logits}
        if head == plan.num_layers - 1:
            if mixing == "full":
                forms["probs"] = builder.op("Softmax", [logits], axis=-1)
        else:
            forms["logits"] = builder.op("Reshape", [logits, builder.constant(np.array([m, m], np.int64), "shape.square")])
            if later or mixing in ("full", "rows"):
                forms["probs"] = builder.op("Softmax", [forms["logits"]], axis=-1)
            if later:
                flat = builder.constant(np.array([1, m * m], np.int64), "shape.flat")
                flat_probs.append(builder.op("Reshape", [forms["probs"], flat]))
        heads.append(forms)
    return heads


def _routed(builder: GraphBuilder, step: MixingStep, head: dict[str, str], sources: str | list[str], prefix: str) -> str:
    """
    A mixing's routed inputs ReLU(P @ sources) (T, W), P the routing rows over the active sources: as they are
    (``"full"``), a gather of rows (``"rows"``, bound input ``{prefix}.rows`` (T,)), or a softmax over the gathered
    logits of the (target, source) pairs (``"subset"``, bound input ``{prefix}.pairs`` (T, S, 2); the final mixing's
    ``final.cols`` (S,)).
    """
    if step.mixing == "full":
        routing = head["probs"]
    elif step.mixing == "rows":
        rows = builder.bound_input(f"{prefix}.rows", [step.count], TensorProto.INT64)
        routing = builder.op("Gather", [head["probs"], rows])
    elif prefix == "final":
        cols = builder.bound_input("final.cols", [step.sources], TensorProto.INT64)
        routing = builder.op("Softmax", [builder.op("Gather", [head["logits"], cols], axis=1)], axis=-1)
    else:
        pairs = builder.bound_input(f"{prefix}.pairs", [step.targets, step.sources, 2], TensorProto.INT64)
        routing = builder.op("Softmax", [builder.op("GatherND", [head["logits"], pairs])], axis=-1)
    return builder.op("Relu", [builder.op("MatMul", [routing, _stack(builder, sources)])])


def template_graph(
    layout: WeightLayout, counts: Sequence[int], observation_dim: int, num_tasks: int, action_dim: int
) -> onnx.ModelProto:
    """
    The batch-1 actor for every mask with these per-layer module counts, as :func:`sb3_modec.nets.deployed_pass.deployed_plan`
    lays it out: only the routing heads that a mixing needs, no mixing where a layer reads a single source.

    Inputs the runtime binds per mask, besides ``observation`` and ``task``: ``l{l}.slot{i}.w`` / ``.b`` (the weights
    of the i-th selected module of layer l), ``l{l}.rows`` (a partial layer's selected modules: its routing rows),
    ``l{l}.pairs`` ((target, source) index pairs of the routing logits when the previous layer is partial) and
    ``final.cols`` (the last partial layer's modules); a template declares those its pattern reads. A layer's sources
    are its previous layer's module outputs (or the M routed inputs a bypassed layer passes on); a mixing's routed
    inputs feed one module ``Gemm`` each.

    :param layout: The weights file's layout
    :param counts: (c_1, ..., c_L), each in 0..M, at least one > 0
    :return: a model with inputs ``observation`` (1, obs), ``task`` (1, tasks) and output ``action`` (1, action_dim)
    """
    m = layout.shape("mod0.w")[0]
    plan = deployed_plan(counts, m)
    builder = GraphBuilder(layout)
    encoded = state_encoding(builder)
    stream = builder.op("Relu", [encoded])
    heads = _template_routing(builder, plan, encoded)

    weight_shapes = [layout.shape(f"mod{layer}.w")[1:] for layer in range(plan.num_layers)]
    bias_shapes = [layout.shape(f"mod{layer}.b")[1:] for layer in range(plan.num_layers)]

    def run_modules(layer: int, inputs: list[str]) -> list[str]:
        return [
            builder.gemm(
                x,
                builder.bound_input(f"l{layer}.slot{i}.w", weight_shapes[layer]),
                builder.bound_input(f"l{layer}.slot{i}.b", bias_shapes[layer]),
            )
            for i, x in enumerate(inputs)
        ]

    # sources: one vector (1, W), a (S, W) matrix of routed inputs, or a list of S module outputs (1, W)
    sources: str | list[str] = run_modules(0, [stream] * plan.counts[0]) if plan.counts[0] > 0 else stream
    relu_inputs = plan.relu_inputs()
    for index, step in enumerate(plan.steps):
        layer = index + 1
        if step.mixing == "none":
            single = sources[0] if isinstance(sources, list) else sources
            routed = builder.op("Relu", [single]) if relu_inputs[index] else single
            inputs = [routed] * step.count
        else:
            routed = _routed(builder, step, heads[index], sources, "final" if layer == plan.num_layers else f"l{layer}")
            if step.count <= 1:
                inputs = [routed] * step.count
            else:
                inputs = [builder.name("split") for _ in range(step.count)]
                builder.nodes.append(helper.make_node("Split", [routed], inputs, axis=0))
        if layer == plan.num_layers:
            _head(builder, routed)
        elif step.count == 0:  # bypassed layer: its slots pass their routed inputs on
            sources = routed
        else:
            sources = run_modules(layer, inputs)
    inputs = [value_info("observation", [1, observation_dim]), value_info("task", [1, num_tasks])]
    return builder.model(inputs, [value_info("action", [1, action_dim])], "actor_" + "".join(map(str, counts)))


def _stack(builder: GraphBuilder, sources: str | list[str]) -> str:
    """Sources as one (S, W) matrix: a list of (1, W) module outputs is concatenated (one output is used as it is)."""
    if isinstance(sources, str):
        return sources
    return sources[0] if len(sources) == 1 else builder.op("Concat", sources, axis=0)


def generic_graph(
    layout: WeightLayout, num_layers: int, observation_dim: int, num_tasks: int, action_dim: int
) -> onnx.ModelProto:
    """
    The actor for any mask given as an input: the dense masked pass (every module runs; routing weights masked and
    renormalised over the active sources; a layer with no active module passes its routed inputs on).

    :return: a model with inputs ``observation``, ``task``, ``mask`` (N,) float 0/1 and output ``action``
    """
    m, width = layout.shape("mod0.w")[:2]
    builder = GraphBuilder(layout)
    stream, routing_logits, final = _routing(builder, num_layers, m)
    axis1 = builder.constant(np.array([1], np.int64), "axis.1")
    axis0 = builder.constant(np.array([0], np.int64), "axis.0")
    layer_mask = builder.op("Reshape", ["mask", builder.constant(np.array([num_layers, m], np.int64), "shape.mask")])
    ones = builder.constant(np.ones(m, np.float32), "ones")
    zero = builder.constant(np.float32(0.0), "zero")
    expand = builder.constant(np.array([1, m, 1], np.int64), "shape.expand")
    sources = builder.op("Expand", [builder.op("Unsqueeze", [stream, axis1]), expand])
    active = ones
    minus_infinity = builder.constant(np.float32(-np.inf), "minus_infinity")

    def mix(logits: str, sources: str, active: str) -> str:
        """Renormalised over the active sources as the torch pass does it: a softmax of their logits (no underflow)."""
        masked = builder.op("Where", [builder.op("Greater", [active, zero]), logits, minus_infinity])
        return builder.op("MatMul", [builder.op("Softmax", [masked], axis=-1), sources])

    for layer in range(num_layers):
        inputs = sources if layer == 0 else builder.op("Relu", [mix(routing_logits[layer - 1], sources, active)])
        per_module = builder.op("Transpose", [inputs], perm=[1, 0, 2])  # (M, B, W)
        weight = builder.external(f"mod{layer}.w")
        bias = builder.external(f"l{layer}.all.b", f"mod{layer}.b", shape=(m, 1, width))
        outputs = builder.op(
            "Transpose", [builder.op("Add", [builder.op("MatMul", [per_module, weight]), bias])], perm=[1, 0, 2]
        )
        row = builder.constant(np.array([layer], np.int64), f"row{layer}")
        layer_active = builder.op("Squeeze", [builder.op("Gather", [layer_mask, row], axis=0), axis0])
        bypass = builder.op("Equal", [builder.op("ReduceSum", [layer_active], keepdims=1), zero])  # (1,)
        sources = builder.op("Where", [bypass, inputs, outputs])
        active = builder.op("Where", [bypass, ones, layer_active])
    latent = builder.op(
        "Relu", [builder.op("Squeeze", [mix(builder.op("Unsqueeze", [final, axis1]), sources, active), axis1])]
    )
    _head(builder, latent)
    inputs = [
        value_info("observation", ["batch", observation_dim]),
        value_info("task", ["batch", num_tasks]),
        value_info("mask", [num_layers * m]),
    ]
    return builder.model(inputs, [value_info("action", ["batch", action_dim])], "actor_any_mask")


def save_checked(model: onnx.ModelProto, path: str) -> None:
    """Save a model next to the weights file and run ONNX's checker on it (which resolves the external data)."""
    onnx.save(model, path)
    onnx.checker.check_model(path)

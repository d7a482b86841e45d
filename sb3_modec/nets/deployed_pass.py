"""
The structure of the soft-modular net's deployed batch-1 pass for one per-layer module-count pattern.

What the deployment runtime executes for a mask (:func:`sb3_modec.runtime.graphs.template_graph`) and what the
simulated devices model (:meth:`sb3_modec.nets.SoftModularNet.flops` / ``kernel_count``) are both read from this
plan, so that the two cannot drift apart.

The plan leaves out the work that cannot change the action, which is what makes small K cheap on a real device:

* **A layer whose modules read a single source needs no routing.** The routing weights into a target are
  renormalised over the active sources; over one source that weight is exactly 1, so the routed input is
  ``ReLU(source)`` whatever the routing network computed. The same holds where every source is a copy of one
  vector (the ``M`` pass-through slots of a bypassed layer fed by a single source): the renormalised weights sum
  to 1, so their mix is that vector (exact up to float rounding, about 1e-7). The final mixing is treated alike.
* **The routing network runs only as far as a mixing needs it.** The mixing into layer ``l`` uses routing head
  ``l - 1`` (the final mixing head ``L - 1``), and head ``j`` needs the probabilities of heads ``0 .. j - 1`` (its
  condition). A pattern whose layers all read single sources (e.g. one module per layer) runs no routing at all:
  only ``f(s, task)``, its modules and the action head.
* **Renormalised routing over a subset of sources is a softmax over that subset's logits**:
  ``p_ij / sum_{j in A} p_ij = exp(z_ij) / sum_{j in A} exp(z_ij)``, so a partial mixing gathers the logits it
  needs and takes one softmax (2 operators) instead of gathering, summing and dividing probabilities.

The numbers are those of :class:`~sb3_modec.nets.SoftModularNet`'s sparse pass (same routing, renormalisation and
bypass), up to float rounding.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: How a layer's (or the final) routed inputs are formed from its sources:
#: ``"none"``: one distinct source, the input is ReLU(source) (no routing);
#: ``"full"``: every target from every source, the routing probabilities as they are;
#: ``"rows"``: some targets from every source (a gather of probability rows, which already sum to one);
#: ``"subset"``: from a subset of the sources (a gather of logits and a softmax over them)
MIXINGS = ("none", "full", "rows", "subset")


@dataclass(frozen=True)
class MixingStep:
    """
    The routed inputs of one module layer (or of the final mixing).

    :param count: Selected modules of the layer (0: bypassed; the final mixing has 1 target)
    :param sources: Distinct source vectors it reads (1 where it reads a single one or copies of one)
    :param targets: Routed inputs computed (``count``, or ``M`` slots for a bypassed layer, 1 for the final mixing)
    :param mixing: One of :data:`MIXINGS`
    """

    count: int
    sources: int
    targets: int
    mixing: str


@dataclass(frozen=True)
class DeployedPlan:
    """
    The deployed pass of one count pattern (see the module docstring).

    :param counts: Selected modules per layer
    :param num_modules: M, modules per layer
    :param layers: The mixing into each layer ``l >= 1`` (index ``l - 1``)
    :param final: The final mixing over the last layer's outputs
    :param routing_heads: How many routing heads run (0: no routing network; ``L``: all of it)
    """

    counts: tuple[int, ...]
    num_modules: int
    layers: tuple[MixingStep, ...]
    final: MixingStep
    routing_heads: int

    @property
    def num_layers(self) -> int:
        return len(self.counts)

    @property
    def steps(self) -> tuple[MixingStep, ...]:
        """The mixings in order: into layers 1 .. L - 1, then the final one."""
        return (*self.layers, self.final)

    def relu_inputs(self) -> list[bool]:
        """
        Per step of :attr:`steps`: whether a single-source input takes a ReLU of its own (not where the source is
        already non-negative: ReLU(f(s, task)) or a routed input passed on by a bypassed layer).
        """
        needs, nonnegative = [], self.counts[0] == 0  # a bypassed first layer passes ReLU(f(s, task)) on
        for step in self.steps:
            needs.append(step.mixing == "none" and not nonnegative)
            nonnegative = step.count == 0
        return needs

    def head_outputs(self, head: int) -> int:
        """Outputs of routing head ``head``: M x M routing logits, or the M final weights for the last head."""
        return self.num_modules if head == self.num_layers - 1 else self.num_modules**2

    def routing_parameters(self, num_tasks: int, width: int, routing_width: int) -> int:
        """Weights and biases of the routing network that the pass reads (none if no routing head runs)."""
        if self.routing_heads == 0:
            return 0
        r, m2 = routing_width, self.num_modules**2
        total = num_tasks * width + width * r + r  # h(task) (no bias), routing hidden
        for head in range(self.routing_heads):
            outputs = self.head_outputs(head)
            total += r * outputs + outputs + (head * m2 * r + r if head > 0 else 0)  # head, its condition
        return total

    def flops(self, observation_dim: int, num_tasks: int, width: int, routing_width: int) -> int:
        """Multiply-adds of the pass: every matmul it runs and the weighted sums of its mixings."""
        r = routing_width
        total = (observation_dim + num_tasks) * width  # f(s, task)
        if self.routing_heads > 0:
            total += num_tasks * width + width * r  # h(task), routing hidden
            for head in range(self.routing_heads):
                total += r * self.head_outputs(head)  # routing head
                total += head * self.num_modules**2 * r  # its condition on the previous heads' probabilities
        total += sum(count * width * width for count in self.counts)
        for step in self.steps:
            if step.mixing != "none":
                total += step.targets * step.sources * width
        return int(total)

    def kernel_count(self) -> int:
        """
        Operators of the runtime's graph for this pattern, the action head excepted (a test checks it against the
        graph): the ``Concat`` of state and task, ``f(s, task)`` and its ReLU (3); if any routing head runs, the task
        embedding, routing input and hidden layer (5), per head its ``Gemm``, a later head's condition (``Concat`` from
        the third head on, ``Gemm``, ``Mul``, ``ReLU``) and the probabilities read from it (see :meth:`_head_kernels`);
        one ``Gemm`` per module; per mixing the selection of its routing (0-2), the ``Concat`` of separate module
        outputs, the ``MatMul``, its ReLU and the ``Split`` of its output among several modules; a single-source
        input's ReLU where needed.
        """
        total = 3 + sum(self.counts)
        if self.routing_heads > 0:
            total += 5 + sum(self._head_kernels(head) for head in range(self.routing_heads))
        for index, (step, relu) in enumerate(zip(self.steps, self.relu_inputs(), strict=True)):
            if step.mixing == "none":
                total += int(relu)
                continue
            total += {"full": 0, "rows": 1, "subset": 2}[step.mixing]
            total += int(self.counts[index] > 1)  # Concat of the previous layer's module outputs
            total += 2 + int(step.count > 1)  # MatMul, ReLU, Split
        return total

    def _head_kernels(self, head: int) -> int:
        """
        Routing head ``head``: its condition (from the second head on), its ``Gemm``, and the forms of its output the
        pass reads: the (M, M) logits (a ``Reshape``) for a gather, their ``Softmax`` for a full or row mixing or a
        later head's condition, and the flat probabilities (a ``Reshape``) for that condition.
        """
        kernels = 1 + (3 + int(head >= 2) if head > 0 else 0)
        conditions_later = head < self.routing_heads - 1
        mixing = self.steps[head].mixing
        if head == self.num_layers - 1:  # the final weights: (1, M), no reshape
            return kernels + int(mixing == "full")
        kernels += 1  # Reshape to (M, M)
        kernels += int(conditions_later or mixing in ("full", "rows"))  # Softmax
        return kernels + int(conditions_later)  # flat Reshape


def unit_action_bounds(low: Sequence[float], high: Sequence[float]) -> bool:
    """Whether the action bounds are [-1, 1] in every dimension: the action is then tanh(mu) itself."""
    return all(float(value) == -1.0 for value in low) and all(float(value) == 1.0 for value in high)


def action_head_kernels(low: np.ndarray, high: np.ndarray) -> int:
    """
    Operators of the deterministic action head: ``Gemm``, ``Tanh``, and the rescaling and clip to bounds other than
    [-1, 1].

    :param low: The action space's lower bounds (any shape)
    :param high: Its upper bounds
    """
    return 2 if unit_action_bounds(np.reshape(low, -1), np.reshape(high, -1)) else 6


def deployed_plan(counts: Sequence[int], num_modules: int) -> DeployedPlan:
    """
    The deployed pass of a count pattern.

    :param counts: Selected modules per layer, each in 0..M, at least one in all
    :param num_modules: M, modules per layer
    """
    counts = tuple(int(count) for count in counts)
    m = num_modules
    if not counts or not all(0 <= count <= m for count in counts) or sum(counts) < 1:
        raise ValueError(f"a count pattern needs 0..{m} modules per layer and at least one in all, got {counts}")
    # Distinct sources after layer 0: its module outputs, or ReLU(f(s, task)) passed through a bypass
    sources = counts[0] if counts[0] > 0 else 1
    layers = []
    for count in counts[1:]:
        targets = count if count > 0 else m
        if sources == 1:
            layers.append(MixingStep(count, 1, targets, "none"))
            sources = count if count > 0 else 1  # a bypass of a single source passes copies of one vector
            continue
        partial_rows, partial_sources = 0 < count < m, sources < m
        mixing = "subset" if partial_sources else ("rows" if partial_rows else "full")
        layers.append(MixingStep(count, sources, targets, mixing))
        sources = targets
    final = MixingStep(1, sources, 1, "none" if sources == 1 else ("subset" if sources < m else "full"))
    needed = [index for index, step in enumerate((*layers, final)) if step.mixing != "none"]
    routing_heads = max(needed) + 1 if needed else 0
    return DeployedPlan(counts, m, tuple(layers), final, routing_heads)

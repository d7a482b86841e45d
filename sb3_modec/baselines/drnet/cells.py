"""DRNet's network: a stem, then serially connected cells, each a small DAG of nodes whose edges are gated per input.

Cell ``c`` reads its input ``x`` (the previous cell's output; the stem's for the first cell). Its P nodes are
ordered; node ``j`` has one incoming edge from ``x`` and one from each earlier node, ``E = P (P + 1) / 2`` edges in
all, and computes ``n_j = ReLU(W_j (sum_i g_ij src_i) + b_j)`` over the edges whose gate ``g_ij`` is on and whose
source is active. A node without such an edge is inactive: it is not computed and its output is zero. The cell
outputs ``x + (1 / P) sum_j n_j`` (a residual, so a cell whose gates are all off is the identity and costs only its
gate). The gates of a cell come from a small MLP on the cell's input (one logit per edge): the path through the
cell depends on the state.

Three gate modes: ``"full"`` (every edge on, the full-capacity pass; the gates are not computed), ``"deterministic"``
(an edge is on where its logit is > 0) and ``"sample"`` (Gumbel-sigmoid draws with a straight-through gradient:
the forward value is 0/1, the backward pass uses the gradient of the relaxed sigmoid). A batch of one observation
runs only the active nodes and edges (the deployed pass); a larger batch runs every node and multiplies by the
gates and activities, with the same numbers.

Cost (multiply-adds, element-wise operations not counted): the stem, each cell's gate MLP (unless ``"full"``), W per
used edge (the sum of the node inputs), ``W * W`` per active node and W per active node for the cell output.
:meth:`DRNetNet.forward` returns it per sample, differentiable in the straight-through gates (for the cost term of
the loss); :meth:`DRNetNet.flops` counts it for a configuration.
"""

from __future__ import annotations

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_modec.nets.selectors import mlp_flops, selector_mlp

GATE_MODES = ("full", "deterministic", "sample")


class DRNetNet(nn.Module):
    """
    Stem and gated cells of DRNet (the latent of the policy heads).

    :param input_dim: Size of the stem's input (state and task one-hot)
    :param num_cells: Number of cells C
    :param num_nodes: Nodes per cell P
    :param node_width: Width W of every node (and of the stem)
    :param gate_width: Hidden width of each cell's gate MLP
    :param gate_temperature: Temperature of the Gumbel-sigmoid draws in ``"sample"`` mode
    """

    def __init__(
        self,
        input_dim: int,
        num_cells: int = 4,
        num_nodes: int = 4,
        node_width: int = 256,
        gate_width: int = 32,
        gate_temperature: float = 1.0,
    ) -> None:
        super().__init__()
        if min(num_cells, num_nodes, node_width, gate_width) < 1:
            raise ValueError(
                f"num_cells, num_nodes, node_width and gate_width must be >= 1, got {num_cells}, {num_nodes}, "
                f"{node_width}, {gate_width}"
            )
        if gate_temperature <= 0:
            raise ValueError(f"gate_temperature must be > 0, got {gate_temperature}")
        self.input_dim = input_dim
        self.num_cells = num_cells
        self.num_nodes = num_nodes
        self.node_width = node_width
        self.gate_width = gate_width
        self.gate_temperature = gate_temperature
        #: Edge e of a cell goes from source edge_sources[e] (0: the cell input, i: node i - 1) into node edge_targets[e]
        self.edge_sources = [source for target in range(num_nodes) for source in range(target + 1)]
        self.edge_targets = [target for target in range(num_nodes) for _ in range(target + 1)]
        self.num_edges = len(self.edge_sources)
        width = node_width
        self.stem = nn.Linear(input_dim, width)
        self.gates = nn.ModuleList([selector_mlp(width, [gate_width], self.num_edges) for _ in range(num_cells)])
        bound = 1.0 / width**0.5
        self.node_weights = nn.ParameterList(
            [nn.Parameter(th.empty(num_nodes, width, width).uniform_(-bound, bound)) for _ in range(num_cells)]
        )
        self.node_biases = nn.ParameterList(
            [nn.Parameter(th.empty(num_nodes, width).uniform_(-bound, bound)) for _ in range(num_cells)]
        )

    @property
    def configuration_shape(self) -> tuple[int, int]:
        """Shape (C, E) of a configuration: the 0/1 gate of every edge of every cell."""
        return (self.num_cells, self.num_edges)

    def gate_flops(self) -> int:
        """Multiply-adds of one cell's gate MLP at batch 1."""
        return mlp_flops(self.gates[0])

    def full_flops(self) -> int:
        """Multiply-adds of the full-capacity pass (every edge and node, no gate computed)."""
        w, p = self.node_width, self.num_nodes
        return self.input_dim * w + self.num_cells * (self.num_edges * w + p * (w * w + w))

    def min_flops(self) -> int:
        """Multiply-adds of the cheapest gated pass: every gate off, each cell the identity."""
        return self.input_dim * self.node_width + self.num_cells * self.gate_flops()

    def check_configuration(self, configuration: th.Tensor) -> th.Tensor:
        """Validate a (C, E) 0/1 gate configuration and return it as floats."""
        if tuple(configuration.shape) != self.configuration_shape:
            raise ValueError(f"A DRNet configuration has shape {self.configuration_shape}, got {tuple(configuration.shape)}")
        configuration = configuration.float()
        if not th.all((configuration == 0) | (configuration == 1)):
            raise ValueError("DRNet configuration entries (edge gates) must be 0 or 1")
        return configuration

    def activity(self, configuration: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Which edges are used and which nodes run under a configuration.

        :param configuration: (C, E) gates
        :return: (C, E) used edges (gate on and source active) and (C, P) active nodes
        """
        gates = self.check_configuration(configuration.cpu())
        used = th.zeros_like(gates)
        active = th.zeros(self.num_cells, self.num_nodes)
        for edge, (source, target) in enumerate(zip(self.edge_sources, self.edge_targets, strict=True)):
            source_active = 1.0 if source == 0 else active[:, source - 1]
            used[:, edge] = gates[:, edge] * source_active
            active[:, target] = th.maximum(active[:, target], used[:, edge])
        return used, active

    def flops(self, configuration: th.Tensor) -> int:
        """
        Multiply-adds of the batch-1 gated pass with this configuration (gates included).

        :param configuration: (C, E) gates
        """
        used, active = self.activity(configuration)
        w = self.node_width
        total = self.input_dim * w + self.num_cells * self.gate_flops()
        return int(total + used.sum().item() * w + active.sum().item() * (w * w + w))

    def kernel_count(self, configuration: th.Tensor) -> int:
        """
        Operators of the batch-1 gated pass as the deployment runtime runs it (:mod:`sb3_modec.runtime.drnet`; a test
        checks it against the graphs), the policy's action head excepted: the input ``Concat``, the stem's ``Gemm``
        and ReLU; per cell, its gate MLP (each linear and activation, in the graph before the cell's) and the
        threshold of its logits (``logits > 0``: one operator, run in numpy between the graphs), an ``Add`` per used
        edge beyond a node's first, a ``Gemm`` and a ReLU per active node and, when a node ran, the cell output
        ``x + (sum_j n_j) / P`` (an ``Add`` per active node beyond the first, the ``Div``, the residual ``Add``).

        :param configuration: (C, E) gates
        """
        used, active = self.activity(configuration)
        nodes = active.sum(-1)  # every active node reads at least one used edge
        outputs = (nodes + 1) * (nodes > 0)
        per_cell = (used.sum(-1) - nodes) + 2 * nodes + outputs
        return int(3 + self.num_cells * (len(self.gates[0]) + 1) + per_cell.sum().item())

    def param_bytes(self, configuration: th.Tensor) -> int:
        """Bytes of weights the batch-1 gated pass reads: the stem, the gates and the active nodes."""
        _, active = self.activity(configuration)
        weight = self.node_weights[0]
        per_node = (weight[0].numel() + self.node_biases[0][0].numel()) * weight.element_size()
        shared = sum(p.numel() * p.element_size() for name, p in self.named_parameters() if not name.startswith("node_"))
        return int(shared + per_node * active.sum().item())

    def gate_values(self, logits: th.Tensor, mode: str) -> th.Tensor:
        """0/1 gates from logits: ``logits > 0`` (deterministic), or straight-through Gumbel-sigmoid draws (sample)."""
        if mode == "deterministic":
            return (logits > 0).float()
        uniform = th.rand_like(logits).clamp(1e-6, 1 - 1e-6)
        soft = th.sigmoid((logits + th.log(uniform) - th.log1p(-uniform)) / self.gate_temperature)
        return (soft > 0.5).float() + (soft - soft.detach())

    def forward(self, inputs: th.Tensor, mode: str = "full") -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Run the stem and the cells.

        :param inputs: (B, input_dim) state and task one-hot
        :param mode: ``"full"``, ``"deterministic"`` or ``"sample"`` (see the module docstring)
        :return: latent (B, W); gates (B, C, E) (ones in ``"full"`` mode); cost (B,) in multiply-adds
        """
        if mode not in GATE_MODES:
            raise ValueError(f"Unknown gate mode {mode!r}, choose from {GATE_MODES}")
        x = F.relu(self.stem(inputs))
        batch_size, w = x.shape[0], self.node_width
        cost = th.full((batch_size,), float(self.input_dim * w), device=x.device)
        all_gates = []
        for cell in range(self.num_cells):
            if mode == "full":
                gates = th.ones(batch_size, self.num_edges, device=x.device)
            else:
                gates = self.gate_values(self.gates[cell](x), mode)
                cost = cost + self.gate_flops()
            all_gates.append(gates)
            if batch_size == 1:
                x, cell_cost = self._sparse_cell(cell, x, gates[0].detach())
                cost = cost + cell_cost
            else:
                x, cell_cost = self._dense_cell(cell, x, gates)
                cost = cost + cell_cost
        return x, th.stack(all_gates, dim=1), cost

    def _dense_cell(self, cell: int, x: th.Tensor, gates: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Every node of a cell, multiplied by its (straight-through) activity; per-sample cost."""
        w = self.node_width
        ones = th.ones(x.shape[0], device=x.device)
        sources, source_active = [x], [ones]
        inputs = [th.zeros_like(x) for _ in range(self.num_nodes)]
        idle = [ones for _ in range(self.num_nodes)]  # prod over incoming edges of (1 - used)
        cost = th.zeros(x.shape[0], device=x.device)
        edge = 0
        for node in range(self.num_nodes):
            for source in range(node + 1):
                used = gates[:, edge] * source_active[source]
                inputs[node] = inputs[node] + used.unsqueeze(-1) * sources[source]
                idle[node] = idle[node] * (1 - used)
                cost = cost + used * w
                edge += 1
            active = 1 - idle[node]
            output = F.relu(th.addmm(self.node_biases[cell][node], inputs[node], self.node_weights[cell][node]))
            sources.append(active.unsqueeze(-1) * output)
            source_active.append(active)
            cost = cost + active * (w * w + w)
        return x + sum(sources[1:]) / self.num_nodes, cost  # type: ignore[operator]

    def _sparse_cell(self, cell: int, x: th.Tensor, gates: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Batch of one: only the used edges and active nodes of a cell are computed."""
        w = self.node_width
        sources: list[th.Tensor | None] = [x]
        outputs = []
        used_edges, active_nodes = 0, 0
        edge = 0
        for node in range(self.num_nodes):
            node_input = None
            for source in range(node + 1):
                src = sources[source]
                if src is not None and bool(gates[edge] > 0.5):
                    node_input = src if node_input is None else node_input + src
                    used_edges += 1
                edge += 1
            if node_input is None:
                sources.append(None)
                continue
            output = F.relu(th.addmm(self.node_biases[cell][node], node_input, self.node_weights[cell][node]))
            sources.append(output)
            outputs.append(output)
            active_nodes += 1
        cost = th.full((1,), float(used_edges * w + active_nodes * (w * w + w)), device=x.device)
        if not outputs:
            return x, cost
        return x + th.stack(outputs).sum(0) / self.num_nodes, cost

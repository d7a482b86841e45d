"""Soft-modular base network with a module mask (the paper's pi_base, sections 3.2 and 4).

Soft modularization (Yang et al. 2020) as the official code does it: a state encoder ``f`` and a task
embedding ``h(task)`` of equal width, the routing input ``e = f * h(task)``, routing probabilities for the
connections into layer ``l + 1`` computed from ``e`` and all previous layers' routing probabilities (softmax over
the *source* modules), ReLU after mixing, each module a ``Linear`` layer, learned softmax weights over the last
layer's modules, then the output.

MoDeC adds a module mask ``m`` in ``{0, 1}^(L * M)`` (row-major: module ``j`` of layer ``l`` is entry
``l * M + j``). Choices made where the paper is silent, and why:

* **The state encoder reads the task as well**: ``f(s, task)`` (one ``Linear`` over the state and the task one-hot),
  where soft modularization encodes the state alone, ``f(s)``, and lets the task in only through the routing. With
  every module on, that is enough. With few modules it is not: the routing weights of a layer whose source is a single
  module are 1 whatever the task, so a mask with one module (or one per layer) made the action *independent of the
  task* (the same action for every task one-hot, to float precision), and on an env whose state does not show the
  goal (ToyReach) MoDeC's cheapest masks could not tell the tasks apart. Soft modularization's Meta-World
  observations carry the goal, which hid this. Reading the task in ``f`` costs ``num_tasks * W`` multiply-adds and
  gives every mask, down to K = 1, a task-conditioned policy.

* **Inactive modules are not computed** and are removed from the routing graph: the routing weights into a
  target module are renormalised over the *active* source modules of the previous layer (the same for the
  final mixing weights). The routing network itself does not depend on the mask: it is the task- and
  state-conditioned soft structure, the mask only prunes the module graph it routes over. The renormalised weights
  ``p_ij / sum_{k active} p_ik`` are computed from the routing *logits*, as a softmax over the active sources, not
  by dividing probabilities: trained routing grows peaked (docs/results/selector_quality.md, seed 5), and in
  probability space the sum over a set of unlikely sources underflows (0 / 0 in the forward pass, and earlier its
  square in the backward pass divides by 0), which ended a joint phase in NaN.
* **A layer with no active module is bypassed**: each of its module slots passes its routed input through
  unchanged (an identity module), and those ``M`` pass-through vectors are the sources of the next layer. For
  the first layer this forwards ``ReLU(f(s, task))``. This makes ``K = 1`` (a single module in the whole net) a
  valid input, as the paper samples ``K`` from ``{1, ..., N}``; a bypass costs only the weighted sums of the
  mixing, never a matmul.
* **Two forward paths with the same numbers**: one mask for the whole batch (always the case at deployment)
  computes the selected modules only, reading their weights in place (see :meth:`SoftModularNet._run_modules`);
  one mask per sample (training on masks from a buffer) runs a dense pass over all modules and masks the
  routing.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_modec.nets.deployed_pass import DeployedPlan, deployed_plan

#: Cap of ``z - max active z`` for an inactive source in a renormalisation whose mask carries a gradient (see
#: :meth:`SoftModularNet._mix`): its weight is multiplied by 0, and exp(30) keeps that product 0, not inf * 0
INACTIVE_EXPONENT_CAP = 30.0


class Routing(NamedTuple):
    """
    The routing of a batch of states (:meth:`SoftModularNet.routing`).

    :param stream: ReLU(f(s, task)), shape (B, W), the first layer's input
    :param probs: L - 1 tensors (B, M_target, M_source) of routing probabilities, rows summing to one over sources
    :param final_weights: (B, M) softmax weights of the final mixing over the last layer's modules
    :param logits: The logits of ``probs``, same shapes
    :param final_logits: The logits of ``final_weights``
    """

    stream: th.Tensor
    probs: list[th.Tensor]
    final_weights: th.Tensor
    logits: list[th.Tensor]
    final_logits: th.Tensor

    def rows(self, index: th.Tensor) -> Routing:
        """The routing of the states ``index`` (a (P,) index tensor into the batch)."""
        return Routing(
            self.stream[index],
            [prob[index] for prob in self.probs],
            self.final_weights[index],
            [logit[index] for logit in self.logits],
            self.final_logits[index],
        )


class SoftModularNet(nn.Module):
    """
    Soft-modular network whose modules can be switched off by a mask.

    Soft Modularization (Yang, Xu, Wu and Wang, "Multi-Task Reinforcement Learning with Soft Modularization",
    NeurIPS 2020). Paper: https://arxiv.org/abs/2003.13661

    :param observation_dim: Size of the (flat) state observation
    :param num_tasks: Number of tasks (size of the task one-hot)
    :param output_dim: Size of the latent output (the policy heads sit on top of it)
    :param num_layers: Number of module layers L
    :param num_modules: Number of modules per layer M
    :param module_width: Width of every module (and of the state encoder and task embedding)
    :param routing_width: Hidden width of the routing network
    """

    def __init__(
        self,
        observation_dim: int,
        num_tasks: int,
        output_dim: int | None = None,
        num_layers: int = 4,
        num_modules: int = 4,
        module_width: int = 256,
        routing_width: int = 64,
    ) -> None:
        super().__init__()
        if num_layers < 1 or num_modules < 1:
            raise ValueError(f"num_layers and num_modules must be >= 1, got {num_layers} x {num_modules}")
        self.observation_dim = observation_dim
        self.num_tasks = num_tasks
        self.num_layers = num_layers
        self.num_modules = num_modules
        self.module_width = module_width
        self.routing_width = routing_width
        self.output_dim = module_width if output_dim is None else output_dim

        width, m = module_width, num_modules
        self.state_encoder = nn.Linear(observation_dim + num_tasks, width)  # f(s, task)
        self.task_embedding = nn.Linear(num_tasks, width, bias=False)  # h(task)
        # Routing: layer l -> l + 1 probabilities from e and all previous probabilities
        self.routing_hidden = nn.Linear(width, routing_width)
        self.routing_heads = nn.ModuleList([nn.Linear(routing_width, m * m) for _ in range(num_layers - 1)])
        self.routing_heads.append(nn.Linear(routing_width, m))  # final mixing weights over the last layer
        self.routing_conditions = nn.ModuleList([nn.Linear(i * m * m, routing_width) for i in range(1, num_layers)])
        # Modules: one stacked (M, in, out) weight per layer (x @ W + b: stored input-major, so the batched
        # matmul reads it as it is and its gradient arrives contiguous), so a layer's modules run in one batched
        # call and any subset can be gathered; one parameter per layer (not one (L, M, in, out) tensor) keeps
        # the backward pass from filling and summing a full-size gradient for every layer it indexes
        bound = 1.0 / width**0.5
        self.module_weights = nn.ParameterList(
            [nn.Parameter(th.empty(m, width, width).uniform_(-bound, bound)) for _ in range(num_layers)]
        )
        self.module_biases = nn.ParameterList(
            [nn.Parameter(th.empty(m, width).uniform_(-bound, bound)) for _ in range(num_layers)]
        )
        self.output_layer = nn.Linear(width, self.output_dim) if output_dim is not None else nn.Identity()

    @property
    def total_modules(self) -> int:
        """Number of modules N = L * M."""
        return self.num_layers * self.num_modules

    def full_mask(self, device: th.device | str = "cpu") -> th.Tensor:
        """Mask with every module active (the paper's m_full)."""
        return th.ones(self.total_modules, device=device)

    def check_mask(self, mask: th.Tensor, batch_size: int) -> th.Tensor:
        """
        Validate a mask and return it as a float tensor of shape (N,) or (batch_size, N).

        :param mask: Module mask, shape (N,) for the whole batch or (batch_size, N) per sample
        :param batch_size: Batch size of the input it goes with
        """
        n = self.total_modules
        if mask.shape not in ((n,), (batch_size, n)):
            raise ValueError(f"Module mask must have shape ({n},) or ({batch_size}, {n}), got {tuple(mask.shape)}")
        mask = mask.float()
        if not th.all((mask == 0) | (mask == 1)):
            raise ValueError("Module mask entries must be 0 or 1")
        if th.any(mask.sum(-1) < 1):
            raise ValueError("Module mask selects no module: K must be at least 1")
        return mask

    def routing(self, observation: th.Tensor, task: th.Tensor) -> Routing:
        """
        Encode the state and compute the (unmasked) routing probabilities and their logits.

        :param observation: States, shape (B, observation_dim)
        :param task: Task one-hots, shape (B, num_tasks)
        :return: the :class:`Routing`
        """
        encoded = self.state_encoder(th.cat([observation, task], dim=-1))
        embedding = F.relu(encoded * self.task_embedding(task), inplace=True)  # e = f(s, task) * h(task)
        m = self.num_modules
        hidden = self.routing_hidden(embedding)
        routing_input = F.relu(hidden)
        probs: list[th.Tensor] = []
        flat_probs: list[th.Tensor] = []
        square_logits: list[th.Tensor] = []
        for layer in range(self.num_layers):
            if layer > 0:
                condition = self.routing_conditions[layer - 1](th.cat(flat_probs, dim=-1))
                routing_input = F.relu(condition * hidden, inplace=True)
            logits = self.routing_heads[layer](routing_input)
            if layer < self.num_layers - 1:
                square_logits.append(logits.view(-1, m, m))
                prob = th.softmax(square_logits[-1], dim=-1)
                probs.append(prob)
                flat_probs.append(prob.flatten(1))
            else:
                final_logits, final_weights = logits, th.softmax(logits, dim=-1)
        return Routing(F.relu(encoded), probs, final_weights, square_logits, final_logits)

    def forward(
        self, observation: th.Tensor, task: th.Tensor, mask: th.Tensor | None = None, state_index: th.Tensor | None = None
    ) -> th.Tensor:
        """
        Run the masked network.

        :param observation: States, shape (B, observation_dim)
        :param task: Task one-hots, shape (B, num_tasks)
        :param mask: Module mask of shape (N,) (one for the batch: only the selected modules are computed) or
            (B, N) (one per sample: each module runs on the rows that select it); ``None`` means every module
        :param state_index: Optional (P,) indices into the B states: then ``mask`` is (P, N), row i runs state
            ``state_index[i]`` with mask i, and the routing (which the mask does not change) runs once per state
        :return: Latent output of shape (B, output_dim), or (P, output_dim) with ``state_index``
        """
        routing = self.routing(observation, task)
        if state_index is not None:
            if mask is None or mask.dim() != 2 or state_index.dim() != 1:
                raise ValueError("state_index needs (P,) indices and a (P, N) mask per row")
            routing = routing.rows(state_index)
        if mask is None:  # m_full: every module of every layer, no masking or renormalisation of the routing
            latent = self._full_forward(routing)
        else:
            mask = self.check_mask(mask, routing.stream.shape[0])
            if mask.dim() == 1:
                latent = self._sparse_forward(routing, mask)
            else:
                latent = self._dense_forward(routing, mask)
        return self.output_layer(latent)

    def _full_forward(self, routing: Routing) -> th.Tensor:
        """Every module (soft modularization itself): a softmax row already sums to one, nothing is renormalised."""
        sources = self._run_modules(0, None, routing.stream.unsqueeze(1).expand(-1, self.num_modules, -1))
        for layer in range(1, self.num_layers):
            sources = self._run_modules(layer, None, F.relu(th.bmm(routing.probs[layer - 1], sources), inplace=True))
        return F.relu(th.bmm(routing.final_weights.unsqueeze(1), sources).squeeze(1), inplace=True)

    @staticmethod
    def _mix(logits: th.Tensor, sources: th.Tensor, active: th.Tensor) -> th.Tensor:
        """
        Mix source outputs with routing weights renormalised over the active sources, from the routing logits (see
        the module docstring): ``a_j exp(z_ij - m_i) / sum_k a_k exp(z_ik - m_i)``, ``m_i`` the largest active
        logit of the row, which is ``p_ij / sum_{k active} p_ik`` for a 0/1 activity ``a``.

        A mask without a gradient takes the softmax over the active logits. A mask with a gradient (pi_ms's
        straight-through masks) takes the product form, through which its gradient flows; there an inactive source
        whose logit exceeds the active maximum by more than :data:`INACTIVE_EXPONENT_CAP` has its exponent capped, so
        that its weight stays 0 rather than inf * 0. Only the mask's gradient sees the cap (for such a source it is
        then e^30 / sum instead of a larger value).

        :param logits: (B, T, S) routing logits, rows over sources
        :param sources: (B, S, W) source outputs
        :param active: (S,) or (B, S) 0/1 activity of the sources, at least one active source per row
        :return: (B, T, W) mixed inputs
        """
        active = active.unsqueeze(-2)
        inactive = active == 0
        if not active.requires_grad:
            return th.bmm(th.softmax(logits.masked_fill(inactive, float("-inf")), dim=-1), sources)
        top = logits.detach().masked_fill(inactive, float("-inf")).amax(-1, keepdim=True)
        weights = th.exp((logits - top).clamp(max=INACTIVE_EXPONENT_CAP)) * active
        return th.bmm(weights / weights.sum(-1, keepdim=True), sources)

    def _sparse_forward(self, routing: Routing, mask: th.Tensor) -> th.Tensor:
        """
        One mask for the batch: compute the selected modules only (bypassing layers with none).

        Routing rows are renormalised only where some sources are inactive (a softmax row over all sources
        already sums to one), and full layers skip the row selection: the full-mask training pass does no more
        work than soft modularization itself.
        """
        layer_mask = mask.view(self.num_layers, self.num_modules).bool()
        sources = routing.stream.unsqueeze(1)  # the first layer's single source: ReLU(f(s, task))
        source_index: th.Tensor | None = None  # active source slots of the previous layer (None: all)
        for layer in range(self.num_layers):
            selected = layer_mask[layer].nonzero().squeeze(-1)
            count = selected.numel()
            if layer == 0:
                inputs = sources.expand(-1, count if count > 0 else self.num_modules, -1)
            else:
                full_rows = count in (0, self.num_modules)
                if source_index is None:  # every source active: the probabilities as they are
                    probs = routing.probs[layer - 1]
                    weights = probs if full_rows else probs[:, selected]
                else:  # renormalised over the active sources: a softmax over their logits
                    logits = routing.logits[layer - 1] if full_rows else routing.logits[layer - 1][:, selected]
                    weights = th.softmax(logits[:, :, source_index], dim=-1)
                inputs = F.relu(th.bmm(weights, sources))
            if count == 0:  # bypassed layer: its M slots pass their inputs on
                sources, source_index = inputs, None
            else:
                source_index = None if count == self.num_modules else selected
                sources = self._run_modules(layer, source_index, inputs)
        if source_index is None:
            last_weights = routing.final_weights
        else:
            last_weights = th.softmax(routing.final_logits[:, source_index], dim=-1)
        return F.relu(th.bmm(last_weights.unsqueeze(1), sources).squeeze(1))

    def _run_modules(self, layer: int, selected: th.Tensor | None, inputs: th.Tensor) -> th.Tensor:
        """
        Run the selected modules of one layer on their inputs.

        On CUDA, the (selected) weights run in one batched matmul (two kernels whatever K: launches dominate
        there). On the CPU, one ``addmm`` per selected module reads the weights in place, because gathering them
        copies the weights, which at batch size 1 costs more than the matmul itself; a full layer takes the one
        batched matmul only for batches above one (training), so that at batch 1 (deployment) a full layer costs
        what M partial modules cost and the latency rises with K without a step at full layers
        (``benchmarks/latency_vs_k.py``, docs/results/latency_vs_k.md). All paths give the same numbers.

        :param layer: Layer index
        :param selected: Indices of the selected modules of that layer, ``None`` for all of them
        :param inputs: (B, K_l, in) input of each selected module
        :return: (B, K_l, out) outputs
        """
        if inputs.is_cuda or (selected is None and inputs.shape[0] > 1):
            weight, bias = self.module_weights[layer], self.module_biases[layer]
            if selected is not None:
                weight, bias = weight.index_select(0, selected), bias.index_select(0, selected)
            # (K_l, B, in) x (K_l, in, out) -> (K_l, B, out)
            return th.baddbmm(bias.unsqueeze(1), inputs.transpose(0, 1), weight).transpose(0, 1)
        modules = range(self.num_modules) if selected is None else selected.tolist()
        outputs = [
            th.addmm(self.module_biases[layer][module], inputs[:, slot], self.module_weights[layer][module])
            for slot, module in enumerate(modules)
        ]
        return th.stack(outputs, dim=1)

    def _dense_forward(self, routing: Routing, mask: th.Tensor) -> th.Tensor:
        """
        One mask per sample: each module runs only on the rows that select it, routing masked per sample.

        A layer's active (row, module) pairs are gathered module by module and each module runs one ``addmm`` on
        its rows (the prefixes of the joint phase select a few modules each, so this computes a fraction of a
        dense pass and its backward pass only that fraction). An inactive slot's output is zero, which the next
        mixing weighs by zero, so the numbers are those of a dense pass masked afterwards; a bypassed row passes
        its routed inputs on in all ``M`` slots.

        A mask that carries a gradient (pi_ms's straight-through masks, for its RL term) takes the dense pass: every
        module runs on every row, so the gradient of an inactive module's mask entry sees that module's output.
        """
        batch_size = routing.stream.shape[0]
        dense = mask.requires_grad
        layer_mask = mask.view(batch_size, self.num_layers, self.num_modules)
        active = th.ones(batch_size, self.num_modules, device=mask.device)
        sources = routing.stream  # the first layer's single source, shared by its modules
        for layer in range(self.num_layers):
            if layer == 0:
                inputs = sources
            else:
                inputs = F.relu(self._mix(routing.logits[layer - 1], sources, active), inplace=True)
            active = layer_mask[:, layer]
            bypass = active.sum(-1) == 0  # (B,)
            if dense:
                full_inputs = inputs if layer > 0 else inputs.unsqueeze(1).expand(-1, self.num_modules, -1)
                sources = self._run_modules(layer, None, full_inputs)
                if bool(bypass.any()):
                    sources = th.where(bypass.view(-1, 1, 1), full_inputs, sources)
            else:
                sources = self._run_modules_per_sample(layer, inputs, active, bypass)
            if bool(bypass.any()):
                active = th.where(bypass.unsqueeze(-1), th.ones_like(active), active)
        return F.relu(self._mix(routing.final_logits.unsqueeze(1), sources, active).squeeze(1), inplace=True)

    def _run_modules_per_sample(self, layer: int, inputs: th.Tensor, active: th.Tensor, bypass: th.Tensor) -> th.Tensor:
        """
        Run each module of one layer on the rows whose mask selects it.

        :param layer: Layer index
        :param inputs: (B, M, in) routed input of each module slot, or (B, in) shared by the slots (the first layer)
        :param active: (B, M) 0/1 mask of the layer's modules per row
        :param bypass: (B,) rows with no active module in this layer (their slots pass ``inputs`` on)
        :return: (B, M, out) module outputs, zero in inactive slots, ``inputs`` in bypassed rows
        """
        batch_size, num_modules = inputs.shape[0], self.num_modules
        shared = inputs.dim() == 2
        if shared:
            inputs = inputs.unsqueeze(1).expand(-1, num_modules, -1)
        if bool(active.all()):  # every row runs every module: the batched matmul of the full layer
            return self._run_modules(layer, None, inputs)
        pairs = active.t().reshape(-1).nonzero().squeeze(-1)  # module-major: module j's rows are contiguous
        rows = pairs % batch_size
        if shared:
            gathered = inputs[:, 0].index_select(0, rows)
        else:
            gathered = inputs.reshape(batch_size * num_modules, -1).index_select(0, rows * num_modules + pairs // batch_size)
        counts = active.sum(0).long().tolist()
        pieces = gathered.split(counts)
        # unbind, not indexing: the backward pass then builds the layer's weight gradient once, not once per module
        weights, biases = self.module_weights[layer].unbind(0), self.module_biases[layer].unbind(0)
        outputs = [th.addmm(biases[module], piece, weights[module]) for module, piece in enumerate(pieces) if counts[module]]
        base = inputs * bypass.view(-1, 1, 1) if bool(bypass.any()) else th.zeros_like(inputs)
        if not outputs:
            return base
        slots = rows * num_modules + pairs // batch_size  # in the (B * M, out) rows of the output
        # in place: base is a fresh tensor whose value no backward pass reads
        base.view(batch_size * num_modules, -1).index_copy_(0, slots, th.cat(outputs))
        return base

    def _layer_counts(self, mask: th.Tensor | None) -> list[int]:
        """Number of selected modules per layer of an (N,) mask."""
        mask = self.full_mask() if mask is None else self.check_mask(mask.cpu(), 1)
        return mask.reshape(-1, self.num_layers, self.num_modules)[0].sum(-1).long().tolist()

    def deployed_plan(self, mask: th.Tensor | None = None) -> DeployedPlan:
        """The structure of the deployed batch-1 pass with this mask (:mod:`sb3_modec.nets.deployed_pass`)."""
        return deployed_plan(self._layer_counts(mask), self.num_modules)

    def kernel_count(self, mask: th.Tensor | None = None) -> int:
        """
        Operators of one batch-1 pass with this mask as the deployment runtime runs it (the graph specialised for the
        mask, :func:`sb3_modec.runtime.graphs.template_graph`), which the simulated devices model; the policy's
        action head is not included (:func:`~sb3_modec.nets.deployed_pass.action_head_kernels`).
        """
        return self.deployed_plan(mask).kernel_count() + (1 if isinstance(self.output_layer, nn.Linear) else 0)

    def param_bytes(self, mask: th.Tensor | None = None) -> int:
        """
        Bytes of weights one deployed pass with this mask reads: the state encoder, the selected modules, the part
        of the routing network the pass runs (:meth:`deployed_plan`) and the output layer.
        """
        plan = self.deployed_plan(mask)
        element = self.module_weights[0].element_size()
        count = sum(p.numel() for p in self.state_encoder.parameters())
        count += sum(p.numel() for p in self.output_layer.parameters())
        count += plan.routing_parameters(self.num_tasks, self.module_width, self.routing_width)
        count += sum(plan.counts) * (self.module_width + 1) * self.module_width
        return element * count

    def flops(self, mask: th.Tensor | None = None) -> int:
        """
        Analytical multiply-add count of one batch-1 deployed pass with this mask: every matmul it runs (encoder,
        the routing it needs, selected modules, output) and the weighted sums of its mixings; element-wise
        operations are not counted. The routing that cannot change the output is not run
        (:mod:`sb3_modec.nets.deployed_pass`), so this is the work of the deployment runtime's graph, not of the
        eager pass (which computes the whole routing network).

        :param mask: Module mask of shape (N,); ``None`` means every module
        """
        total = self.deployed_plan(mask).flops(self.observation_dim, self.num_tasks, self.module_width, self.routing_width)
        if isinstance(self.output_layer, nn.Linear):
            total += self.module_width * self.output_dim
        return int(total)

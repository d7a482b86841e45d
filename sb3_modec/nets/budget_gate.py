"""A gate that picks one of a few configurations of a net per state, within the module budget K of the observation.

The one-model baselines (DS-Net's width gate, RL-AA's high-level policy) read the module budget K in 1..N as the
cost fraction K / N of their own full-capacity pass (multiply-adds, the gate included). A configuration c is
feasible at K when ``cost(c) <= K / N * cost(full)``; the gate's categorical over the configurations masks the
infeasible ones out (sb3-contrib's :class:`MaskableCategoricalDistribution`), so an over-budget configuration is
never picked, whatever the gate's weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import torch as th
from sb3_contrib.common.maskable.distributions import MaskableCategoricalDistribution
from torch import nn

from sb3_modec.common.cost_fractions import covering_budget
from sb3_modec.nets.selectors import mlp_flops, selector_mlp


class BudgetGate(nn.Module):
    """
    MLP (state, task one-hot, K / N) -> a categorical over configurations, the over-budget ones masked out.

    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param num_budgets: N, the largest module budget K
    :param choice_flops: Multiply-adds of each configuration's pass without the gate, in increasing order
    :param hidden: Hidden layer widths of the gate
    """

    def __init__(
        self, observation_dim: int, num_tasks: int, num_budgets: int, choice_flops: Sequence[int], hidden: Sequence[int]
    ) -> None:
        super().__init__()
        if num_budgets < 1:
            raise ValueError(f"num_budgets N must be >= 1, got {num_budgets}")
        choice_flops = [int(flops) for flops in choice_flops]
        if len(choice_flops) < 1 or any(b <= a for a, b in pairwise(choice_flops)):
            raise ValueError(f"choice_flops must be a non-empty list of strictly increasing costs, got {choice_flops}")
        self.num_tasks = num_tasks
        self.num_budgets = num_budgets
        self.net = selector_mlp(observation_dim + num_tasks + 1, list(hidden), len(choice_flops))
        #: Multiply-adds of each configuration's pass, the gate included
        self.pass_flops = [flops + self.flops() for flops in choice_flops]
        budgets = th.arange(1, num_budgets + 1).unsqueeze(1)
        costs = th.tensor(self.pass_flops).unsqueeze(0)
        feasible = costs * num_budgets <= budgets * self.full_flops  # cost(c) <= K / N * cost(full), in integers
        if not bool(feasible[0].any()):
            raise ValueError(
                f"No configuration fits the module budget K=1 (cost fraction 1/{num_budgets}): the cheapest costs "
                f"{self.pass_flops[0] / self.full_flops:.3f} of the full pass, gate included. Add a cheaper configuration."
            )
        self.register_buffer("feasible", feasible, persistent=False)

    @property
    def num_choices(self) -> int:
        """Number of configurations."""
        return len(self.pass_flops)

    @property
    def full_flops(self) -> int:
        """Multiply-adds of the full-capacity pass (the costliest configuration), gate included."""
        return self.pass_flops[-1]

    def budget_of(self, index: int) -> int:
        """The smallest K whose cost fraction covers configuration ``index`` (see :func:`covering_budget`)."""
        return covering_budget(self.pass_flops[index], self.full_flops, self.num_budgets)

    def feasible_mask(self, k: th.Tensor) -> th.Tensor:
        """(B, C) bool: the configurations within each row's module budget K (a (B,) tensor in 1..N)."""
        if th.any(k < 1) or th.any(k > self.num_budgets):
            raise ValueError(f"Module budget K must be in 1..{self.num_budgets}, got {sorted(set(k.tolist()))}")
        return self.feasible[k.long() - 1]

    def logits(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor) -> th.Tensor:
        """(B, C) unmasked logits."""
        inputs = th.cat([observation.flatten(1), task, (k.float() / self.num_budgets).unsqueeze(-1)], dim=-1)
        return self.net(inputs)

    def distribution(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor) -> MaskableCategoricalDistribution:
        """The categorical over the configurations with the over-budget ones masked out."""
        distribution = MaskableCategoricalDistribution(self.num_choices)
        distribution.proba_distribution(self.logits(observation, task, k))
        distribution.apply_masking(self.feasible_mask(k))
        return distribution

    def select(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """
        (B,) configuration indices, each within its row's budget.

        :param observation: (B, obs) states
        :param task: (B, tasks) task one-hots
        :param k: (B,) module budgets in 1..N
        :param deterministic: The most likely feasible configuration (else a sample)
        """
        if deterministic:  # argmax over the feasible ones, without building a distribution
            return self.logits(observation, task, k).masked_fill(~self.feasible_mask(k), float("-inf")).argmax(-1)
        return self.distribution(observation, task, k).sample()

    def flops(self) -> int:
        """Multiply-adds of one batch-1 call."""
        return mlp_flops(self.net)

    def kernel_count(self) -> int:
        """
        Operators of one batch-1 call as the deployment runtime's gate graph runs it
        (:func:`~sb3_modec.runtime.baseline_graphs.gate_graph`; a test checks it against the graph): K / N from K
        (``Cast``, ``Reshape``, ``Div``), the input ``Concat``, each linear and activation of the MLP, the feasible
        row of K (``Sub``, ``Gather``), the masking of the others (``Where``) and the ``ArgMax``.
        """
        return 4 + len(self.net) + 4

    def param_bytes(self) -> int:
        """Bytes of weights one call reads."""
        return sum(p.numel() * p.element_size() for p in self.parameters())

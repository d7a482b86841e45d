"""RL-AA's policy: a family of SAC actors of increasing size and a high-level policy on (state, task, budget).

The family is derived from the largest actor's hidden layers ``actor_arch`` and the cost fractions
``budget_fractions``: actor i has the same depth with every hidden layer scaled by one ratio, the largest for which
its pass plus the high-level policy's costs at most ``budget_fractions[i]`` of the largest actor's pass plus the
high-level policy's. So actor i is feasible exactly from the module budget ``K = budget_fractions[i] * N`` on, and
the default fractions (1/16, 1/8, 1/4, 1/2, 1) give 5 actors whose costs span 1/16 .. 1 of the full pass.

Fairness: the largest actor is an MLP over (state, task one-hot) with hidden layers ``actor_arch`` and one output
layer of 2 * action_dim, as DS-Net's full width: the default ``[736, 736, 736]`` has 1.09-1.13 M multiply-adds
against MoDeC's 4 x 4 x 256 net's 1.09-1.10 M, the toy zoo entry's ``[200, 200, 200]`` 82 k against MoDeC's
4 x 4 x 64 net's 83 k (``tests/test_baseline_rlaa.py`` asserts both are within 15%).
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from typing import Any

from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_modec.baselines.budgeted import BudgetedPolicy, ConfigurableActor
from sb3_modec.nets.slimmable import SlimmableMLP

#: Default cost fractions of the actors: 1/16 .. 1 of the full pass in doublings
DEFAULT_BUDGET_FRACTIONS = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0)


def _mlp_flops(sizes: Sequence[int]) -> int:
    """Multiply-adds of an MLP with these layer sizes (input, hidden..., output)."""
    return sum(size_in * size_out for size_in, size_out in pairwise(sizes))


def actor_family(
    input_dim: int, output_dim: int, actor_arch: Sequence[int], budget_fractions: Sequence[float], gate_flops: int
) -> list[list[int]]:
    """
    Hidden layers of each actor: the largest ``actor_arch``, each smaller one the widest uniform scaling that fits.

    :param input_dim: Size of the actors' input
    :param output_dim: Size of the actors' output
    :param actor_arch: Hidden layers of the largest actor
    :param budget_fractions: Strictly increasing cost fractions in (0, 1], the last 1.0
    :param gate_flops: Multiply-adds of the high-level policy (counted in every pass)
    """
    fractions = [float(fraction) for fraction in budget_fractions]
    increasing = all(b > a for a, b in pairwise(fractions))
    if len(fractions) < 2 or fractions[-1] != 1.0 or fractions[0] <= 0 or not increasing:
        raise ValueError(
            f"budget_fractions must increase strictly within (0, 1], end with 1.0 and have >= 2 entries, got {fractions}"
        )
    arch = [int(width) for width in actor_arch]
    if not arch or min(arch) < 1:
        raise ValueError(f"actor_arch must be a non-empty list of widths >= 1, got {arch}")
    full = _mlp_flops([input_dim, *arch, output_dim]) + gate_flops
    family: list[list[int]] = []
    for fraction in fractions[:-1]:
        for first in range(arch[0], 0, -1):
            widths = [max(1, round(first / arch[0] * width)) for width in arch]
            if _mlp_flops([input_dim, *widths, output_dim]) + gate_flops <= fraction * full:
                break
        else:
            raise ValueError(
                f"No actor fits the cost fraction {fraction:.4f} of the full pass: the high-level policy alone costs "
                f"{gate_flops / full:.4f} of it. Use a smaller gate_arch or larger budget_fractions."
            )
        if family and widths == family[-1]:
            raise ValueError(f"budget_fractions {fractions} give the same actor {widths} twice: use fewer fractions")
        family.append(widths)
    return [*family, arch]


class ActorFamily(ConfigurableActor):
    """
    SAC actors of increasing size with no shared weights; configuration i runs actor i alone.

    :param observation_space: Dict observation space
    :param action_space: Box action space
    :param actor_archs: Hidden layers of each actor, in increasing cost
    :param normalize_images: Unused (state observations), kept for SB3's interface
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        actor_archs: list[list[int]],
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, normalize_images=normalize_images)
        self.actor_archs = [list(arch) for arch in actor_archs]
        self.nets = nn.ModuleList([SlimmableMLP(self.input_dim, arch, 2 * self.action_dim) for arch in self.actor_archs])

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(actor_archs=self.actor_archs)
        return data

    @property
    def num_configurations(self) -> int:
        return len(self.nets)

    def configuration_net(self, index: int) -> tuple[SlimmableMLP, int]:
        return self.nets[index], 0  # type: ignore[return-value]


class RLAAPolicy(BudgetedPolicy):
    """
    RL-AA's SAC policy: the actor family, an MLP critic over (state, task) shared by every actor, the high-level policy.

    The high-level policy is the policy's ``gate`` (a :class:`sb3_modec.nets.budget_gate.BudgetGate` over the actors).

    :param observation_space: Dict observation space with keys "observation", "task", "budget"
    :param action_space: Box action space
    :param lr_schedule: Learning rate schedule
    :param actor_arch: Hidden layers of the largest actor
    :param budget_fractions: Cost fraction of each actor's pass (see the module docstring)
    :param net_arch: Hidden layers of the MLP critic (a list, or a dict with key ``"qf"``)
    :param gate_arch: Hidden layers of the high-level policy
    :param selector: Initial selector, ``"gate"`` (the high-level policy) or ``"full"`` (the largest actor)
    :param kwargs: Other :class:`stable_baselines3.sac.policies.SACPolicy` arguments
    """

    actor: ActorFamily

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Any,
        actor_arch: list[int] | None = None,
        budget_fractions: Sequence[float] = DEFAULT_BUDGET_FRACTIONS,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        gate_arch: list[int] | None = None,
        selector: str = "gate",
        **kwargs: Any,
    ) -> None:
        self.actor_arch = [736, 736, 736] if actor_arch is None else list(actor_arch)
        self.budget_fractions = tuple(float(fraction) for fraction in budget_fractions)
        observation_dim = get_flattened_obs_dim(observation_space["observation"])
        num_tasks = get_flattened_obs_dim(observation_space["task"])
        hidden = [64] if gate_arch is None else list(gate_arch)
        gate_flops = _mlp_flops([observation_dim + num_tasks + 1, *hidden, len(self.budget_fractions)])
        self.actor_archs = actor_family(
            observation_dim + num_tasks, 2 * int(action_space.shape[0]), self.actor_arch, self.budget_fractions, gate_flops
        )
        super().__init__(observation_space, action_space, lr_schedule, net_arch, gate_arch, selector, **kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(actor_arch=self.actor_arch, budget_fractions=self.budget_fractions)
        return data

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> ActorFamily:
        return ActorFamily(
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,  # type: ignore[arg-type]
            self.actor_archs,
            normalize_images=self.normalize_images,
        ).to(self.device)


MultiInputPolicy = RLAAPolicy

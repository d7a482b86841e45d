"""D2NN policy: MoDeC's soft-modular actor with control nodes (a Bernoulli module selector) for one condition.

The actor is :class:`sb3_modec.modec.policies.MoDeCActor`, the very class (and sizes) of MoDeC's pi_base, so the
full-capacity nets of the two methods have the same multiply-adds; the control nodes add
``mlp_flops(selector)`` (``(obs + tasks) * 64 + 64 * N`` with the default ``selector_arch=[64]``). See
:mod:`sb3_modec.baselines.d2nn.d2nn` for the method and its adaptation.
"""

from __future__ import annotations

from itertools import product
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import BernoulliDistribution
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_modec.baselines.per_condition import PerConditionPolicy
from sb3_modec.modec.policies import MoDeCActor
from sb3_modec.nets.masks import collapse_mask
from sb3_modec.nets.selectors import mlp_flops, selector_mlp


class ControlNodes(nn.Module):
    """
    The control nodes: (state, task) -> one keep logit per module (independent Bernoulli decisions).

    A second MLP of the same shape, ``value_net``, estimates the selection reward of a state (the REINFORCE
    baseline); it only runs in training, so it is not part of the inference pass nor of its cost.

    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param num_modules: Number of modules N of the base net
    :param hidden: Hidden layer widths
    """

    def __init__(self, observation_dim: int, num_tasks: int, num_modules: int, hidden: list[int]) -> None:
        super().__init__()
        self.num_modules = num_modules
        self.net = selector_mlp(observation_dim + num_tasks, hidden, num_modules)
        self.value_net = selector_mlp(observation_dim + num_tasks, hidden, 1)
        self.distribution = BernoulliDistribution(num_modules)

    @staticmethod
    def inputs(obs: dict[str, th.Tensor]) -> th.Tensor:
        """(B, obs + tasks) input of the control nodes."""
        return th.cat([obs["observation"].flatten(1).float(), obs["task"].float()], dim=-1)

    def logits(self, obs: dict[str, th.Tensor]) -> th.Tensor:
        """(B, N) keep logits."""
        return self.net(self.inputs(obs))

    def dist(self, obs: dict[str, th.Tensor]) -> BernoulliDistribution:
        """The Bernoulli distribution of the keep decisions."""
        return self.distribution.proba_distribution(self.logits(obs))

    def value(self, obs: dict[str, th.Tensor]) -> th.Tensor:
        """(B,) estimated selection reward (REINFORCE baseline)."""
        return self.value_net(self.inputs(obs)).squeeze(-1)

    @staticmethod
    def masks_from_logits(logits: th.Tensor, deterministic: bool) -> th.Tensor:
        """
        (B, N) 0/1 masks: keep a module where its logit is > 0 (deterministic) or with its Bernoulli probability.

        A row that keeps no module keeps its most likely one instead (the base net needs one module).
        """
        if deterministic:
            masks = (logits > 0).float()
        else:
            masks = th.bernoulli(th.sigmoid(logits))
        empty = masks.sum(-1) == 0
        if bool(empty.any()):
            masks[empty] = nn.functional.one_hot(logits[empty].argmax(-1), logits.shape[-1]).float()
        return masks


class D2NNPolicy(PerConditionPolicy):
    """
    SAC policy for D2NN: a soft-modular actor whose modules the control nodes switch on per state.

    The policy serves one condition, ``target_budget`` (see :mod:`sb3_modec.baselines.per_condition`: the K of an
    observation is checked, never used). A configuration is an (N,) module mask.

    :param observation_space: Dict observation space with keys "observation", "task", "budget"
    :param action_space: Box action space
    :param lr_schedule: Learning rate schedule
    :param target_budget: The condition K_target in 1..N (set by :class:`~sb3_modec.baselines.d2nn.D2NN`)
    :param num_layers: Number of module layers L of the actor
    :param num_modules: Number of modules per layer M of the actor
    :param module_width: Width of each module
    :param routing_width: Hidden width of the routing network
    :param selector_arch: Hidden layers of the control nodes
    :param kwargs: Other :class:`~sb3_modec.baselines.per_condition.PerConditionPolicy` arguments (``net_arch``: the
        critic's hidden layers)
    """

    method_name = "D2NN"
    actor: MoDeCActor
    control_nodes: ControlNodes

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Any,
        target_budget: int | None = None,
        num_layers: int = 4,
        num_modules: int = 4,
        module_width: int = 256,
        routing_width: int = 64,
        selector_arch: list[int] | None = None,
        **kwargs: Any,
    ) -> None:
        self.modular_kwargs = dict(
            num_layers=num_layers, num_modules=num_modules, module_width=module_width, routing_width=routing_width
        )
        self.selector_arch = [64] if selector_arch is None else list(selector_arch)
        super().__init__(observation_space, action_space, lr_schedule, target_budget=target_budget, **kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self.modular_kwargs)
        data.update(selector_arch=self.selector_arch)
        return data

    def _build(self, lr_schedule: Any) -> None:
        self.control_nodes = ControlNodes(
            get_flattened_obs_dim(self.observation_space["observation"]),  # type: ignore[index]
            get_flattened_obs_dim(self.observation_space["task"]),  # type: ignore[index]
            self.modular_kwargs["num_layers"] * self.modular_kwargs["num_modules"],
            self.selector_arch,
        ).to(self.device)
        self._flops_by_counts: dict[tuple[int, ...], int] = {}
        super()._build(lr_schedule)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> MoDeCActor:
        return MoDeCActor(
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,  # type: ignore[arg-type]
            normalize_images=self.normalize_images,
            **self.modular_kwargs,
        ).to(self.device)

    @property
    def total_modules(self) -> int:
        """Number of modules N of the actor."""
        return self.actor.total_modules

    @property
    def full_flops(self) -> int:
        """Multiply-adds of the full-capacity pass (every module, no control nodes): the reference of K / N."""
        return self.actor.base_net.flops(None) + self.head_flops

    def flops(self, configuration: th.Tensor) -> int:
        """
        Multiply-adds of the batch-1 pass with this module mask: the control nodes, the masked net and the mean head.

        :param configuration: (N,) module mask
        """
        return mlp_flops(self.control_nodes.net) + self.actor.base_net.flops(configuration.cpu()) + self.head_flops

    def kernel_count(self, configuration: th.Tensor) -> int:
        """
        Operators of the batch-1 pass with this module mask as the deployment runtime runs it
        (:mod:`sb3_modec.runtime.d2nn`; a test checks it against the graphs): the control nodes' graph (the input
        ``Concat``, each linear and activation), the threshold of their logits (``logits > 0``: one operator, run in
        numpy between the two graphs), then the mask's actor graph (the masked net's template and the action head,
        as MoDeC's :meth:`~sb3_modec.modec.policies.MoDeCPolicy.pass_cost` counts them).

        :param configuration: (N,) module mask
        """
        control_nodes = 1 + len(self.control_nodes.net) + 1
        return control_nodes + self.actor.base_net.kernel_count(configuration.cpu()) + self.head_kernels

    def param_bytes(self, configuration: th.Tensor) -> int:
        """Bytes of weights read: the masked net's and the control nodes'."""
        nodes = sum(p.numel() * p.element_size() for p in self.control_nodes.net.parameters())
        return self.actor.base_net.param_bytes(configuration.cpu()) + nodes

    def _counts_flops(self, counts: tuple[int, ...]) -> int:
        """Multiply-adds of a pass whose mask has these numbers of modules per layer (memoised)."""
        if counts not in self._flops_by_counts:
            mask = th.zeros(self.actor.num_layers, self.actor.num_modules)
            for layer, count in enumerate(counts):
                mask[layer, :count] = 1
            self._flops_by_counts[counts] = self.flops(mask.flatten())
        return self._flops_by_counts[counts]

    def cheapest_flops(self) -> int:
        """
        Multiply-adds of the cheapest configuration, over every number of modules per layer.

        Not always a single module: a bypassed layer still mixes its M pass-through slots, so with narrow modules
        one module per layer can cost less than one module in the whole net.
        """
        layers, modules = self.actor.num_layers, self.actor.num_modules
        return min(self._counts_flops(counts) for counts in product(range(modules + 1), repeat=layers) if sum(counts) > 0)

    def batch_cost_fractions(self, masks: th.Tensor) -> th.Tensor:
        """
        (B,) cost of each mask's pass as a fraction of :attr:`full_flops` (what the condition bounds).

        The cost depends only on the number of modules in each layer, so it is computed once per distinct count.

        :param masks: (B, N) module masks
        """
        counts = masks.view(masks.shape[0], self.actor.num_layers, self.actor.num_modules).sum(-1).long()
        unique, inverse = th.unique(counts, dim=0, return_inverse=True)
        values = [self._counts_flops(tuple(row)) for row in unique.tolist()]
        return th.tensor(values, dtype=th.float32, device=masks.device)[inverse] / self.full_flops

    def select_masks(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        """
        (B, N) module masks of the control nodes for a batch of observations (the budget K is only checked).

        :param obs: Dict observation batch
        :param deterministic: Keep the modules with a keep probability above 1/2 (else sample the decisions)
        """
        assert isinstance(obs, dict)
        self.check_budget(obs)
        return self.control_nodes.masks_from_logits(self.control_nodes.logits(obs), deterministic)

    def configuration(self, observation: Any) -> th.Tensor:
        """
        The (N,) module mask the control nodes choose (deterministically) for one observation.

        :param observation: A Dict observation (arrays, batched with batch size 1 or not)
        """
        obs = self.single_observation(observation)
        with th.no_grad():
            return self.select_masks(obs, deterministic=True)[0]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        masks = collapse_mask(self.select_masks(observation, deterministic))
        return self.actor(observation, deterministic, mask=masks)


MultiInputPolicy = D2NNPolicy

"""MoDeC policy: a SAC policy whose actor is the masked soft-modular net (the paper's pi_base).

Observations are a ``spaces.Dict`` with the keys ``"observation"`` (the state), ``"task"`` (the task one-hot)
and ``"budget"`` (``[K, time budget in ms]``, see :class:`sb3_modec.common.wrappers.BudgetWrapper`).

Critic choice: an SB3 ``ContinuousCritic`` (MLP) over the state and the task one-hot, *without* the budget.
The critic never runs at deployment, so its cost is irrelevant to the latency budget, and an MLP critic is
the stable, well-tested choice of SB3 and of the multi-task SAC literature. It does not see K because Q(s, a)
is the value of an action in the environment: the budget changes which action the actor picks, not what the
action is worth.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import nn

from sb3_modec.common.multitask_policy import MultiTaskSACPolicy
from sb3_modec.common.observations import (
    ObservationTaskExtractor,
    check_observation,
    check_observation_space,
)
from sb3_modec.devices.adapter import ON_INFEASIBLE, DeviceAdapter
from sb3_modec.devices.base import PassCost
from sb3_modec.devices.online_adapter import OnlineDeviceAdapter
from sb3_modec.nets.deployed_pass import action_head_kernels
from sb3_modec.nets.masks import collapse_mask, module_budget, random_mask
from sb3_modec.nets.selectors import IterativeModuleSelector, OneStepModuleSelector
from sb3_modec.nets.soft_modular import SoftModularNet


class MoDeCActor(BasePolicy):
    """
    Squashed-Gaussian SAC actor on top of the masked soft-modular net.

    :param observation_space: Dict observation space (see module docstring)
    :param action_space: Box action space
    :param num_layers: Number of module layers L
    :param num_modules: Number of modules per layer M
    :param module_width: Width of each module
    :param routing_width: Hidden width of the routing network
    :param normalize_images: Unused (state observations), kept for SB3's interface
    """

    action_space: spaces.Box

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        num_layers: int = 4,
        num_modules: int = 4,
        module_width: int = 256,
        routing_width: int = 64,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, normalize_images=normalize_images, squash_output=True)
        check_observation_space(observation_space)
        self.num_layers = num_layers
        self.num_modules = num_modules
        self.module_width = module_width
        self.routing_width = routing_width
        action_dim = int(action_space.shape[0])
        self.base_net = SoftModularNet(
            observation_dim=get_flattened_obs_dim(observation_space["observation"]),
            num_tasks=get_flattened_obs_dim(observation_space["task"]),
            num_layers=num_layers,
            num_modules=num_modules,
            module_width=module_width,
            routing_width=routing_width,
        )
        self.mu = nn.Linear(module_width, action_dim)
        self.log_std = nn.Linear(module_width, action_dim)
        self.action_dist = SquashedDiagGaussianDistribution(action_dim)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                num_layers=self.num_layers,
                num_modules=self.num_modules,
                module_width=self.module_width,
                routing_width=self.routing_width,
            )
        )
        return data

    @property
    def total_modules(self) -> int:
        """Number of modules N of the base net."""
        return self.base_net.total_modules

    def get_action_dist_params(
        self, obs: PyTorchObs, mask: th.Tensor | None = None, state_index: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Mean and log std of the action distribution with this module mask.

        :param obs: Dict observation batch
        :param mask: (N,) or (B, N) module mask, ``None`` for every module
        :param state_index: Optional (P,) indices into the batch's states for a (P, N) mask (several masks per
            state, see :meth:`sb3_modec.nets.soft_modular.SoftModularNet.forward`)
        """
        assert isinstance(obs, dict)
        latent = self.base_net(obs["observation"].flatten(1).float(), obs["task"].float(), mask, state_index)
        log_std = th.clamp(self.log_std(latent), LOG_STD_MIN, LOG_STD_MAX)
        return self.mu(latent), log_std

    def forward(self, obs: PyTorchObs, deterministic: bool = False, mask: th.Tensor | None = None) -> th.Tensor:
        mean_actions, log_std = self.get_action_dist_params(obs, mask)
        return self.action_dist.actions_from_params(mean_actions, log_std, deterministic=deterministic)

    def action_log_prob(self, obs: PyTorchObs, mask: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        mean_actions, log_std = self.get_action_dist_params(obs, mask)
        return self.action_dist.log_prob_from_params(mean_actions, log_std)

    def deterministic_action(
        self, obs: PyTorchObs, mask: th.Tensor | None = None, state_index: th.Tensor | None = None
    ) -> th.Tensor:
        """Squashed mean action pi_base(s, task, m), the action the paper's Dist() and L_RG compare."""
        mean_actions, _ = self.get_action_dist_params(obs, mask, state_index)
        return th.tanh(mean_actions)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation, deterministic)


class MoDeCPolicy(MultiTaskSACPolicy):
    """
    SAC policy for MoDeC: the soft-modular actor takes its module mask from a selector.

    Selectors (``policy.selector``), K read from ``obs["budget"]``: ``"ms"`` (default) the distilled one-step
    selector pi_ms; ``"ims"`` the iterative selector pi_ims (the paper's MoDeC-I at inference); ``"random"``
    K modules drawn uniformly; ``"full"`` every module; ``"fixed"`` the mask given to :meth:`set_selector`.

    Constraint-aware inference: with a device adapter pi_da (:meth:`set_device_adapter`), an observation whose
    time budget ``obs["budget"][1]`` is > 0 ms runs ``K = pi_da(c)`` modules (see :meth:`budget_k`), so
    ``model.predict(obs)`` takes the budget from the observation.

    The policy also holds ``pretrained_actor``, a frozen copy of the actor taken when pre-training ends (the
    paper's bar-pi_base, used by L_RG, eq. 9), so that save/load keeps it.

    :param observation_space: Dict observation space with keys "observation", "task", "budget"
    :param action_space: Box action space
    :param lr_schedule: Learning rate schedule
    :param num_layers: Number of module layers L of the actor
    :param num_modules: Number of modules per layer M of the actor
    :param module_width: Width of each module
    :param routing_width: Hidden width of the routing network
    :param net_arch: Hidden layers of the MLP critic (a list, or a dict with key ``"qf"``)
    :param selector: Initial selector (see above)
    :param ims_arch: Hidden layers of the iterative selector pi_ims
    :param ms_arch: Hidden layers of the one-step selector pi_ms
    :param kwargs: Other :class:`stable_baselines3.sac.policies.SACPolicy` arguments
    """

    actor: MoDeCActor
    selector_names: tuple[str, ...] = ("ms", "ims", "random", "full", "fixed")
    ims_selector: IterativeModuleSelector
    ms_selector: OneStepModuleSelector
    pretrained_actor: MoDeCActor

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Any,
        num_layers: int = 4,
        num_modules: int = 4,
        module_width: int = 256,
        routing_width: int = 64,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        selector: str = "ms",
        ims_arch: list[int] | None = None,
        ms_arch: list[int] | None = None,
        features_extractor_class: type[BaseFeaturesExtractor] = ObservationTaskExtractor,
        **kwargs: Any,
    ) -> None:
        check_observation_space(observation_space)
        total = num_layers * num_modules
        budget_high = int(observation_space["budget"].high[0])
        if budget_high != total:
            raise ValueError(
                f"The budget observation allows K up to {budget_high} but the actor has {num_layers} x {num_modules} = "
                f"{total} modules: give BudgetWrapper num_modules={total}"
            )
        self.modular_kwargs = dict(
            num_layers=num_layers, num_modules=num_modules, module_width=module_width, routing_width=routing_width
        )
        if selector not in self.selector_names or selector == "fixed":
            raise ValueError(f"Unknown initial selector {selector!r}, choose from {self.selector_names[:-1]}")
        self.selector = selector
        self.selector_kwargs = dict(
            ims_arch=[128, 128] if ims_arch is None else ims_arch,
            ms_arch=[64] if ms_arch is None else ms_arch,
        )
        self.fixed_mask: th.Tensor | None = None
        self.device_adapter: DeviceAdapter | None = None
        self.on_infeasible = "raise"
        self.record_latency = False
        #: K of the last batch-1 pass of :meth:`predict` (``None`` before the first, or after a batch)
        self.last_k: int | None = None
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            features_extractor_class=features_extractor_class,
            **kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self.modular_kwargs)
        data.update(self.selector_kwargs)
        data["selector"] = self.selector if self.selector != "fixed" else "ms"
        return data

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        self.pretrained_actor = self.make_actor()
        self.pretrained_actor.load_state_dict(self.actor.state_dict())
        self.pretrained_actor.requires_grad_(False)
        self.pretrained_actor.set_training_mode(False)
        observation_dim = get_flattened_obs_dim(self.observation_space["observation"])  # type: ignore[index]
        num_tasks = get_flattened_obs_dim(self.observation_space["task"])  # type: ignore[index]
        total = self.actor.total_modules
        self.ims_selector = IterativeModuleSelector(observation_dim, num_tasks, total, self.selector_kwargs["ims_arch"])
        self.ms_selector = OneStepModuleSelector(observation_dim, num_tasks, total, self.selector_kwargs["ms_arch"])
        self.ims_selector.to(self.device)
        self.ms_selector.to(self.device)

    def freeze_pretrained_actor(self) -> None:
        """Copy the current actor into the frozen bar-pi_base (the end of pre-training)."""
        self.pretrained_actor.load_state_dict(self.actor.state_dict())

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

    def set_selector(self, selector: str, mask: th.Tensor | None = None) -> None:
        """
        Choose where the actor's module mask comes from.

        :param selector: One of :attr:`selector_names`
        :param mask: The (N,) mask for ``"fixed"``
        """
        if selector not in self.selector_names:
            raise ValueError(f"Unknown selector {selector!r}, choose from {self.selector_names}")
        if selector == "fixed":
            if mask is None:
                raise ValueError("selector='fixed' needs a mask")
            self.fixed_mask = self.actor.base_net.check_mask(th.as_tensor(mask, device=self.device), 1)
        elif mask is not None:
            raise ValueError(f"A mask is only used with selector='fixed', not {selector!r}")
        self.selector = selector

    def set_device_adapter(
        self, adapter: DeviceAdapter | None, on_infeasible: str = "raise", record_latency: bool | None = None
    ) -> None:
        """
        Hold the device adapter pi_da of the device the policy runs on (constraint-aware inference).

        The adapter is not saved with the model (it belongs to a device, not to the policy): save it with
        :meth:`DeviceAdapter.save` and set it again after loading.

        With an :class:`~sb3_modec.devices.online_adapter.OnlineDeviceAdapter` and ``record_latency``, every
        batch-1 :meth:`predict` under a time budget times itself (wall clock, the whole call: what a deployed
        eager step costs on this machine) and feeds ``(K, latency)`` to the adapter, which refits itself.
        A caller that times the pass on another device (e.g. the constrained evaluation) leaves it off and calls
        ``adapter.observe`` with that device's latency.

        :param adapter: An adapter fitted for this policy's N modules, or ``None`` to read K from the observation
        :param on_infeasible: Time budgets below ``adapter.min_budget_ms``: ``"raise"`` (default) a ``ValueError``
            naming the budget and the minimum, or ``"min_k"``: run K = 1, which is expected to overrun the budget
            (:func:`sb3_modec.evaluation.evaluate_constrained` counts every such step as a violation)
        :param record_latency: Whether :meth:`predict` feeds its own latency to an online adapter (default: whether
            ``adapter`` is an online adapter)
        """
        if on_infeasible not in ON_INFEASIBLE:
            raise ValueError(f"on_infeasible must be one of {ON_INFEASIBLE}, got {on_infeasible!r}")
        if adapter is not None and adapter.num_modules != self.total_modules:
            state = "is not fitted" if not adapter.is_fitted else f"is fitted for N={adapter.num_modules} modules"
            raise ValueError(f"The device adapter {state}, the policy has N={self.total_modules} modules")
        if record_latency and not isinstance(adapter, OnlineDeviceAdapter):
            raise ValueError("record_latency=True needs an OnlineDeviceAdapter (a static adapter does not learn from it)")
        self.device_adapter = adapter
        self.on_infeasible = on_infeasible
        self.record_latency = isinstance(adapter, OnlineDeviceAdapter) if record_latency is None else record_latency

    def budget_k(self, budget: th.Tensor) -> th.Tensor:
        """
        Number of modules to run: ``pi_da(c)`` where the time budget c is > 0 ms and a device adapter is set,
        else the K of the observation.

        :param budget: (B, 2) budget observations ``[K, time budget ms]``
        :return: (B,) long tensor of K
        """
        k = module_budget(budget, self.total_modules)
        time_budget = budget[:, 1]
        if bool((time_budget < 0).any()):
            raise ValueError(
                f"time budget {float(time_budget.min()):.4g} ms in the observation's 'budget' entry is negative: "
                "give a budget >= 0 ms (0 means no time budget)"
            )
        timed = time_budget > 0
        if self.device_adapter is None or not bool(timed.any()):
            return k
        adapted = self.device_adapter.predict_k(time_budget[timed].cpu().double().numpy(), on_infeasible=self.on_infeasible)
        k = k.clone()
        k[timed] = th.as_tensor(adapted, device=k.device)
        return k

    def select_mask(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor | None:
        """
        Module mask for a batch of observations from the current selector.

        :param obs: Dict observation batch
        :param deterministic: Whether a learned selector acts greedily
        :return: ``None`` (every module), an (N,) mask shared by the batch, or (B, N) masks
        """
        assert isinstance(obs, dict)
        if self.selector == "full":
            return None
        if self.selector == "fixed":
            return self.fixed_mask
        k = self.budget_k(obs["budget"])
        observation, task = obs["observation"].flatten(1).float(), obs["task"].float()
        if self.selector == "ms":
            # Stochastic selection: K modules without replacement from softmax(scores) (Gumbel-top-k)
            masks = self.ms_selector.select(observation, task, k, noise=0.0 if deterministic else 1.0)
        elif self.selector == "ims":
            masks, _, _ = self.ims_selector.select(observation, task, k, deterministic=deterministic)
        else:
            masks = random_mask(k, self.total_modules)
        return collapse_mask(masks)

    def pass_cost(self, mask: th.Tensor, selector: str | None = None) -> PassCost:
        """
        Analytical cost of one batch-1 deployed pass, as the deployment runtime runs it (:mod:`sb3_modec.runtime`):
        the selector's calls plus the masked actor's deterministic action.

        :param mask: The (N,) mask the selector chose
        :param selector: Selector that chose it (default: the current one); ``"ims"`` costs K calls of pi_ims,
            ``"ms"`` one call of pi_ms, the others nothing
        """
        selector = self.selector if selector is None else selector
        net = self.actor.base_net
        k = int(net.check_mask(mask.cpu(), 1).sum())
        head = net.module_width * int(self.action_space.shape[0])  # the deterministic action's mean head
        flops = net.flops(mask) + head
        # the operators of the deployment runtime's graph for this mask, action head included
        kernels = net.kernel_count(mask) + action_head_kernels(self.action_space.low, self.action_space.high)
        param_bytes = net.param_bytes(mask) + 4 * head
        chooser = {"ims": self.ims_selector, "ms": self.ms_selector}.get(selector)
        if chooser is not None:
            calls = k if selector == "ims" else 1
            flops += chooser.flops(k)
            kernels += calls * chooser.kernels_per_call()
            param_bytes += calls * chooser.param_bytes()
        return PassCost(k=k, flops=flops, num_kernels=kernels, param_bytes=param_bytes)

    def obs_to_tensor(self, observation: Any) -> tuple[PyTorchObs, bool]:
        """SB3's conversion, after :func:`~sb3_modec.common.observations.check_observation` (keys, NaN / inf)."""
        check_observation(observation)
        return super().obs_to_tensor(observation)

    def predict(self, observation: Any, *args: Any, **kwargs: Any) -> Any:
        """SB3's ``predict``; with an online adapter and ``record_latency``, the step's latency is fed back to it."""
        if not self.record_latency:
            return super().predict(observation, *args, **kwargs)
        start = time.perf_counter()
        result = super().predict(observation, *args, **kwargs)
        latency_ms = (time.perf_counter() - start) * 1e3
        budget = np.asarray(observation["budget"]).reshape(-1, 2) if isinstance(observation, dict) else None
        if self.last_k is not None and budget is not None and len(budget) == 1 and budget[0, 1] > 0:
            self.device_adapter.observe(self.last_k, latency_ms)  # type: ignore[union-attr]
        return result

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        mask = self.select_mask(observation, deterministic)
        batch = observation["observation"].shape[0]  # type: ignore[index]
        self.last_k = None
        if batch == 1:
            self.last_k = self.total_modules if mask is None else int(mask.reshape(-1, mask.shape[-1])[0].sum())
        return self.actor(observation, deterministic, mask=mask)


MultiInputPolicy = MoDeCPolicy

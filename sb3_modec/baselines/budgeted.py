"""What the one-model-for-every-budget baselines (DS-Net, RL-AA) share: an actor with a few configurations, a gate.

Both baselines are one multi-task SAC model whose actor runs in one of C configurations of increasing cost
(DS-Net: width ratios of one slimmable MLP; RL-AA: separate actors of increasing size), and a gate (DS-Net's
width gate, RL-AA's high-level policy) that picks a configuration per state from (state, task, K / N), never one
over the budget (:class:`sb3_modec.nets.budget_gate.BudgetGate`). The budget interface is the package's: the
module budget K in 1..N of ``obs["budget"][0]`` read as the cost fraction K / N of the model's own full-capacity
pass, gate included.

* :class:`ConfigurableActor`: a squashed-Gaussian SAC actor whose ``action_log_prob(obs)`` is the full-capacity
  configuration (what :class:`MultiTaskSAC`'s loss and temperatures use);
* :class:`BudgetedPolicy`: the SAC policy (critic: an SB3 ``ContinuousCritic`` over state and task, as MoDeC's)
  with the gate and the evaluation interface ``configuration(obs)``, ``pass_cost(config)``, ``flops(config)``;
* :class:`BudgetGatedSAC`: :class:`MultiTaskSAC` plus gate updates with their own optimizer after the SAC updates.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, PyTorchObs
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN

from sb3_modec.common.cost_fractions import covering_budget
from sb3_modec.common.multitask_policy import MultiTaskSACPolicy
from sb3_modec.common.multitask_sac import MultiTaskSAC
from sb3_modec.common.observations import (
    ObservationTaskExtractor,
    check_observation,
    check_observation_space,
)
from sb3_modec.common.optimizers import make_adam
from sb3_modec.devices.base import PassCost
from sb3_modec.nets.budget_gate import BudgetGate
from sb3_modec.nets.deployed_pass import action_head_kernels
from sb3_modec.nets.masks import module_budget
from sb3_modec.nets.slimmable import SlimmableMLP

#: Where a policy's configuration comes from: the gate (default), the full-capacity one, or a fixed index
SELECTORS = ("gate", "full", "fixed")


class ConfigurableActor(BasePolicy):
    """
    Squashed-Gaussian SAC actor over (state, task one-hot) whose net runs in one of C configurations.

    Configuration indices run from 0 (cheapest) to C - 1 (full capacity). Each configuration's net outputs the
    mean and the log std of the action distribution (one linear output layer of size 2 * action_dim).

    :param observation_space: Dict observation space
    :param action_space: Box action space
    :param normalize_images: Unused (state observations), kept for SB3's interface
    """

    action_space: spaces.Box

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Box, normalize_images: bool = True) -> None:
        super().__init__(observation_space, action_space, normalize_images=normalize_images, squash_output=True)
        check_observation_space(observation_space)
        self.action_dim = int(action_space.shape[0])
        self.input_dim = get_flattened_obs_dim(observation_space["observation"]) + get_flattened_obs_dim(
            observation_space["task"]
        )
        self.action_dist = SquashedDiagGaussianDistribution(self.action_dim)

    @property
    @abstractmethod
    def num_configurations(self) -> int:
        """Number of configurations C."""

    @abstractmethod
    def configuration_net(self, index: int) -> tuple[SlimmableMLP, int]:
        """The net and its width index that run configuration ``index``."""

    def check_configuration(self, index: int) -> int:
        """Validate a configuration index."""
        if not 0 <= int(index) < self.num_configurations:
            raise ValueError(f"Configuration index must be in 0..{self.num_configurations - 1}, got {index}")
        return int(index)

    def configuration_flops(self, index: int) -> int:
        """Multiply-adds of one batch-1 pass of configuration ``index``."""
        net, width = self.configuration_net(self.check_configuration(index))
        return net.flops(width)

    def configuration_param_bytes(self, index: int) -> int:
        """Bytes of weights a pass of configuration ``index`` reads."""
        net, width = self.configuration_net(self.check_configuration(index))
        return net.param_bytes(width)

    def configuration_kernels(self, index: int) -> int:
        """
        Operators of configuration ``index``'s graph in the deployment runtime
        (:func:`~sb3_modec.runtime.baseline_graphs.mlp_actor_graph`; a test checks it against the graph): the input
        ``Concat``, the net (each linear and ReLU; its output layer is the mean head's ``Gemm``) and the rest of the
        deterministic action head (:func:`~sb3_modec.nets.deployed_pass.action_head_kernels` less that ``Gemm``).
        """
        net, _ = self.configuration_net(self.check_configuration(index))
        return 1 + net.kernel_count() + action_head_kernels(self.action_space.low, self.action_space.high) - 1

    def get_action_dist_params(
        self, obs: PyTorchObs, configuration: int | th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Mean and log std of the action distribution.

        :param obs: Dict observation batch
        :param configuration: ``None`` (full capacity), one index for the batch, or a (B,) tensor of indices (each
            row runs only its own configuration)
        """
        assert isinstance(obs, dict)
        inputs = th.cat([obs["observation"].flatten(1).float(), obs["task"].float()], dim=1)
        if configuration is None:
            configuration = self.num_configurations - 1
        if isinstance(configuration, th.Tensor) and configuration.dim() > 0:
            if configuration.shape != (inputs.shape[0],):
                raise ValueError(f"Per-sample configurations must have shape ({inputs.shape[0]},), got {configuration.shape}")
            unique = configuration.unique()
            if unique.numel() == 1:
                output = self._run(inputs, int(unique[0]))
            else:
                output = inputs.new_zeros(inputs.shape[0], 2 * self.action_dim)
                for index in unique.tolist():
                    rows = configuration == index
                    output[rows] = self._run(inputs[rows], index)
        else:
            output = self._run(inputs, int(configuration))
        mean, log_std = output.split(self.action_dim, dim=1)
        return mean, th.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def _run(self, inputs: th.Tensor, index: int) -> th.Tensor:
        net, width = self.configuration_net(self.check_configuration(index))
        return net(inputs, width)

    def forward(self, obs: PyTorchObs, deterministic: bool = False, configuration: int | th.Tensor | None = None) -> th.Tensor:
        mean_actions, log_std = self.get_action_dist_params(obs, configuration)
        return self.action_dist.actions_from_params(mean_actions, log_std, deterministic=deterministic)

    def action_log_prob(self, obs: PyTorchObs, configuration: int | th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        mean_actions, log_std = self.get_action_dist_params(obs, configuration)
        return self.action_dist.log_prob_from_params(mean_actions, log_std)

    def deterministic_action(self, obs: PyTorchObs, configuration: int | th.Tensor | None = None) -> th.Tensor:
        """Squashed mean action of a configuration."""
        mean_actions, _ = self.get_action_dist_params(obs, configuration)
        return th.tanh(mean_actions)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation, deterministic)


class BudgetedPolicy(MultiTaskSACPolicy):
    """
    SAC policy whose actor has C configurations and whose gate picks one per state within the budget K of the obs.

    Selectors (``policy.selector``): ``"gate"`` (default) the gate, from (state, task, K / N); ``"full"`` the
    full-capacity configuration whatever the budget; ``"fixed"`` the index given to :meth:`set_selector`.

    :param observation_space: Dict observation space with keys "observation", "task", "budget"
    :param action_space: Box action space
    :param lr_schedule: Learning rate schedule
    :param net_arch: Hidden layers of the MLP critic (a list, or a dict with key ``"qf"``)
    :param gate_arch: Hidden layers of the gate
    :param selector: Initial selector, ``"gate"`` or ``"full"``
    :param kwargs: Other :class:`stable_baselines3.sac.policies.SACPolicy` arguments
    """

    actor: ConfigurableActor
    gate: BudgetGate

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Any,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        gate_arch: list[int] | None = None,
        selector: str = "gate",
        features_extractor_class: type[BaseFeaturesExtractor] = ObservationTaskExtractor,
        **kwargs: Any,
    ) -> None:
        check_observation_space(observation_space)
        if selector not in ("gate", "full"):
            raise ValueError(f"Unknown initial selector {selector!r}, choose from ('gate', 'full')")
        #: N: the largest module budget K of the observation
        self.num_budgets = int(observation_space["budget"].high[0])
        self.gate_arch = [64] if gate_arch is None else list(gate_arch)
        self.selector = selector
        self.fixed_configuration: int | None = None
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
        data.update(gate_arch=self.gate_arch, selector=self.selector if self.selector != "fixed" else "gate")
        return data

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        self.gate = BudgetGate(
            get_flattened_obs_dim(self.observation_space["observation"]),  # type: ignore[index]
            get_flattened_obs_dim(self.observation_space["task"]),  # type: ignore[index]
            self.num_budgets,
            [self.actor.configuration_flops(index) for index in range(self.actor.num_configurations)],
            self.gate_arch,
        ).to(self.device)

    @property
    def num_configurations(self) -> int:
        """Number of configurations C of the actor."""
        return self.actor.num_configurations

    def set_selector(self, selector: str, configuration: int | None = None) -> None:
        """
        Choose where the actor's configuration comes from.

        :param selector: One of :data:`SELECTORS`
        :param configuration: The index for ``"fixed"``
        """
        if selector not in SELECTORS:
            raise ValueError(f"Unknown selector {selector!r}, choose from {SELECTORS}")
        if selector == "fixed":
            if configuration is None:
                raise ValueError("selector='fixed' needs a configuration index")
            self.fixed_configuration = self.actor.check_configuration(configuration)
        elif configuration is not None:
            raise ValueError(f"A configuration index is only used with selector='fixed', not {selector!r}")
        self.selector = selector

    def select_configurations(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        """
        (B,) configuration index of each observation from the current selector.

        :param obs: Dict observation batch
        :param deterministic: Whether the gate picks its most likely feasible configuration (else it samples)
        """
        assert isinstance(obs, dict)
        k = module_budget(obs["budget"], self.num_budgets)  # validates K in 1..N
        if self.selector == "full":
            return th.full_like(k, self.num_configurations - 1)
        if self.selector == "fixed":
            assert self.fixed_configuration is not None
            return th.full_like(k, self.fixed_configuration)
        return self.gate.select(obs["observation"].flatten(1).float(), obs["task"].float(), k, deterministic)

    def configuration(self, observation: Any) -> int:
        """
        The configuration chosen (deterministically) for one observation, as the evaluation runs it.

        :param observation: One observation (a dict of arrays without a batch dimension, or a batch of one)
        """
        obs_tensor, _ = self.obs_to_tensor(observation)
        assert isinstance(obs_tensor, dict)
        if obs_tensor["budget"].shape[0] != 1:
            raise ValueError(f"configuration() takes one observation, got a batch of {obs_tensor['budget'].shape[0]}")
        with th.no_grad():
            return int(self.select_configurations(obs_tensor, deterministic=True)[0])

    def pass_cost(self, configuration: int, selector: str | None = None) -> PassCost:
        """
        Analytical cost of one batch-1 inference pass: the gate (when it chooses) and the configuration's actor pass.

        ``k`` is the smallest module budget K whose cost fraction K / N covers the pass (see
        :func:`sb3_modec.nets.budget_gate.covering_budget`), so devices keyed on K apply.

        :param configuration: Configuration index
        :param selector: Selector that chose it (default: the current one); only ``"gate"`` runs the gate
        """
        selector = self.selector if selector is None else selector
        if selector not in SELECTORS:
            raise ValueError(f"Unknown selector {selector!r}, choose from {SELECTORS}")
        index = self.actor.check_configuration(configuration)
        flops = self.actor.configuration_flops(index)
        kernels = self.actor.configuration_kernels(index)
        param_bytes = self.actor.configuration_param_bytes(index)
        if selector == "gate":
            flops += self.gate.flops()
            kernels += self.gate.kernel_count()
            param_bytes += self.gate.param_bytes()
        k = covering_budget(flops, self.gate.full_flops, self.num_budgets)
        return PassCost(k=k, flops=flops, num_kernels=kernels, param_bytes=param_bytes)

    def flops(self, configuration: int, selector: str | None = None) -> int:
        """Multiply-adds of one batch-1 pass of a configuration (see :meth:`pass_cost`)."""
        return self.pass_cost(configuration, selector).flops

    def obs_to_tensor(self, observation: Any) -> tuple[PyTorchObs, bool]:
        check_observation(observation)
        return super().obs_to_tensor(observation)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        configurations = self.select_configurations(observation, deterministic)
        return self.actor(observation, deterministic, configuration=configurations)


class BudgetGatedSAC(MultiTaskSAC):
    """
    :class:`MultiTaskSAC` whose policy has a :class:`BudgetGate`, trained after each round of SAC updates.

    Each round of ``gradient_steps`` SAC updates is followed by as many gate updates, each on its own replay batch,
    with the loss of :meth:`_gate_loss` and the gate's own Adam optimizer (the gate is not part of the actor's).
    The gate's budgets are drawn uniformly from 1..N per sample rather than read from the replay buffer, so the gate
    learns every budget whatever budgets the training env drew.

    :param policy: The policy (a :class:`BudgetedPolicy`)
    :param env: Env with the package's Dict observation
    :param gate_learning_rate: Learning rate of the gate
    :param kwargs: :class:`MultiTaskSAC` arguments
    """

    policy: BudgetedPolicy

    def __init__(
        self, policy: Any, env: Any, gate_learning_rate: float = 1e-3, _init_setup_model: bool = True, **kwargs: Any
    ) -> None:
        if gate_learning_rate <= 0:
            raise ValueError(f"gate_learning_rate must be > 0, got {gate_learning_rate}")
        self.gate_learning_rate = gate_learning_rate
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.gate_optimizer = make_adam(self.policy.gate.parameters(), lr=self.gate_learning_rate)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "gate_optimizer"], variables

    def random_budgets(self, batch_size: int) -> th.Tensor:
        """(batch_size,) module budgets drawn uniformly from 1..N."""
        return th.randint(1, self.policy.num_budgets + 1, (batch_size,), device=self.device)

    @abstractmethod
    def _gate_loss(self, replay_data: DictReplayBufferSamples, k: th.Tensor) -> tuple[th.Tensor, dict[str, float]]:
        """
        The gate's loss on one replay batch at the budgets ``k``, and the values to log (under ``train/``).

        :param replay_data: A replay batch
        :param k: (B,) module budgets in 1..N, one per sample
        """

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        losses, logged = [], {}
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            loss, info = self._gate_loss(replay_data, self.random_budgets(batch_size))  # type: ignore[arg-type]
            self.gate_optimizer.zero_grad()
            loss.backward()
            self.gate_optimizer.step()
            losses.append(loss.item())
            for key, value in info.items():
                logged.setdefault(key, []).append(value)
        if losses:
            self.logger.record("train/gate_loss", np.mean(losses))
            for key, values in logged.items():
                self.logger.record(f"train/{key}", np.mean(values))

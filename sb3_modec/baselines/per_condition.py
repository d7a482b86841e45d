"""What the per-condition baselines (D2NN, DRNet) share: the ``target_budget`` condition, its checks and the cost.

A per-condition model is trained for one module budget K_target (a cost of K_target / N of its full-capacity pass,
see :mod:`sb3_modec.baselines.budgets`), given to the algorithm as the hyperparameter ``target_budget`` (so
``train.py --algo <name> -params target_budget:K`` trains one model per condition) and stored in the policy's
constructor parameters (so a saved policy knows its condition). The K of an observation is checked (1..N, else a
``ValueError``) but never changes what the model runs: an observation whose K is below K_target gets a pass that
may cost more than K / N of the full pass. The evaluation is meant to pick, for each budget, the model trained for
the largest target that fits.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs

from sb3_modec.baselines.budgets import check_target_budget
from sb3_modec.common.cost_fractions import budget_resolution, covering_budget
from sb3_modec.common.multitask_policy import MultiTaskSACPolicy
from sb3_modec.common.multitask_sac import MultiTaskSAC
from sb3_modec.common.observations import (
    OBSERVATION_KEYS,
    ObservationTaskExtractor,
    check_observation,
    check_observation_space,
)
from sb3_modec.devices.base import PassCost
from sb3_modec.nets.deployed_pass import action_head_kernels
from sb3_modec.nets.masks import module_budget


class PerConditionPolicy(MultiTaskSACPolicy):
    """
    SAC policy of a per-condition baseline: an MLP critic over (state, task) and an actor built by the subclass.

    Subclasses build the actor (:meth:`make_actor`) and give its costs: :attr:`full_flops`, :meth:`cheapest_flops`,
    :meth:`flops`, :meth:`kernel_count`, :meth:`param_bytes` of a configuration, and :meth:`configuration` itself.

    :param observation_space: Dict observation space with keys "observation", "task", "budget"
    :param action_space: Box action space
    :param lr_schedule: Learning rate schedule
    :param target_budget: The condition K_target in 1..N (N: the budget observation's largest K); default N
    :param net_arch: Hidden layers of the MLP critic (a list, or a dict with key ``"qf"``)
    :param kwargs: Other :class:`stable_baselines3.sac.policies.SACPolicy` arguments
    """

    #: Name of the method in error messages
    method_name = "baseline"

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Any,
        target_budget: int | None = None,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        features_extractor_class: type[BaseFeaturesExtractor] = ObservationTaskExtractor,
        **kwargs: Any,
    ) -> None:
        check_observation_space(observation_space)
        self.num_budgets = budget_resolution(observation_space)
        self._target_budget_arg = self.num_budgets if target_budget is None else target_budget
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
        data.update(target_budget=self.target_budget)
        return data

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        self.target_budget = check_target_budget(
            self._target_budget_arg, self.num_budgets, self.cheapest_flops(), self.full_flops, self.method_name
        )

    @property
    def head_flops(self) -> int:
        """
        Multiply-adds of the actor's mean head: the deterministic action that is deployed, counted as MoDeC's
        :meth:`~sb3_modec.modec.policies.MoDeCPolicy.pass_cost` counts it (the log-std head does not run there).
        """
        return int(self.actor.mu.in_features) * int(self.action_space.shape[0])  # type: ignore[index]

    @property
    def head_kernels(self) -> int:
        """
        Operators of the deployed action head: the mean's ``Gemm``, ``Tanh``, and the rescaling and clip to bounds
        other than [-1, 1] (:func:`~sb3_modec.nets.deployed_pass.action_head_kernels`).
        """
        return action_head_kernels(self.action_space.low, self.action_space.high)  # type: ignore[union-attr]

    @property
    @abstractmethod
    def full_flops(self) -> int:
        """Multiply-adds of the full-capacity pass: the reference of the fractions K / N."""

    @abstractmethod
    def cheapest_flops(self) -> int:
        """Multiply-adds of the cheapest configuration's pass."""

    @abstractmethod
    def flops(self, configuration: th.Tensor) -> int:
        """Multiply-adds of the batch-1 pass with this configuration, its selection included."""

    @abstractmethod
    def kernel_count(self, configuration: th.Tensor) -> int:
        """Operators of the batch-1 pass with this configuration, as the method's deployment runtime runs it."""

    @abstractmethod
    def param_bytes(self, configuration: th.Tensor) -> int:
        """Bytes of weights the batch-1 pass with this configuration reads."""

    @abstractmethod
    def configuration(self, observation: Any) -> th.Tensor:
        """What the model runs (deterministically) for one observation."""

    def pass_cost(self, configuration: th.Tensor) -> PassCost:
        """
        Analytical cost of one batch-1 inference pass with this configuration; ``k`` is the smallest module budget
        whose fraction K / N of :attr:`full_flops` covers it.

        :param configuration: A configuration from :meth:`configuration`
        """
        flops = self.flops(configuration)
        return PassCost(
            k=covering_budget(flops, self.full_flops, self.num_budgets),
            flops=flops,
            num_kernels=self.kernel_count(configuration),
            param_bytes=self.param_bytes(configuration),
        )

    def check_budget(self, obs: PyTorchObs) -> th.Tensor:
        """
        Check the module budget K of a batch of observations (1..N) and return it; it does not change the pass.

        :param obs: Dict observation batch
        :return: (B,) long tensor of K
        """
        assert isinstance(obs, dict)
        return module_budget(obs["budget"], self.num_budgets)

    def single_observation(self, observation: Any) -> dict[str, th.Tensor]:
        """
        One observation as a batch-1 dict of tensors, its keys and budget checked.

        :param observation: A Dict observation (arrays, batched with batch size 1 or not, or a batch-1 tensor dict)
        """
        if isinstance(observation, dict) and all(isinstance(observation.get(key), th.Tensor) for key in OBSERVATION_KEYS):
            obs = observation
        else:
            obs, _ = self.obs_to_tensor(observation)  # type: ignore[assignment]
        batch = obs["observation"].shape[0]
        if batch != 1:
            raise ValueError(f"configuration() takes one observation, got a batch of {batch}")
        self.check_budget(obs)
        return obs

    def obs_to_tensor(self, observation: Any) -> tuple[PyTorchObs, bool]:
        check_observation(observation)
        return super().obs_to_tensor(observation)


class PerConditionSAC(MultiTaskSAC):
    """
    MultiTaskSAC of a per-condition baseline: ``target_budget`` is an algorithm hyperparameter passed to the policy.

    :param policy: The policy (class or registered alias), a :class:`PerConditionPolicy`
    :param env: Env with the package's Dict observation
    :param target_budget: The condition K_target in 1..N; default N (full capacity)
    :param kwargs: :class:`stable_baselines3.SAC` arguments
    """

    policy: PerConditionPolicy

    def __init__(self, policy: Any, env: Any, target_budget: int | None = None, _init_setup_model: bool = True, **kwargs: Any):
        if "target_budget" in (kwargs.get("policy_kwargs") or {}):
            raise ValueError(f"Give target_budget to {type(self).__name__}, not in policy_kwargs")
        self.target_budget = target_budget
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _setup_model(self) -> None:
        self.policy_kwargs = {**self.policy_kwargs, "target_budget": self.target_budget}
        super()._setup_model()
        self.policy_kwargs.pop("target_budget")
        self.target_budget = self.policy.target_budget

    @property
    def target_fraction(self) -> float:
        """
        K_target / N: the cost fraction of the full pass the model is trained for; infinite for K_target = N.

        A configuration's selection (gates, control nodes) costs a little on top of the full-capacity pass, and
        :func:`~sb3_modec.baselines.budgets.covering_budget` clips its ``k`` to N: the largest budget admits every
        configuration, so the full-capacity condition is unconstrained.
        """
        if self.policy.target_budget == self.policy.num_budgets:
            return float("inf")
        return self.policy.target_budget / self.policy.num_budgets

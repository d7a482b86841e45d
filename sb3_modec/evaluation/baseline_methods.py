"""
The paper's baselines as methods of the constrained evaluation, on MoDeC's protocol (see
:mod:`sb3_modec.evaluation.constrained`).

* **One-model baselines** (DS-Net, RL-AA: a :class:`~sb3_modec.baselines.budgeted.BudgetedPolicy`,
  :class:`BaselineMethod`): the method reads the module budget K of ``obs["budget"][0]`` as the cost fraction K / N
  of its full pass, and its gate picks a configuration within it. It is calibrated on each device exactly as MoDeC
  (:func:`~sb3_modec.evaluation.methods.calibrate_method`: per-K latency samples over many env states, a
  percentile fit of the device adapter), with each sample labelled by the K the method was *given* (its pass may
  cost less: its ``PassCost.k`` is the smallest K covering the configuration). At evaluation the adapter turns the
  step's time budget into K, inside the timed pass as MoDeC's selector does, and the baseline runs with that K.
* **Per-condition baselines** (D2NN, DRNet: a :class:`~sb3_modec.baselines.per_condition.PerConditionPolicy`,
  :class:`PerConditionMethod`): a set of models, one per ``target_budget``. Each model is calibrated on each
  device on its own passes over many env states (as many samples as an adaptive method's calibration takes over
  all K, :func:`calibrate_conditions`), and its *latency target* is the budget the adapters would need for that
  pass: the per-pass median times the spread factor bounding the same high percentile
  (:func:`~sb3_modec.devices.calibration.latency_targets`). A (device, budget) cell runs the model with the
  **largest target_budget whose latency target fits the budget** (the most capacity the device can afford, as
  the issue's condition grid intends); a cell no model fits is reported as ``no model`` and not filled in. For a
  moving budget the lowest budget of its range has to fit (the model cannot change within an episode). The
  model's observations carry K = N (it only checks K).

The timed pass of every baseline is batch 1: its own configuration choice (gate, high-level policy, control nodes
or path gates) and only the chosen configuration's computation (:func:`make_baseline_pass`). On a device that
``runs_runtime`` (``host:onnx``) it is the baseline's deployment runtime, timed as MoDeC's is
(:class:`~sb3_modec.evaluation.runtime_pass.BaselineRuntimePass`: the policy exported once, every session the
calibration's passes need built before any is timed); elsewhere it is eager torch (:class:`BaselinePass`:
``policy._predict``, which runs one configuration for a batch of one). Its cost is the policy's ``pass_cost`` of the
configuration it picks either way, so simulated devices model it and its FLOPs are counted.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import ClassVar, Optional, Union

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_modec.baselines.budgeted import BudgetedPolicy
from sb3_modec.baselines.per_condition import PerConditionPolicy
from sb3_modec.common.budgets import MovingBudget
from sb3_modec.common.wrappers import BudgetWrapper
from sb3_modec.devices import Device, PassCost
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.calibration import PassFactory, collect_latency_samples, latency_targets
from sb3_modec.evaluation.methods import default_quantile
from sb3_modec.evaluation.results import Budget, Calibration
from sb3_modec.evaluation.states import DEFAULT_NUM_STATES, rollout_states

BaselinePolicy = Union[BudgetedPolicy, PerConditionPolicy]


def runs_runtime(device: Optional[Device]) -> bool:
    """Whether a device times the deployment runtime (``host:onnx``) rather than the eager torch pass."""
    return device is not None and bool(getattr(device, "runs_runtime", False))


def step_k(observation: dict[str, np.ndarray], adapter: Optional[DeviceAdapter], on_infeasible: str) -> int:
    """
    The module budget K a baseline's step runs: the adapter's for the observation's time budget when an adapter is
    set and the budget is > 0, else the observation's K.
    """
    k, time_budget = np.asarray(observation["budget"], dtype=np.float32).reshape(-1)[:2]
    if adapter is None or time_budget <= 0:
        return int(k)
    return int(adapter.predict_k(float(time_budget), on_infeasible=on_infeasible))


def make_baseline_pass(
    policy: BaselinePolicy,
    observation: dict[str, np.ndarray],
    device: Optional[Device],
    adapter: Optional[DeviceAdapter] = None,
    on_infeasible: str = "raise",
):  # -> BaselinePass or sb3_modec.evaluation.runtime_pass.BaselineRuntimePass
    """
    The pass a device times: on the baseline's deployment runtime for a device that ``runs_runtime`` (``host:onnx``,
    :class:`~sb3_modec.evaluation.runtime_pass.BaselineRuntimePass`), else the eager torch pass (:class:`BaselinePass`).

    :param policy: The baseline's policy
    :param observation: A Dict observation (arrays, no batch dimension)
    :param device: The device that will time the pass (``None``: eager)
    :param adapter: Device adapter turning the time budget into K
    :param on_infeasible: The adapter's ``predict_k`` setting
    """
    if runs_runtime(device):
        from sb3_modec.evaluation.runtime_pass import BaselineRuntimePass, policy_runtime, runtime_settings  # imports this

        runtime = policy_runtime(policy, **runtime_settings(device))  # type: ignore[arg-type]
        return BaselineRuntimePass(policy, observation, runtime, adapter, on_infeasible)
    return BaselinePass(policy, observation, adapter, on_infeasible)


class BaselinePass:
    """
    One batch-1 pass of a baseline on one observation: its :class:`PassCost` and a closure running it.

    The configuration that defines the cost is chosen once beforehand, with the adapter's K for the step's time
    budget (when an adapter is set and the budget is > 0; the timed call sees ``[K, 0]``, as MoDeC's
    :class:`~sb3_modec.evaluation.methods.PolicyPass`); calling the object runs the pass as deployed: the
    configuration choice and the chosen configuration's computation, keeping the deterministic action in
    :attr:`action`.

    :param policy: The baseline's policy
    :param observation: A Dict observation (arrays, no batch dimension)
    :param adapter: Device adapter turning the time budget into K (``None``: the K of the observation)
    :param on_infeasible: The adapter's ``predict_k`` setting for budgets below what K = 1 needs
    """

    def __init__(
        self,
        policy: BaselinePolicy,
        observation: dict[str, np.ndarray],
        adapter: Optional[DeviceAdapter] = None,
        on_infeasible: str = "raise",
    ) -> None:
        self.policy = policy
        #: The module budget K the method is given for this step
        self.k = step_k(observation, adapter, on_infeasible)
        chosen = {**observation, "budget": np.array([self.k, 0.0], dtype=np.float32)}
        self.obs, _ = policy.obs_to_tensor(chosen)
        self.configuration = policy.configuration(chosen)
        self.action: Optional[th.Tensor] = None

    @functools.cached_property
    def cost(self) -> PassCost:
        """The pass's analytical cost, counted when first read, as :attr:`~sb3_modec.evaluation.methods.PolicyPass.cost`."""
        return self.policy.pass_cost(self.configuration)

    def __call__(self) -> th.Tensor:
        with th.no_grad():
            self.action = self.policy._predict(self.obs, deterministic=True)
        return self.action


class BaselineMethod:
    """
    A one-model baseline (DS-Net, RL-AA) as a method: its gate picks the configuration within the adapter's K.

    :param name: Name shown in the tables
    :param policy: The baseline's policy (its selector is set to its gate for the evaluation)
    """

    label_by_budget: ClassVar[bool] = True

    def __init__(self, name: str, policy: BudgetedPolicy) -> None:
        if not isinstance(policy, BudgetedPolicy):
            raise ValueError(f"method {name!r}: a one-model baseline needs a BudgetedPolicy, got {type(policy).__name__}")
        self.name = name
        self._policy = policy
        self.adapter: Optional[DeviceAdapter] = None
        self.on_infeasible = "raise"

    @property
    def policy(self) -> BudgetedPolicy:
        return self._policy

    @property
    def adaptive(self) -> bool:
        """Always: the device adapter gives its K."""
        return True

    @property
    def total_modules(self) -> int:
        """N: the largest module budget K of its observations."""
        return self._policy.num_budgets

    @property
    def observation_space(self) -> spaces.Space:
        return self._policy.observation_space

    @contextmanager
    def using(self, adapter: Optional[DeviceAdapter] = None, on_infeasible: str = "raise") -> Iterator[None]:
        """Run the gate with this device adapter, then restore the policy's selector."""
        if adapter is not None and adapter.num_modules != self.total_modules:
            raise ValueError(f"method {self.name!r}: adapter fitted for N={adapter.num_modules}, not {self.total_modules}")
        saved = (self._policy.selector, self._policy.fixed_configuration, self.adapter, self.on_infeasible)
        self._policy.set_selector("gate")
        self.adapter, self.on_infeasible = adapter, on_infeasible
        try:
            yield
        finally:
            self._policy.set_selector(saved[0], saved[1] if saved[0] == "fixed" else None)
            self.adapter, self.on_infeasible = saved[2], saved[3]

    def step_pass(self, obs: dict[str, np.ndarray], device: Optional[Device] = None) -> BaselinePass:
        """One evaluation step's pass (:func:`make_baseline_pass`), K from the adapter set by :meth:`using`."""
        return make_baseline_pass(self._policy, obs, device, self.adapter, self.on_infeasible)


class PerConditionMethod:
    """
    A per-condition baseline (D2NN, DRNet) as a method: one model per ``target_budget``, one chosen per cell.

    :param name: Name shown in the tables
    :param policies: The models' policies, with distinct target budgets and the same observation space
    """

    label_by_budget: ClassVar[bool] = True

    def __init__(self, name: str, policies: Sequence[PerConditionPolicy]) -> None:
        if len(policies) == 0:
            raise ValueError(f"method {name!r}: no models given")
        for policy in policies:
            if not isinstance(policy, PerConditionPolicy):
                raise ValueError(f"method {name!r}: {type(policy).__name__} is not a per-condition baseline's policy")
        targets = [policy.target_budget for policy in policies]
        if len(set(targets)) != len(targets):
            raise ValueError(f"method {name!r}: two models share a target_budget ({sorted(targets)})")
        kinds = {type(policy).__name__ for policy in policies}
        if len(kinds) > 1:
            raise ValueError(f"method {name!r}: models of different methods ({sorted(kinds)})")
        if any(policy.observation_space != policies[0].observation_space for policy in policies):
            raise ValueError(f"method {name!r}: the models' observation spaces differ")
        self.name = name
        #: target_budget -> policy, increasing
        self.models = {policy.target_budget: policy for policy in sorted(policies, key=lambda p: p.target_budget)}
        self.target: Optional[int] = None
        self._states: dict[tuple[int, int, int], list[dict[str, np.ndarray]]] = {}

    @property
    def policy(self) -> PerConditionPolicy:
        """The model of the current condition (:meth:`condition`), else the largest target's."""
        return self.models[max(self.models) if self.target is None else self.target]

    @property
    def adaptive(self) -> bool:
        """Never: a model runs what it was trained for (its cells are chosen by :func:`choose_model`)."""
        return False

    @property
    def total_modules(self) -> int:
        return self.policy.num_budgets

    @property
    def observation_space(self) -> spaces.Space:
        return self.policy.observation_space

    @contextmanager
    def condition(self, target_budget: int) -> Iterator[None]:
        """Run the model trained for ``target_budget``."""
        if target_budget not in self.models:
            raise ValueError(f"method {self.name!r} has no model for target_budget={target_budget} ({list(self.models)})")
        saved, self.target = self.target, target_budget
        try:
            yield
        finally:
            self.target = saved

    @contextmanager
    def using(self, adapter: Optional[DeviceAdapter] = None, on_infeasible: str = "raise") -> Iterator[None]:
        """No adapter: a per-condition model does not adapt to the budget."""
        if adapter is not None:
            raise ValueError(f"method {self.name!r} is per-condition: it takes no device adapter")
        yield

    def step_pass(self, obs: dict[str, np.ndarray], device: Optional[Device] = None) -> BaselinePass:
        """One evaluation step's pass of the current model (:func:`make_baseline_pass`)."""
        return make_baseline_pass(self.policy, obs, device)

    def pass_factory(self, observation: dict[str, np.ndarray], device: Optional[Device] = None) -> PassFactory:
        """``factory(k)``: the current model's pass on ``observation`` (K = k is only checked by the model)."""

        def factory(k: int) -> tuple[PassCost, BaselinePass]:
            budget = np.array([k, 0.0], dtype=np.float32)
            step = make_baseline_pass(self.policy, {**observation, "budget": budget}, device)
            return step.cost, step

        return factory

    def states(self, env: BudgetWrapper, num_states: int, seed: int) -> list[dict[str, np.ndarray]]:
        """The current model's calibration states (its own seeded rollouts), rolled out once and shared by devices."""
        key = (self.policy.target_budget, num_states, seed)
        if key not in self._states:
            self._states[key] = rollout_states(self.policy, env, num_states, seed)  # type: ignore[arg-type]
        return self._states[key]


def calibrate_conditions(
    method: PerConditionMethod,
    device: Device,
    env: BudgetWrapper,
    samples_per_k: int,
    safety_margin: Optional[float] = None,
    seed: int = 0,
    num_states: int = DEFAULT_NUM_STATES,
    quantile: Optional[float] = None,
) -> list[Calibration]:
    """
    The latency target of each model of a per-condition method on a device (see the module docstring).

    Each model is timed on ``samples_per_k * N`` passes (the sample count of an adaptive method's calibration over
    its N budgets, so the spread factor bounds the same percentile as well) over ``num_states`` states of its own
    rollouts, labelled K = N (the K its observations carry).

    :param method: The method
    :param device: The device
    :param env: Env with the package's Dict observation
    :param samples_per_k: Calibration samples per K of the adaptive methods
    :param safety_margin: ``None``: measured spread; a number: a fixed margin (as for the adapters)
    :param seed: Seed of the rollouts' first reset
    :param num_states: Number of distinct env states
    :param quantile: The latency percentile targeted (``None``: the device's default,
        :func:`~sb3_modec.evaluation.methods.default_quantile`)
    :return: One calibration per model, its ``latency_target_ms`` set and no adapter
    """
    quantile = default_quantile(device, quantile)
    n = method.total_modules
    calibrations = []
    for target in method.models:
        with method.condition(target):
            states = method.states(env, num_states, seed)
            factories = [method.pass_factory(state, device) for state in states]
            if runs_runtime(device):  # every session the passes need, built before any is timed
                from sb3_modec.evaluation.runtime_pass import EXPORT_STATES, prepare_baseline_runtime, runtime_settings

                export_states = method.states(env, EXPORT_STATES, seed + 1)  # as MoDeC's export: the policy's rollouts
                settings = runtime_settings(device)
                prepare_baseline_runtime(
                    method.policy, settings["threads"], states, export_states, backend=settings["backend"]
                )
            samples = collect_latency_samples(device, factories, [n], samples_per_k * n, label_by_budget=True)
        targets = latency_targets(samples, quantile, safety_margin=safety_margin)
        calibrations.append(
            Calibration(
                device=device.label,
                method=method.name,
                samples=samples,
                adapter=None,
                safety_margin=targets.safety_margin,
                margin_derived=targets.derived,
                num_states=len(states),
                quantile=quantile,
                target_budget=target,
                latency_target_ms=targets.targets_ms[n],
            )
        )
    return calibrations


def choose_model(calibrations: Sequence[Calibration], budget_ms: Budget) -> Optional[int]:
    """
    The target_budget of the model a cell runs: the largest whose latency target fits the budget (the lowest
    budget of a moving one's range), or ``None`` when none fits.

    :param calibrations: The method's calibrations on the cell's device
    :param budget_ms: The cell's budget
    """
    lowest = budget_ms.bounds[0] if isinstance(budget_ms, MovingBudget) else float(budget_ms)
    fitting = [  # compared in float32, as the observation stores the budget (see DeviceAdapter.below_minimum)
        c.target_budget
        for c in calibrations
        if c.latency_target_ms is not None and np.float32(c.latency_target_ms) <= np.float32(lowest)
    ]
    return max(fitting) if fitting else None  # type: ignore[type-var]

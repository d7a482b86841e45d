"""
Constrained evaluation: episodes under a time budget on a device, the protocol of the paper's Tables 1-3.

For each device, each time budget c (ms) and each method (a MoDeC policy and a selector, or a baseline: see
:mod:`sb3_modec.evaluation.baseline_methods` for how the one-model baselines are calibrated like MoDeC and how a
per-condition baseline's model is chosen per cell):

1. **Calibration** (Algorithm 2): the device adapter pi_da of the method is fitted on (K, latency) samples of the
   method's own inference pass on that device, over the masks its selector picks on many env states, on a high
   percentile of latency with a safety margin measured from the device's spread
   (:func:`sb3_modec.evaluation.methods.calibrate_method`). The full net needs no adapter: it always runs its N modules.
   With ``online_adapter``, every cell starts from that calibration and the adapter refits itself from the latency of
   each step it runs (:class:`~sb3_modec.devices.online_adapter.OnlineDeviceAdapter`).
2. **Episodes**: at every step the policy runs ``K = pi_da(c)`` modules (constraint-aware inference, see
   :meth:`sb3_modec.modec.policies.MoDeCPolicy.set_device_adapter`) and the step's latency is
   ``device.latency_ms(policy.pass_cost(mask), run_pass)``, where ``run_pass`` runs the selector and the masked
   actor on the batch-1 observation (so the host device times the real pass, see :class:`PolicyPass`).
3. **Violations** (the paper's CARLA protocol): a step whose latency exceeds its budget c is a violation and the *previous*
   action (the one applied at the previous step) is applied instead. A violation at the first step of an episode
   applies the zero action, clipped into the action space: there is no previous action, and zero is "no command"
   for the package's envs. On a deployment runtime, an episode's first pass runs once untimed before its timed call
   (:class:`~sb3_modec.evaluation.steps.EpisodeSteps`): the first observation comes with the reset, before the
   control clock starts, and a deployed controller warms its sessions on it.

A budget is a number of ms, or a :class:`~sb3_modec.common.budgets.MovingBudget` (a schedule or a bounded random
walk, e.g. ``moving_budgets=["walk"]``): then every step has its own budget (the one its observation carries), the
adapter picks K for it, and the step's latency is compared with it. Such a row is labelled by the budget's
``label`` (``"walk 2-4 ms"``).

A budget below what K = 1 needs on the device (``pi_da.min_budget_ms``) is infeasible for that method: with
``on_infeasible="skip"`` (default) its cell is left empty (the paper's "-"), and a budget no method can meet is an
error; with ``on_infeasible="min_k"`` the method runs K = 1 and every step counts as a violation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional, Union

import numpy as np
from tqdm.auto import tqdm

from sb3_modec.common.budgets import MovingBudget, parse_moving_budget
from sb3_modec.common.seeding import seeded_torch
from sb3_modec.common.wrappers import BudgetWrapper, make_modec_env
from sb3_modec.devices import Device, load_device
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.online_adapter import OnlineDeviceAdapter
from sb3_modec.evaluation.baseline_methods import PerConditionMethod, calibrate_conditions, choose_model
from sb3_modec.evaluation.budget_derivation import DEFAULT_NUM_BUDGETS, check_budgets, derive_budgets, warn_if_within_noise
from sb3_modec.evaluation.episodes import EpisodeStats, episode_success, random_policy_episodes
from sb3_modec.evaluation.methods import (
    EVAL_PENALTY,
    EVAL_SAMPLES_PER_K,
    EvaluationMethod,
    calibrate_method,
)
from sb3_modec.evaluation.results import NO_MODEL, Budget, Calibration, CellResult, ConstrainedResults
from sb3_modec.evaluation.states import DEFAULT_NUM_STATES
from sb3_modec.evaluation.steps import EpisodeSteps

ON_INFEASIBLE_CELLS = ("skip", "min_k")


#: ``reference`` of :func:`evaluate_constrained` that derives the budgets over every adaptive method's range
ALL_METHODS = "all"


def run_cell(
    method: EvaluationMethod,
    device: Device,
    env: BudgetWrapper,
    budget_ms: Budget,
    n_episodes: int,
    seed: int = 0,
    adapter: Optional[DeviceAdapter] = None,
    progress: Optional[tqdm] = None,
) -> CellResult:
    """
    Run one cell's episodes with the violation protocol (see the module docstring).

    :param method: The method (its selector is set on its policy for the cell, then the policy's own is restored)
    :param device: The device
    :param env: Env with MoDeC's Dict observation and N modules
    :param budget_ms: Time budget c in ms, or a moving budget (put into the observations)
    :param n_episodes: Number of episodes
    :param seed: Seed of the first reset (the same for every cell, so cells compare on the same start states) and of
        torch's draws in the cell (the random selector's masks, :func:`~sb3_modec.common.seeding.seeded_torch`)
    :param adapter: The method's device adapter (``None``: K from the observation, i.e. N). A step whose budget is
        below its ``min_budget_ms`` runs K = 1 and counts as a violation. An
        :class:`~sb3_modec.devices.online_adapter.OnlineDeviceAdapter` is fed every step's latency (it is
        modified: give each cell a fresh one)
    :param progress: Progress bar advanced after each episode
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    with method.using(adapter, on_infeasible="min_k"), seeded_torch(seed):
        return _run_episodes(method, device, env, budget_ms, n_episodes, seed, adapter, progress)


def _run_episodes(
    method: EvaluationMethod,
    device: Device,
    env: BudgetWrapper,
    budget_ms: Budget,
    n_episodes: int,
    seed: int,
    adapter: Optional[DeviceAdapter],
    progress: Optional[tqdm],
) -> CellResult:
    """The episodes of :func:`run_cell`, with the method set on its policy (steps: :class:`EpisodeSteps`)."""
    env.set_budget(module_budget=method.total_modules, time_budget_ms=budget_ms)
    steps = EpisodeSteps(method, device, env, adapter)
    successes, returns, records = [], [], []
    steps.reset(seed)
    for episode in range(n_episodes):
        while not steps.done:
            records.append(steps.step())
        successes.append(episode_success(steps.info))
        returns.append(steps.episode_return)
        if episode < n_episodes - 1:
            steps.prepare_missed()
        steps.reset()
        if progress is not None:
            progress.update(1)
    on_runtime = [record.generic for record in records if record.generic is not None]
    return CellResult(
        device=device.label,
        budget_ms=budget_ms,
        method=method.name,
        episodes=EpisodeStats(np.array(successes), np.array(returns)),
        steps=len(records),
        violations=sum(record.violated for record in records),
        mean_flops=float(np.mean([record.flops for record in records])),
        mean_latency_ms=float(np.mean([record.latency_ms for record in records])),
        mean_k=float(np.mean([record.k for record in records])),
        feasible=sum(record.infeasible for record in records) < len(records),
        online_adapter=steps.online is not None,
        generic_steps=sum(on_runtime) if on_runtime else None,  # None unless the passes ran on a deployment runtime
    )


@dataclass(frozen=True)
class DevicePlan:
    """
    What a device's episodes need: the device, its adapter-fitted calibrations (by method name) and its budgets.

    :param device: The device
    :param calibrations: Method name -> calibration, for the adaptive methods
    :param budgets: Time budgets in ms, then the moving budgets
    :param derived: Whether the budgets were derived from the calibration
    :param conditions: Method name -> one calibration per model, for the per-condition methods
    """

    device: Device
    calibrations: dict[str, Calibration]
    budgets: list[Budget]
    derived: bool
    conditions: dict[str, list[Calibration]] = field(default_factory=dict)


def plan_device(
    device: Device,
    methods: Sequence[EvaluationMethod],
    envs: Mapping[str, BudgetWrapper],
    budgets: Optional[Sequence[float]],
    num_budgets: int,
    calibration_kwargs: dict[str, Any],
    on_infeasible: str,
    moving_budgets: Sequence[Union[str, MovingBudget]] = (),
    reference: Optional[str] = None,
    num_states: int = DEFAULT_NUM_STATES,
    check_feasible: bool = True,
    calibrated: Optional[Mapping[str, Calibration]] = None,
) -> DevicePlan:
    """
    Calibrate the adaptive methods on a device, then fix and check its budgets (see :func:`evaluate_constrained`).

    :param device: The device
    :param methods: The methods
    :param envs: Method name -> evaluation env
    :param budgets: The device's budgets, or ``None`` to derive them
    :param num_budgets: Number of derived budgets
    :param calibration_kwargs: Keyword arguments of :func:`calibrate_method`
    :param on_infeasible: ``"skip"`` or ``"min_k"``
    :param moving_budgets: Moving budgets (or their specifications, see
        :func:`~sb3_modec.common.budgets.parse_moving_budget`: ``"walk"`` spans the device's lowest to highest budget)
        added after the fixed budgets
    :param reference: The adaptive method whose calibration derives the budgets (``None``: the first adaptive one;
        :data:`ALL_METHODS`: the range of all of them)
    :param num_states: Distinct env states each per-condition model is timed on (its own rollouts)
    :param check_feasible: Raise for a budget no method can meet (with ``on_infeasible="skip"``)
    :param calibrated: Method name -> its calibration on this device, measured beforehand (the others are measured
        here, see :func:`calibrate_adaptive`)
    """
    measured = dict(calibrated or {})
    measured.update(calibrate_adaptive([m for m in methods if m.name not in measured], device, envs, **calibration_kwargs))
    calibrations = {method.name: measured[method.name] for method in methods if method.adaptive}
    # per-condition models fit no adapter (no penalty) and take samples_per_k rounds
    condition_kwargs = {key: value for key, value in calibration_kwargs.items() if key not in ("penalty", "min_seconds")}
    conditions = {
        method.name: calibrate_conditions(method, device, envs[method.name], num_states=num_states, **condition_kwargs)
        for method in methods
        if isinstance(method, PerConditionMethod)
    }
    derived = budgets is None
    if budgets is None:
        if not calibrations:
            raise ValueError(f"no time budgets for device {device.label}: give them, or include an adaptive method")
        if reference is not None and reference != ALL_METHODS and reference not in calibrations:
            raise ValueError(
                f"reference method {reference!r} is not one of the adaptive methods {sorted(calibrations)} nor {ALL_METHODS!r}"
            )
        names = list(calibrations) if reference == ALL_METHODS else [reference or next(iter(calibrations))]
        budgets = derive_budgets([calibrations[name].adapter for name in names], num_budgets)  # type: ignore[misc]
        warn_if_within_noise(budgets, [calibrations[name].samples for name in names], device.label)
    checked = check_budgets(budgets, device.label)
    minima = [c.min_budget_ms for c in calibrations.values()] + [c.min_budget_ms for cs in conditions.values() for c in cs]
    for budget in checked:
        unmet = minima and all(np.float32(budget) < np.float32(minimum) for minimum in minima)
        if check_feasible and on_infeasible == "skip" and unmet:
            minimum = min(minima)
            raise ValueError(
                f"time budget {budget} ms on {device.label}: no K can meet it, K=1 needs at least {minimum:.4g} ms "
                "(calibrated, with the safety margin); give a larger budget, or on_infeasible='min_k'"
            )
    moving = [
        parse_moving_budget(budget, (min(checked), max(checked))) if isinstance(budget, str) else budget
        for budget in moving_budgets
    ]
    for budget in moving:
        check_budgets(budget.bounds, device.label)
    return DevicePlan(device, calibrations, [*checked, *moving], derived, conditions)


def calibrate_adaptive(
    methods: Sequence[EvaluationMethod], device: Device, envs: Mapping[str, BudgetWrapper], **calibration_kwargs: Any
) -> dict[str, Calibration]:
    """
    Calibrate the adaptive methods among ``methods`` on a device (:func:`~sb3_modec.evaluation.methods.calibrate_method`).

    :param methods: The methods (the others than the adaptive ones are left out)
    :param device: The device
    :param envs: Method name -> evaluation env (:func:`method_envs`)
    :param calibration_kwargs: Keyword arguments of :func:`~sb3_modec.evaluation.methods.calibrate_method` (for
        calibrations given to :func:`evaluate_constrained`, the same as its own)
    :return: Method name -> calibration
    """
    return {
        method.name: calibrate_method(method, device, envs[method.name], **calibration_kwargs)
        for method in methods
        if method.adaptive
    }


def method_envs(
    methods: Sequence[EvaluationMethod], env_id: str, env_kwargs: Optional[dict[str, Any]] = None
) -> dict[str, BudgetWrapper]:
    """Method name -> an evaluation env of ``env_id`` for it; ``ValueError`` if its policy's observation space differs."""
    envs = {}
    for method in methods:
        envs[method.name] = make_modec_env(env_id, num_modules=method.total_modules, **(env_kwargs or {}))
        if envs[method.name].observation_space != method.observation_space:
            raise ValueError(f"method {method.name!r}: the policy's observation space does not match the env {env_id!r}")
    return envs


def check_settings(
    names: Sequence[str], num_devices: int, n_episodes: int, quantile: Optional[float], on_infeasible: str
) -> None:
    """The checks of :func:`evaluate_constrained`'s arguments that run before any calibration (``ValueError``)."""
    if len(names) == 0 or len(set(names)) != len(names):
        raise ValueError(f"give at least one method, with unique names; got {list(names)}")
    if num_devices == 0:
        raise ValueError("no devices to evaluate on")
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if quantile is not None and not 0 < quantile < 1:
        raise ValueError(f"the calibration's quantile must be in (0, 1), got {quantile}")
    if on_infeasible not in ON_INFEASIBLE_CELLS:
        raise ValueError(f"on_infeasible must be one of {ON_INFEASIBLE_CELLS}, got {on_infeasible!r}")


def evaluate_constrained(
    methods: Sequence[EvaluationMethod],
    devices: Sequence[Union[str, Device]],
    env_id: str,
    budgets: Union[Sequence[float], Mapping[str, Sequence[float]], None] = None,
    n_episodes: int = 30,
    num_budgets: int = DEFAULT_NUM_BUDGETS,
    samples_per_k: int = EVAL_SAMPLES_PER_K,
    penalty: float = EVAL_PENALTY,
    quantile: Optional[float] = None,
    safety_margin: Optional[float] = None,
    on_infeasible: str = "skip",
    seed: int = 0,
    progress_bar: bool = False,
    env_kwargs: Optional[dict[str, Any]] = None,
    num_states: int = DEFAULT_NUM_STATES,
    online_adapter: Union[bool, Mapping[str, Any]] = False,
    moving_budgets: Sequence[Union[str, MovingBudget]] = (),
    reference: Optional[str] = None,
    check_feasible: bool = True,
    calibration_seconds: Optional[float] = None,
    random_reference: bool = True,
    calibrations: Optional[Mapping[str, Mapping[str, Calibration]]] = None,
) -> ConstrainedResults:
    """
    Constrained evaluation of several methods on several devices (see the module docstring for the protocol).

    Every device is calibrated and every budget checked before the first episode runs, so bad input fails fast.

    :param methods: The methods (e.g. from :func:`modec_methods`); names must be unique
    :param devices: Device specifications for :func:`sb3_modec.devices.load_device` (``"orin"``, ``"host"``, ...)
        or :class:`Device` objects
    :param env_id: Gymnasium id of the env the policies were trained on
    :param budgets: Time budgets in ms: one list for every device, a mapping from device name to its list (devices
        it leaves out get derived budgets), or ``None``: ``num_budgets`` budgets derived from each device's
        calibration (:func:`derive_budgets` on the first adaptive method's adapter)
    :param n_episodes: Episodes per cell
    :param num_budgets: Number of derived budgets per device
    :param samples_per_k: Calibration samples per K
    :param penalty: p of eq. 13 for the adapters
    :param quantile: The latency percentile every calibration targets (adapters and per-condition models alike;
        ``None``: each device's default, :func:`~sb3_modec.evaluation.methods.default_quantile`: 0.99 on a simulated
        device, 0.995 on a measured one)
    :param safety_margin: ``None`` (default): each adapter's headroom is measured from the spread of its device's
        samples (:func:`~sb3_modec.devices.calibration.spread_factor`); a number >= 0: that fixed fraction instead
    :param on_infeasible: ``"skip"`` or ``"min_k"``, see the module docstring
    :param seed: Seed of the episodes' first reset and of the devices' jitter
    :param progress_bar: Show a tqdm progress bar per device
    :param env_kwargs: Passed to ``gym.make``
    :param num_states: Distinct env states each per-condition model is timed on (its own rollouts; the adaptive
        methods calibrate in their own episodes, see :func:`~sb3_modec.evaluation.methods.calibrate_method`)
    :param online_adapter: ``True``, or keyword arguments of
        :class:`~sb3_modec.devices.online_adapter.OnlineDeviceAdapter`: every adaptive cell starts from its
        calibration and refits pi_da from the latency of each step it runs
    :param moving_budgets: Rows with budgets that move within an episode, after each device's fixed budgets:
        :class:`~sb3_modec.common.budgets.MovingBudget` objects or specifications (``"walk"``: a walk over the
        device's budget range, ``"walk:2-4"``, ``"schedule:0=2,50=4@100"``)
    :param reference: Name of the adaptive method whose calibration derives a device's budgets (default: the
        first adaptive method), or :data:`ALL_METHODS`: from the least any adaptive method needs (K = 1) to the
        largest calibrated latency of any
    :param check_feasible: Raise a ``ValueError`` for a budget no method can meet (with ``on_infeasible="skip"``);
        ``False``: report its cells as infeasible (budgets fixed from another model's calibration, e.g. another seed)
    :param calibration_seconds: Least time each adaptive method's calibration samples on a measured device
        (``None``: :data:`~sb3_modec.devices.calibration.DEFAULT_MEASURED_SECONDS`; simulated devices take
        ``samples_per_k`` rounds)
    :param random_reference: Also run ``n_episodes`` of uniform random actions from the same first-reset seed
        (:attr:`ConstrainedResults.random_policy`: the floor the methods' success is read against)
    :param calibrations: Device name -> method name -> calibration measured beforehand on that device object (given
        in ``devices``) with these calibration settings (:func:`calibrate_adaptive`), e.g. to derive budgets from
        several models' calibrations (:func:`derive_shared_budgets`); the methods it leaves out are calibrated here
    """
    names = [method.name for method in methods]
    check_settings(names, len(devices), n_episodes, quantile, on_infeasible)
    loaded = [load_device(spec, seed=seed) if isinstance(spec, str) else spec for spec in devices]
    if isinstance(budgets, Mapping):
        unknown = sorted(set(budgets) - {device.name for device in loaded})
        if unknown:
            raise ValueError(f"budgets given for devices {unknown} that are not evaluated ({[d.name for d in loaded]})")
    envs = method_envs(methods, env_id, env_kwargs)
    online_kwargs = (dict(online_adapter) if isinstance(online_adapter, Mapping) else {}) if online_adapter else None
    if online_kwargs is not None:
        OnlineDeviceAdapter.check_settings(**online_kwargs)
    calibration_kwargs = dict(
        samples_per_k=samples_per_k,
        penalty=penalty,
        quantile=quantile,
        safety_margin=safety_margin,
        seed=seed,
        min_seconds=calibration_seconds,
    )
    plans = [
        plan_device(
            device,
            methods,
            envs,
            budgets.get(device.name) if isinstance(budgets, Mapping) else budgets,
            num_budgets,
            calibration_kwargs,
            on_infeasible,
            moving_budgets,
            reference,
            num_states,
            check_feasible,
            (calibrations or {}).get(device.name),
        )
        for device in loaded
    ]
    results = ConstrainedResults(
        methods=names,
        devices={plan.device.label: plan.device.description for plan in plans},
        budgets={plan.device.label: plan.budgets for plan in plans},
        derived_budgets={plan.device.label: plan.derived for plan in plans},
        calibrations=[
            calibration
            for plan in plans
            for calibration in [*plan.calibrations.values(), *(c for cs in plan.conditions.values() for c in cs)]
        ],
        settings=dict(
            env_id=env_id,
            env_kwargs=dict(env_kwargs or {}),
            episodes=n_episodes,
            on_infeasible=on_infeasible,
            num_states=num_states,
            online_adapter=online_kwargs,
            **calibration_kwargs,
        ),
    )
    for plan in plans:
        with tqdm(
            total=len(plan.budgets) * len(methods) * n_episodes, desc=plan.device.label, disable=not progress_bar
        ) as bar:
            for budget in plan.budgets:
                for method in methods:
                    results.cells.append(
                        evaluate_cell(
                            method, plan, envs[method.name], budget, n_episodes, seed, on_infeasible, bar, online_kwargs
                        )
                    )
    if random_reference:
        results.random_policy = random_policy_episodes(next(iter(envs.values())), n_episodes, seed)
    return results


def evaluate_cell(
    method: EvaluationMethod,
    plan: DevicePlan,
    env: BudgetWrapper,
    budget_ms: Budget,
    n_episodes: int,
    seed: int,
    on_infeasible: str,
    progress: tqdm,
    online_kwargs: Optional[dict[str, Any]] = None,
) -> CellResult:
    """
    One cell of :func:`evaluate_constrained`: the method with its calibrated adapter (a fresh online adapter from
    it with ``online_kwargs``), or an infeasible cell (a moving budget only when all of its range is infeasible).
    A per-condition method runs the model :func:`~sb3_modec.evaluation.baseline_methods.choose_model` picks for
    the cell, or gives a ``no model`` cell.
    """
    if isinstance(method, PerConditionMethod):
        target = choose_model(plan.conditions[method.name], budget_ms)
        if target is None:
            progress.update(n_episodes)
            return CellResult(plan.device.label, budget_ms, method.name, None, feasible=False, note=NO_MODEL)
        with method.condition(target):
            cell = run_cell(method, plan.device, env, budget_ms, n_episodes, seed, None, progress)
        return dataclasses.replace(cell, model=f"target_budget={target}")
    calibration = plan.calibrations.get(method.name)
    adapter = None if calibration is None else calibration.adapter
    highest = budget_ms.bounds[1] if isinstance(budget_ms, MovingBudget) else budget_ms
    infeasible = adapter is not None and bool(adapter.below_minimum(highest))
    if adapter is not None and online_kwargs is not None:
        adapter = OnlineDeviceAdapter(adapter, **online_kwargs)
    if infeasible and on_infeasible == "skip":
        progress.update(n_episodes)
        return CellResult(plan.device.label, budget_ms, method.name, None, feasible=False)
    return run_cell(method, plan.device, env, budget_ms, n_episodes, seed, adapter, progress)

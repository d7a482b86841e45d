"""
The evaluation's step, one loop for a cell's episodes and for the calibration's samples.

A cell (:func:`sb3_modec.evaluation.constrained.run_cell`) and the calibration
(:func:`sb3_modec.evaluation.methods.calibrate_method`) both take their steps through :class:`EpisodeSteps`, so that
what runs between two timed passes is the same: the device adapter's lookup for the step's budget, the Dict
observation to tensors, the pass's construction, the runtime's bookkeeping, the action's conversion, the env's step
and wrappers. The calibration gives K in turn through a
:class:`~sb3_modec.devices.calibration.RoundRobinAdapter` that first runs the lookup of an adapter fitted on its
warmup. Why: when the calibration ran a lighter loop of its own (no lookup, no bookkeeping), a cell's steps ran
slower than the calibration's passes at the same K (``docs/results/calibration_gap.md``), and a K's 99th-percentile
target has no headroom for a shift of its median.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Optional, cast

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_modec.common.wrappers import MAX_TIME_BUDGET_MS, BudgetWrapper
from sb3_modec.devices import Device, PassCost
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.calibration import (
    DEFAULT_QUANTILE,
    DEFAULT_WARMUP,
    RoundRobinAdapter,
    fit_percentile_adapter,
    sampling_rounds,
)
from sb3_modec.devices.online_adapter import OnlineDeviceAdapter
from sb3_modec.evaluation.states import state_key

if TYPE_CHECKING:
    from sb3_modec.evaluation.methods import EvaluationMethod


def env_action(policy: Any, action: th.Tensor) -> np.ndarray:
    """The env action of a batch-1 actor output, post-processed as ``policy.predict`` does."""
    actions = action.cpu().numpy().reshape((-1, *policy.action_space.shape))  # type: ignore[misc]
    if policy.squash_output:
        actions = policy.unscale_action(actions)
    assert isinstance(policy.action_space, spaces.Box)
    return np.clip(actions, policy.action_space.low, policy.action_space.high)[0]


@dataclass(frozen=True)
class StepRecord:
    """
    One timed step.

    :param k: The K of the pass's cost (a baseline may run fewer modules than it was given)
    :param latency_ms: The pass's latency on the device
    :param flops: The pass's multiply-adds
    :param infeasible: The step's budget was below what K = 1 needs (a violation whatever the latency)
    :param violated: The step overran its budget (or was infeasible): the previous action was applied
    :param generic: Whether the pass ran the deployment runtime's generic graph (``None``: not on a runtime)
    """

    k: int
    latency_ms: float
    flops: float
    infeasible: bool
    violated: bool
    generic: Optional[bool]


class EpisodeSteps:
    """
    Steps of a method's episodes under the violation protocol (see :mod:`sb3_modec.evaluation.constrained`).

    :meth:`reset` starts an episode, :meth:`step` runs one step: the budget's lookup, the method's pass timed by the
    device, the action (the previous one after a violation; the zero action, clipped, at an episode's first step),
    the env's step. :attr:`done`, :attr:`info` and :attr:`episode_return` describe the current episode.

    At an episode's first step, a pass on a deployment runtime runs once untimed before its timed call, as a deployed
    controller runs its policy on the observation the reset returns before the control clock starts: a new
    episode's task selects masks (and sessions, weights) that the previous episode's steps left out of the caches,
    and its first pass was the slow one (``docs/results/comparison_toy.md``, host rows). Every method on a runtime is
    warmed alike, in the calibration's episodes as in a cell's; the eager path is not (its passes run the same code
    at every step).

    :param method: The method, with its selector and ``adapter`` set (``method.using``)
    :param device: The device timing (or modelling) each pass
    :param env: Env with MoDeC's Dict observation, its budget set
    :param adapter: The method's device adapter (``None``: K from the observation); an
        :class:`~sb3_modec.devices.online_adapter.OnlineDeviceAdapter` is fed each step's latency
    :param build_sessions: A pass that ran the deployment runtime's generic graph (its configuration had no session)
        builds the session and is timed again, and so is a pass whose mask was bound at that call, so the step's
        latency is that of the pass later steps run (the calibration does; a cell's pass without a session runs the
        generic graph, and is counted). Building it after the timed call rather than before keeps the work before
        every timed pass a cell's
    """

    def __init__(
        self,
        method: EvaluationMethod,
        device: Device,
        env: BudgetWrapper,
        adapter: Optional[DeviceAdapter] = None,
        build_sessions: bool = False,
    ) -> None:
        self.method, self.device, self.env, self.adapter = method, device, env, adapter
        self.build_sessions = build_sessions
        self.online = adapter if isinstance(adapter, OnlineDeviceAdapter) else None
        action_space = env.action_space
        assert isinstance(action_space, spaces.Box)
        self.zero_action = np.clip(np.zeros(action_space.shape, dtype=action_space.dtype), action_space.low, action_space.high)
        self.observation: dict[str, np.ndarray] = {}
        self.previous, self.done, self.episode_return, self.info = self.zero_action, True, 0.0, {}
        self._runtime: Any = None  # the deployment runtime the last step ran on (None: not on a runtime)
        self._first_step = False  # the next step is its episode's first

    def reset(self, seed: Optional[int] = None) -> None:
        """Start an episode (``seed``: the env's seed, for the first one)."""
        self.observation, _ = self.env.reset(seed=seed)
        self.previous, self.done, self.episode_return, self.info = self.zero_action, False, 0.0, {}
        self._first_step = True

    def prepare_missed(self) -> int:
        """
        Between episodes: the runtime the steps ran on builds the sessions of the configurations that ran its generic
        graph (:meth:`~sb3_modec.runtime.base.StepRuntime.prepare_missed`), as a deployed controller does while no
        episode runs; a cell's steps on the generic graph are then those of configurations first met in an episode.

        :return: how many sessions were built (0 off a runtime)
        """
        return 0 if self._runtime is None else self._runtime.prepare_missed()

    def step(self) -> StepRecord:
        """Run one step of the current episode."""
        if self.done:
            raise RuntimeError("the episode is over: call reset() first")
        obs, device, adapter = self.observation, self.device, self.adapter
        step_budget = float(obs["budget"][1])  # this step's own budget, as the policy sees it
        infeasible = adapter is not None and bool(adapter.below_minimum(step_budget))
        step = self.method.step_pass(obs, device)
        runtime = self._runtime = getattr(step, "runtime", None)
        if self._first_step and runtime is not None:
            step()  # untimed: the controller warms its sessions on the reset's observation (see the class docstring)
        self._first_step = False
        latency, generic, bound_late = self._timed(step, runtime)
        if self.build_sessions and (bound_late or (generic and step.prepare_session() > 0)):
            latency, generic, bound_late = self._timed(step, runtime)
        if step.action is None:
            raise RuntimeError(f"device {device.label} did not run the pass")
        if self.online is not None:
            # the deployed step's own latency refits pi_da, at the K it was given (a baseline's pass may cost less)
            self.online.observe(getattr(step, "k", step.cost.k), latency)
        violated = infeasible or latency > step_budget
        action = self.previous if violated else env_action(self.method.policy, step.action)
        self.observation, reward, terminated, truncated, self.info = self.env.step(action)
        self.previous = action
        self.episode_return += float(reward)
        self.done = bool(terminated or truncated)
        return StepRecord(step.cost.k, latency, step.cost.flops, infeasible, violated, generic)

    def _timed(self, step: Any, runtime: Any) -> tuple[float, Optional[bool], bool]:
        """
        The pass's latency on the device, whether it ran the generic graph (``None``: not on a runtime), and whether
        its mask was bound at this call (a masked actor's runtime: the binding is the first call's cost only).

        :param step: The step's pass
        :param runtime: The deployment runtime it runs on (``None``: not on a runtime)
        """
        cost = cast(PassCost, _CostWhenRead(step))
        if runtime is None:
            return self.device.latency_ms(cost, step), None, False
        misses, late = runtime.misses, runtime.late_bindings
        latency = self.device.latency_ms(cost, step)
        return latency, runtime.misses > misses, runtime.late_bindings > late


class _CostWhenRead:
    """
    A pass's :class:`PassCost` for the device, counted only if the device reads it (the passes' ``cost`` is counted
    when first read): a modelling device reads it, a measuring one does not, so there the count (a few hundred small
    torch ops and Python calls) runs after the timed call. Run right before it, that count slowed the compiled
    backend's pass and thickened its tail (``benchmarks/pre_call_work.py``); a deployed controller never counts it.
    """

    def __init__(self, step: Any) -> None:
        self._step = step

    def __getattr__(self, name: str) -> Any:
        return getattr(self._step.cost, name)


@contextmanager
def _restored_budget(env: BudgetWrapper, module_budget: Optional[int], time_budget_ms: Any) -> Iterator[None]:
    """Set the env's budgets back to these when the block ends."""
    try:
        yield
    finally:
        env.set_budget(module_budget, time_budget_ms)


def episode_latency_samples(
    method: EvaluationMethod,
    device: Device,
    env: BudgetWrapper,
    samples_per_k: int,
    seed: int = 0,
    min_seconds: float = 0.0,
    warmup: int = DEFAULT_WARMUP,
    quantile: float = DEFAULT_QUANTILE,
    ks: Optional[Sequence[int]] = None,
    lookup: Optional[DeviceAdapter] = None,
) -> tuple[list[tuple[int, float]], int]:
    """
    (K, latency) samples of a method's passes taken in its own episodes, by a cell's steps (:class:`EpisodeSteps`).

    Each step times the pass at the next K in turn (K = 1..N, round-robin: drift spreads over every K) on the env's
    current state and applies that pass's action, so the timed states are those the method visits when it runs
    every K, and every pass follows the work an evaluation step does before its pass. The steps' budget is
    :data:`~sb3_modec.common.wrappers.MAX_TIME_BUDGET_MS` (no violation replaces an action) and a
    :class:`~sb3_modec.devices.calibration.RoundRobinAdapter` gives the K: during ``warmup`` rounds (discarded) it
    runs no lookup; then it runs the lookup of an adapter fitted on the warmup's samples (``quantile`` and a fixed
    margin 0: only its cost matters), as a cell's steps run the calibrated adapter's. Then
    :func:`~sb3_modec.devices.calibration.sampling_rounds` rounds (``samples_per_k`` at least, ``min_seconds``).

    :param method: An adaptive method (its samples are labelled by the K it was given: a baseline may run a cheaper
        pass, see :attr:`EvaluationMethod.label_by_budget`; MoDeC's must run that K)
    :param device: The device
    :param env: Env with MoDeC's Dict observation
    :param samples_per_k: Fewest samples per K
    :param seed: Seed of the first reset (the later ones continue its RNG)
    :param min_seconds: Least sampling time
    :param warmup: Discarded rounds (>= 1 without ``lookup``: its adapter is fitted on them)
    :param quantile: Percentile of the lookup adapter's fit
    :param ks: The Ks to time, in turn (default 1..N)
    :param lookup: The adapter whose lookup each step runs (default: fitted on the warmup, see above)
    :return: the samples in the order taken, and the number of distinct states timed
    """
    if warmup < (1 if lookup is None else 0):
        raise ValueError(f"warmup must be >= 1 round without a lookup adapter (it is fitted on them), got {warmup}")
    n = method.total_modules
    ks = list(range(1, n + 1)) if ks is None else list(ks)
    rounds = sampling_rounds(samples_per_k, min_seconds)
    cycle = RoundRobinAdapter(n, ks)
    saved = (env.module_budget, env.moving_budget or env.time_budget_bounds)  # restored afterwards
    env.set_budget(module_budget=n, time_budget_ms=MAX_TIME_BUDGET_MS)
    timed: set[bytes] = set()
    with method.using(cycle, on_infeasible="min_k"), _restored_budget(env, *saved):
        steps = EpisodeSteps(method, device, env, cycle, build_sessions=True)
        steps.reset(seed)

        def take_round() -> list[tuple[int, float]]:
            taken = []
            for _ in ks:
                if steps.done:
                    steps.reset()
                timed.add(state_key(steps.observation))
                lookups = cycle.lookups
                record = steps.step()
                if cycle.lookups != lookups + 1:  # the K each sample is labelled with is the one its step asked for
                    raise RuntimeError(f"method {method.name!r} looked up K {cycle.lookups - lookups} times in one step")
                if record.k != cycle.last_k and not method.label_by_budget:
                    raise ValueError(f"method {method.name!r} was given K = {cycle.last_k} and ran K = {record.k}")
                taken.append((cycle.last_k, record.latency_ms))
            return taken

        warm = [sample for _ in range(warmup) for sample in take_round()]
        cycle.lookup = lookup or fit_percentile_adapter(warm, n, quantile, safety_margin=0.0, device_name=device.label)[0]
        timed.clear()
        samples = [sample for _ in rounds for sample in take_round()]
    return samples, len(timed)

"""Methods of a constrained evaluation and their few-shot calibration on a device.

A method is a MoDeC policy run with one selector (:class:`Method`), or a baseline
(:mod:`sb3_modec.evaluation.baseline_methods`: one model, or one model per condition). Every method gives the
evaluation the same interface (:class:`EvaluationMethod`). A MoDeC method's inference pass (:class:`PolicyPass`:
the selector, then the masked actor, on a batch-1 observation;
:class:`~sb3_modec.evaluation.runtime_pass.RuntimePass` on the deployment runtime for ``host:onnx``, see
:func:`make_pass`; a baseline's on its own runtime, :class:`~sb3_modec.evaluation.runtime_pass.BaselineRuntimePass`)
is what a device times or models; the method's device adapter pi_da is fitted on (K, latency) samples of that pass
over many env states (:func:`calibrate_method`).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar, Optional, Protocol

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_modec.common.seeding import seeded_torch
from sb3_modec.common.wrappers import BudgetWrapper
from sb3_modec.devices import Device, PassCost
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.calibration import (
    DEFAULT_CONFIDENCE,
    DEFAULT_MEASURED_SECONDS,
    bound_sample_count,
    fit_percentile_adapter,
)
from sb3_modec.evaluation.results import Calibration
from sb3_modec.evaluation.states import rollout_states
from sb3_modec.evaluation.steps import episode_latency_samples
from sb3_modec.modec.policies import MoDeCPolicy

#: Selectors whose network runs inside the timed pass (the others choose their mask for free, see ``pass_cost``)
LEARNED_SELECTORS = ("ms", "ims")
#: Method name of each selector, after the model's name
METHOD_SUFFIXES = {"ms": "", "ims": "-I", "random": " (random modules)", "full": " (full net)"}
#: The latency percentile the evaluation's adapters target on a simulated device: the paper's 1% violation rate
#: (``--quantile`` sets another). A simulated device's jitter is the same at calibration and in the cells, so a
#: cell's expected violation rate is then at most 1%.
EVAL_QUANTILE = 0.99
#: The percentile targeted on a measured device (the host): a tighter one, for headroom. A measured device drifts
#: between its calibration and the cells (docs/results/host_stability.md), and at 0.99 a cell's expected rate sits
#: at the 1% goal, so drift put cells of the host over it (docs/results/host_constrained.md compares the two on the
#: same models). Each K's own bound of it needs ``bound_sample_count(MEASURED_QUANTILE)`` samples, which the measured
#: device's :data:`~sb3_modec.devices.calibration.DEFAULT_MEASURED_SECONDS` of sampling give on the host. (At 32
#: samples per K, before the calibration sampled for a least time, 0.995 made the bound the largest of 512 samples,
#: and two spikes of 3 ms set a 5.7x safety margin.)
MEASURED_QUANTILE = 0.995
#: The evaluation's calibration (see :func:`calibrate_method`) samples each K at least this often: enough for each
#: K's own bound of :data:`EVAL_QUANTILE` (:func:`~sb3_modec.devices.calibration.bound_sample_count`, 230), so that
#: every device, simulated ones included, gets per-K targets. With 32 per K (before) the simulated boards took the
#: pooled spread, and the K whose masks vary most set every K's: K = 2 (masks with and without routing) made MoDeC's
#: K = 1 need about twice its own latency, which left it out of the lowest budgets of the baselines' table
#: (docs/results/baselines_toy.md). A measured device samples for a least time too, which gives more.
#: p = -3 (eq. 13): the percentile targets already carry the tail, so the penalty only has to keep pi_da below
#: targets that are not monotone in K.
EVAL_SAMPLES_PER_K = bound_sample_count(EVAL_QUANTILE, DEFAULT_CONFIDENCE)
EVAL_PENALTY = -3.0


def default_quantile(device: Device, quantile: Optional[float] = None) -> float:
    """
    The latency percentile a calibration on ``device`` targets: ``quantile`` if given, else :data:`EVAL_QUANTILE` on
    a simulated device and :data:`MEASURED_QUANTILE` on a measured one.
    """
    if quantile is not None:
        return quantile
    return EVAL_QUANTILE if device.simulated else MEASURED_QUANTILE


class EvaluationMethod(Protocol):
    """
    What the evaluation needs of a method (a MoDeC :class:`Method`, or a baseline's, see
    :mod:`sb3_modec.evaluation.baseline_methods`).

    ``policy`` acts in the calibration rollouts and post-processes actions; ``step_pass`` builds one step's timed
    pass from a Dict observation (a cell's and the calibration's, see :mod:`sb3_modec.evaluation.steps`); ``using``
    sets the device adapter (time budget -> module budget K); ``label_by_budget``: the calibration labels a sample
    by the K the method was given (a baseline may run a cheaper configuration) instead of its pass's own K.
    """

    name: str
    label_by_budget: ClassVar[bool]

    @property
    def policy(self) -> Any: ...

    @property
    def adaptive(self) -> bool: ...

    @property
    def total_modules(self) -> int: ...

    @property
    def observation_space(self) -> spaces.Space: ...

    def using(self, adapter: Optional[DeviceAdapter] = None, on_infeasible: str = "raise") -> Any: ...

    def step_pass(self, obs: dict[str, np.ndarray], device: Optional[Device] = None) -> Any: ...


@dataclass(frozen=True)
class Method:
    """
    A column group of the tables: a policy run with one selector.

    :param name: Name shown in the tables
    :param policy: The MoDeC policy
    :param selector: ``"ms"``, ``"ims"``, ``"random"`` (K from the device adapter) or ``"full"`` (every module)
    """

    name: str
    policy: MoDeCPolicy
    selector: str

    def __post_init__(self) -> None:
        if self.selector not in METHOD_SUFFIXES:
            raise ValueError(f"method {self.name!r}: unknown selector {self.selector!r}, choose from {list(METHOD_SUFFIXES)}")

    #: MoDeC's passes run exactly the K they are given
    label_by_budget: ClassVar[bool] = False

    @property
    def adaptive(self) -> bool:
        """Whether the method picks K from the time budget with a device adapter (every method but the full net)."""
        return self.selector != "full"

    @property
    def total_modules(self) -> int:
        """N: the largest module budget K."""
        return self.policy.total_modules

    @property
    def observation_space(self) -> spaces.Space:
        """The policy's observation space (the evaluation env must match it)."""
        return self.policy.observation_space

    def using(self, adapter: Optional[DeviceAdapter] = None, on_infeasible: str = "raise") -> Any:
        """:func:`using_method` on this method."""
        return using_method(self, adapter, on_infeasible)

    def step_pass(self, obs: dict[str, np.ndarray], device: Optional[Device] = None) -> PolicyPass:
        """One evaluation step's pass on a Dict observation (:func:`make_pass`)."""
        obs_tensor, _ = self.policy.obs_to_tensor(obs)
        return make_pass(self.policy, obs_tensor, device)  # type: ignore[arg-type]


def modec_methods(policy: MoDeCPolicy, name: str = "MoDeC", selectors: Sequence[str] = tuple(METHOD_SUFFIXES)) -> list[Method]:
    """
    The methods one MoDeC model gives: pi_ms (``name``), pi_ims (``name-I``), random modules, the full net.

    :param policy: The model's policy
    :param name: The model's name
    :param selectors: Which of ``"ms"``, ``"ims"``, ``"random"``, ``"full"`` to include
    """
    return [Method(name + METHOD_SUFFIXES[selector], policy, selector) for selector in selectors]


class PolicyPass:
    """
    One batch-1 inference pass of a policy with its current selector: its :class:`PassCost` and a closure running it.

    The mask that defines the cost is selected once beforehand (greedily). Calling the object runs the pass, i.e. a
    learned selector (which picks that mask again) and the masked actor, and keeps the deterministic action in
    :attr:`action`. The random selector's mask is drawn beforehand and reused: it costs nothing at inference
    (see :meth:`MoDeCPolicy.pass_cost`). The device adapter's K for the step's time budget is also chosen
    beforehand (the timed call sees ``[K, 0]``), as on the deployment runtime: the calibration's passes, which fit
    the adapter, run without one, so a lookup inside the timed call would make every step slower than calibrated.

    :param policy: The policy
    :param obs: Batch-1 Dict observation tensors
    """

    def __init__(self, policy: MoDeCPolicy, obs: dict[str, th.Tensor]) -> None:
        self.policy = policy
        self.obs = with_budget_k(policy, obs)
        with th.no_grad():
            mask = policy.select_mask(self.obs, deterministic=True)
        self.mask = policy.actor.base_net.full_mask(policy.device) if mask is None else mask
        self.action: Optional[th.Tensor] = None

    @functools.cached_property
    def cost(self) -> PassCost:
        """
        The pass's analytical cost, counted when first read: a device that models latency reads it before the pass, a
        measuring one never does, and the evaluation's step then reads it after the timed call
        (:meth:`sb3_modec.evaluation.steps.EpisodeSteps.step`), so the count does not run right before the clock.
        """
        return self.policy.pass_cost(self.mask)

    def __call__(self) -> th.Tensor:
        with th.no_grad():
            learned = self.policy.selector in LEARNED_SELECTORS
            mask = self.policy.select_mask(self.obs, deterministic=True) if learned else self.mask
            self.action = self.policy.actor(self.obs, deterministic=True, mask=mask)
        return self.action


def with_budget_k(policy: MoDeCPolicy, obs: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """
    The observation with its budget replaced by ``[K, 0]``, K the policy's (its device adapter's lookup for the time
    budget, run here once), so that the selectors that read the budget afterwards look nothing up again.

    :param policy: The policy, with its selector and adapter set
    :param obs: Batch-1 Dict observation tensors
    """
    k = policy.budget_k(obs["budget"]).to(obs["budget"].dtype)
    return {**obs, "budget": th.stack([k, th.zeros_like(k)], dim=1)}


def make_pass(policy: MoDeCPolicy, obs: dict[str, th.Tensor], device: Optional[Device] = None) -> PolicyPass:
    """
    The pass a device times: the deployment runtime's (a :class:`PolicyPass` subclass,
    :class:`~sb3_modec.evaluation.runtime_pass.RuntimePass`) for a device that ``runs_runtime``
    (``host:onnx``), else the eager torch pass (:class:`PolicyPass`).

    :param policy: The policy, with its selector (and adapter) set
    :param obs: Batch-1 Dict observation tensors
    :param device: The device that will time the pass (``None``: eager)
    """
    if device is not None and getattr(device, "runs_runtime", False):
        from sb3_modec.evaluation.runtime_pass import RuntimePass, policy_runtime, runtime_settings  # imports this module

        return RuntimePass(policy, obs, policy_runtime(policy, **runtime_settings(device)))
    return PolicyPass(policy, obs)


@contextmanager
def using_method(method: Method, adapter: Optional[DeviceAdapter] = None, on_infeasible: str = "raise") -> Iterator[None]:
    """Set the method's selector and device adapter on its policy, and restore the policy's own afterwards."""
    policy = method.policy
    saved = (policy.selector, policy.fixed_mask, policy.device_adapter, policy.on_infeasible)
    policy.set_selector(method.selector)
    policy.set_device_adapter(adapter, on_infeasible)
    try:
        yield
    finally:
        policy.set_selector(saved[0], saved[1] if saved[0] == "fixed" else None)
        policy.set_device_adapter(saved[2], saved[3])


def calibrate_method(
    method: EvaluationMethod,
    device: Device,
    env: BudgetWrapper,
    samples_per_k: int = EVAL_SAMPLES_PER_K,
    penalty: float = EVAL_PENALTY,
    safety_margin: Optional[float] = None,
    seed: int = 0,
    quantile: Optional[float] = None,
    min_seconds: Optional[float] = None,
) -> Calibration:
    """
    Fit the method's device adapter on the device from passes on many env states, on a high latency percentile.

    1. Samples (:func:`~sb3_modec.evaluation.steps.episode_latency_samples`), round-robin over K (drift spreads over
       every K), taken **in the method's own episodes by an evaluation cell's steps**: each env step times the pass
       at one K on the env's current observation and applies that pass's action, so that

       - the timed states are those the method visits when it runs every K, not only the full net's (a calibration
         on full-K rollouts never timed the states that cheap masks lead to, nor their masks);
       - each timed pass follows exactly what precedes a pass in an evaluation cell
         (:class:`~sb3_modec.evaluation.steps.EpisodeSteps`: the
         adapter's lookup, the pass's construction, the bookkeeping, the previous action's conversion, the env's
         step). On the host a pass timed after lighter work ran on warmer caches: passes timed back to back on
         fixed states, and later a calibration loop of its own without the lookup, sat below the cells' steps at
         the same K, a gap the targets of the fastest-fitting K had no headroom for.

       ``N x samples_per_k`` steps at least, after 2 warmup rounds. On a measured device (not ``simulated``: the
       host) the rounds go on for :data:`~sb3_modec.devices.calibration.DEFAULT_MEASURED_SECONDS` by default, so
       that the samples span the device's slow and fast stretches, and every K then has enough samples for its own
       percentile target.
    2. Fit: :func:`~sb3_modec.devices.calibration.fit_percentile_adapter`: per-K medians and the spread measured on
       the device (the ``quantile`` of the pooled deviations from the medians, upper-bounded at 90% confidence),
       then L_DA (eq. 13) on those targets.

    On the deployment runtime the method's runtime is exported first, on
    :data:`~sb3_modec.evaluation.runtime_pass.EXPORT_STATES` states of its own rollouts (sessions for the masks pi_ms
    picks there at every K), and a pass whose mask has no session gets one before it is timed.

    :param method: An adaptive method (MoDeC's, or a one-model baseline's: its samples are labelled by the module
        budget K it was given, see :attr:`EvaluationMethod.label_by_budget`)
    :param device: The device
    :param env: Env with MoDeC's Dict observation (its budgets are restored afterwards)
    :param samples_per_k: Latency samples per K
    :param penalty: p of eq. 13
    :param safety_margin: ``None`` (default): measured spread; a number >= 0: a fixed margin instead
    :param seed: Seed of the calibration episodes' first reset and of torch's draws in them (the random selector's
        masks, :func:`~sb3_modec.common.seeding.seeded_torch`)
    :param quantile: The latency percentile the adapter targets (the violation rate aimed at is ``1 - quantile``;
        ``None``: the device's default, :func:`default_quantile`)
    :param min_seconds: Sample for at least this many seconds (``None``: the default above; 0: ``samples_per_k``
        rounds only)
    """
    if min_seconds is None:
        min_seconds = 0.0 if device.simulated else DEFAULT_MEASURED_SECONDS
    quantile = default_quantile(device, quantile)
    with seeded_torch(seed):
        if getattr(device, "runs_runtime", False):  # export on the states the policy visits
            from sb3_modec.evaluation.runtime_pass import (
                EXPORT_STATES,
                policy_runtime,
                prepare_baseline_runtime,
                runtime_settings,
            )

            with method.using():
                export_states = rollout_states(method.policy, env, EXPORT_STATES, seed + 1)
            prepare_runtime = policy_runtime if isinstance(method, Method) else prepare_baseline_runtime
            settings = runtime_settings(device)
            prepare_runtime(method.policy, settings["threads"], export_states, backend=settings["backend"])
        samples, num_states = episode_latency_samples(method, device, env, samples_per_k, seed, min_seconds, quantile=quantile)
    adapter, targets = fit_percentile_adapter(
        samples, method.total_modules, quantile, penalty=penalty, safety_margin=safety_margin, device_name=device.label
    )
    return Calibration(
        device=device.label,
        method=method.name,
        samples=samples,
        adapter=adapter,
        safety_margin=targets.safety_margin,
        margin_derived=targets.derived,
        num_states=num_states,
        quantile=quantile,
    )

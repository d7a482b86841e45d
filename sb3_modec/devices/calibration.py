"""
Calibration: collect (K, latency) samples on a device and fit the device adapter pi_da from them (Algorithm 2).

The fit (:func:`fit_percentile_adapter`) targets a high percentile of latency, not its typical value, so that the
adapter keeps the violation rate of a step near ``1 - quantile``:

1. **Per-K level**: the median latency ``m_K`` of each K's samples (robust to the tail, few samples suffice).
2. **Spread**, under two noise models, each pooled over every K (``N x samples_per_k`` samples, enough to bound a
   99th percentile, where one K's few samples are not), each bound distribution-free at ``confidence``
   (:func:`spread_factor`):

   - multiplicative (clock, cache effects scale the whole pass): the spread factor ``s``, the bound of the
     ``quantile``-quantile of the ratios ``latency / m_K``;
   - additive (waiting for a time slice on a shared core, an interrupt: a delay whatever the pass): ``d``, the bound
     of the ``quantile``-quantile of the excesses ``latency - m_K``.
3. **Targets**: the latency budget K needs is ``c_K = s * m_K`` or ``c_K = m_K + d``, its ``quantile``-quantile under
   the model whose targets are lower in total. The pooled statistic of the wrong model is inflated by the K it
   mis-scales (under additive delays the ratios of the fastest K dominate ``s``: a 10 ms delay is 100x a 0.1 ms pass,
   20x a 0.5 ms one; under multiplicative jitter the excesses of the slowest K dominate ``d``), so the right model
   gives the tighter curve, and under it the pooled bound covers every K alike. (A per-K minimum of the two would
   under-cover the slowest K under multiplicative jitter, whose excesses exceed the pooled ones.) The headroom
   ``c_K / m_K - 1`` is the safety margin, measured on the device rather than set by hand.

   **Per K**, where every K has enough samples to bound its own ``quantile``-quantile (230 for the defaults: a
   measured device's calibration, which samples for :data:`DEFAULT_MEASURED_SECONDS`), ``c_K`` is that bound
   instead: a K's latency also varies with the masks pi_ms picks (K = 2 runs all of the routing for some states and
   none of it for others), and a pooled spread lets the K with the most varied masks widen every other K's target.
4. **eq. 13**: pi_da is fitted with L_DA (:func:`~sb3_modec.devices.adapter.device_adaptation_loss`) on the
   (K, c_K) pairs. With one target per K the asymmetric penalty decides what a monotone pi_da does where the
   targets are not monotone in K (a pass that is faster at K = 16 than at K = 12): over-predicting K costs ``1 - p``
   and under-predicting 1, so the fit follows the lower envelope (it runs fewer modules than an unreachable fast
   K rather than more modules than a slow one allows), i.e. it errs towards meeting the budget.
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch as th

from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.base import Device, PassCost
from sb3_modec.devices.profiled import ProfiledDevice, validate_samples

#: The few-shot point of the paper: a handful of samples per K is enough to fit pi_da.
DEFAULT_SAMPLES_PER_K = 5
DEFAULT_WARMUP = 2
#: Latency percentile the adapter targets: the paper's 1% violation rate
DEFAULT_QUANTILE = 0.99
#: Confidence of the upper bound of that percentile (:func:`spread_factor`)
DEFAULT_CONFIDENCE = 0.9
#: Seconds a measured device's calibration samples for at least (``min_seconds`` of :func:`collect_latency_samples`):
#: long enough to span several of the host's slow and fast stretches (docs/results/host_stability.md)
DEFAULT_MEASURED_SECONDS = 30.0

PassFactory = Callable[[int], tuple[PassCost, Callable[[], object]]]


def collect_latency_samples(
    device: Device,
    pass_factory: Union[PassFactory, Sequence[PassFactory]],
    ks: Sequence[int],
    samples_per_k: int = DEFAULT_SAMPLES_PER_K,
    warmup: int = DEFAULT_WARMUP,
    label_by_budget: bool = False,
    min_seconds: float = 0.0,
) -> list[tuple[int, float]]:
    """
    Measure (or model, or replay) the latency of passes with each number of modules K, over several inputs.

    ``pass_factory`` may be one factory or one per input (e.g. per env state, so that each K is timed on the masks
    the selector picks for many states). Each timed pass is built by its factory right before it runs, as an
    evaluation step is, so the calibration times what the evaluation will time; ``warmup`` discarded steps are run
    for each K (on its first inputs), then the samples are taken round-robin over ``ks`` (K = 1, 2, ...,
    1, 2, ...) so that a slow drift of the machine (clock, temperature, other processes) spreads over all K instead
    of biasing some of them. Round ``r`` times input ``r mod len(factories)`` for every K, so each K sees
    ``min(samples_per_k, len(factories))`` distinct inputs.

    With ``min_seconds``, rounds go on past ``samples_per_k`` (see :func:`sampling_rounds`). The evaluation's
    calibration takes its samples in the method's own episodes instead
    (:func:`sb3_modec.evaluation.steps.episode_latency_samples`).

    :param device: the device
    :param pass_factory: ``pass_factory(k)`` gives the cost of a pass with ``k`` active modules and a closure running
        it; or a sequence of such factories, one per input
    :param ks: the numbers of modules to calibrate
    :param samples_per_k: samples kept per K
    :param warmup: discarded steps per K before sampling
    :param label_by_budget: ``ks`` are module budgets given to a method that may run a cheaper pass (a baseline's
        configuration whose ``PassCost.k`` is the smallest K covering it): label each sample by the budget it
        was given instead of checking that the pass's ``k`` equals it
    :param min_seconds: Keep sampling (whole rounds) until this many seconds have passed since the first sample
    :return: (K, latency_ms) pairs, in the order they were taken
    """
    factories = [pass_factory] if callable(pass_factory) else list(pass_factory)
    if len(factories) == 0:
        raise ValueError("no pass factories (inputs) to calibrate on")
    if len(ks) == 0:
        raise ValueError("no numbers of modules (ks) to calibrate")
    if min(ks) < 1:
        raise ValueError(f"numbers of modules must be >= 1, got {sorted(ks)}")
    rounds = sampling_rounds(samples_per_k, min_seconds)  # checks both
    if warmup < 0:
        raise ValueError(f"warmup must be >= 0, got {warmup}")
    used = factories[:samples_per_k]  # inputs that round-robin reaches

    def build(factory: PassFactory, k: int) -> tuple[PassCost, Callable[[], object]]:
        cost, run_pass = factory(k)
        if cost.k != k and not label_by_budget:
            raise ValueError(f"pass_factory({k}) returned a PassCost with k={cost.k}")
        return cost, run_pass

    for k in ks:
        for i in range(warmup):
            device.latency_ms(*build(used[i % len(used)], k))
    samples = []
    for r in rounds:
        for k in ks:
            # built right before it is timed, as an episode builds each step's pass (its selection and bookkeeping
            # run untimed in between): a pass timed again and again in a tight loop runs on warmer caches
            cost, run_pass = build(used[r % len(used)], k)
            samples.append((k, device.latency_ms(cost, run_pass)))
    return samples


def sampling_rounds(samples_per_k: int, min_seconds: float = 0.0) -> Iterator[int]:
    """
    Round numbers 0, 1, ... of a calibration: ``samples_per_k`` rounds at least, and more until ``min_seconds`` of
    wall-clock time have passed since the first round began (whole rounds: every K keeps the same number of
    samples), so that the samples of a measured device span its slow and fast stretches: this VM's speed halves
    for seconds at a time (docs/results/host_stability.md), and samples taken within one stretch describe that
    stretch only.

    :param samples_per_k: Fewest rounds (samples per K), >= 1
    :param min_seconds: Least sampling time, >= 0 (counted from the first round drawn)
    """
    if samples_per_k < 1:
        raise ValueError(f"samples_per_k must be >= 1, got {samples_per_k}")
    if not min_seconds >= 0:
        raise ValueError(f"min_seconds must be >= 0, got {min_seconds}")

    def rounds() -> Iterator[int]:
        start, r = time.perf_counter(), 0
        while r < samples_per_k or time.perf_counter() - start < min_seconds:
            yield r
            r += 1

    return rounds()


class RoundRobinAdapter(DeviceAdapter):
    """
    The adapter of a calibration taken in episodes: K = ``ks[0]``, ``ks[1]``, ... in turn, one per lookup, whatever
    the budget, so that a calibration step runs the code of an evaluation step (the budget's lookup included) and
    still times the K it is due to.

    With ``lookup`` (a fitted adapter for the same N, e.g. one fitted on the calibration's warmup), each
    :meth:`predict_k` and :meth:`below_minimum` first runs that adapter's own (its result discarded), so that the
    work before a timed pass is a cell's: docs/results/calibration_gap.md measured a cell's steps slower than the
    passes of a calibration that ran no lookup.

    :param num_modules: N
    :param ks: The Ks in the order they are given (repeated)
    :param lookup: The adapter whose lookup each step runs first (``None``: none, e.g. during the warmup)
    """

    def __init__(self, num_modules: int, ks: Sequence[int], lookup: Optional[DeviceAdapter] = None) -> None:
        super().__init__()
        if len(ks) == 0 or min(ks) < 1 or max(ks) > num_modules:
            raise ValueError(f"the Ks to give must lie in 1..{num_modules}, got {list(ks)}")
        if lookup is not None and lookup.num_modules != num_modules:
            raise ValueError(f"the lookup adapter is fitted for N={lookup.num_modules}, not {num_modules}")
        self.num_modules, self.min_budget_ms = num_modules, 0.0
        self.ks, self.lookup = [int(k) for k in ks], lookup
        #: Lookups so far; the last one gave ``ks[(lookups - 1) % len(ks)]``
        self.lookups = 0

    @property
    def last_k(self) -> int:
        """The K the last :meth:`predict_k` gave."""
        if self.lookups == 0:
            raise RuntimeError("no K given yet")
        return self.ks[(self.lookups - 1) % len(self.ks)]

    def below_minimum(self, budget_ms: Union[float, Sequence[float], np.ndarray]) -> np.ndarray:
        """No budget is below a minimum: every K is given in turn."""
        if self.lookup is not None:
            self.lookup.below_minimum(budget_ms)
        return np.zeros(np.shape(budget_ms), dtype=bool)

    def predict_k(
        self, budget_ms: Union[float, Sequence[float], np.ndarray], on_infeasible: str = "raise"
    ) -> Union[int, np.ndarray]:
        """The next K in turn, for every budget given (a scalar budget gives an ``int``)."""
        if self.lookup is not None:
            self.lookup.predict_k(budget_ms, on_infeasible="min_k")
        k = self.ks[self.lookups % len(self.ks)]
        self.lookups += 1
        return k if np.ndim(budget_ms) == 0 else np.full(np.shape(budget_ms), k, dtype=np.int64)


def quantile_bound_rank(n: int, quantile: float, confidence: float) -> Optional[int]:
    """
    Rank ``j`` (1-based) of the order statistic that bounds the ``quantile``-quantile from above with ``confidence``.

    Distribution-free: the number of n i.i.d. samples at or below the true quantile is Binomial(n, quantile), so the
    j-th smallest sample is >= the quantile with probability ``P(Binomial(n, quantile) <= j - 1)``; ``j`` is the
    smallest rank where that reaches ``confidence``.

    :param n: number of samples
    :param quantile: the quantile, in (0, 1)
    :param confidence: the confidence, in (0, 1)
    :return: the rank, or ``None`` when even the largest sample is not a bound at that confidence (too few samples)
    """
    if not 0 < quantile < 1 or not 0 < confidence < 1:
        raise ValueError(f"quantile and confidence must be in (0, 1), got {quantile} and {confidence}")
    log_q, log_1q = math.log(quantile), math.log1p(-quantile)
    cumulative = 0.0
    for j in range(1, n + 1):  # cumulative = P(Binomial(n, q) <= j - 1)
        i = j - 1
        cumulative += math.exp(math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * log_q + (n - i) * log_1q)
        if cumulative >= confidence:
            return j
    return None


def bound_sample_count(quantile: float = DEFAULT_QUANTILE, confidence: float = DEFAULT_CONFIDENCE) -> int:
    """
    The fewest samples whose largest bounds the ``quantile``-quantile at ``confidence``
    (:func:`quantile_bound_rank` is not ``None``): ``1 - quantile^n >= confidence``, 230 for the defaults. A K with
    that many samples gets its own target in :func:`latency_targets`.

    :param quantile: the quantile, in (0, 1)
    :param confidence: the confidence, in (0, 1)
    """
    if not 0 < quantile < 1 or not 0 < confidence < 1:
        raise ValueError(f"quantile and confidence must be in (0, 1), got {quantile} and {confidence}")
    n = max(1, math.ceil(math.log1p(-confidence) / math.log(quantile)))
    while quantile_bound_rank(n, quantile, confidence) is None:  # the closed form's rounding
        n += 1
    return n


@dataclass(frozen=True)
class LatencyTargets:
    """
    What a calibration says about a device: per-K median latency, the spread factor, and the budget each K needs.

    :param medians_ms: K -> median latency of its samples
    :param spread: spread factor s: the bound of the pooled ``latency / median`` ratios' quantile (>= 1 in practice)
    :param quantile: the latency percentile targeted
    :param derived: whether the spread was measured (``True``) or given as a fixed safety margin
    :param excess_ms: d, the bound of the pooled ``latency - median`` excesses' quantile (``None``: not used)
    :param per_k_ms: K -> the bound of its own samples' quantile, where every K has enough samples (``None``: pooled)
    """

    medians_ms: dict[int, float]
    spread: float
    quantile: float
    derived: bool
    excess_ms: Optional[float] = None
    per_k_ms: Optional[dict[int, float]] = None

    @property
    def model(self) -> str:
        """``"per-K"`` (each K's own bound), else ``"multiplicative"`` (``s * m_K``) or ``"additive"`` (``m_K + d``),
        the one lower in total."""
        if self.per_k_ms is not None:
            return "per-K"
        if self.excess_ms is None:
            return "multiplicative"
        medians = list(self.medians_ms.values())
        additive = sum(medians) + len(medians) * self.excess_ms
        return "additive" if additive < self.spread * sum(medians) else "multiplicative"

    @property
    def targets_ms(self) -> dict[int, float]:
        """K -> the budget it needs under :attr:`model`."""
        if self.per_k_ms is not None:
            return dict(self.per_k_ms)
        if self.model == "additive":
            return {k: median + self.excess_ms for k, median in self.medians_ms.items()}  # type: ignore[operator]
        return {k: self.spread * median for k, median in self.medians_ms.items()}

    @property
    def safety_margin(self) -> float:
        """Typical headroom over the median latency, a fraction of it: the median over K of ``c_K / m_K - 1``."""
        targets = self.targets_ms
        return float(np.median([targets[k] / median - 1.0 for k, median in self.medians_ms.items()]))


def spread_factor(
    samples: Sequence[tuple[int, float]], quantile: float = DEFAULT_QUANTILE, confidence: float = DEFAULT_CONFIDENCE
) -> float:
    """
    The device's measured spread: an upper confidence bound of the ``quantile``-quantile of ``latency / median_K``.

    The ratios of every K are pooled (see the module docstring). With too few samples for a bound at
    ``confidence`` (fewer than ``log(1 - confidence) / log(quantile)``: 230 for the defaults) the largest ratio is
    used, the best those samples can say.

    :param samples: (K, latency_ms) pairs
    :param quantile: the latency percentile, in (0, 1)
    :param confidence: confidence of the bound, in (0, 1)
    :return: the spread factor
    """
    return _pooled_bound(samples, quantile, confidence, lambda latency, median: latency / median)


def excess_bound(
    samples: Sequence[tuple[int, float]], quantile: float = DEFAULT_QUANTILE, confidence: float = DEFAULT_CONFIDENCE
) -> float:
    """
    The additive spread: the same bound as :func:`spread_factor` on the excesses ``latency - median_K`` (ms).

    :param samples: (K, latency_ms) pairs
    :param quantile: the latency percentile, in (0, 1)
    :param confidence: confidence of the bound, in (0, 1)
    :return: the excess in ms
    """
    return _pooled_bound(samples, quantile, confidence, lambda latency, median: latency - median)


def _pooled_bound(
    samples: Sequence[tuple[int, float]],
    quantile: float,
    confidence: float,
    deviation: Callable[[float, float], float],
) -> float:
    """The order statistic of ``deviation(latency, median_K)`` pooled over K that bounds their quantile."""
    samples = validate_samples(samples)
    medians = per_k_medians(samples)
    values = np.sort([deviation(latency, medians[k]) for k, latency in samples])
    rank = quantile_bound_rank(len(values), quantile, confidence)
    return float(values[-1] if rank is None else values[rank - 1])


def samples_by_k(samples: Sequence[tuple[int, float]]) -> dict[int, list[float]]:
    """K -> the latencies (ms) of its samples, K in increasing order."""
    by_k: dict[int, list[float]] = {}
    for k, latency in samples:
        by_k.setdefault(int(k), []).append(float(latency))
    return {k: by_k[k] for k in sorted(by_k)}


def per_k_medians(samples: Sequence[tuple[int, float]]) -> dict[int, float]:
    """K -> median latency of its samples."""
    return {k: float(np.median(latencies)) for k, latencies in samples_by_k(samples).items()}


def latency_targets(
    samples: Sequence[tuple[int, float]],
    quantile: float = DEFAULT_QUANTILE,
    confidence: float = DEFAULT_CONFIDENCE,
    safety_margin: Optional[float] = None,
) -> LatencyTargets:
    """
    Per-K medians and the spreads of calibration samples (steps 1-3 of the module docstring).

    :param samples: (K, latency_ms) pairs
    :param quantile: the latency percentile targeted
    :param confidence: confidence of the percentile's bound
    :param safety_margin: ``None`` (default): measure the spreads; a number >= 0: targets ``(1 + safety_margin) * m_K``
        instead (a fixed margin, e.g. to reproduce an older calibration)
    :return: the targets
    """
    samples = validate_samples(samples)
    if safety_margin is not None and not safety_margin >= 0:
        raise ValueError(f"safety_margin must be >= 0 or None (measured), got {safety_margin}")
    medians = per_k_medians(samples)
    if safety_margin is not None:
        return LatencyTargets(medians, 1.0 + float(safety_margin), quantile, derived=False)
    spread, excess = spread_factor(samples, quantile, confidence), excess_bound(samples, quantile, confidence)
    per_k: Optional[dict[int, float]] = {}
    for k, latencies in samples_by_k(samples).items():
        rank = quantile_bound_rank(len(latencies), quantile, confidence)
        if rank is None:  # too few samples of this K for its own bound: every K takes the pooled one
            per_k = None
            break
        per_k[k] = float(np.sort(latencies)[rank - 1])  # type: ignore[index]
    return LatencyTargets(medians, spread, quantile, derived=True, excess_ms=excess, per_k_ms=per_k)


def fit_percentile_adapter(
    samples: Sequence[tuple[int, float]],
    num_modules: int,
    quantile: float = DEFAULT_QUANTILE,
    confidence: float = DEFAULT_CONFIDENCE,
    penalty: float = -3.0,
    safety_margin: Optional[float] = None,
    device_name: Optional[str] = None,
) -> tuple[DeviceAdapter, LatencyTargets]:
    """
    Fit pi_da on a high percentile of the samples' latency with L_DA (eq. 13), see the module docstring.

    The adapter keeps the per-K medians and the multiplicative spread (:attr:`DeviceAdapter.reference_ms`,
    :attr:`DeviceAdapter.spread`), from which :class:`~sb3_modec.devices.online_adapter.OnlineDeviceAdapter` reads how
    much slower the device has become.

    :param samples: (K, latency_ms) pairs, K = 1 included
    :param num_modules: N
    :param quantile: the latency percentile targeted
    :param confidence: confidence of the percentile's bound
    :param penalty: p of eq. 13 (<= 0)
    :param safety_margin: ``None``: measured spread; a number: fixed margin (see :func:`latency_targets`)
    :param device_name: label of the device, stored with the adapter
    :return: the fitted adapter and the targets it was fitted on
    """
    targets = latency_targets(samples, quantile, confidence, safety_margin)
    adapter = DeviceAdapter(penalty=penalty, device_name=device_name)
    adapter.fit(sorted(targets.targets_ms.items()), num_modules)
    adapter.reference_ms = dict(targets.medians_ms)
    adapter.spread = targets.spread
    adapter.noise_model = targets.model
    adapter.excess_ms = targets.excess_ms
    adapter.targets_ms = dict(targets.targets_ms)
    return adapter, targets


def save_latency_samples(
    path: Union[str, Path],
    device: Device,
    samples: Sequence[tuple[int, float]],
    metadata: Optional[dict[str, Any]] = None,
) -> ProfiledDevice:
    """
    Save samples collected on ``device`` so they can be replayed elsewhere (``load_device("profiled:<path>")``).

    The device's name, simulated flag and description, the machine and torch's version and thread count
    are recorded with the samples, alongside ``metadata``.

    :param path: path of the JSON file to write
    :param device: the device the samples were collected on
    :param samples: (K, latency_ms) pairs, e.g. from :func:`collect_latency_samples`
    :param metadata: extra JSON-serialisable information (model, command, ...)
    :return: the profiled device replaying the samples
    """
    info = {
        "source_description": device.description,
        "machine": platform.platform(),
        "torch_version": th.__version__,
        "torch_num_threads": th.get_num_threads(),
        **(metadata or {}),
    }
    profiled = ProfiledDevice(device.name, samples, simulated=device.simulated, metadata=info)
    profiled.save(path)
    return profiled


def fit_device_adapter(
    device: Device,
    pass_factory: Union[PassFactory, Sequence[PassFactory]],
    num_modules: int,
    samples_per_k: int = DEFAULT_SAMPLES_PER_K,
    warmup: int = DEFAULT_WARMUP,
    penalty: float = -3.0,
    safety_margin: Optional[float] = None,
    quantile: float = DEFAULT_QUANTILE,
    confidence: float = DEFAULT_CONFIDENCE,
) -> tuple[DeviceAdapter, list[tuple[int, float]]]:
    """
    Device adaptation (Algorithm 2, second half): sample the latency of K = 1..N and fit pi_da on its percentile.

    :param device: the device to adapt to
    :param pass_factory: one factory, or one per input (see :func:`collect_latency_samples`)
    :param num_modules: N, the number of modules of the base net
    :param samples_per_k: samples per K
    :param warmup: discarded steps per K before sampling
    :param penalty: p of eq. 13 (<= 0)
    :param safety_margin: ``None`` (default): measured from the samples' spread; a number >= 0: a fixed margin
    :param quantile: the latency percentile targeted
    :param confidence: confidence of the percentile's bound
    :return: the fitted adapter (its ``reference_ms`` and ``spread`` are the targets' medians and spread) and the raw
        samples (to save with :func:`save_latency_samples`)
    """
    samples = collect_latency_samples(device, pass_factory, range(1, num_modules + 1), samples_per_k, warmup)
    adapter, _ = fit_percentile_adapter(samples, num_modules, quantile, confidence, penalty, safety_margin, device.label)
    return adapter, samples

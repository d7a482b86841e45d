"""
The online device adapter (beyond the paper): pi_da refitted while deployed, from the latencies of its own steps.

A calibrated adapter is only as good as the device's state during the calibration. Another process on the core,
thermal throttling or a lower clock make every pass slower, and a static pi_da then keeps picking a K whose latency
no longer fits the budget. :class:`OnlineDeviceAdapter` records the measured latency of every deployed step and
refits pi_da every ``refit_every`` steps on the last ``window`` of them.

Refit rule. A window rarely holds every K: under a fixed budget the policy runs one or two K. So the window is read
as a *ratio* to the calibration: each step's ``latency / m_K`` (``m_K``: the calibration's median latency of its K,
:attr:`DeviceAdapter.reference_ms`), which every K shares under the multiplicative jitter model of
:mod:`sb3_modec.devices.calibration`. A refit moves the calibration's targets ``c_K`` only on evidence (at
``evidence``, 0.99 by default) that the device changed, because a window of 50-100 steps estimates a level and a tail
with a noise of its own, and a refit that followed that noise up made a budget at K = 1's target infeasible on a
quiet device (``docs/results/host_constrained.md``):

- the **level** ``a``: the device's current speed against the calibration. ``a`` is the lower confidence bound of the
  window ratios' median where that bound is above 1 (the device got slower, by at least ``a``), its upper bound where
  that is below 1 (faster, by at most ``a``), else 1. The bounds are order statistics, distribution-free
  (:func:`~sb3_modec.devices.calibration.quantile_bound_rank`);
- the **tail**: the targets at level ``a`` should be overrun in at most ``1 - q`` of the steps (``q``: ``quantile``).
  Where the window holds more overruns than ``Binomial(n, 1 - q)`` gives at that evidence, the tail grew (a slowdown's
  first slow steps do that within one refit, long before they move the median), and the new scale is
  ``max(a, quantile(latency / c_K, q))``: the window's own tail against each K's calibrated target. (Against the
  pooled spread ``s`` instead, K = 1, whose own target has more headroom than ``s``, read as a slowdown.)

The calibration targets ``c_K`` become ``scale * c_K``: the calibration curve scaled, which covers the K the window
lacks.

Under the calibration's *additive* model (``c_K = m_K + d``: a shared core, whose tail is a scheduling delay rather
than a longer pass) the level scales the passes and not the delay: the targets become ``a * m_K + d'``, with
``d' = max(d, quantile(window latency - a * m_K, q))`` where the overruns are evidence of a heavier tail and
``d' = d`` otherwise; the delay bound only grows, a window being too short to show that the tail got lighter.

Refitting eq. 13 on the mapped targets is exact in closed form: pi_da normalises its input by the targets' range, so
mapping every target by ``c -> a * c + b`` gives the same parameters and ``pi_da'(c) = pi_da((c - b) / a)`` (and
``min_budget_ms' = a * min_budget_ms + b``). A refit therefore costs a median and a quantile over the window, not a
gradient descent, and can run between two control steps. The device getting faster again lowers the targets the
same way, once its slow steps have left the window.
"""

from __future__ import annotations

from collections import deque
from typing import Optional

import numpy as np

from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.calibration import quantile_bound_rank

DEFAULT_WINDOW = 100
DEFAULT_REFIT_EVERY = 10
DEFAULT_ONLINE_QUANTILE = 0.99
#: Confidence a refit needs that the device's level or tail changed before it moves the targets (module docstring)
DEFAULT_EVIDENCE = 0.99


class OnlineDeviceAdapter(DeviceAdapter):
    """
    A device adapter that refits itself from observed step latencies (see the module docstring).

    :param adapter: A calibrated adapter with ``reference_ms`` and ``spread`` (from
        :func:`~sb3_modec.devices.calibration.fit_percentile_adapter`); it is copied, not modified
    :param window: Number of most recent steps a refit reads
    :param refit_every: Refit after every this many observed steps
    :param quantile: The targets' quantile: a refit tests the window for more overruns than ``1 - quantile`` of its
        steps, and then bounds its tail by this quantile of its ratios
    :param min_samples: Fewest observed steps before the first refit (default: ``refit_every``, at most ``window``)
    :param evidence: Confidence, in (0, 1), that the device's level or tail changed before a refit moves the targets
    """

    def __init__(
        self,
        adapter: DeviceAdapter,
        window: int = DEFAULT_WINDOW,
        refit_every: int = DEFAULT_REFIT_EVERY,
        quantile: float = DEFAULT_ONLINE_QUANTILE,
        min_samples: Optional[int] = None,
        evidence: float = DEFAULT_EVIDENCE,
    ) -> None:
        if not adapter.is_fitted or adapter.reference_ms is None or adapter.spread is None:
            raise ValueError(
                "OnlineDeviceAdapter needs a calibrated adapter with per-K reference latencies and a spread "
                "(fit it with sb3_modec.devices.calibration.fit_percentile_adapter or calibrate_method)"
            )
        min_samples = self.check_settings(window, refit_every, quantile, min_samples)
        if not 0 < evidence < 1:
            raise ValueError(f"evidence must be in (0, 1), got {evidence}")
        super().__init__(penalty=adapter.penalty, num_segments=adapter.num_segments, device_name=adapter.device_name)
        self.num_modules = adapter.num_modules
        self._bias, self._slopes = adapter._bias, adapter._slopes.copy()
        self.reference_ms = dict(adapter.reference_ms)
        self.spread = float(adapter.spread)
        self.targets_ms = None if adapter.targets_ms is None else dict(adapter.targets_ms)
        assert adapter.latency_range_ms is not None and adapter.min_budget_ms is not None
        self._base_range = adapter.latency_range_ms
        self._base_min_budget = adapter.min_budget_ms
        self.window = window
        self.refit_every = refit_every
        self.quantile = quantile
        self.min_samples = min_samples
        self.evidence = evidence
        self.noise_model = adapter.noise_model or "multiplicative"
        self.excess_ms = adapter.excess_ms
        if self.noise_model == "additive" and self.excess_ms is None:
            raise ValueError("an adapter calibrated with the additive noise model needs its excess_ms")
        self._window: deque[tuple[int, float]] = deque(maxlen=window)
        self.steps = 0
        self.refits = 0
        self.scale, self.shift = 1.0, 0.0
        self.set_scale(1.0)

    @staticmethod
    def check_settings(
        window: int = DEFAULT_WINDOW,
        refit_every: int = DEFAULT_REFIT_EVERY,
        quantile: float = DEFAULT_ONLINE_QUANTILE,
        min_samples: Optional[int] = None,
    ) -> int:
        """
        Check the settings of an online adapter (raises a ``ValueError`` naming the bad one).

        :return: ``min_samples``, its default filled in
        """
        if window < 1 or refit_every < 1:
            raise ValueError(f"window and refit_every must be >= 1, got {window} and {refit_every}")
        if not 0 < quantile < 1:
            raise ValueError(f"quantile must be in (0, 1), got {quantile}")
        min_samples = min(refit_every, window) if min_samples is None else min_samples
        if not 1 <= min_samples <= window:
            raise ValueError(f"min_samples must be in 1..window={window}, got {min_samples}")
        return min_samples

    def set_scale(self, scale: float, shift: float = 0.0) -> None:
        """
        Map the calibration's targets by ``c -> scale * c + shift``: ``pi_da(c) -> pi_da((c - shift) / scale)`` (the
        closed-form refit).

        :param scale: The factor a of the refit rule, > 0
        :param shift: The offset b (ms); the mapped K = 1 target must stay > 0
        """
        if not np.isfinite(scale) or scale <= 0 or not np.isfinite(shift):
            raise ValueError(f"scale must be a positive finite number and shift finite, got {scale} and {shift}")
        if scale * self._base_min_budget + shift <= 0:
            raise ValueError(f"scale {scale} and shift {shift} ms map the K=1 target to <= 0 ms")
        self.scale, self.shift = float(scale), float(shift)
        low, high = self._base_range
        self.latency_range_ms = (low * self.scale + self.shift, high * self.scale + self.shift)
        self.min_budget_ms = self._base_min_budget * self.scale + self.shift

    def calibrated_targets(self) -> Optional[dict[int, float]]:
        """The calibration's targets under the current refit, ``scale * c_K + shift`` (they cap K as pi_da's)."""
        if self.targets_ms is None:
            return None
        return {k: self.scale * target + self.shift for k, target in self.targets_ms.items()}

    def observe(self, k: int, latency_ms: float) -> None:
        """
        Record the measured latency of one deployed step, and refit every :attr:`refit_every` steps.

        :param k: Number of modules the step ran
        :param latency_ms: Its measured latency (ms)
        """
        assert self.reference_ms is not None
        if int(k) not in self.reference_ms:
            calibrated = sorted(self.reference_ms)
            raise ValueError(f"no calibration latency for K={k}: the adapter was calibrated for K in {calibrated}")
        if not np.isfinite(latency_ms) or latency_ms <= 0:
            raise ValueError(f"latency must be a positive finite number of ms, got {latency_ms!r}")
        self._window.append((int(k), float(latency_ms)))
        self.steps += 1
        if self.steps % self.refit_every == 0 and len(self._window) >= self.min_samples:
            self.refit()

    def refit(self) -> None:
        """Refit pi_da on the window (the rule of the module docstring)."""
        if not self._window:
            return
        assert self.reference_ms is not None and self.spread is not None
        ks = [k for k, _ in self._window]
        medians = np.array([self.reference_ms[k] for k in ks])
        targets = np.array([self.targets_ms[k] if self.targets_ms else self.spread * self.reference_ms[k] for k in ks])
        latencies = np.array([latency for _, latency in self._window])
        level = self._level(np.sort(latencies / medians))
        delay = self.excess_ms if self.noise_model == "additive" else None  # the additive model's delay bound d (ms)
        shift = 0.0 if delay is None else (1.0 - level) * delay  # the level scales the passes, not the delay
        overruns = int(np.count_nonzero(latencies > level * targets + shift))
        rank = quantile_bound_rank(len(latencies), 1.0 - self.quantile, self.evidence)
        if rank is None or overruns < rank:  # no more overruns than the targets' rate allows: the tail is as calibrated
            self.set_scale(level, shift)
        elif delay is not None:
            excess = max(delay, float(np.quantile(latencies - level * medians, self.quantile)))
            self.set_scale(level, excess - level * delay)  # level * (c_K - d) + d'
        else:
            self.set_scale(max(level, float(np.quantile(latencies / targets, self.quantile))))
        self.refits += 1

    def _level(self, ratios: np.ndarray) -> float:
        """The level ``a`` of the module docstring from the window's sorted ``latency / m_K`` ratios."""
        rank = quantile_bound_rank(len(ratios), 0.5, self.evidence)  # the median's upper bound; n + 1 - rank: lower
        if rank is None:
            return 1.0
        low, high = float(ratios[len(ratios) - rank]), float(ratios[rank - 1])
        return low if low > 1.0 else high if high < 1.0 else 1.0

    def reset(self) -> None:
        """Forget the observed steps and return to the calibration (e.g. on another device or after a restart)."""
        self._window.clear()
        self.steps = 0
        self.refits = 0
        self.set_scale(1.0)

    def __repr__(self) -> str:
        return (
            f"OnlineDeviceAdapter(device={self.device_name!r}, N={self.num_modules}, window={self.window}, "
            f"refit_every={self.refit_every}, scale={self.scale:.3g}, shift={self.shift:.3g} ms, steps={self.steps})"
        )

"""
The online device adapter (beyond the paper): pi_da refitted while deployed, from the latencies of its own steps.

A calibrated adapter is only as good as the device's state during the calibration. Another process on the core,
thermal throttling or a lower clock make every pass slower, and a static pi_da then keeps picking a K whose latency
no longer fits the budget. :class:`OnlineDeviceAdapter` records the measured latency of every deployed step and
refits pi_da every ``refit_every`` steps on the last ``window`` of them.

Refit rule. A window rarely holds every K: under a fixed budget the policy runs one or two K. So the window is read
as a *ratio* to the calibration: each step's ``latency / m_K`` (``m_K``: the calibration's median latency of its K,
:attr:`DeviceAdapter.reference_ms`), which every K shares under the multiplicative jitter model of
:mod:`sb3_modec.devices.calibration`. The new spread factor is::

    a = max(median(window ratios), quantile(window ratios, q) / s)

- the first term is the device's current *level*: how much slower than at calibration a typical step is now. The
  tail shape stays the calibration's (estimated on many more samples than a window holds): the blend with the
  calibration samples;
- the second term compares the window's own tail with the calibration's multiplicative spread ``s``: it reacts to
  a slowdown within one refit (a window's quantile rises with its first slow steps) and to a tail that grew heavier
  than at calibration.

The calibration targets ``c_K = s * m_K`` (:mod:`sb3_modec.devices.calibration`) become ``a * c_K``: the calibration
curve scaled by ``a``, which covers the K the window lacks.

Under the calibration's *additive* model (``c_K = m_K + d``: a shared core, whose tail is a scheduling delay rather
than a longer pass) the level scales the passes and not the delay: the targets become ``level * m_K + d'`` with
``d' = max(d, quantile(window latency - level * m_K, q))``; the delay bound only grows, a window being too short to
show that the tail got lighter.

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

DEFAULT_WINDOW = 100
DEFAULT_REFIT_EVERY = 10
DEFAULT_ONLINE_QUANTILE = 0.99


class OnlineDeviceAdapter(DeviceAdapter):
    """
    A device adapter that refits itself from observed step latencies (see the module docstring).

    :param adapter: A calibrated adapter with ``reference_ms`` and ``spread`` (from
        :func:`~sb3_modec.devices.calibration.fit_percentile_adapter`); it is copied, not modified
    :param window: Number of most recent steps a refit reads
    :param refit_every: Refit after every this many observed steps
    :param quantile: Quantile of the window's ratios that bounds its tail
    :param min_samples: Fewest observed steps before the first refit (default: ``refit_every``, at most ``window``)
    """

    def __init__(
        self,
        adapter: DeviceAdapter,
        window: int = DEFAULT_WINDOW,
        refit_every: int = DEFAULT_REFIT_EVERY,
        quantile: float = DEFAULT_ONLINE_QUANTILE,
        min_samples: Optional[int] = None,
    ) -> None:
        if not adapter.is_fitted or adapter.reference_ms is None or adapter.spread is None:
            raise ValueError(
                "OnlineDeviceAdapter needs a calibrated adapter with per-K reference latencies and a spread "
                "(fit it with sb3_modec.devices.calibration.fit_percentile_adapter or calibrate_method)"
            )
        min_samples = self.check_settings(window, refit_every, quantile, min_samples)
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
        medians = np.array([self.reference_ms[k] for k, _ in self._window])
        latencies = np.array([latency for _, latency in self._window])
        level = float(np.median(latencies / medians))
        if self.noise_model == "additive":
            assert self.excess_ms is not None
            excess = max(self.excess_ms, float(np.quantile(latencies - level * medians, self.quantile)))
            self.set_scale(level, excess - level * self.excess_ms)  # level * (c_K - d) + d' = level * m_K + d'
        else:
            self.set_scale(max(level, float(np.quantile(latencies / medians, self.quantile)) / self.spread))
        self.refits += 1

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

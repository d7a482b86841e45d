"""The device adapter pi_da of MoDeC: maps a time budget (ms) to the number of modules K to run on one device."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch as th

from sb3_modec.common.json_files import read_json_file, write_json_file
from sb3_modec.devices.profiled import validate_samples

ADAPTER_FORMAT = "sb3-modec-device-adapter"
ADAPTER_FORMAT_VERSION = 1
ON_INFEASIBLE = ("raise", "min_k")
#: pi_da's pinball fit converges to integer plateaus only up to the optimiser's precision: 15.9999 means K = 16.
FLOOR_TOLERANCE = 1e-3


def device_adaptation_loss(predicted_k: th.Tensor, k: th.Tensor, penalty: float) -> th.Tensor:
    """
    L_DA of eq. 13: ``E[ |pi_da(c) - K| * (1 - p) ]`` with ``p = penalty`` where ``pi_da(c) > K`` and ``p = 0`` elsewhere.

    Reading of the sign convention: the paper calls p a penalty "applied when the device adapter predicts the
    number of modules exceeding K" and multiplies by ``(1 - p)``, so a penalty that makes over-prediction cost
    more is negative: ``p <= 0``, over-predicting K weighs ``1 - p = 1 + |p|``, under-predicting weighs 1.
    Over-predicting is the dangerous error (more modules than the measured latency allows: a violation).
    This is a pinball loss whose minimiser is the ``1 / (2 - p)`` quantile of K given c (the median for p = 0).

    :param predicted_k: continuous adapter outputs pi_da(c)
    :param k: numbers of modules measured at those latencies
    :param penalty: p, <= 0
    :return: the mean loss
    """
    error = predicted_k - k
    weight = th.where(error > 0, 1.0 - penalty, 1.0)
    return (error.abs() * weight).mean()


class DeviceAdapter:
    """
    pi_da: a monotone non-decreasing piecewise-linear function of the budget c, fitted few-shot on (K, c) samples.

    ``pi_da(c) = b + sum_j s_j * clip(x - j / S, 0, 1 / S)`` with ``x = (c - c_min) / (c_max - c_min)`` and slopes
    ``s_j >= 0`` on ``S`` equal segments spanning the calibrated latencies (flat outside them); ``b`` and ``s`` are
    fitted by projected gradient descent (Adam) on L_DA (:func:`device_adaptation_loss`). The number of modules run
    under a budget is ``K = clip(floor(pi_da(c)), 1, N)`` (floor up to :data:`FLOOR_TOLERANCE`), non-decreasing
    in the budget.

    Capped by the calibrated targets: where the adapter knows the budget each K needs (:attr:`targets_ms`, set by
    :func:`~sb3_modec.devices.calibration.fit_percentile_adapter`), K is the largest K up to pi_da's whose own target
    fits the budget (K = 1 when none does). Its own: a K's latency need not grow with K (K = 2 and 3 may run routing
    that K = 4 skips), so a K below one whose target fits can still overrun, and a monotone pi_da cannot tell such
    Ks apart. This is this package's addition to the paper's pi_da: a piecewise-linear fit is not identified between
    calibrated latencies far apart (on the deployment runtime K = 1 runs no routing network and K = 2 often runs all
    of it, see :mod:`sb3_modec.nets.deployed_pass`), and L_DA alone may put its rise anywhere in such a gap, i.e.
    predict a K for a budget below that K's measured need. Conversely, a budget that every calibrated target fits
    runs K = N: the calibration measured that every K meets it, while the fit, which follows the lower envelope of
    targets that are not monotone in K (eq. 13's penalty), can stay below N at the top of its range and waste it.
    Without targets (pi_da alone), the same holds for a budget at or above every calibrated latency.

    Budgets below what K = 1 needs (:attr:`min_budget_ms`): with ``on_infeasible="raise"`` (default)
    :meth:`predict_k` raises a ``ValueError`` naming the budget and the minimum; with ``on_infeasible="min_k"``
    it returns K = 1 and the caller must count the step as a violation (K = 1 is the best it can do, and it is
    expected to overrun the budget).

    :param penalty: p of eq. 13 (<= 0); over-predicting K weighs ``1 - p``. 0 gives the symmetric L1 loss.
        The paper gives no value; the default -3 (over-prediction weighs 4) is this package's choice.
    :param num_segments: number of linear pieces of pi_da
    :param device_name: name (label) of the device the adapter is fitted for, stored with it
    """

    def __init__(self, penalty: float = -3.0, num_segments: int = 16, device_name: Optional[str] = None) -> None:
        if not penalty <= 0:
            raise ValueError(f"penalty p must be <= 0 (over-predicting K then weighs 1 - p >= 1), got {penalty}")
        if num_segments < 1:
            raise ValueError(f"num_segments must be >= 1, got {num_segments}")
        self.penalty = float(penalty)
        self.num_segments = num_segments
        self.device_name = device_name
        self.num_modules: Optional[int] = None
        self.latency_range_ms: Optional[tuple[float, float]] = None
        self.min_budget_ms: Optional[float] = None
        #: Per-K median latency (ms) and spread factor of the calibration it was fitted from, when fitted by
        #: :func:`sb3_modec.devices.calibration.fit_percentile_adapter` (the online adapter rescales from them)
        self.reference_ms: Optional[dict[int, float]] = None
        self.spread: Optional[float] = None
        #: The calibration's noise model ("multiplicative" or "additive") and its additive bound d (ms)
        self.noise_model: Optional[str] = None
        self.excess_ms: Optional[float] = None
        #: K -> the budget K needs according to the calibration (the points pi_da was fitted on), which caps K
        self.targets_ms: Optional[dict[int, float]] = None
        self._bias = 0.0
        self._slopes = np.zeros(num_segments)

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` (or :meth:`load`) has set the parameters."""
        return self.num_modules is not None

    @property
    def min_budget_quantile(self) -> float:
        """Fraction ``(1 - p) / (2 - p)`` of K = 1's calibration latencies that :attr:`min_budget_ms` covers."""
        return (1.0 - self.penalty) / (2.0 - self.penalty)

    def fit(
        self,
        samples: Sequence[tuple[int, float]],
        num_modules: int,
        n_steps: int = 500,
        learning_rate: float = 0.05,
    ) -> DeviceAdapter:
        """
        Fit pi_da on (K, latency_ms) samples (a few per K suffice: the few-shot adaptation of Algorithm 2).

        Also sets :attr:`min_budget_ms`, the latency K = 1 needs: the ``(1 - p) / (2 - p)`` quantile of the K = 1
        samples, i.e. the same trade-off between overrunning and wasting budget that L_DA makes.
        Full-batch and deterministic: the same samples give the same adapter.

        :param samples: (K, latency_ms) pairs; K in 1..num_modules, K = 1 included, latencies > 0
        :param num_modules: N, the number of modules of the base net
        :param n_steps: gradient steps (the learning rate decays linearly to 0 over them)
        :param learning_rate: Adam learning rate
        :return: this adapter
        """
        if num_modules < 1:
            raise ValueError(f"num_modules must be >= 1, got {num_modules}")
        if n_steps < 1 or not learning_rate > 0:
            raise ValueError(f"n_steps must be >= 1 and learning_rate > 0, got {n_steps} and {learning_rate}")
        samples = validate_samples(samples)
        ks = np.array([k for k, _ in samples], dtype=np.float64)
        latencies = np.array([latency for _, latency in samples], dtype=np.float64)
        if ks.max() > num_modules:
            raise ValueError(f"latency samples have K up to {int(ks.max())}, outside 1..num_modules={num_modules}")
        if not (ks == 1).any():
            raise ValueError("latency samples must include K=1 (needed for min_budget_ms, the latency K=1 needs)")
        if latencies.min() == latencies.max():
            raise ValueError(f"all latency samples equal {latencies.min()} ms: pi_da(c) cannot be fitted")

        self.num_modules = num_modules
        self.latency_range_ms = (float(latencies.min()), float(latencies.max()))
        self.min_budget_ms = float(np.quantile(latencies[ks == 1], self.min_budget_quantile))

        x = th.as_tensor(self._normalise(latencies))
        target = th.as_tensor(ks)
        # Start from the straight line K = 1 at the fastest sample to K = N at the slowest one
        bias = th.tensor(1.0, dtype=th.float64, requires_grad=True)
        slopes = th.full((self.num_segments,), float(num_modules - 1), dtype=th.float64, requires_grad=True)
        optimizer = th.optim.Adam([bias, slopes], lr=learning_rate)
        scheduler = th.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0 - step / n_steps)
        pieces = self._pieces(x)
        for _ in range(n_steps):
            loss = device_adaptation_loss(bias + pieces @ slopes, target, self.penalty)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            scheduler.step()
            with th.no_grad():
                slopes.clamp_(min=0.0)  # projection: monotone non-decreasing pi_da
        self._bias = float(bias.item())
        self._slopes = slopes.detach().numpy().copy()
        return self

    def _normalise(self, latency_ms: np.ndarray) -> np.ndarray:
        assert self.latency_range_ms is not None
        low, high = self.latency_range_ms
        return (latency_ms - low) / (high - low)

    def _pieces(self, x: Union[np.ndarray, th.Tensor]) -> Union[np.ndarray, th.Tensor]:
        """Basis ``clip(x - j / S, 0, 1 / S)`` of shape (len(x), S), for numpy arrays or tensors."""
        starts = np.arange(self.num_segments) / self.num_segments
        width = 1.0 / self.num_segments
        if isinstance(x, th.Tensor):
            return (x[:, None] - th.as_tensor(starts)).clamp(0.0, width)
        return np.clip(x[:, None] - starts, 0.0, width)

    def below_minimum(self, budget_ms: Union[float, Sequence[float], np.ndarray]) -> np.ndarray:
        """
        Whether each budget is below :attr:`min_budget_ms`, compared at float32 precision.

        The Dict observation stores the budget as float32, so a budget equal to ``min_budget_ms`` can come back one
        float32 rounding below it (``1.26`` is ``1.2599999`` in float32). Rounding is monotone, so comparing both
        sides in float32 rejects no budget >= ``min_budget_ms`` and accepts at most a float32 rounding below it.

        :param budget_ms: time budget(s) in milliseconds
        :return: boolean array of the shape of ``budget_ms``
        """
        self._check_fitted()
        assert self.min_budget_ms is not None
        return np.asarray(budget_ms, dtype=np.float64).astype(np.float32) < np.float32(self.min_budget_ms)

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise RuntimeError("the device adapter is not fitted: call fit() or DeviceAdapter.load() first")

    def output(self, budget_ms: Union[float, Sequence[float], np.ndarray]) -> np.ndarray:
        """
        Continuous output pi_da(c), before flooring and clipping.

        :param budget_ms: time budget(s) in milliseconds
        :return: pi_da of each budget, shape of ``budget_ms`` (a 0-d array for a scalar)
        """
        self._check_fitted()
        budgets = np.asarray(budget_ms, dtype=np.float64)
        x = self._normalise(budgets.reshape(-1))
        return (self._bias + self._pieces(x) @ self._slopes).reshape(budgets.shape)

    def predict_k(
        self, budget_ms: Union[float, Sequence[float], np.ndarray], on_infeasible: str = "raise"
    ) -> Union[int, np.ndarray]:
        """
        Number of modules to run under a time budget: ``clip(floor(pi_da(c)), 1, N)``.

        :param budget_ms: time budget(s) in milliseconds (a scalar or an array)
        :param on_infeasible: what to do with a budget below :attr:`min_budget_ms`: ``"raise"`` a ``ValueError``,
            or ``"min_k"``: return K = 1 (the caller counts the step as a violation)
        :return: K as an ``int`` for a scalar budget, an integer array of the same shape for an array
        """
        if on_infeasible not in ON_INFEASIBLE:
            raise ValueError(f"on_infeasible must be one of {ON_INFEASIBLE}, got {on_infeasible!r}")
        self._check_fitted()
        assert self.min_budget_ms is not None and self.num_modules is not None
        budgets = np.asarray(budget_ms, dtype=np.float64)
        if not np.isfinite(budgets).all():
            raise ValueError(f"time budgets must be finite numbers of ms, got {budget_ms!r}")
        if (budgets < 0).any():
            raise ValueError(f"time budgets must be >= 0 ms, got {budgets.min():.4g} ms")
        below = self.below_minimum(budgets)
        if on_infeasible == "raise" and below.any():
            raise ValueError(
                f"time budget {budgets.min():.4g} ms is below the {self.min_budget_ms:.4g} ms that K=1 needs on "
                f"{self.device_name or 'this device'}; pass on_infeasible='min_k' to run K=1 and count a violation"
            )
        k = np.clip(np.floor(self.output(budgets) + FLOOR_TOLERANCE), 1, self.num_modules).astype(np.int64)
        targets = self.calibrated_targets()
        if targets:  # the largest K up to pi_da's whose own calibrated target fits (float32, as below_minimum)
            ks = np.array(sorted(targets), dtype=np.int64)
            needs = np.array([targets[int(key)] for key in ks], dtype=np.float64).astype(np.float32)
            fits = needs[None, :] <= budgets.astype(np.float32).reshape(-1, 1)
            allowed = fits & (ks[None, :] <= k.reshape(-1, 1))
            k = np.where(allowed, ks[None, :], 1).max(axis=1).reshape(budgets.shape)
            every_k_fits = fits.all(axis=1).reshape(budgets.shape)  # every K's target fits
        else:
            assert self.latency_range_ms is not None
            every_k_fits = budgets >= self.latency_range_ms[1]  # every calibrated latency fits
        k = np.where(every_k_fits, self.num_modules, k)
        k = np.where(below, 1, k)
        return int(k) if k.ndim == 0 else k

    def calibrated_targets(self) -> Optional[dict[int, float]]:
        """K -> the budget (ms) K needs, which caps :meth:`predict_k` (``None``: no cap, pi_da alone)."""
        return self.targets_ms

    def save(self, path: Union[str, Path]) -> None:
        """
        Write the fitted adapter to a JSON file (exact: a loaded adapter gives identical predictions).

        :param path: path of the JSON file
        """
        self._check_fitted()
        content = {
            "device_name": self.device_name,
            "penalty": self.penalty,
            "num_segments": self.num_segments,
            "num_modules": self.num_modules,
            "latency_range_ms": list(self.latency_range_ms or ()),
            "min_budget_ms": self.min_budget_ms,
            "bias": self._bias,
            "slopes": self._slopes.tolist(),
            "reference_ms": None if self.reference_ms is None else {str(k): v for k, v in self.reference_ms.items()},
            "spread": self.spread,
            "noise_model": self.noise_model,
            "excess_ms": self.excess_ms,
            "targets_ms": None if self.targets_ms is None else {str(k): v for k, v in self.targets_ms.items()},
        }
        write_json_file(path, ADAPTER_FORMAT, ADAPTER_FORMAT_VERSION, content)

    @classmethod
    def load(cls, path: Union[str, Path]) -> DeviceAdapter:
        """
        Read an adapter written by :meth:`save`.

        :param path: path of the JSON file
        :return: the fitted adapter
        """
        data = read_json_file(path, ADAPTER_FORMAT, ADAPTER_FORMAT_VERSION, "device-adapter")
        adapter = cls(penalty=data["penalty"], num_segments=data["num_segments"], device_name=data["device_name"])
        adapter.num_modules = int(data["num_modules"])
        low, high = data["latency_range_ms"]
        adapter.latency_range_ms = (float(low), float(high))
        adapter.min_budget_ms = float(data["min_budget_ms"])
        adapter._bias = float(data["bias"])
        adapter._slopes = np.array(data["slopes"], dtype=np.float64)
        reference = data.get("reference_ms")  # absent from files written before the percentile calibration
        adapter.reference_ms = None if reference is None else {int(k): float(v) for k, v in reference.items()}
        adapter.spread = None if data.get("spread") is None else float(data["spread"])
        adapter.noise_model = data.get("noise_model")
        adapter.excess_ms = None if data.get("excess_ms") is None else float(data["excess_ms"])
        targets = data.get("targets_ms")  # absent from files written before the cap
        adapter.targets_ms = None if targets is None else {int(k): float(v) for k, v in targets.items()}
        return adapter

    def __repr__(self) -> str:
        if not self.is_fitted:
            return f"DeviceAdapter(penalty={self.penalty}, not fitted)"
        low, high = self.latency_range_ms
        return (
            f"DeviceAdapter(device={self.device_name!r}, penalty={self.penalty}, N={self.num_modules}, "
            f"min_budget_ms={self.min_budget_ms:.4g}, calibrated {low:.4g}-{high:.4g} ms)"
        )

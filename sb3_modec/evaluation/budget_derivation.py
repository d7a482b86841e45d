"""
The time budgets of a constrained evaluation: derived from calibrations (a device's range, from what K = 1 needs to
the largest calibrated latency), checked, and warned about when they lie within the latency's noise.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Union

import numpy as np

from sb3_modec.common.wrappers import MAX_TIME_BUDGET_MS
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.calibration import samples_by_k

#: Budgets per device when derived
DEFAULT_NUM_BUDGETS = 5


def derive_budgets(adapter: Union[DeviceAdapter, Sequence[DeviceAdapter]], count: int = DEFAULT_NUM_BUDGETS) -> list[float]:
    """
    ``count`` budgets spread evenly over a device's calibrated range: from what K = 1 needs to the largest
    calibrated latency (the budget the slowest K needs, with the percentile calibration: there every K fits, so the
    highest budget affords K = N, see :class:`~sb3_modec.devices.adapter.DeviceAdapter`).

    :param adapter: The fitted adapter of the reference method on the device, or several adapters: then the range
        runs from the least any of them needs for K = 1 to the largest calibrated latency of any
    :param count: Number of budgets
    :return: Budgets in ms, rounded up to the microsecond (so the lowest one stays feasible)
    """
    return derive_shared_budgets([[adapter] if isinstance(adapter, DeviceAdapter) else list(adapter)], count)


def derive_shared_budgets(groups: Sequence[Sequence[DeviceAdapter]], count: int = DEFAULT_NUM_BUDGETS) -> list[float]:
    """
    Budgets over several groups' calibrated ranges (e.g. a comparison's seeds, a group each), that every group can
    meet: each group's range is that of :func:`derive_budgets`, and the budgets run from the largest of the groups'
    lowest budgets (so the lowest one affords K = 1 in every group) to the largest calibrated latency of any.

    :param groups: The fitted adapters of each group on the device
    :param count: Number of budgets
    :return: Budgets in ms, rounded up to the microsecond
    """
    if count < 1:
        raise ValueError(f"the number of budgets must be >= 1, got {count}")
    lows, highs = [], []
    for adapters in groups:
        for fitted in adapters:
            assert fitted.min_budget_ms is not None and fitted.latency_range_ms is not None
        lows.append(min(float(fitted.min_budget_ms) for fitted in adapters))  # type: ignore[arg-type]
        highs.append(max(max(fitted.latency_range_ms[1], fitted.min_budget_ms) for fitted in adapters))  # type: ignore[index,type-var]
    return [float(np.ceil(budget * 1e3) / 1e3) for budget in np.linspace(max(lows), max(highs), count)]


def warn_if_within_noise(budgets: Sequence[float], samples: Sequence[Sequence[tuple[int, float]]], device: str) -> None:
    """
    Warn when derived budgets lie closer together than a pass's latency varies at a fixed K.

    A method whose calibrated latency is nearly flat in K (DS-Net and RL-AA on a small net) derives a range of a
    few microseconds: its budgets are then one budget, repeated, and the rows of the table test nothing. The noise
    is the interquartile range of the latency at one K (the median over K, the largest over the calibrations that
    derived the budgets): budgets closer than that are met or missed by the same passes. (Not the safety margin:
    it bounds the tail, and budgets inside it still tell methods apart, as the full net's violation rates do.)

    :param budgets: The derived budgets (ms)
    :param samples: The (K, latency_ms) samples of each calibration that derived them
    :param device: Device label, for the message
    """
    if len(budgets) < 2:
        return
    spreads = [
        float(np.median([np.subtract(*np.percentile(values, [75, 25])) for values in samples_by_k(calibration).values()]))
        for calibration in samples
    ]
    if not spreads:
        return
    low, high, noise = min(budgets), max(budgets), max(spreads)
    if high - low < noise:
        warnings.warn(
            f"the derived budgets of {device} span {high - low:.4g} ms ({low:.4g} - {high:.4g} ms), less than a "
            f"pass's latency varies at one K ({noise:.4g} ms, interquartile range): they are one budget within "
            "noise; give budgets (--budgets), or derive them from another reference method",
            stacklevel=2,
        )


def check_budgets(budgets: Sequence[float], device: str) -> list[float]:
    """
    Validate the time budgets of a device.

    :param budgets: Budgets in ms
    :param device: Device label, for the error messages
    """
    if len(budgets) == 0:
        raise ValueError(f"no time budgets given for device {device}")
    for budget in budgets:
        if not 0 < budget <= MAX_TIME_BUDGET_MS:
            raise ValueError(f"time budget {budget} ms for device {device} is outside (0, {MAX_TIME_BUDGET_MS}] ms")
    return [float(budget) for budget in budgets]

"""The device interface: a device answers "how long does this forward pass take here"."""

from __future__ import annotations

import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def device_rng(seed: int, name: str) -> np.random.Generator:
    """
    The random stream of a device's jitter or draws: seeded by ``seed`` *and* the device's name, so that devices
    built with the same seed (every board of one evaluation) draw independent streams instead of one stream whose
    jitter would rise and fall on every board at the same steps. The name enters as its CRC-32, which, unlike
    Python's ``hash``, is the same in every process.

    :param seed: The evaluation's seed
    :param name: The device's name
    """
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


@dataclass(frozen=True)
class PassCost:
    """
    Analytical cost of one batch-1 inference pass (selector + masked base net).

    :param k: number of active modules
    :param flops: multiply-adds of the pass (the net's ``flops(mask)`` plus the selector's)
    :param num_kernels: operator launches (each matmul / fused elementwise op counts 1)
    :param param_bytes: bytes of weights the pass reads
    """

    k: int
    flops: int
    num_kernels: int
    param_bytes: int

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ValueError(f"PassCost.k must be >= 1 (number of active modules), got {self.k}")
        for field in ("flops", "num_kernels", "param_bytes"):
            if getattr(self, field) < 0:
                raise ValueError(f"PassCost.{field} must be >= 0, got {getattr(self, field)}")


class Device(ABC):
    """
    A device on which a MoDeC policy runs, seen only through the latency of one inference step.

    Every device calls ``run_pass()`` at least once per :meth:`latency_ms` call (the host device
    ``repeats`` times), so a caller that needs the output of the pass can capture it in the closure.

    :param name: short name of the device (e.g. ``"orin"``, ``"host"``)
    :param simulated: whether the latency is modelled or replayed rather than measured now on the
        hardware it names. Every table, plot or log line built from a simulated device must say so:
        use :attr:`label`.
    """

    def __init__(self, name: str, simulated: bool) -> None:
        self.name = name
        self.simulated = simulated

    @property
    def label(self) -> str:
        """Name to print in tables, plots and logs; marks simulated devices as such."""
        return f"{self.name} (simulated)" if self.simulated else self.name

    @property
    @abstractmethod
    def description(self) -> str:
        """One line saying what the device is and how its latencies are obtained."""

    @abstractmethod
    def latency_ms(self, cost: PassCost, run_pass: Callable[[], object]) -> float:
        """
        Latency of one inference step on this device.

        :param cost: analytical cost of the pass (used by devices that model or replay latency)
        :param run_pass: closure running the pass once (timed by devices that measure latency)
        :return: latency in milliseconds
        """

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.description!r})"

"""Profiled devices: replay (K, latency) samples measured elsewhere, e.g. by a calibration on the real board."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from sb3_modec.common.json_files import read_json_file, write_json_file
from sb3_modec.devices.base import Device, PassCost, device_rng

#: Identifies the JSON files written by :meth:`ProfiledDevice.save`.
SAMPLES_FORMAT = "sb3-modec-latency-samples"
SAMPLES_FORMAT_VERSION = 1


def validate_samples(samples: Sequence[tuple[int, float]]) -> list[tuple[int, float]]:
    """
    Check (K, latency_ms) samples and return them as a list of ``(int, float)`` pairs.

    :param samples: pairs of number of active modules and latency in milliseconds
    :return: the validated samples
    """
    if len(samples) == 0:
        raise ValueError("no latency samples given (expected (K, latency_ms) pairs)")
    checked = []
    for i, sample in enumerate(samples):
        if len(sample) != 2:
            raise ValueError(f"latency sample {i} is {sample!r}, expected a (K, latency_ms) pair")
        k, latency = sample
        if int(k) != k or k < 1:
            raise ValueError(f"latency sample {i}: K must be an integer >= 1, got {k!r}")
        if not np.isfinite(latency) or latency <= 0:
            raise ValueError(f"latency sample {i}: latency must be a positive finite number of ms, got {latency!r}")
        checked.append((int(k), float(latency)))
    return checked


class ProfiledDevice(Device):
    """
    A device that replays latencies measured elsewhere: each step draws one of the stored samples for its K.

    A profiled device is labelled simulated when its samples came from a simulated device.

    :param name: name of the device the samples were measured on
    :param samples: (K, latency_ms) pairs
    :param simulated: whether the samples came from a simulated device
    :param metadata: free-form JSON-serialisable information (board, software versions, command, date, ...)
    :param seed: seed of the draws (with the device's name: :func:`~sb3_modec.devices.base.device_rng`)
    """

    def __init__(
        self,
        name: str,
        samples: Sequence[tuple[int, float]],
        simulated: bool = False,
        metadata: Optional[dict[str, Any]] = None,
        seed: int = 0,
    ) -> None:
        super().__init__(name=name, simulated=simulated)
        self.samples = validate_samples(samples)
        self.metadata = dict(metadata or {})
        self.seed = seed
        self._rng = device_rng(seed, name)
        self._by_k: dict[int, np.ndarray] = {}
        for k in sorted({k for k, _ in self.samples}):
            self._by_k[k] = np.array([latency for k_, latency in self.samples if k_ == k])

    @property
    def ks(self) -> list[int]:
        """The numbers of active modules that have samples."""
        return list(self._by_k)

    @property
    def description(self) -> str:
        source = "SIMULATED samples" if self.simulated else "samples measured on the device"
        return f"profiled {self.name}: replays {len(self.samples)} {source} for K in {self.ks} (seed {self.seed})"

    def latency_ms(self, cost: PassCost, run_pass: Callable[[], object]) -> float:
        """
        Run the pass (untimed) and return one stored latency for ``cost.k``, drawn uniformly (seeded).

        :param cost: analytical cost of the pass; only ``cost.k`` is used
        :param run_pass: closure running the pass once
        :return: latency in milliseconds
        """
        if cost.k not in self._by_k:
            raise ValueError(
                f"profiled device '{self.name}' has no latency samples for K={cost.k}; it has samples for K in {self.ks}"
            )
        run_pass()
        return float(self._rng.choice(self._by_k[cost.k]))

    def save(self, path: Union[str, Path]) -> None:
        """
        Write the samples, the device name and the metadata to a JSON file.

        :param path: path of the JSON file
        """
        content = {
            "device": self.name,
            "simulated": self.simulated,
            "metadata": self.metadata,
            "samples": [[k, latency] for k, latency in self.samples],
        }
        write_json_file(path, SAMPLES_FORMAT, SAMPLES_FORMAT_VERSION, content)

    @classmethod
    def load(cls, path: Union[str, Path], seed: int = 0) -> ProfiledDevice:
        """
        Read a profiled device from a JSON file written by :meth:`save`.

        :param path: path of the JSON file
        :param seed: seed of the draws (with the device's name: :func:`~sb3_modec.devices.base.device_rng`)
        :return: the profiled device
        """
        data = read_json_file(path, SAMPLES_FORMAT, SAMPLES_FORMAT_VERSION, "latency-samples")
        samples = [tuple(sample) for sample in data["samples"]]
        return cls(data["device"], samples, simulated=bool(data["simulated"]), metadata=data.get("metadata"), seed=seed)

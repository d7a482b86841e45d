"""Simulated devices: latency modelled from the analytical cost of a pass and a device profile."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Union

import yaml

from sb3_modec.devices.base import Device, PassCost, device_rng

EXECUTION_MODES = ("gpu", "cpu")


@dataclass(frozen=True)
class DeviceProfile:
    """
    Parameters of the latency model of :class:`SimulatedDevice`, usually read from a YAML file.

    :param name: short name of the device
    :param description: one line describing the board and the operating point modelled
    :param peak_flops_per_s: peak FP32 throughput (FLOP/s; one multiply-add is 2 FLOPs)
    :param compute_efficiency: fraction of the peak reached by batch-1 layers, in (0, 1]
    :param memory_bandwidth_bytes_per_s: peak DRAM bandwidth (bytes/s)
    :param memory_efficiency: fraction of the peak bandwidth reached when reading the weights, in (0, 1]
    :param fixed_overhead_ms: per-step cost independent of the pass (input/output copies, synchronisation)
    :param per_kernel_overhead_us: cost of one operator launch (framework dispatch + kernel launch)
    :param jitter_sigma: standard deviation of the log of the multiplicative jitter (0: deterministic)
    :param specs: free-form public specifications the profile was built from (informational only)
    :param execution: where the deployment runtime's graph runs on the board: ``"gpu"`` (its operators are kernel
        launches) or ``"cpu"`` (ONNX Runtime's CPU execution provider on one ARM core: the peak is that core's
        vector throughput, the per-operator overhead ONNX Runtime's dispatch on it); optional, default ``"gpu"``
    """

    name: str
    description: str
    peak_flops_per_s: float
    compute_efficiency: float
    memory_bandwidth_bytes_per_s: float
    memory_efficiency: float
    fixed_overhead_ms: float
    per_kernel_overhead_us: float
    jitter_sigma: float
    specs: dict[str, Any] = field(default_factory=dict)
    execution: str = "gpu"

    def __post_init__(self) -> None:
        if self.execution not in EXECUTION_MODES:
            raise ValueError(
                f"device profile '{self.name}': execution must be one of {EXECUTION_MODES}, got {self.execution!r}"
            )
        for name in ("peak_flops_per_s", "memory_bandwidth_bytes_per_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"device profile '{self.name}': {name} must be > 0, got {getattr(self, name)}")
        for name in ("compute_efficiency", "memory_efficiency"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"device profile '{self.name}': {name} must be in (0, 1], got {getattr(self, name)}")
        for name in ("fixed_overhead_ms", "per_kernel_overhead_us", "jitter_sigma"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"device profile '{self.name}': {name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_yaml(cls, path: Union[str, Path]) -> DeviceProfile:
        """
        Read a profile from a YAML file holding one mapping with the fields of this class.

        :param path: path of the YAML file
        :return: the profile
        """
        with open(path) as file:
            data = yaml.safe_load(file)
        if not isinstance(data, dict):
            raise ValueError(f"device profile {path}: expected a YAML mapping, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        required = known - {"specs", "execution"}
        unknown = sorted(set(data) - known)
        missing = sorted(required - set(data))
        if unknown or missing:
            raise ValueError(
                f"device profile {path}: unknown keys {unknown}, missing keys {missing} (expected keys: {sorted(known)})"
            )
        numbers = {}
        for key, value in data.items():
            if key not in ("name", "description", "specs", "execution"):
                try:
                    numbers[key] = float(value)
                except (TypeError, ValueError):
                    raise ValueError(f"device profile {path}: {key} must be a number, got {value!r}") from None
        return cls(
            name=str(data["name"]),
            description=str(data["description"]),
            specs=dict(data.get("specs") or {}),
            execution=str(data.get("execution", "gpu")),
            **numbers,
        )


class SimulatedDevice(Device):
    """
    A device whose latency is modelled from the analytical cost of the pass (always labelled simulated).

    The cost is that of the deployment runtime's pass (:meth:`sb3_modec.modec.MoDeCPolicy.pass_cost`): its operators,
    its multiply-adds and the weights it reads, each of which rises with K, so the modelled latency does too. A
    profile with ``execution: cpu`` models the runtime on one of the board's ARM cores instead of its GPU.

    ``latency = (fixed_overhead + num_kernels * per_kernel_overhead + 2 * flops / (peak_flops * compute_efficiency)
    + param_bytes / (memory_bandwidth * memory_efficiency)) * exp(sigma * z)``, ``z ~ N(0, 1)``: a roofline-free
    additive model (launch-bound and memory-bound terms add up, as they do for batch-1 passes of small nets
    that cannot overlap them), times a lognormal jitter whose median is 1. The jitter stream is seeded at
    construction, so the same seed and the same sequence of calls give the same latencies.

    :param profile: the device profile
    :param seed: seed of the jitter (with the profile's name: :func:`~sb3_modec.devices.base.device_rng`)
    """

    def __init__(self, profile: DeviceProfile, seed: int = 0) -> None:
        super().__init__(name=profile.name, simulated=True)
        self.profile = profile
        self.seed = seed
        self._rng = device_rng(seed, profile.name)

    @property
    def description(self) -> str:
        where = "CPU execution of the deployment runtime" if self.profile.execution == "cpu" else "GPU execution"
        return (
            f"SIMULATED {self.profile.description} ({where}, latency model, jitter sigma {self.profile.jitter_sigma}, "
            f"seed {self.seed})"
        )

    def expected_latency_ms(self, cost: PassCost) -> float:
        """
        Median latency of a pass under the model (the latency without jitter).

        :param cost: analytical cost of the pass
        :return: latency in milliseconds
        """
        profile = self.profile
        compute_s = 2.0 * cost.flops / (profile.peak_flops_per_s * profile.compute_efficiency)
        memory_s = cost.param_bytes / (profile.memory_bandwidth_bytes_per_s * profile.memory_efficiency)
        return (
            profile.fixed_overhead_ms + cost.num_kernels * profile.per_kernel_overhead_us * 1e-3 + (compute_s + memory_s) * 1e3
        )

    def latency_ms(self, cost: PassCost, run_pass: Callable[[], object]) -> float:
        """
        Run the pass (untimed) and return its modelled latency with seeded jitter.

        :param cost: analytical cost of the pass
        :param run_pass: closure running the pass once
        :return: latency in milliseconds
        """
        run_pass()
        return self.expected_latency_ms(cost) * math.exp(self.profile.jitter_sigma * self._rng.standard_normal())

"""The host devices: time the real pass on this machine, eager torch (``host``) or the deployment runtime (``host:onnx``,
``host:jit``)."""

from __future__ import annotations

import importlib.metadata
import platform
import statistics
import time
from collections.abc import Callable
from typing import Union

import torch as th

from sb3_modec.devices.base import Device, PassCost


class HostDevice(Device):
    """
    Measures the latency of a pass by running it on this machine (wall clock, ``time.perf_counter``).

    When the pass runs on a CUDA device, ``torch.cuda.synchronize`` is called before starting and
    before stopping the clock, so the time covers the kernels and not just their launch.
    The analytical :class:`PassCost` is ignored. Timings depend on what else runs on the machine and
    on torch's thread count, which :attr:`description` states (read when it is called).

    :param torch_device: the torch device the pass runs on (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...)
    :param repeats: run the pass this many times per :meth:`latency_ms` call and return the median
    """

    #: Whether the evaluation gives this device the deployment runtime's pass (see :class:`RuntimeHostDevice`)
    runs_runtime = False

    def __init__(self, torch_device: Union[th.device, str] = "cpu", repeats: int = 1) -> None:
        if repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {repeats}")
        self.torch_device = th.device(torch_device)
        if self.torch_device.type not in ("cpu", "cuda"):
            raise ValueError(f"HostDevice supports 'cpu' and 'cuda' torch devices, got {self.torch_device}")
        if self.torch_device.type == "cuda" and not th.cuda.is_available():
            raise ValueError("HostDevice(torch_device='cuda') requested but CUDA is not available on this machine")
        self.repeats = repeats
        super().__init__(name="host" if self.torch_device.type == "cpu" else "host-cuda", simulated=False)

    @property
    def description(self) -> str:
        cpu = platform.processor() or platform.machine()
        where = f"CPU {cpu}"
        if self.torch_device.type == "cuda":
            where = f"GPU {th.cuda.get_device_name(self.torch_device)} (host {where})"
        median = f", median of {self.repeats} runs" if self.repeats > 1 else ""
        return f"host {where}, torch {th.__version__}, torch threads: {th.get_num_threads()}, measured{median}"

    def _sync(self) -> None:
        if self.torch_device.type == "cuda":
            th.cuda.synchronize(self.torch_device)

    def latency_ms(self, cost: PassCost, run_pass: Callable[[], object]) -> float:
        """
        Run the pass ``repeats`` times and return the median wall-clock time.

        :param cost: ignored (the host measures, it does not model)
        :param run_pass: closure running the pass once
        :return: latency in milliseconds
        """
        timings = []
        for _ in range(self.repeats):
            self._sync()
            start = time.perf_counter()
            run_pass()
            self._sync()
            timings.append((time.perf_counter() - start) * 1e3)
        return statistics.median(timings)


#: The deployment runtime's backends a :class:`RuntimeHostDevice` can time, each for every method: ONNX Runtime, or
#: the compiled backend (numba, :mod:`sb3_modec.runtime.compiled` and :mod:`sb3_modec.runtime.compiled_baselines`)
RUNTIME_BACKENDS = ("onnx", "compiled")


class RuntimeHostDevice(HostDevice):
    """
    The host CPU timing the *deployment runtime* (:mod:`sb3_modec.runtime`) instead of the eager pass.

    The device only measures (wall clock, as :class:`HostDevice`); it tells the evaluation which pass to give it:
    passes built for a device whose :attr:`runs_runtime` is true (``sb3_modec.evaluation.methods.make_pass`` for
    MoDeC, ``sb3_modec.evaluation.baseline_methods.make_baseline_pass`` for the baselines) run the exported policy on
    the :attr:`backend` runtime, the full net's column included: ONNX Runtime with :attr:`threads` intra-op threads
    (``host:onnx``), or the compiled backend (``host:jit``). Every method, MoDeC and the four baselines, has a runtime
    on both, so a comparison on either device times every method on the same kind of runtime.

    :param threads: ONNX Runtime intra-op threads of the runtime the evaluation builds for this device
    :param repeats: run the pass this many times per :meth:`latency_ms` call and return the median
    :param backend: One of :data:`RUNTIME_BACKENDS`
    """

    runs_runtime = True

    def __init__(self, threads: int = 1, repeats: int = 1, backend: str = "onnx") -> None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if backend not in RUNTIME_BACKENDS:
            raise ValueError(f"backend must be one of {RUNTIME_BACKENDS}, got {backend!r}")
        super().__init__("cpu", repeats)
        self.threads = threads
        self.backend = backend
        self.name = "host-onnx" if backend == "onnx" else "host-jit"

    @property
    def description(self) -> str:
        cpu = platform.processor() or platform.machine()
        median = f", median of {self.repeats} runs" if self.repeats > 1 else ""
        if self.backend == "compiled":
            return f"host CPU {cpu}, deployment runtime's compiled backend (numba {_version('numba')}), measured{median}"
        return (
            f"host CPU {cpu}, deployment runtime on ONNX Runtime {_version('onnxruntime')} (CPUExecutionProvider, "
            f"{self.threads} intra-op thread(s)), measured{median}"
        )


def _version(package: str) -> str:
    """An installed package's version, or ``(not installed)`` (the evaluation raises a clear error when it needs it)."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "(not installed)"

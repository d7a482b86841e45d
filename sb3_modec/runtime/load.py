"""Loading any exported folder with its method's runtime (numpy and onnxruntime only)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Union

from sb3_modec.runtime.base import StepRuntime
from sb3_modec.runtime.budgeted import BudgetedRuntime
from sb3_modec.runtime.d2nn import D2NNRuntime
from sb3_modec.runtime.drnet import DRNetRuntime
from sb3_modec.runtime.manifest import manifest_method, read_manifest
from sb3_modec.runtime.runtime import ModularRuntime

#: The runtime class of each method, by the manifest's ``method``
RUNTIMES: dict[str, type[StepRuntime]] = {
    "modec": ModularRuntime,
    "dsnet": BudgetedRuntime,
    "rlaa": BudgetedRuntime,
    "d2nn": D2NNRuntime,
    "drnet": DRNetRuntime,
}


def load_runtime(folder: Union[str, Path], threads: int = 1, **kwargs: Any) -> StepRuntime:
    """
    The runtime of an exported folder, picked by its manifest's method.

    :param folder: Folder written by ``python -m sb3_modec export``
    :param threads: ONNX Runtime intra-op threads
    :param kwargs: Other arguments of the method's runtime class (e.g. ``masks`` of :class:`ModularRuntime`)
    """
    method = manifest_method(read_manifest(folder))
    if method not in RUNTIMES:
        raise ValueError(f"{folder}: the runtime of {method!r} exports is not implemented; runtimes: {sorted(RUNTIMES)}")
    return RUNTIMES[method](folder, threads=threads, **kwargs)  # type: ignore[call-arg]

"""train.py with every optimizer on PyTorch's default single-tensor Adam instead of the package's fused kernel.

Usage: python benchmarks/train_default_adam.py <train.py arguments>, e.g.
``python benchmarks/train_default_adam.py --algo modec --env sb3_modec/ToyReach-v0 -f logs_default --seed 0``.

The control of docs/results/selector_quality.md: the same train.py run, with the package's two optimizer helpers
(:mod:`sb3_modec.common.optimizers`) patched back to ``th.optim.Adam(...)``, so that the optimizer kernel is the only
difference between two runs of one seed.
"""

import runpy
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch as th

import sb3_modec.baselines.budgeted
import sb3_modec.baselines.d2nn.d2nn
import sb3_modec.common.multitask_policy
import sb3_modec.common.multitask_sac
import sb3_modec.modec.modec


def default_adam(parameters: Iterable[Any], lr: float) -> th.optim.Adam:
    """PyTorch's default Adam (no ``fused`` / ``foreach`` choice)."""
    return th.optim.Adam(parameters, lr=lr)


def default_kwargs(optimizer_class: type, optimizer_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """The user's optimizer arguments unchanged (no ``fused=True`` added)."""
    return dict(optimizer_kwargs or {})


if __name__ == "__main__":
    for module in (
        sb3_modec.modec.modec,
        sb3_modec.common.multitask_sac,
        sb3_modec.baselines.budgeted,
        sb3_modec.baselines.d2nn.d2nn,
    ):
        module.make_adam = default_adam
    sb3_modec.common.multitask_policy.default_optimizer_kwargs = default_kwargs
    sys.argv = ["train.py", *sys.argv[1:]]
    runpy.run_path(str(Path(__file__).resolve().parents[1] / "train.py"), run_name="__main__")

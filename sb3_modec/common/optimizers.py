"""Adam as the package's training loops build it: PyTorch's fused kernel by default.

PyTorch's default Adam on the CPU updates each parameter tensor with a chain of element-wise operators (about ten
passes over the tensor and its two moments). ``fused=True`` does the same update in one kernel per tensor (CPU since
torch 2.4, CUDA and MPS) and gives the same numbers up to float rounding. On the CPU the default kernel's steps are a
large share of an SAC gradient step of the package's actor (docs/results/throughput.md measures the whole step with
each kernel), so every optimizer of the package takes the fused kernel unless the user chose
the implementation: the policies' actor and critic optimizers (:func:`default_optimizer_kwargs`) and the extra
optimizers of the algorithms (temperatures, selectors, gates: :func:`make_adam`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch as th

#: Optimizer arguments that choose the implementation: given any of them, the user's choice stands
IMPLEMENTATION_KEYS = ("fused", "foreach", "differentiable", "capturable")


def default_optimizer_kwargs(
    optimizer_class: type[th.optim.Optimizer], optimizer_kwargs: dict[str, Any] | None
) -> dict[str, Any]:
    """
    The optimizer arguments of a policy: ``fused=True`` added for Adam and AdamW unless the user chose an implementation.

    :param optimizer_class: The policy's optimizer class
    :param optimizer_kwargs: The user's arguments (``None``: none)
    :return: A new dict of arguments
    """
    kwargs = dict(optimizer_kwargs or {})
    if optimizer_class in (th.optim.Adam, th.optim.AdamW) and not any(key in kwargs for key in IMPLEMENTATION_KEYS):
        kwargs["fused"] = True
    return kwargs


def make_adam(parameters: Iterable[th.Tensor] | Iterable[dict[str, Any]], lr: float) -> th.optim.Adam:
    """
    Fused Adam over ``parameters`` (see the module docstring).

    :param parameters: Tensors or parameter groups
    :param lr: Learning rate
    """
    return th.optim.Adam(parameters, lr=lr, fused=True)

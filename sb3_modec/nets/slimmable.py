"""Slimmable MLP: one set of weights that runs at several widths (Yu et al. 2019; DS-Net, Li et al. 2021).

Each hidden layer keeps its first ``round(ratio * width)`` units at a width ratio; a layer's weight is sliced to
``[:out, :in]`` (a view read in place, so a narrow pass computes only its own units), the input layer keeps the
whole input and the output layer the whole output. An MLP with the single ratio 1.0 is a plain MLP, which is how
RL-AA's actors of several sizes use it. There is no normalisation layer (SAC's MLPs have none), so slimmable nets'
switchable batch norm is not needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import torch as th
from torch import nn
from torch.nn import functional as F


class SlimmableMLP(nn.Module):
    """
    MLP with ReLU hidden layers that runs at any of a set of width ratios.

    :param input_dim: Size of the input
    :param hidden: Hidden layer widths at ratio 1.0
    :param output_dim: Size of the output
    :param width_ratios: Increasing width ratios in (0, 1], the last one 1.0
    """

    def __init__(self, input_dim: int, hidden: Sequence[int], output_dim: int, width_ratios: Sequence[float] = (1.0,)) -> None:
        super().__init__()
        ratios = [float(ratio) for ratio in width_ratios]
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must be a non-empty list of widths >= 1, got {list(hidden)}")
        if not ratios or ratios[-1] != 1.0 or any(b <= a for a, b in pairwise(ratios)) or ratios[0] <= 0:
            raise ValueError(f"width_ratios must increase strictly within (0, 1] and end with 1.0, got {ratios}")
        self.input_dim = input_dim
        self.hidden = [int(width) for width in hidden]
        self.output_dim = output_dim
        self.width_ratios = ratios
        self.layers = nn.ModuleList()
        for width_in, width_out in zip([input_dim, *self.hidden], [*self.hidden, output_dim], strict=True):
            self.layers.append(nn.Linear(width_in, width_out))
        self._widths = [[max(1, round(ratio * width)) for width in self.hidden] for ratio in ratios]
        for narrow, wide in pairwise(self._widths):
            if narrow == wide:
                raise ValueError(f"width_ratios {ratios} give the same hidden widths {narrow} twice: use fewer ratios")

    @property
    def num_widths(self) -> int:
        """Number of width ratios."""
        return len(self.width_ratios)

    def check_index(self, index: int) -> int:
        """Validate a width index (0 is the narrowest)."""
        if not 0 <= int(index) < self.num_widths:
            raise ValueError(f"Width index must be in 0..{self.num_widths - 1}, got {index}")
        return int(index)

    def widths(self, index: int) -> list[int]:
        """Hidden layer widths at width index ``index``."""
        return list(self._widths[self.check_index(index)])

    def _shapes(self, index: int) -> list[tuple[int, int]]:
        """(in, out) of each layer's sliced weight."""
        widths = self.widths(index)
        return list(zip([self.input_dim, *widths], [*widths, self.output_dim], strict=True))

    def sliced(self, index: int | None = None) -> list[tuple[th.Tensor, th.Tensor]]:
        """(weight (out, in), bias (out,)) of each layer at a width: views of the full weights (``None``: the widest)."""
        index = self.num_widths - 1 if index is None else index
        return [
            (layer.weight[:width_out, :width_in], layer.bias[:width_out])
            for layer, (width_in, width_out) in zip(self.layers, self._shapes(index), strict=True)
        ]

    def forward(self, x: th.Tensor, index: int | None = None) -> th.Tensor:
        """
        Run the MLP at one width.

        :param x: (B, input_dim) inputs
        :param index: Width index, ``None`` for the widest
        """
        layers = self.sliced(index)
        for number, (weight, bias) in enumerate(layers):
            x = F.linear(x, weight, bias)
            if number < len(layers) - 1:
                x = F.relu(x)
        return x

    def flops(self, index: int | None = None) -> int:
        """Multiply-adds of one batch-1 pass at a width (``None``: the widest)."""
        index = self.num_widths - 1 if index is None else index
        return sum(width_in * width_out for width_in, width_out in self._shapes(index))

    def param_bytes(self, index: int | None = None) -> int:
        """Bytes of weights and biases one pass at a width reads."""
        index = self.num_widths - 1 if index is None else index
        size = self.layers[0].weight.element_size()
        return size * sum(width_in * width_out + width_out for width_in, width_out in self._shapes(index))

    def kernel_count(self) -> int:
        """Operator launches of one pass (each linear and each ReLU), the same at every width."""
        return 2 * len(self.layers) - 1

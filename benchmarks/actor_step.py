"""Where a training step of the soft-modular actor goes, and whether ``torch.compile`` makes it faster.

Usage: python benchmarks/actor_step.py [--widths 64 256] [--batch-size 256] [--repeats 15] [--output PATH]
Writes docs/results/actor_step.md (the command, the machine's load, the tables).

One timed step is the actor loss's forward and backward pass through the full-mask soft-modular net (what every
pre-training gradient step does, eq. 3) on a batch of env states, and the same through an MLP of equal multiply-adds
(the SAC actor of ``benchmarks/env_throughput.py``). Variants, timed in turns within each repeat so that a change of
the machine's load spreads over all of them:

- **eager**: the net as the package runs it;
- **torch.compile**: ``torch.compile(net)`` (Inductor's C++ kernels on the CPU), compiled before the timing, with its
  compile time reported; where compilation fails the error is reported instead (the package does not compile);
- **MLP**: SB3's MLP of the same multiply-adds, eager.

The op table is ``torch.profiler``'s self CPU time of the eager step by operator and input shape: which operators
(and which shapes) hold the step.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from env_throughput import mlp_width  # a sibling script (python benchmarks/actor_step.py puts its folder on the path)
from torch import nn

from sb3_modec.nets import SoftModularNet

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "actor_step.md"
#: The toy env's state and task sizes (``sb3_modec/ToyReach-v0``: 4 floats, 4 tasks) and action size
OBSERVATION_DIM, NUM_TASKS, ACTION_DIM = 4, 4, 2


def step_function(net: Callable[..., th.Tensor], head: nn.Module, inputs: tuple, parameters: list) -> Callable[[], None]:
    """One actor-loss step: forward, a squared loss on the action head's output, backward, gradients cleared."""

    def step() -> None:
        loss = head(net(*inputs)).pow(2).mean()
        loss.backward()
        for parameter in parameters:
            parameter.grad = None

    return step


def op_table(step: Callable[[], None], rows: int = 10) -> list[tuple[str, str, int, float]]:
    """(operator, input shapes, calls per step, self CPU ms per step) of the eager step, most expensive first."""
    from torch.profiler import ProfilerActivity, profile

    steps = 10
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as profiler:
        for _ in range(steps):
            step()
    averages = profiler.key_averages(group_by_input_shape=True)
    table = [
        (event.key, str(event.input_shapes), event.count // steps, event.self_cpu_time_total / 1000 / steps)
        for event in averages
    ]
    return sorted(table, key=lambda row: -row[3])[:rows]


def measure(width: int, batch_size: int, repeats: int, seed: int) -> dict[str, Any]:
    th.manual_seed(seed)
    net = SoftModularNet(OBSERVATION_DIM, NUM_TASKS, num_layers=4, num_modules=4, module_width=width)
    head = nn.Linear(width, 2 * ACTION_DIM)  # mu and log_std, as the actor's heads
    observation = th.rand(batch_size, OBSERVATION_DIM) * 2 - 1
    task = th.eye(NUM_TASKS)[th.randint(NUM_TASKS, (batch_size,))]
    modec_flops = net.flops() + width * 2 * ACTION_DIM
    mlp_hidden = mlp_width(OBSERVATION_DIM + NUM_TASKS, 2 * ACTION_DIM, net.num_layers, modec_flops)
    layers: list[nn.Module] = []
    sizes = [OBSERVATION_DIM + NUM_TASKS] + [mlp_hidden] * net.num_layers
    for size_in, size_out in pairwise(sizes):
        layers += [nn.Linear(size_in, size_out), nn.ReLU()]
    mlp = nn.Sequential(*layers)
    mlp_head = nn.Linear(mlp_hidden, 2 * ACTION_DIM)
    modec_parameters = [*net.parameters(), *head.parameters()]
    steps = {
        "eager": step_function(net, head, (observation, task), modec_parameters),
        "MLP": step_function(mlp, mlp_head, (th.cat([observation, task], 1),), [*mlp.parameters(), *mlp_head.parameters()]),
    }
    compile_s, compile_error = None, None
    try:
        start = time.perf_counter()
        compiled = step_function(th.compile(net, dynamic=False), head, (observation, task), modec_parameters)
        compiled()  # compiles the forward and the backward graphs
        compile_s = time.perf_counter() - start
        steps["torch.compile"] = compiled
    except Exception:  # any failure of the compiler stack is a result here, not a crash
        compile_error = traceback.format_exc(limit=1).strip().splitlines()[-1]
    timings: dict[str, list[float]] = {name: [] for name in steps}
    for name in steps:
        for _ in range(3):  # warm-up
            steps[name]()
    for _ in range(repeats):
        for name, step in steps.items():
            start = time.perf_counter()
            for _ in range(5):
                step()
            timings[name].append((time.perf_counter() - start) / 5)
    medians = {name: float(np.median(values)) * 1000 for name, values in timings.items()}
    return dict(
        medians=medians,
        compile_s=compile_s,
        compile_error=compile_error,
        ops=op_table(steps["eager"]),
        modec_flops=modec_flops,
        mlp=f"{net.num_layers} x {mlp_hidden}",
        mlp_flops=mlp_hidden * (OBSERVATION_DIM + NUM_TASKS)
        + (net.num_layers - 1) * mlp_hidden**2
        + mlp_hidden * 2 * ACTION_DIM,
    )


def machine_load() -> str:
    return "load average (1 / 5 / 15 min) " + " / ".join(f"{value:.1f}" for value in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    th.set_num_threads(1)
    load_before, start = machine_load(), time.perf_counter()
    results = {width: measure(width, args.batch_size, args.repeats, args.seed) for width in args.widths}
    lines = [
        "# The soft-modular actor's training step: where it goes, and torch.compile",
        "",
        f"Command: `python {' '.join(sys.argv)}` ({time.perf_counter() - start:.0f} s)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, torch {th.__version__} (1 thread), Python "
        f"{platform.python_version()}. At the start: {load_before}; at the end: {machine_load()}.",
        "",
        f"One step: the actor loss's forward and backward pass on a batch of {args.batch_size} (4 x 4 modules, full mask, "
        "the toy env's sizes), against an MLP of equal multiply-adds; median of "
        f"{args.repeats} repeats of 5 steps, the variants in turns (see the script's docstring).",
    ]
    for width, result in results.items():
        medians = result["medians"]
        lines += [
            "",
            f"## Module width {width}",
            "",
            f"Multiply-adds per sample: soft-modular {result['modec_flops']}, MLP {result['mlp']} {result['mlp_flops']}.",
            "",
            "| variant | ms per step | / eager |",
            "|---|---|---|",
            *(f"| {name} | {value:.2f} | {value / medians['eager']:.2f} |" for name, value in medians.items()),
            "",
            (
                f"torch.compile: {result['compile_s']:.0f} s to compile (forward and backward)."
                if result["compile_error"] is None
                else f"torch.compile failed: `{result['compile_error']}`."
            ),
            "",
            "Eager step by operator (torch.profiler, self CPU time; the profiler's own overhead inflates small ops):",
            "",
            "| operator | input shapes | calls per step | self ms per step |",
            "|---|---|---|---|",
            *(f"| `{op}` | `{shapes}` | {calls} | {ms:.2f} |" for op, shapes, calls, ms in result["ops"]),
        ]
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

"""What the evaluation step's work right before a timed call does to a deployment runtime's pass on the host.

Usage::

    python benchmarks/pre_call_work.py --model PATH.zip [--device host:jit] [--blocks 6] [--steps 600]

The same deployed pass (pi_ms and the actor on the runtime, as ``evaluate`` times it) at K = 1, N/4 and N, timed by
the evaluation's own step loop (``sb3_modec.evaluation.steps.EpisodeSteps``, through ``episode_latency_samples`` at one
K, the calibrated adapter's lookup before each pass) in two orders of the step's work:

- ``cost after``: the package's order: the pass's analytical cost (``RuntimePass.cost``, the FLOPs, operator and byte
  counts the tables report) is counted after the timed call;
- ``cost before``: the same step with that count run right before the timed call (a device that reads the cost
  first), the order the evaluation had before.

Blocks of both orders interleave in time (the order alternating from block to block), so that the host's drift
(docs/results/host_stability.md) hits them alike. Per order and K: the median over the blocks of each block's median,
p99 and p99.9 over every sample, and the share of samples more than 20 us above that K's overall median. Writes
docs/results/pre_call_work.md (or ``--output``) with the command and the machine's load.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch as th

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.devices import Device, PassCost, load_device
from sb3_modec.evaluation.methods import Method, calibrate_method
from sb3_modec.evaluation.steps import episode_latency_samples

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.latency_vs_k import machine_load  # noqa: E402

ENV_ID = "sb3_modec/ToyReach-v0"
RESULTS = ROOT / "docs" / "results" / "pre_call_work.md"
ORDERS = ("cost after", "cost before")
#: An excess over a K's median counted as a spike (us)
SPIKE_US = 20.0


class CostFirstDevice(Device):
    """
    The host device, reading the pass's cost before it times the call (so the count runs right before it).

    :param inner: The host device that times the pass
    """

    def __init__(self, inner: Device) -> None:
        super().__init__(name=inner.name, simulated=inner.simulated)
        self.inner = inner
        # the evaluation builds the same deployment runtime's pass as for the inner device
        self.runs_runtime, self.threads, self.backend = True, inner.threads, inner.backend  # type: ignore[attr-defined]

    @property
    def description(self) -> str:
        return self.inner.description

    def latency_ms(self, cost: PassCost, run_pass: Callable[[], object]) -> float:
        cost.k  # noqa: B018  (the count, before the clock starts)
        return self.inner.latency_ms(cost, run_pass)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--device", default="host:jit", help="host:jit or host:onnx")
    parser.add_argument("--blocks", type=int, default=6, help="blocks of each order, interleaved")
    parser.add_argument("--steps", type=int, default=600, help="timed passes per K and block")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    th.set_num_threads(1)
    start, load_start = time.time(), machine_load()
    model = MoDeC.load(args.model)
    host = load_device(args.device)
    devices = {"cost after": host, "cost before": CostFirstDevice(host)}
    method = Method("MoDeC", model.policy, "ms")
    adapter = calibrate_method(method, host, make_modec_env(ENV_ID), samples_per_k=4, min_seconds=0).adapter
    n = method.total_modules
    ks = (1, n // 4, n)
    samples: dict[tuple[str, int], list[np.ndarray]] = {(order, k): [] for order in ORDERS for k in ks}
    for block in range(args.blocks):
        for order in ORDERS if block % 2 == 0 else ORDERS[::-1]:  # each order first in half of the blocks
            for k in ks:
                taken, _ = episode_latency_samples(
                    method, devices[order], make_modec_env(ENV_ID), args.steps, seed=block, warmup=0, ks=[k], lookup=adapter
                )
                samples[order, k].append(np.array([latency for _, latency in taken]) * 1e3)
        print(block, {f"{order} K={k}": round(float(np.median(v[-1])), 1) for (order, k), v in samples.items()}, flush=True)
    rows = []
    medians = {}
    for k in ks:
        for order in ORDERS:
            blocks, pooled = samples[order, k], np.concatenate(samples[order, k])
            medians[order, k] = float(np.median([np.median(block) for block in blocks]))
            spikes = 100 * np.mean(pooled - np.median(pooled) > SPIKE_US)
            p99, p999 = np.percentile(pooled, [99, 99.9])
            rows.append(f"| {k} | {order} | {medians[order, k]:.1f} | {p99:.1f} | {p999:.1f} | {spikes:.2f}% |")
    lines = [
        "# The evaluation step's work right before a timed call",
        "",
        f"Command: `python {shlex.join(sys.argv)}`",
        "",
        f"Device {host.description}; model `{args.model}`; {args.blocks} blocks of each order, interleaved (order "
        f"alternating), {args.steps} timed passes per K and block; {(time.time() - start) / 60:.1f} min.",
        "",
        f"At the start: {load_start}. At the end: {machine_load()}.",
        "",
        "| K | order | median of block medians (us) | p99 (us) | p99.9 (us) | samples > median + 20 us |",
        "|---|---|---:|---:|---:|---:|",
        *rows,
        "",
        "Ratios of the medians, cost before / cost after: "
        + ", ".join(f"K = {k} {medians['cost before', k] / medians['cost after', k]:.2f}" for k in ks)
        + ".",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

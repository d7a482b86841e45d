"""Whether the calibration's passes and a cell's steps at the same K take the same time on the host.

Usage::

    python benchmarks/calibration_gap.py --model PATH.zip [--device host:onnx] [--blocks 6] [--steps 200]

Two ways of timing the same deployed pass at one K (the adapter's K for a budget just above what K = 1 needs), in
blocks interleaved in time so that the host's drift (docs/results/host_stability.md) hits them alike (the
order of the two ways alternates from block to block):

- ``calibration``: the calibration's steps (``episode_latency_samples`` at that one K, the calibrated adapter's
  lookup run before each pass, as the calibration runs its warmup adapter's);
- ``cell``: an evaluation cell (``run_cell``) at that budget.

Both take their steps through ``sb3_modec.evaluation.steps.EpisodeSteps``. Each block's median latency per way;
the page gives the medians over blocks and their ratio. Writes docs/results/calibration_gap.md (or ``--output``)
with the command and the machine's load.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.devices import load_device
from sb3_modec.evaluation.constrained import run_cell
from sb3_modec.evaluation.methods import Method, calibrate_method
from sb3_modec.evaluation.steps import episode_latency_samples

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.online_adapter import SlowedDevice  # noqa: E402  (its log of every timed pass; factor 1: no slowdown)

ENV_ID = "sb3_modec/ToyReach-v0"
RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "calibration_gap.md"
WAYS = ("calibration", "cell")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--device", default="host:onnx")
    parser.add_argument("--blocks", type=int, default=6, help="blocks of each way, interleaved")
    parser.add_argument("--steps", type=int, default=200, help="calibration passes per block")
    parser.add_argument("--episodes", type=int, default=30, help="cell episodes per block")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    th.set_num_threads(1)
    start, load_start = time.time(), os.getloadavg()[0]
    model = MoDeC.load(args.model)
    device = SlowedDevice(load_device(args.device), factor=1.0, slow_from=0)
    method = Method("MoDeC", model.policy, "ms")
    adapter = calibrate_method(method, device, make_modec_env(ENV_ID), samples_per_k=4, min_seconds=0).adapter
    budget = float(adapter.min_budget_ms) * 1.01
    k = int(adapter.predict_k(np.float32(budget)))
    medians: dict[str, list[float]] = {way: [] for way in WAYS}
    for block in range(args.blocks):
        for way in WAYS if block % 2 == 0 else WAYS[::-1]:  # each way first in half of the blocks
            device.log = []
            env = make_modec_env(ENV_ID)
            if way == "cell":
                run_cell(method, device, env, budget, args.episodes, seed=block, adapter=adapter)  # type: ignore[arg-type]
            else:
                episode_latency_samples(method, device, env, args.steps, seed=block, warmup=0, ks=[k], lookup=adapter)
            medians[way].append(float(np.median([latency for _, latency in device.log])))
        print(block, {way: round(values[-1], 4) for way, values in medians.items()}, flush=True)
    overall = {way: float(np.median(values)) for way, values in medians.items()}
    lines = [
        "# The calibration's passes against a cell's steps at the same K",
        "",
        f"Command: `python {shlex.join(sys.argv)}`",
        "",
        f"Device {device.description}; model `{args.model}`; K = {k} (the adapter's K for {budget:.4g} ms). "
        f"{args.blocks} blocks of each way, interleaved (order alternating); {args.steps} calibration passes or "
        f"{args.episodes} cell episodes per block. Load average {load_start:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end; {(time.time() - start) / 60:.1f} min.",
        "",
        "| block | " + " | ".join(f"{way} median (ms)" for way in WAYS) + " |",
        "|---|" + "---:|" * len(WAYS),
        *(f"| {block} | " + " | ".join(f"{medians[way][block]:.4f}" for way in WAYS) + " |" for block in range(args.blocks)),
        "| median | " + " | ".join(f"{overall[way]:.4f}" for way in WAYS) + " |",
        "",
        "Ratios of the medians: "
        + ", ".join(f"{way} / calibration {overall[way] / overall['calibration']:.2f}" for way in WAYS[1:])
        + f"; median of the blocks' own cell / calibration ratios "
        f"{np.median(np.array(medians['cell']) / np.array(medians['calibration'])):.2f}"
        + f"; blocks where the cell is slower than the calibration: "
        f"{sum(c > a for a, c in zip(medians['calibration'], medians['cell'], strict=True))} of {args.blocks}.",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

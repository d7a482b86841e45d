"""Why a cell's steps run slower than the calibration's passes at the same K: the work before the timed call.

Usage::

    python benchmarks/calibration_gap.py --model PATH.zip [--device host:onnx] [--blocks 6] [--steps 200]

Three ways of timing the same deployed pass at one K (the adapter's K for a budget just above what K = 1 needs), in
blocks interleaved in time so that the host's drift (docs/results/host_stability.md) hits them alike:

- ``calibration``: the calibration's own loop (``CalibrationEpisodes`` and ``collect_latency_samples`` at one K);
- ``calibration + lookup``: the same, with the device adapter's lookup (``below_minimum`` and ``predict_k`` on the
  cell's budget, untimed) run before each pass, as an evaluation cell runs it when it builds a step;
- ``cell``: an evaluation cell (``run_cell``) at that budget.

Each block's median latency per way; the page gives the medians over blocks and their ratios. Writes
docs/results/calibration_gap.md (or ``--output``) with the command and the machine's load.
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
from sb3_modec.devices.calibration import collect_latency_samples
from sb3_modec.evaluation.constrained import run_cell
from sb3_modec.evaluation.methods import CalibrationEpisodes, Method, calibrate_method

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.online_adapter import SlowedDevice  # noqa: E402  (its log of every timed pass; factor 1: no slowdown)

ENV_ID = "sb3_modec/ToyReach-v0"
RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "calibration_gap.md"
WAYS = ("calibration", "calibration + lookup", "cell")


class LookupEpisodes(CalibrationEpisodes):
    """The calibration's episodes, with the adapter's lookup of a cell's step run before each pass (untimed)."""

    def __init__(self, *args, adapter, budget_ms: float, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.adapter, self.budget_ms = adapter, budget_ms

    def next_input(self, run_pass):
        factory = super().next_input(run_pass)
        self.adapter.below_minimum(self.budget_ms)
        self.adapter.predict_k(np.float32(self.budget_ms), on_infeasible="min_k")
        return factory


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
        for way in WAYS:
            device.log = []
            env = make_modec_env(ENV_ID)
            if way == "cell":
                run_cell(method, device, env, budget, args.episodes, seed=block, adapter=adapter)  # type: ignore[arg-type]
            else:
                with method.using():
                    kwargs = dict(adapter=adapter, budget_ms=budget) if way != "calibration" else {}
                    episodes = (LookupEpisodes if kwargs else CalibrationEpisodes)(method, device, env, block, **kwargs)
                    collect_latency_samples(device, episodes.first(), [k], args.steps, 0, next_input=episodes.next_input)
            medians[way].append(float(np.median([latency for _, latency in device.log])))
        print(block, {way: round(values[-1], 4) for way, values in medians.items()}, flush=True)
    overall = {way: float(np.median(values)) for way, values in medians.items()}
    lines = [
        "# The calibration's passes against a cell's steps at the same K",
        "",
        f"Command: `python {shlex.join(sys.argv)}`",
        "",
        f"Device {device.description}; model `{args.model}`; K = {k} (the adapter's K for {budget:.4g} ms). "
        f"{args.blocks} blocks of each way, interleaved; {args.steps} calibration passes or {args.episodes} cell "
        f"episodes per block. Load average {load_start:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; "
        f"{(time.time() - start) / 60:.1f} min.",
        "",
        "| block | " + " | ".join(f"{way} median (ms)" for way in WAYS) + " |",
        "|---|" + "---:|" * len(WAYS),
        *(f"| {block} | " + " | ".join(f"{medians[way][block]:.4f}" for way in WAYS) + " |" for block in range(args.blocks)),
        "| median | " + " | ".join(f"{overall[way]:.4f}" for way in WAYS) + " |",
        "",
        "Ratios of the medians: "
        + ", ".join(f"{way} / calibration {overall[way] / overall['calibration']:.2f}" for way in WAYS[1:])
        + f"; blocks where the cell is slower than the calibration: "
        f"{sum(c > a for a, c in zip(medians['calibration'], medians['cell'], strict=True))} of {args.blocks}.",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

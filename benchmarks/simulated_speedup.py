"""MoDeC's deployed pass at K = N/4 against the full net's on every simulated board (the runtime issue's first item).

Usage::

    python benchmarks/simulated_speedup.py --model PATH.zip [--model PATH2.zip ...] [--states 32]

For each model (trained on the toy env) and each packaged profile (the GPU boards and their ``*_cpu`` modes), the
modelled latency of the deployed step at K = N/4 (pi_ms's call and the actor on the mask it picks, the cost that
``MoDeCPolicy.pass_cost`` counts for the deployment runtime's graph) on ``--states`` env states of the policy's own
rollouts, against the full net's deployed pass (every module, no selector). Each latency is the median of 21 draws of
the device's jitter; the page gives the median over the states of each and their ratio, and the slowest state's
ratio. Writes docs/results/simulated_speedup.md (or ``--output``).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.devices import Device, PassCost, available_profiles, load_device
from sb3_modec.evaluation.states import rollout_states

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "simulated_speedup.md"
ENV_ID = "sb3_modec/ToyReach-v0"
#: Draws of a simulated device's jitter per pass (their median is the pass's latency)
DRAWS = 21


def modelled_ms(device: Device, cost: PassCost) -> float:
    """A pass's modelled latency on a simulated device: the median of :data:`DRAWS` draws of its jitter."""
    return float(np.median([device.latency_ms(cost, lambda: None) for _ in range(DRAWS)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, action="append", required=True, help="a MoDeC zip (repeat for more)")
    parser.add_argument("--states", type=int, default=32, help="env states of the policy's rollouts")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    th.set_num_threads(1)
    start = time.time()
    rows = []
    for path in args.model:
        policy = MoDeC.load(path).policy
        policy.selector = "ms"
        n = policy.total_modules
        k = n // 4
        width = policy.actor.base_net.module_width
        states = rollout_states(policy, make_modec_env(ENV_ID), args.states, seed=0)
        masks = []
        for state in states:
            obs, _ = policy.obs_to_tensor({**state, "budget": np.array([k, 0.0], dtype=np.float32)})
            with th.no_grad():
                masks.append(policy.select_mask(obs, deterministic=True).reshape(-1))
        costs = [policy.pass_cost(mask, selector="ms") for mask in masks]
        full = policy.pass_cost(th.ones(n), selector="full")
        for name in available_profiles():
            device = load_device(name)
            deployed = np.array([modelled_ms(device, cost) for cost in costs])
            full_ms = modelled_ms(device, full)
            ratios = full_ms / deployed
            rows.append(
                f"| {width} | {device.label} | {np.median(deployed):.4f} | {full_ms:.4f} | {np.median(ratios):.2f}x | "
                f"{ratios.min():.2f}x |"
            )
    lines = [
        "# MoDeC's deployed pass at K = N/4 against the full net's, on the simulated boards",
        "",
        f"Command: `python {shlex.join(sys.argv)}` ({time.time() - start:.0f} s)",
        "",
        f"Models: {', '.join(f'`{path}`' for path in args.model)}; {args.states} env states of each policy's rollouts; "
        f"each latency the median of {DRAWS} draws of the device's jitter (seed 0). Modelled, not measured: every row "
        "is a simulated device.",
        "",
        "| module width | device | K = N/4 deployed pass, median over states (ms) | full net (ms) | full / K = N/4, "
        "median over states | slowest state |",
        "|---|---|---:|---:|---:|---:|",
        *rows,
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Batch-1 latency of the one-step selector pi_ms, the iterative selector pi_ims and the masked base pass, per K.

Eager torch (the training / ``predict`` path) and the deployment runtime (``ModularRuntime.select``, pi_ms's scores
and top-K in numpy; ``ModularRuntime.select_iterative``, pi_ims's K picks in numpy), on the same untrained policy.

Usage: python benchmarks/selector_overhead.py [--threads 1] [--calls 300] [--module-width 256]
Writes docs/results/selector_overhead.md (table, ratios and the command used).
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch as th

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.nets.masks import module_budget
from sb3_modec.runtime import ModularRuntime
from sb3_modec.runtime.export import export_runtime

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "selector_overhead.md"


def median_us(function: Callable[[], object], calls: int) -> float:
    """Median wall time of ``function`` over ``calls`` timed calls after ``calls // 5`` warm-up calls."""
    with th.inference_mode():
        for _ in range(calls // 5):
            function()
        timings = []
        for _ in range(calls):
            start = time.perf_counter()
            function()
            timings.append(time.perf_counter() - start)
    return float(np.median(timings) * 1e6)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--module-width", type=int, default=256)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(0)
    env = make_modec_env("sb3_modec/ToyReach-v0")
    policy = MoDeC("MultiInputPolicy", env, policy_kwargs=dict(module_width=args.module_width), seed=0).policy
    policy.set_training_mode(False)
    raw, _ = env.reset(seed=0)
    folder = tempfile.TemporaryDirectory(prefix="selector_overhead_")
    export_runtime(policy, folder.name, num_states=4, max_masks=1, check=0)
    runtime = ModularRuntime(folder.name, threads=args.threads, masks=[])
    lines = [
        "# Selector overhead (host CPU, batch 1)",
        "",
        f"Command: `python {' '.join(sys.argv)}`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {th.get_num_threads()} torch thread(s), "
        f"torch {th.__version__}. "
        f"Default MoDeC policy (4 x 4 modules of width {args.module_width}; pi_ims MLP {policy.selector_kwargs['ims_arch']}, "
        f"pi_ms MLP {policy.selector_kwargs['ms_arch']}), untrained weights (timing does not depend on them). Medians of "
        f"{args.calls} timed calls after warm-up. 'select' is the selector alone (reading K from the observation included); "
        "'base' is the masked actor pass on the selected mask. 'runtime' columns: the deployment runtime's selectors "
        "(numpy, buffers allocated once), what `host:onnx` times in a MoDeC or MoDeC-I step before the actor's session.",
        "",
        "| K | base (us) | pi_ms select (us) | pi_ims select (us) | pi_ms / base | pi_ims / pi_ms "
        "| runtime pi_ms (us) | runtime pi_ims (us) | runtime pi_ims / pi_ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rows = []
    state, one_hot = raw["observation"], raw["task"]  # the runtime's inputs (K is an argument)
    for k in range(1, policy.total_modules + 1):
        raw["budget"][0] = k
        obs, _ = policy.obs_to_tensor(raw)
        observation, task = obs["observation"].flatten(1).float(), obs["task"].float()

        def select_ms(obs=obs, observation=observation, task=task):
            return policy.ms_selector.select(observation, task, module_budget(obs["budget"], policy.total_modules))

        def select_ims(obs=obs, observation=observation, task=task):
            return policy.ims_selector.select(observation, task, module_budget(obs["budget"], policy.total_modules))[0]

        with th.inference_mode():
            mask = select_ms()[0]
        base = median_us(lambda obs=obs, mask=mask: policy.actor(obs, deterministic=True, mask=mask), args.calls)
        ms, ims = median_us(select_ms, args.calls), median_us(select_ims, args.calls)
        runtime_ms = median_us(lambda k=k: runtime.select(state, one_hot, k), args.calls)
        runtime_ims = median_us(lambda k=k: runtime.select_iterative(state, one_hot, k), args.calls)
        rows.append((k, base, ms, ims, runtime_ms, runtime_ims))
        lines.append(
            f"| {k} | {base:.1f} | {ms:.1f} | {ims:.1f} | {ms / base:.2f} | {ims / ms:.1f} "
            f"| {runtime_ms:.1f} | {runtime_ims:.1f} | {runtime_ims / runtime_ms:.1f} |"
        )
        print(lines[-1], flush=True)
    k, base, ms, ims, runtime_ms, runtime_ims = rows[-1]
    lines += [
        "",
        f"At K = N = {k}: pi_ms adds {100 * ms / base:.1f}% to the base pass (criterion: at most 10%); "
        f"pi_ims costs {ims / ms:.1f}x pi_ms (K sequential calls). On the runtime: pi_ms {runtime_ms:.1f} us, "
        f"pi_ims {runtime_ims:.1f} us ({runtime_ims / runtime_ms:.1f}x), K = 1: {rows[0][4]:.1f} and {rows[0][5]:.1f} us.",
        "",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines))
    print(lines[-2])


if __name__ == "__main__":
    main()

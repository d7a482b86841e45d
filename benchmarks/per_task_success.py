"""Success per task of a MoDeC model's selectors at fixed module budgets K, against uniform random actions.

Usage:
    python benchmarks/per_task_success.py --model logs/modec/.../model.zip --env sb3_modec/HighwaySuite-v0 \
        --ks 1 2 4 8 16 --episodes 10 --output per_task.md

A multi-task env's aggregate success hides which tasks a model solves. A comparison across budgets means something
only where capacity binds: where the full net succeeds and random modules at a small K do not. This script shows,
task by task, whether that is so. Each episode forces its task (``reset(options={"task_id": i})``, since a seeded
reset alone restarts the round robin at task 0) and is seeded by its task and index, so every selector and K starts
from the same states. K is fixed per row (``BudgetWrapper.set_budget``), with no time budget and no device. Writes a
markdown table (success % per task and K for each selector, and the random-action floor per task).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch as th

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.common.wrappers import BudgetWrapper
from sb3_modec.evaluation.episodes import UniformRandomPolicy, episode_success

SELECTORS = ("ms", "ims", "random", "full")


def task_success(policy: object, env: BudgetWrapper, task: int, episodes: int, seed: int) -> float:
    """Success rate of ``policy.predict`` over episodes of one forced task."""
    successes = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + 1000 * task + episode, options={"task_id": task})
        done, info = False, {}
        while not done:
            action, _ = policy.predict(obs, deterministic=True)  # type: ignore[attr-defined]
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        successes.append(episode_success(info))
    return float(np.mean(successes))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True, help="a MoDeC zip")
    parser.add_argument("--env", default="sb3_modec/ToyReach-v0", help="gymnasium id the model was trained on")
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--selectors", nargs="+", default=list(SELECTORS), choices=SELECTORS)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per (task, K, selector)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(args.seed)
    model = MoDeC.load(args.model, device="cpu")
    total = model.policy.total_modules
    bad = [k for k in args.ks if not 1 <= k <= total]
    if bad:
        parser.error(f"--ks must lie in 1..{total} (the model's modules), got {bad}")
    env = make_modec_env(args.env, num_modules=total, module_budget=total)
    num_tasks = int(getattr(env.unwrapped, "num_tasks", 1))
    names = list(getattr(env.unwrapped, "task_names", None) or [f"task {task}" for task in range(num_tasks)])
    random_actions = UniformRandomPolicy(env.action_space, seed=args.seed)
    floor = [task_success(random_actions, env, task, args.episodes, args.seed) for task in range(len(names))]
    lines = [
        f"Command: `python {shlex.join(sys.argv)}`",
        "",
        f"Model: {args.model}, trained {model.num_timesteps} env steps; {args.episodes} episodes per cell, each task forced "
        "and every cell started from the same seeded states. Success in %.",
        "",
        "| task | uniform random actions | K | " + " | ".join(args.selectors) + " |",
        "|---|---:|---:|" + "---:|" * len(args.selectors),
    ]
    means: dict[tuple[int, str], list[float]] = {}
    for task, name in enumerate(names):
        full_rate: float | None = None  # the full net runs every module whatever K: its episodes run once per task
        for k in args.ks:
            env.set_budget(module_budget=k)
            cells = []
            for selector in args.selectors:
                if selector == "full" and full_rate is not None:
                    rate = full_rate
                else:
                    model.policy.set_selector(selector)
                    rate = task_success(model, env, task, args.episodes, args.seed)
                    if selector == "full":
                        full_rate = rate
                means.setdefault((k, selector), []).append(rate)
                cells.append(f"{100 * rate:.0f}")
            lines.append(f"| {name} | {100 * floor[task]:.0f} | {k} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    for k in args.ks:
        cells = " | ".join(f"{100 * np.mean(means[(k, selector)]):.0f}" for selector in args.selectors)
        lines.append(f"| mean over tasks | {100 * np.mean(floor):.0f} | {k} | {cells} |")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

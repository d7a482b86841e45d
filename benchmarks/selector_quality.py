"""Success rate and Dist(K) of each module selector at each K on the toy env, for one trained model.

Usage:
    python train.py --algo modec --env sb3_modec/ToyReach-v0 -f logs --seed 0
    python benchmarks/selector_quality.py --model logs/modec/sb3_modec-ToyReach-v0_1/sb3_modec-ToyReach-v0.zip
Writes docs/results/selector_quality.md (table and the commands used).

Dist(K) is || bar-pi_base(s, task, m_full) - pi_base(s, task, m) || (the frozen pre-trained actor's full action
against the masked actor's; see sb3_modec.modec.ims_training), averaged over states visited by the full policy.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch as th

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.evaluation import evaluate_episodes
from sb3_modec.modec.ims_training import action_distances

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "selector_quality.md"
SELECTORS = ("ms", "ims", "random", "full")


def visited_states(model: MoDeC, episodes: int, seed: int) -> dict[str, th.Tensor]:
    """Observations seen by the full-mask policy over some episodes."""
    env = make_modec_env("sb3_modec/ToyReach-v0", module_budget=model.policy.total_modules)
    model.policy.set_selector("full")
    observations = []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        done = False
        while not done:
            observations.append(obs)
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        obs, _ = env.reset()
    return {key: th.as_tensor(np.stack([o[key] for o in observations])) for key in observations[0]}


def mean_distance(model: MoDeC, states: dict[str, th.Tensor], selector: str, k: int) -> float:
    """Mean Dist(K) of the selector's masks on the states."""
    policy = model.policy
    policy.set_selector(selector)
    budget = states["budget"].clone()
    budget[:, 0] = k
    batch = {**states, "budget": budget}
    with th.no_grad():
        masks = policy.select_mask(batch, deterministic=True)
    masks = policy.actor.base_net.full_mask() if masks is None else masks
    masks = masks.expand(budget.shape[0], -1) if masks.dim() == 1 else masks
    distances = action_distances(
        policy.actor, policy.pretrained_actor, states["observation"], states["task"], masks.unsqueeze(1)
    )
    return float(distances.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=30, help="evaluation episodes per (selector, K)")
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 2, 4, 6, 8, 12, 16])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    parser.add_argument(
        "--train-command",
        default="python train.py --algo modec --env sb3_modec/ToyReach-v0 -f logs --seed 0 --eval-freq -1",
        help="the command that trained the model (written to the page)",
    )
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(args.seed)
    model = MoDeC.load(args.model)
    n = model.policy.total_modules
    states = visited_states(model, episodes=20, seed=args.seed)
    env = make_modec_env("sb3_modec/ToyReach-v0", module_budget=n)
    lines = [
        "# Module selectors on the toy env: success rate and Dist(K) per K",
        "",
        "Commands:",
        "",
        "```",
        args.train_command,
        f"python {shlex.join(sys.argv)}",
        "```",
        "",
        f"Model: {args.model.name}, trained for {model.num_timesteps} steps (phases {model.pretrain_steps} / "
        f"{model.joint_steps} / {model.distill_steps}, ims_train_freq {model.ims_train_freq}). Success rate over "
        f"{args.episodes} episodes per cell (same seeds for every cell), +- 95% CI; Dist(K) over "
        f"{states['observation'].shape[0]} states visited by the full policy. "
        "'full' runs every module whatever K.",
        "",
        "| K | " + " | ".join(f"{name} success | {name} Dist(K)" for name in SELECTORS) + " |",
        "|---|" + "---|---|" * len(SELECTORS),
    ]
    for k in args.ks:
        env.set_budget(module_budget=k)
        cells = []
        for selector in SELECTORS:
            distance = mean_distance(model, states, selector, k)
            model.policy.set_selector(selector)
            stats = evaluate_episodes(model, env, args.episodes, seed=args.seed + 1000)
            cells.append(f"{100 * stats.success_rate:.0f} +- {100 * stats.success_ci95:.0f}% | {distance:.3f}")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

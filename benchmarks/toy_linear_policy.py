"""Does ToyReach need capacity? A policy linear in the observation and the task one-hot, against a random policy.

Usage: python benchmarks/toy_linear_policy.py [--episodes 200] [--output docs/results/toy_linear_policy.md]

A comparison of budgeted methods means something only on an env where capacity binds: where a small configuration
(one module, a narrow width, the small low-level policy) loses against the full net. This script checks whether
ToyReach is such an env by running, through the package's Dict observation (``make_modec_env``), the linear
state feedback ``a = W [observation; task]`` with ``W = [-kp I, -kd I, kp G]``: ``G`` holds the tasks' goals as
columns, so ``G task`` is the goal of the one-hot task, and the action is a proportional-derivative step towards it
(clipped by the env). Such a map is what one ``Linear`` layer computes, so every configuration of every method in
this package (MoDeC's K = 1 included: ``f(s, task)`` is a ``Linear`` over the state and the task) can represent it.
A random policy (uniform actions) is the control, on the same start states.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sb3_modec.common.wrappers import make_modec_env
from sb3_modec.envs import ToyReachEnv

ENV_ID = "sb3_modec/ToyReach-v0"
RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "toy_linear_policy.md"
#: (kp, kd) gains of the linear policies tried
GAINS = ((1.0, 0.5), (3.0, 1.0), (5.0, 2.0), (10.0, 5.0))


def linear_policy(goals: np.ndarray, kp: float, kd: float) -> np.ndarray:
    """
    The weights of ``a = W [observation; task]`` (observation: position and velocity).

    :param goals: The tasks' goals, shape (num_tasks, 2)
    :param kp: Gain on the distance to the goal
    :param kd: Gain on the velocity (damping)
    :return: W, shape (2, 4 + num_tasks)
    """
    eye = np.eye(2)
    return np.concatenate([-kp * eye, -kd * eye, kp * goals.T], axis=1)


def success_per_task(weights: np.ndarray | None, episodes: int, seed: int) -> np.ndarray:
    """
    Success rate per task of the linear policy (``weights``) or of uniform random actions (``None``).

    :param weights: W of :func:`linear_policy`, or ``None`` for the random policy
    :param episodes: Episodes (tasks in round robin)
    :param seed: Seed of the first reset and of the random actions
    :return: success rate of each task
    """
    env = make_modec_env(ENV_ID)
    rng = np.random.default_rng(seed)
    num_tasks = env.observation_space["task"].shape[0]
    wins, counts = np.zeros(num_tasks), np.zeros(num_tasks)
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        task = int(np.argmax(obs["task"]))
        done, info = False, {}
        while not done:
            if weights is None:
                action = rng.uniform(-1.0, 1.0, size=2)
            else:
                action = weights @ np.concatenate([obs["observation"], obs["task"]])
            obs, _, terminated, truncated, info = env.step(np.clip(action, -1.0, 1.0))
            done = terminated or truncated
        wins[task] += float(info["success"])
        counts[task] += 1
        obs, _ = env.reset()
    return wins / np.maximum(counts, 1)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200, help="episodes per policy (tasks in round robin)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    goals = ToyReachEnv().goals
    rows = [("random actions", success_per_task(None, args.episodes, args.seed))]
    for kp, kd in GAINS:
        rates = success_per_task(linear_policy(goals, kp, kd), args.episodes, args.seed)
        rows.append((f"linear, kp = {kp:g}, kd = {kd:g}", rates))
    header = "| policy | " + " | ".join(f"task {task}" for task in range(len(goals))) + " | all tasks |"
    lines = [
        "# Does ToyReach need capacity? A linear policy against random actions",
        "",
        f"Command: `{' '.join(['python benchmarks/toy_linear_policy.py', *(sys.argv[1:] if argv is None else argv)])}`",
        "",
        f"Env `{ENV_ID}` through `make_modec_env` (the package's Dict observation), {args.episodes} episodes per "
        f"policy (tasks in round robin), the same start states for every policy (seed {args.seed}). Linear policy: "
        "`a = W [observation; task]` with `W = [-kp I, -kd I, kp G]` (G: the tasks' goals as columns), one "
        "`Linear` layer's map, clipped by the env. Success rate per task:",
        "",
        header,
        "|" + "---|" * (len(goals) + 2),
    ]
    for name, rates in rows:
        lines.append(f"| {name} | " + " | ".join(f"{100 * rate:.1f}%" for rate in rates) + f" | {100 * rates.mean():.1f}% |")
    args.output.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

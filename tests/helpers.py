"""Helpers shared by several test files."""

import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_modec import make_modec_env
from sb3_modec.devices import PassCost

ROOT = Path(__file__).resolve().parents[1]
#: A tiny actor and critic: for the tests of everything but learning (see the ``tiny_model`` fixture in conftest.py)
TINY_POLICY = dict(module_width=16, routing_width=16, net_arch=[32, 32])


def check_without_warnings(env: gym.Env) -> None:
    """Run gymnasium's and SB3's env checkers; a warning from either (e.g. about bounds) fails the test."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
        sb3_check_env(env)


def no_op() -> None:
    return None


def small_net_cost(k: int) -> PassCost:
    """Cost of a 4x4 soft-modular net of width 256 with k active modules (one batched matmul per layer)."""
    return PassCost(k=k, flops=k * 256 * 256 + 50_000, num_kernels=40, param_bytes=4 * (k * 256 * 256 + 125_000))


def small_net_factory(k: int):
    return small_net_cost(k), no_op


def toy_observations(n: int = 8, k: int = 16, num_tasks: int = 2) -> list[dict[str, np.ndarray]]:
    """First observations of n toy-env episodes (seeds 0..n-1) with module budget k."""
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=num_tasks, module_budget=k)
    return [env.reset(seed=i)[0] for i in range(n)]


def stack_observations(observations: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """A batch of Dict observations."""
    return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}


def random_policy_return(env: gym.Env, n_eval_episodes: int = 20, seed: int = 0) -> float:
    """Mean return of uniformly random actions on the env (the baseline a learning test must beat)."""

    class RandomAgent:
        def predict(self, obs, state=None, episode_start=None, deterministic=False):
            return np.stack([env.action_space.sample() for _ in range(len(obs["task"]))]), None

    env.action_space.seed(seed)
    mean_return, _ = evaluate_policy(RandomAgent(), env, n_eval_episodes=n_eval_episodes)  # type: ignore[arg-type]
    return float(mean_return)


def run_train_py(algo: str, folder: Path, *args: str) -> subprocess.CompletedProcess:
    """Run ``train.py --algo <algo> --env sb3_modec/ToyReach-v0 -f <folder>/logs`` (one torch thread) with more args."""
    command = [sys.executable, str(ROOT / "train.py"), "--algo", algo, "--env", "sb3_modec/ToyReach-v0"]
    command += ["-f", str(folder / "logs"), "--num-threads", "1", *args]
    return subprocess.run(command, cwd=folder, capture_output=True, text=True, timeout=300, check=False)


def count_lookups(adapter) -> list:
    """Record every ``adapter.predict_k`` call (its arguments) in the returned list; the calls still predict."""
    lookups = []
    predict_k = adapter.predict_k
    adapter.predict_k = lambda *args, **kwargs: lookups.append(args) or predict_k(*args, **kwargs)
    return lookups

"""Success rate and return of a policy over episodes, with a 95% confidence interval."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Optional

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class EpisodeStats:
    """Outcome of a set of evaluation episodes."""

    successes: np.ndarray  # (n,) 0/1 per episode
    returns: np.ndarray  # (n,) undiscounted return per episode

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean())

    @property
    def success_ci95(self) -> float:
        """Half-width of the 95% confidence interval of the success rate (Student t on the 0/1 outcomes)."""
        from scipy import stats  # imported here: scipy.stats takes seconds to import, and every CLI command would wait

        n = len(self.successes)
        if n < 2:
            return float("nan")
        return float(stats.t.ppf(0.975, n - 1) * self.successes.std(ddof=1) / np.sqrt(n))

    @property
    def mean_return(self) -> float:
        return float(self.returns.mean())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values: the rate, its CI (``None`` from a single episode), the mean return, each outcome."""
        ci95 = self.success_ci95
        return {
            "episodes": len(self.successes),
            "success_rate": self.success_rate,
            "success_ci95": None if np.isnan(ci95) else ci95,
            "mean_return": self.mean_return,
            "successes": self.successes.tolist(),
        }


class UniformRandomPolicy:
    """
    The reference a trained policy must clearly beat: actions drawn uniformly from the action space whatever the
    observation, with SB3's ``predict`` signature so that :func:`evaluate_episodes` runs it as it runs a model. A
    table of budgeted methods means something only where their success is clearly above this one's.

    :param action_space: The env's action space (copied: the draws have their own seeded stream, not the env's)
    :param seed: Seed of the draws
    """

    def __init__(self, action_space: gym.Space, seed: int = 0) -> None:
        self.action_space = copy.deepcopy(action_space)
        self.action_space.seed(seed)

    def predict(
        self,
        observation: Any,
        state: Optional[tuple[np.ndarray, ...]] = None,
        episode_start: Optional[np.ndarray] = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Optional[tuple[np.ndarray, ...]]]:
        """A uniform random action (``observation`` and ``deterministic`` are ignored)."""
        return self.action_space.sample(), state


def episode_success(info: dict[str, Any]) -> float:
    """
    1.0 or 0.0: the success of an episode, from the info of its final step.

    :param info: Final step info (see :class:`sb3_modec.common.wrappers.SuccessInfoWrapper`)
    """
    if "is_success" not in info:
        raise ValueError("The env's final step info has no 'is_success': wrap it with SuccessInfoWrapper")
    return float(info["is_success"])


def evaluate_episodes(model: Any, env: gym.Env, n_episodes: int, deterministic: bool = True, seed: int = 0) -> EpisodeStats:
    """
    Run episodes with ``model.predict`` on a single (non-vectorised) env.

    :param model: Anything with SB3's ``predict(obs, deterministic=...)``
    :param env: Env whose final step info has ``"is_success"`` (see :class:`sb3_modec.common.wrappers.SuccessInfoWrapper`)
    :param n_episodes: Number of episodes
    :param deterministic: Whether the policy acts deterministically
    :param seed: Seed of the first reset; the later episodes follow from it, so they are reproducible, and a
        multi-task env's round robin goes on across them (see :class:`sb3_modec.common.tasks.TaskScheduler`)
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    successes, returns = [], []
    obs, _ = env.reset(seed=seed)
    for _ in range(n_episodes):
        done, episode_return, info = False, 0.0, {}
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(action)
            episode_return += float(reward)
            done = terminated or truncated
        successes.append(episode_success(info))
        returns.append(episode_return)
        obs, _ = env.reset()
    return EpisodeStats(np.array(successes), np.array(returns))


def random_policy_episodes(env: gym.Env, n_episodes: int, seed: int = 0) -> EpisodeStats:
    """
    Episodes of uniform random actions (:class:`UniformRandomPolicy`, its draws seeded by ``seed``), run as
    :func:`evaluate_episodes` runs a model: the floor a trained policy's success is read against.

    :param env: The evaluation env (its first reset is seeded by ``seed``)
    :param n_episodes: Number of episodes
    :param seed: Seed of the first reset and of the draws
    """
    return evaluate_episodes(UniformRandomPolicy(env.action_space, seed=seed), env, n_episodes, seed=seed)

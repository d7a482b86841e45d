"""Env states for calibrating a method: the states the method's own policy visits in seeded rollouts."""

from __future__ import annotations

import math

import numpy as np

from sb3_modec.common.wrappers import BudgetWrapper
from sb3_modec.modec.policies import MoDeCPolicy

#: Distinct env states the calibration times each K on (the issue's floor: at least 32)
DEFAULT_NUM_STATES = 32
#: Fewest episodes the states come from, so that start, middle and end of several episodes (and tasks) are covered
MIN_EPISODES = 4


def state_key(state: dict[str, np.ndarray]) -> bytes:
    """The bytes of a Dict observation's state and task: equal for equal states, whatever its budget entry."""
    return b"".join(np.ascontiguousarray(state[name]).tobytes() for name in ("observation", "task"))


def rollout_states(
    policy: MoDeCPolicy, env: BudgetWrapper, num_states: int = DEFAULT_NUM_STATES, seed: int = 0
) -> list[dict[str, np.ndarray]]:
    """
    ``num_states`` distinct Dict observations from seeded rollouts of ``policy`` (deterministic actions) in ``env``.

    Why the policy itself and not random actions: the evaluation applies the policy's actions, so these are the
    states (and hence the masks pi_ms picks) it will time; random actions visit states a trained policy never
    reaches (e.g. it never sits on the goal). The budget of the rollouts is the env's (K drawn per episode unless
    fixed), so the trajectories mix capacities. The states are spread evenly over each episode (start, middle and
    end) and over at least ``min(num_states, max(MIN_EPISODES, number of tasks))`` episodes, which the env's task
    round robin assigns to different tasks. The first reset is seeded, the next ones continue its RNG
    (reproducible), and states whose arrays repeat an earlier state's are skipped.

    :param policy: The policy, with the selector to calibrate set and no device adapter (K from the observation)
    :param env: Env with MoDeC's Dict observation
    :param num_states: Number of distinct states
    :param seed: Seed of the first reset
    :return: The observations (their budget entries are left as the env gave them)
    """
    if num_states < 1:
        raise ValueError(f"num_states must be >= 1, got {num_states}")
    num_tasks = int(env.observation_space["task"].shape[0])  # type: ignore[index]
    episodes = min(num_states, max(MIN_EPISODES, num_tasks))
    per_episode = math.ceil(num_states / episodes)
    states: list[dict[str, np.ndarray]] = []
    seen: set[bytes] = set()
    obs, _ = env.reset(seed=seed)
    for _ in range(20 * num_states):  # bound: an env whose episodes keep repeating their states
        trajectory, done = [obs], False
        while not done:
            action, _ = policy.predict(obs, deterministic=True)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            if not done:
                trajectory.append(obs)
        for index in np.unique(np.linspace(0, len(trajectory) - 1, per_episode).round().astype(int)):
            state = trajectory[index]
            key = state_key(state)
            if key not in seen:
                seen.add(key)
                states.append(state)
            if len(states) == num_states:
                return states
        obs, _ = env.reset()
    raise ValueError(f"the env gave only {len(states)} distinct states in {20 * num_states} episodes, {num_states} needed")

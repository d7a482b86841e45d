"""Task choice of the multi-task envs: seeded episodes are reproducible and cover the tasks."""

import gymnasium as gym
import numpy as np
import pytest

from sb3_modec.common.tasks import TaskScheduler
from sb3_modec.common.wrappers import make_modec_env
from sb3_modec.devices import load_device
from sb3_modec.envs.multi_task import MultiTaskEnv, single_task_arguments
from sb3_modec.envs.toy_reach import ToyReachEnv
from sb3_modec.evaluation import Method, run_cell
from sb3_modec.evaluation.episodes import UniformRandomPolicy, evaluate_episodes


@pytest.mark.parametrize("sampling", ["round_robin", "random"])
def test_seeded_episodes_cover_the_tasks(sampling):
    env = gym.make("sb3_modec/ToyReach-v0", num_tasks=4, task_sampling=sampling)
    tasks = [env.reset(seed=seed)[1]["task_id"] for seed in range(10)]
    assert len(set(tasks)) > 1, f"reset(seed=i) gave the tasks {tasks}"
    assert tasks == [env.reset(seed=seed)[1]["task_id"] for seed in range(10)], "seeded resets must be reproducible"
    if sampling == "round_robin":
        assert tasks == [seed % 4 for seed in range(10)]


def test_seeded_reset_reproduces_the_episode_and_what_follows():
    env = gym.make("sb3_modec/ToyReach-v0", num_tasks=3)
    first = [env.reset(seed=7)[0], *(env.reset()[0] for _ in range(4))]
    tasks = [env.unwrapped.task_id]
    env.reset(seed=1)
    again = [env.reset(seed=7)[0], *(env.reset()[0] for _ in range(4))]
    tasks.append(env.unwrapped.task_id)
    np.testing.assert_array_equal(np.stack(first), np.stack(again))
    assert tasks[0] == tasks[1] == (7 + 4) % 3


def test_forced_task_and_bad_input():
    scheduler = TaskScheduler(3)
    rng = np.random.default_rng(0)
    assert scheduler.next_task(rng, 5, {"task_id": 0}) == 0
    with pytest.raises(ValueError, match="task_id"):
        scheduler.next_task(rng, None, {"task_id": 3})
    with pytest.raises(ValueError, match="task_sampling"):
        TaskScheduler(3, "shuffled")


class TaskRecorder(gym.Wrapper):
    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.tasks: list[int] = []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.tasks.append(info["task_id"])
        return obs, info


class ZeroPolicy:
    def predict(self, obs, deterministic=True):
        return np.zeros(2, dtype=np.float32), None


def test_seeded_evaluation_covers_the_tasks():
    recorder = TaskRecorder(gym.make("sb3_modec/ToyReach-v0", num_tasks=4, max_episode_steps=5))
    evaluate_episodes(ZeroPolicy(), make_modec_env(recorder), n_episodes=8, seed=3)
    assert sorted(recorder.tasks[:8]) == [0, 0, 1, 1, 2, 2, 3, 3]


def test_uniform_random_policy_draws_its_own_seeded_stream():
    env = make_modec_env("sb3_modec/ToyReach-v0")
    obs, _ = env.reset(seed=0)

    def draws(seed):
        policy = UniformRandomPolicy(env.action_space, seed=seed)
        return np.array([policy.predict(obs)[0] for _ in range(20)])

    env.action_space.seed(5)
    reference = [env.action_space.sample() for _ in range(2)]
    env.action_space.seed(5)
    first = env.action_space.sample()
    assert np.array_equal(draws(1), draws(1)) and not np.allclose(draws(1), draws(2))
    assert np.all(np.abs(draws(1)) <= 1) and draws(1).std() > 0.3  # uniform over [-1, 1], not a constant
    assert np.array_equal([first, env.action_space.sample()], reference)  # the env's own stream is untouched


def test_multi_task_env_skeleton():
    env = ToyReachEnv(num_tasks=3, max_episode_steps=2)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(2, dtype=np.float32))
    _, info = env.reset(seed=0, options={"task_id": 2})
    assert info == {"task_id": 2, "task_name": "goal_2"} and env.task_name == "goal_2"
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        done = terminated or truncated
    assert info["task_name"] == "goal_2"
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match="duplicates"):
        MultiTaskEnv(["a", "a"])
    with pytest.raises(ValueError, match="empty"):
        MultiTaskEnv([])
    with pytest.raises(ValueError, match="render_mode"):
        MultiTaskEnv(["a"], render_mode="human")
    with pytest.raises(TypeError, match="one task"):
        single_task_arguments("OneTaskEnv", "task_names", "a", {"task_names": ["a", "b"]})
    assert single_task_arguments("OneTaskEnv", "task_names", "a", {"seed": 1}) == {"seed": 1, "task_names": ["a"]}


@pytest.mark.parametrize("seed", [0, 5])
def test_a_constrained_evaluation_cell_covers_the_tasks(tiny_model, seed):
    """A cell seeds its first reset only (the same seed for every cell), so its episodes go round the tasks."""
    recorder = TaskRecorder(ToyReachEnv(num_tasks=4, max_episode_steps=3))
    env = make_modec_env(recorder, num_modules=tiny_model.policy.total_modules)
    run_cell(Method("full", tiny_model.policy, "full"), load_device("orin"), env, 1000.0, n_episodes=8, seed=seed)
    assert sorted(recorder.tasks[:8]) == [0, 0, 1, 1, 2, 2, 3, 3]

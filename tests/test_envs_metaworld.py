"""Meta-World envs: the ids build, pass the checkers, and follow the package's multi-task env contract."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env as sb3_check_env

pytest.importorskip("metaworld", reason="needs the [metaworld] extra: pip install -e .[metaworld]")

from helpers import check_without_warnings
from metaworld.policies import ENV_POLICY_MAP

from sb3_modec.common.wrappers import SuccessInfoWrapper, make_modec_env
from sb3_modec.envs.metaworld_envs import MT3_TASKS, MT10_TASKS, MetaWorldMultiTaskEnv


@pytest.fixture(scope="module")
def mt3() -> gym.Env:
    # gym.make consumes max_episode_steps itself (a TimeLimit wrapper on top of the env's own limit of 500)
    env = gym.make("sb3_modec/MetaWorld-MT3-v0", max_episode_steps=20)
    yield env
    env.close()


@pytest.mark.parametrize(
    "env_id, kwargs, task_names",
    [
        pytest.param("sb3_modec/MetaWorld-MT10-v0", {}, list(MT10_TASKS), marks=pytest.mark.slow),  # builds 10 tasks
        ("sb3_modec/MetaWorld-MT1-v0", {"task_name": "drawer-close-v3"}, ["drawer-close-v3"]),
    ],
)
def test_ids_build_and_pass_checkers(env_id, kwargs, task_names):
    env = gym.make(env_id, **kwargs).unwrapped
    assert env.max_episode_steps == 500
    assert env.task_names == task_names
    assert env.num_tasks == len(task_names)
    assert env.observation_space == gym.spaces.Box(-10.0, 10.0, shape=(39,), dtype=np.float32)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
    check_without_warnings(env)
    env.close()


def test_mt3_passes_checkers(mt3):
    assert mt3.unwrapped.task_names == list(MT3_TASKS)
    check_without_warnings(mt3.unwrapped)


def test_random_episode_and_final_info(mt3):
    env = SuccessInfoWrapper(mt3)
    obs, info = env.reset(seed=0, options={"task_id": 1})
    assert info["task_id"] == 1 and info["task_name"] == "drawer-close-v3" and info["success"] is False
    successes, steps, done = [], 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.dtype == np.float32 and env.observation_space.contains(obs)
        assert isinstance(info["success"], bool)
        if not (terminated or truncated):
            assert "is_success" not in info
        assert info["task_id"] == 1
        successes.append(info["success"])
        steps, done = steps + 1, terminated or truncated
    assert steps == 20 and truncated and not terminated
    assert info["is_success"] == any(successes)


@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")  # Meta-World's scripted policy warns by design
def test_scripted_policy_succeeds_and_success_comes_from_metaworld():
    # Meta-World's own scripted reach policy solves reach-v3: success must show up per step and in is_success
    env = SuccessInfoWrapper(gym.make("sb3_modec/MetaWorld-MT1-v0", task_name="reach-v3", max_episode_steps=100))
    policy = ENV_POLICY_MAP["reach-v3"]()
    obs, _ = env.reset(seed=1)
    successes, done = [], False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.get_action(obs.astype(np.float64)))
        successes.append(info["success"])
        done = terminated or truncated
    assert any(successes), "Meta-World's scripted reach policy should succeed within 100 steps"
    assert info["is_success"] is True


def test_episode_length_defaults_to_path_limit_and_is_capped():
    env = MetaWorldMultiTaskEnv(["reach-v3"], max_episode_steps=10_000)
    assert env.max_episode_steps == env.path_limit == 500
    env.reset(seed=0)
    for step in range(1, 501):  # stepping past Meta-World's limit would raise ValueError inside it
        _, _, terminated, truncated, _ = env.step(np.zeros(4, dtype=np.float32))
        assert truncated == (step == 500) and not terminated
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(4, dtype=np.float32))
    assert MetaWorldMultiTaskEnv(["reach-v3"]).max_episode_steps == 500


def test_task_selection(mt3):
    mt3 = mt3.unwrapped
    seen = [mt3.reset(seed=0)[1]["task_id"]] + [mt3.reset()[1]["task_id"] for _ in range(5)]
    assert seen == [0, 1, 2, 0, 1, 2]
    assert mt3.task_id == 2 and mt3.task_name == "button-press-topdown-v3"
    for task_id in (2, 0, 1):
        _, info = mt3.reset(options={"task_id": task_id})
        assert info["task_id"] == mt3.task_id == task_id
    with pytest.raises(ValueError, match="task_id"):
        mt3.reset(options={"task_id": 3})
    _, info = mt3.reset(options={"task_id": 0, "goal_id": 7})
    assert info["goal_id"] == 7


def test_random_task_sampling_is_seeded():
    env = MetaWorldMultiTaskEnv(list(MT3_TASKS), max_episode_steps=5, task_sampling="random")

    def tasks(seed):
        return [env.reset(seed=seed)[1]["task_id"]] + [env.reset()[1]["task_id"] for _ in range(11)]

    first = tasks(3)
    assert first == tasks(3)
    assert set(first) == {0, 1, 2}


def test_seeded_resets_are_reproducible(mt3):
    mt3 = mt3.unwrapped

    def rollout(seed):
        obs, info = mt3.reset(seed=seed)
        observations, rewards = [obs], []
        actions = np.random.default_rng(0).uniform(-1, 1, size=(10, 4)).astype(np.float32)
        for action in actions:
            obs, reward, *_ = mt3.step(action)
            observations.append(obs)
            rewards.append(reward)
        return info["goal_id"], np.array(observations), np.array(rewards)

    goal, observations, rewards = rollout(5)
    mt3.reset(seed=123)  # some other history in between
    goal_again, observations_again, rewards_again = rollout(5)
    assert goal == goal_again
    np.testing.assert_array_equal(observations, observations_again)
    np.testing.assert_array_equal(rewards, rewards_again)
    goals = {mt3.reset(seed=seed)[1]["goal_id"] for seed in range(6)}
    assert len(goals) > 1, "different seeds should draw different goal configurations"


def test_invalid_arguments():
    with pytest.raises(ValueError, match="Unknown Meta-World v3 task"):
        MetaWorldMultiTaskEnv(["reach-v2"])
    with pytest.raises(ValueError, match="task_sampling"):
        MetaWorldMultiTaskEnv(["reach-v3"], task_sampling="cyclic")
    with pytest.raises(ValueError, match="MT10"):
        MetaWorldMultiTaskEnv("MT50")
    with pytest.raises(ValueError, match=r"goal_set must be one of \['train', 'held_out'\], got 'test'"):
        MetaWorldMultiTaskEnv(["reach-v3"], goal_set="test")


def test_held_out_goals_are_observed_and_none_is_a_training_goal():
    """goal_set="held_out": Meta-World's 50 test goals of the task (ML1's), with the goal in the observation as in
    training, none of them a training goal; a seeded reset still reproduces its episode."""
    train = MetaWorldMultiTaskEnv(["reach-v3"])
    held_out = MetaWorldMultiTaskEnv(["reach-v3"], goal_set="held_out")
    assert held_out.goal_set == "held_out" and held_out.num_goals == 50
    goals = {}
    for name, env in (("train", train), ("held_out", held_out)):
        goals[name] = np.array([env.reset(seed=0, options={"goal_id": j})[0][-3:] for j in range(50)])
    assert np.all(np.abs(goals["held_out"]).sum(axis=1) > 0), "the held-out goal must be observed"
    distances = np.linalg.norm(goals["held_out"][:, None] - goals["train"][None], axis=-1)
    assert distances.min() > 1e-5, "a held-out goal is a training goal"  # two random draws: distinct, maybe close
    first, _ = held_out.reset(seed=3)
    again, _ = held_out.reset(seed=3)
    np.testing.assert_array_equal(first, again)


def test_full_modec_chain(mt3):
    env = make_modec_env(mt3, num_modules=16)
    obs, _ = env.reset(seed=0, options={"task_id": 2})
    assert set(obs) == {"observation", "task", "budget"}
    np.testing.assert_array_equal(obs["task"], np.array([0.0, 0.0, 1.0], dtype=np.float32))
    assert env.observation_space.contains(obs)
    sb3_check_env(env)

"""
Meta-World (v3) multi-task benchmarks as single gymnasium envs: MT10, a three-task subset, and MT1.

SB3 trains on one env (or a VecEnv of copies); Meta-World's own ``gym.make_vec("Meta-World/MT10")`` is a
vector of one env per task. :class:`MetaWorldMultiTaskEnv` instead holds one Meta-World env per task (each
built once and reused) and switches task at every reset, so MT10 is a single gymnasium env with a task per
episode. Registered ids (see :mod:`sb3_modec.envs`):

- ``"sb3_modec/MetaWorld-MT10-v0"``: the ten MT10 tasks, with the goals of ``metaworld.MT10(seed)``.
- ``"sb3_modec/MetaWorld-MT3-v0"``: :data:`MT3_TASKS`, three MT10 tasks that need no grasping or insertion
  (reach a point, push a drawer shut, press a button from above) and are among the first that multi-task SAC
  methods solve in published MT10 results, so that a multi-task run can show progress within this project's
  CPU budgets (tens of thousands of steps; MT10 takes millions). Goals from ``metaworld.MT1(task, seed)``.
- ``"sb3_modec/MetaWorld-MT1-v0"``: one task, any v3 name (kwarg ``task_name``, default ``"reach-v3"``).

Raw and training speeds per task: ``docs/results/throughput.md``. Building MT10 takes seconds (Meta-World
generates 50 goals per task). Needs the ``[metaworld]`` extra (``pip install -e .[metaworld]``, metaworld 3.1.1).
"""

from __future__ import annotations

import pickle
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_modec.envs.multi_task import MultiTaskEnv, single_task_arguments

#: The MT10 tasks, in Meta-World's order
MT10_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

#: Three easy MT10 tasks (see the module docstring)
MT3_TASKS: tuple[str, ...] = ("reach-v3", "drawer-close-v3", "button-press-topdown-v3")

#: Meta-World's observation: hand xyz, gripper opening, two objects (pos + quat), the previous frame, goal xyz
OBSERVATION_DIM = 39

#: Bound of every observation entry (see :class:`MetaWorldMultiTaskEnv`)
OBSERVATION_BOUND = 10.0

#: Values of ``goal_set``: the goal configurations a policy trains on, or goals held out from them
GOAL_SETS = ("train", "held_out")


def _import_metaworld() -> Any:
    try:
        import metaworld
    except ImportError as error:
        raise ImportError(
            "The Meta-World envs need the metaworld package: pip install -e .[metaworld] (metaworld==3.1.1)"
        ) from error
    return metaworld


class MetaWorldMultiTaskEnv(MultiTaskEnv):
    """
    Several Meta-World v3 tasks as one env: the task is fixed for an episode and chosen at reset
    (:class:`sb3_modec.envs.multi_task.MultiTaskEnv`).

    At each reset the env picks a task (round-robin over episodes by default, or uniformly with the env's
    seeded RNG when ``task_sampling="random"``, or ``reset(options={"task_id": i})``), then one of the task's
    50 goal configurations (object and goal positions) uniformly with the same RNG, or
    ``options={"goal_id": j}``. This is what Meta-World's own ``RandomTaskSelectWrapper`` does per task.
    ``reset(seed=s)`` reseeds that RNG and, in round robin, starts at task ``s % num_tasks`` (see
    :class:`sb3_modec.common.tasks.TaskScheduler`), so two envs reset with the same seed and fed the same actions
    give the same episodes, and ``reset(seed=i)`` over episodes visits every task. The goal configurations
    themselves are fixed by ``benchmark_seed`` (Meta-World's benchmark seed), so training and evaluation envs share
    them.

    Seen and unseen goals (the paper's seen / unseen configurations): ``goal_set="train"`` (default) gives the
    benchmark's training goals (``metaworld.MT10`` / ``MT1``: what a policy trains on), ``goal_set="held_out"`` the
    50 goal configurations Meta-World holds out of each task for testing, those of ``metaworld.ML1(task,
    benchmark_seed)``'s test set. ML1 generates them separately from its training goals, which are MT1's (the same
    seed gives the same 50), so none of them is a training goal of MT1 or MT3. For MT10, whose goals
    ``metaworld.MT10`` draws on its own, they are goals of the same distributions that MT10 did not draw. ML1 hides
    the goal from the observation (its tasks are ``partially_observable``); here the goal stays observed, as in
    training, so that only the goal positions differ between the two sets.

    Observation: Meta-World's 39 floats as float32 in ``Box(-10, 10)``. Meta-World's own space is not reused: it
    has ``low == high == 0`` on the goal part although the goal is observed, and infinite object bounds (which
    gymnasium's checker flags). The entries are positions in metres around the table (all within +-1.1 over
    MT10 random-action episodes), quaternion entries and the gripper opening (in [-1, 1]); observations are
    clipped to +-10 so the bounds hold even if a simulation diverges.
    Action: Meta-World's ``Box(-1, 1, (4,), float32)`` (hand xyz displacement and gripper effort).
    Reward: Meta-World's v2 reward function (in [0, 10]) unless ``reward_function_version="v1"``.

    ``info["success"]`` is Meta-World's own per-step success flag (a float 0/1 there, a bool here); it does not
    end the episode (Meta-World's default, ``terminate_on_success=False``), ``terminated`` is always False.
    An episode counts as solved if any of its steps succeeded (the literature's convention, applied by
    :class:`sb3_modec.common.wrappers.SuccessInfoWrapper`). ``info`` also carries ``task_id``, ``task_name`` and
    ``goal_id`` and Meta-World's other per-step metrics.

    Episode length: ``max_episode_steps`` defaults to 500, each task's own ``max_path_length``, which is what
    Meta-World 3 recommends and uses in its registered envs (papers also use 150 or 200). The episode is
    truncated after ``min(max_episode_steps, max_path_length)`` steps: Meta-World raises ``ValueError`` when
    stepped past its limit, so a longer ``max_episode_steps`` is capped there. Note that
    ``gym.make(id, max_episode_steps=n)`` (and rl-zoo's ``env_kwargs``) does not reach this argument: gymnasium
    consumes it and adds a ``TimeLimit`` wrapper, which has the same effect for ``n <= 500``.

    Rendering (``render_mode``) is forwarded to Meta-World; pixel rendering (EGL and OSMesa) could not be
    tested on the CPU machines this package was developed on.

    :param task_names: ``"MT10"`` (the ten MT10 tasks, with ``metaworld.MT10``'s goals) or a sequence of v3 task
        names (goals from ``metaworld.MT1`` per task)
    :param max_episode_steps: Episode length (``None``: 500, Meta-World's ``max_path_length``)
    :param task_sampling: ``"round_robin"`` (default) or ``"random"`` task order over episodes
    :param benchmark_seed: Seed Meta-World uses to generate the 50 goal configurations of each task
    :param goal_set: ``"train"`` (the goals of training) or ``"held_out"`` (goals held out from them, see above)
    :param reward_function_version: Meta-World reward version, ``"v2"`` (default, as ``gym.make`` uses) or ``"v1"``
    :param render_mode: Forwarded to the Meta-World envs (``None``, ``"human"``, ``"rgb_array"``, ``"depth_array"``)
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array", "depth_array"]}

    def __init__(
        self,
        task_names: str | Sequence[str] = "MT10",
        max_episode_steps: int | None = None,
        task_sampling: str = "round_robin",
        benchmark_seed: int = 0,
        reward_function_version: str = "v2",
        render_mode: str | None = None,
        goal_set: str = "train",
    ) -> None:
        metaworld = _import_metaworld()
        if goal_set not in GOAL_SETS:
            raise ValueError(f"goal_set must be one of {list(GOAL_SETS)}, got {goal_set!r}")
        if max_episode_steps is not None and int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        if reward_function_version not in ("v1", "v2"):
            raise ValueError(f"reward_function_version must be 'v1' or 'v2', got {reward_function_version!r}")
        if isinstance(task_names, str) and task_names != "MT10":
            raise ValueError(f"task_names must be 'MT10' or a sequence of Meta-World v3 task names, got {task_names!r}")
        names = list(MT10_TASKS) if isinstance(task_names, str) else list(task_names)
        super().__init__(names, task_sampling, render_mode)

        if isinstance(task_names, str):
            benchmark = metaworld.MT10(seed=benchmark_seed)
            benchmarks = {name: benchmark for name in names}
        else:
            unknown = [name for name in names if name not in metaworld.ALL_V3_ENVIRONMENTS]
            if unknown:
                raise ValueError(
                    f"Unknown Meta-World v3 task(s) {unknown}; valid names: {sorted(metaworld.ALL_V3_ENVIRONMENTS)}"
                )
            benchmarks = {name: metaworld.MT1(name, seed=benchmark_seed) for name in names}
        self.goal_id: int = 0
        self.benchmark_seed = benchmark_seed
        self.goal_set = goal_set
        self._goals: list[list[Any]] = []
        for name in names:
            env_cls = benchmarks[name].train_classes[name]
            self.task_envs.append(env_cls(reward_function_version=reward_function_version, render_mode=render_mode))
            if goal_set == "train":
                self._goals.append([task for task in benchmarks[name].train_tasks if task.env_name == name])
            else:
                self._goals.append(_observed_goals(metaworld.ML1(name, seed=benchmark_seed).test_tasks, metaworld.Task))
        self.path_limit = min(int(env.max_path_length) for env in self.task_envs)
        self.max_episode_steps = self.path_limit if max_episode_steps is None else min(int(max_episode_steps), self.path_limit)

        self.observation_space = spaces.Box(-OBSERVATION_BOUND, OBSERVATION_BOUND, shape=(OBSERVATION_DIM,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self._steps = 0

    @property
    def num_goals(self) -> int:
        """Number of goal configurations of the current task (50 in Meta-World 3)."""
        return len(self._goals[self.task_id])

    @staticmethod
    def _observation(observation: np.ndarray) -> np.ndarray:
        return np.clip(observation, -OBSERVATION_BOUND, OBSERVATION_BOUND).astype(np.float32)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        info["success"] = bool(info.get("success", False))
        info["goal_id"] = self.goal_id
        return self.task_info(info)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        self.start_episode(seed, options)
        goals = self._goals[self.task_id]
        if options is not None and options.get("goal_id") is not None:
            goal_id = int(options["goal_id"])
            if not 0 <= goal_id < len(goals):
                raise ValueError(f"goal_id must be in 0..{len(goals) - 1}, got {options['goal_id']}")
        else:
            goal_id = int(self.np_random.integers(len(goals)))
        self.goal_id = goal_id
        env = self.task_envs[self.task_id]
        env.set_task(goals[goal_id])
        env.seed(int(self.np_random.integers(2**31 - 1)))  # Meta-World's own RNG (the goal itself is fixed by set_task)
        observation, _ = env.reset()
        self._steps = 0
        return self._observation(observation), self._info({"success": False})

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.check_can_step()
        observation, reward, terminated, truncated, info = self.task_envs[self.task_id].step(np.asarray(action))
        self._steps += 1
        truncated = bool(truncated) or self._steps >= self.max_episode_steps
        terminated = bool(terminated)
        self.end_step(terminated, truncated)
        return self._observation(observation), float(reward), terminated, truncated, self._info(dict(info))


def _observed_goals(tasks: Sequence[Any], task_class: Any) -> list[Any]:
    """Meta-World tasks (goal configurations) with their goal observed (``partially_observable`` off)."""
    goals = []
    for task in tasks:
        data = pickle.loads(task.data)  # Meta-World's own serialisation of its tasks
        goals.append(task_class(env_name=task.env_name, data=pickle.dumps({**data, "partially_observable": False})))
    return goals


class MetaWorldMT1Env(MetaWorldMultiTaskEnv):
    """
    One Meta-World v3 task (MT1: one task, 50 goal configurations, goal in the observation).

    :param task_name: Meta-World v3 task name, e.g. ``"reach-v3"``
    :param kwargs: Passed to :class:`MetaWorldMultiTaskEnv` (``max_episode_steps``, ``benchmark_seed``, ...)
    """

    def __init__(self, task_name: str = "reach-v3", **kwargs: Any) -> None:
        super().__init__(**single_task_arguments("MetaWorldMT1Env", "task_names", task_name, kwargs))

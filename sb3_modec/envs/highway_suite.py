"""
A multi-task driving suite on highway-env (the package's stand-in for the paper's CARLA experiments).

Each scenario of highway-env 1.12.1 is one task of :class:`HighwaySuiteEnv` (id ``"sb3_modec/HighwaySuite-v0"``);
:class:`HighwayScenarioEnv` (id ``"sb3_modec/Highway-v0"``, kwarg ``scenario``) is a single scenario with the
same spaces. Every scenario uses the same spaces:

- action: highway-env's ``ContinuousAction`` with throttle *and* steering, ``Box(-1, 1, (2,), float32)``
  (mapped to [-5, 5] m/s^2 and [-pi/4, pi/4] rad; racetrack's default of steering only is overridden);
- observation: ``Kinematics`` of the ego and its 4 nearest vehicles (``vehicles_observed``), features
  ``presence, x, y, vx, vy, cos_h, sin_h``, coordinates relative to the ego, x/y normalised from +-50 m and
  vx/vy from +-40 m/s and clipped, flattened to ``Box(-1, 1, (35,), float32)``;
- policy frequency 5 Hz (a continuous action is held 0.2 s; at highway-env's default of 1 Hz for highway and
  intersection a random steering command leaves the road within one step).

Scenarios (task order of the default suite), with what differs from the highway-env env they are based on:

================  =====================  =======  ====================================================
task              based on               sim Hz   changes (besides action / observation / 5 Hz policy)
================  =====================  =======  ====================================================
``highway``       ``highway-fast-v0``    5        10 vehicles (20), 20 s (30 s), off-road ends episode
``intersection``  ``intersection-v0``    15       5 initial vehicles (10), spawn prob. 0.12 per step
                                                  (0.6 per 1 s step: same traffic rate), off-road ends
``racetrack``     ``racetrack-v0``       15       30 s (300 s)
``merge``         ``merge-v0``           15       20 s time limit (none), off-road ends; reward fix
``roundabout``    ``roundabout-v0``      15       off-road ends episode; reward fix
================  =====================  =======  ====================================================

Fewer vehicles and simulation frames per step than highway-env's defaults keep the scenarios fast enough to
train on a CPU: the cost is pure-Python vehicle code and pandas in the observation, so it grows with the number
of vehicles and of simulation frames per step. Each scenario's steps/s (``benchmarks/env_throughput.py``) are in
``docs/results/throughput.md``.

merge and roundabout crash on reset with continuous actions in highway-env 1.12.1 (their reward code does
``action in [0, 2]``, the discrete lane-change actions, which raises on an array). Their suite versions
override ``_rewards`` to pass no action, so the lane-change term is 0: a continuous action has no discrete
lane change. merge-v0 also has no time limit and only ends past the ramp, so the suite adds one.

Success (``info["success"]``, True only on the step that ends the episode successfully; an episode that ends
by a crash, by leaving the road or early by a ``TimeLimit`` wrapper is never a success):

- ``highway``, ``racetrack``, ``roundabout``: the scenario's time limit is reached without a crash, on the
  road, and with a mean forward speed of at least ``min_mean_speed`` (12 m/s, 4 m/s and 4 m/s: standing still
  is not driving);
- ``intersection``: the ego leaves the intersection 25 m into the exit lane of another arm than the one it came
  from (highway-env's arrival test, which also counts driving the wrong way into its own arm's exit lane, is
  restricted accordingly; with continuous control the ego has no planned route, so any other exit counts);
- ``merge``: the ego passes the end of the merge zone (x > 370 m, highway-env's end of episode) without a crash,
  on the road.

Time limits (``duration``): highway 20 s, intersection 13 s, racetrack 30 s, merge 20 s, roundabout 11 s, i.e.
100, 65, 150, 100 and 55 steps at 5 Hz; ``duration=`` sets one for all scenarios.

Rewards are highway-env's own per scenario (different scales: ``highway`` and ``racetrack`` in [0, 1],
``intersection`` unnormalised). Needs the ``[highway]`` extra (``pip install -e .[highway]``).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_modec.envs.multi_task import MultiTaskEnv, single_task_arguments

try:
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.highway_env import HighwayEnvFast
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.envs.racetrack_env import RacetrackEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv
    from highway_env.vehicle.kinematics import Vehicle
except ImportError as error:  # pragma: no cover - depends on the extra
    raise ImportError("The driving suite needs highway-env: pip install -e .[highway] (highway-env==1.12.1)") from error

#: Kinematics features of every scenario
FEATURES: tuple[str, ...] = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")

#: x of the end of merge-v0's merge zone (its ``_is_terminated``)
MERGE_END_X = 370.0


class SuiteMergeEnv(MergeEnv):
    """merge-v0 that accepts continuous actions, with a time limit and optional off-road termination."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"duration": 20, "offroad_terminal": True})
        return config

    def _rewards(self, action: Any) -> dict[str, float]:
        # highway-env's lane-change term is `action in [0, 2]` (discrete actions); a continuous action has none
        return super()._rewards(None)

    def _is_terminated(self) -> bool:
        off_road = self.config["offroad_terminal"] and not self.vehicle.on_road
        return bool(self.vehicle.crashed or off_road or self.vehicle.position[0] > MERGE_END_X)

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"])


class SuiteRoundaboutEnv(RoundaboutEnv):
    """roundabout-v0 that accepts continuous actions, with optional off-road termination."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"offroad_terminal": True})
        return config

    def _rewards(self, action: Any) -> dict[str, float]:
        # see SuiteMergeEnv._rewards
        return super()._rewards(None)

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or (self.config["offroad_terminal"] and not self.vehicle.on_road))


class SuiteIntersectionEnv(IntersectionEnv):
    """intersection-v0 whose arrival test excludes the exit lane of the arm a controlled vehicle came from."""

    def has_arrived(self, vehicle: Vehicle, exit_distance: float = 25) -> bool:
        if not super().has_arrived(vehicle, exit_distance):
            return False
        for index, controlled in enumerate(self.controlled_vehicles):
            if controlled is vehicle:  # controlled vehicle i starts on arm o{i % 4} (IntersectionEnv._make_vehicles)
                return vehicle.lane_index[1] != f"o{index % 4}"
        return True


@dataclass
class Scenario:
    """
    A task of the suite.

    :param env_class: highway-env env class
    :param config: highway-env config overrides (on top of the class defaults)
    :param goal: ``"survive"`` (reach the time limit), ``"arrive"`` (intersection exit) or ``"merge"`` (pass the merge)
    :param min_mean_speed: For ``"survive"``: minimum mean forward speed over the episode (m/s)
    """

    env_class: type[AbstractEnv]
    config: dict[str, Any] = field(default_factory=dict)
    goal: str = "survive"
    min_mean_speed: float = 0.0


#: The scenarios, in the suite's default task order (see the module docstring)
SCENARIOS: dict[str, Scenario] = {
    "highway": Scenario(
        HighwayEnvFast,
        {"simulation_frequency": 5, "vehicles_count": 10, "duration": 20, "offroad_terminal": True},
        min_mean_speed=12.0,
    ),
    "intersection": Scenario(
        SuiteIntersectionEnv,
        {"simulation_frequency": 15, "initial_vehicle_count": 5, "spawn_probability": 0.12, "offroad_terminal": True},
        goal="arrive",
    ),
    "racetrack": Scenario(RacetrackEnv, {"simulation_frequency": 15, "duration": 30}, min_mean_speed=4.0),
    "merge": Scenario(SuiteMergeEnv, {"simulation_frequency": 15}, goal="merge"),
    "roundabout": Scenario(SuiteRoundaboutEnv, {"simulation_frequency": 15}, min_mean_speed=4.0),
}

DEFAULT_SCENARIOS: tuple[str, ...] = tuple(SCENARIOS)


def suite_config(scenario: str, vehicles_observed: int = 5, policy_frequency: int = 5) -> dict[str, Any]:
    """
    The highway-env config the suite gives a scenario (action, observation, frequencies and scenario overrides).

    :param scenario: Name of a scenario in :data:`SCENARIOS`
    :param vehicles_observed: Vehicles in the observation (the ego included)
    :param policy_frequency: Decisions per simulated second
    :return: A config dict for the scenario's highway-env class
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"Unknown scenario {scenario!r}; available: {list(SCENARIOS)}")
    return {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        "observation": {
            "type": "Kinematics",
            "vehicles_count": vehicles_observed,
            "features": list(FEATURES),
            "features_range": {"x": [-50.0, 50.0], "y": [-50.0, 50.0], "vx": [-40.0, 40.0], "vy": [-40.0, 40.0]},
            "absolute": False,
            "normalize": True,
            "clip": True,
        },
        "policy_frequency": policy_frequency,
        **copy.deepcopy(SCENARIOS[scenario].config),
    }


class HighwaySuiteEnv(MultiTaskEnv):
    """
    Several highway-env scenarios as the tasks of one env: the scenario is fixed for an episode, chosen at reset
    (:class:`sb3_modec.envs.multi_task.MultiTaskEnv`).

    Tasks go round-robin over episodes (default) or are drawn with the env's seeded RNG
    (``task_sampling="random"``); ``reset(options={"task_id": i})`` forces one. Each scenario's env is built
    once and reused. ``reset(seed=s)`` reseeds the env's RNG, which seeds every scenario reset, and in round robin
    starts at task ``s % num_tasks`` (see :class:`sb3_modec.common.tasks.TaskScheduler`), so the same seed and actions
    give the same episodes and ``reset(seed=i)`` over episodes visits every scenario. See the module docstring for the
    scenarios, spaces and the success definition; ``info`` carries ``success``, ``task_id``, ``task_name`` and
    highway-env's own info (``speed``, ``crashed``, ``rewards``, ...), without ``is_success``.

    :param scenarios: Scenario names (keys of :data:`SCENARIOS`), in task order
    :param task_sampling: ``"round_robin"`` (default) or ``"random"`` task order over episodes
    :param vehicles_observed: Vehicles in the observation, the ego included (observation size ``7 * vehicles_observed``)
    :param policy_frequency: Decisions per simulated second (must divide every scenario's simulation frequency)
    :param duration: Episode time limit in simulated seconds for every scenario (``None``: each scenario's own)
    :param scenario_configs: Extra highway-env config per scenario name, applied last, e.g. ``{"highway": {"lanes_count": 4}}``
    :param render_mode: Forwarded to highway-env (``None``, ``"human"`` or ``"rgb_array"``)
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"]}

    def __init__(
        self,
        scenarios: Sequence[str] = DEFAULT_SCENARIOS,
        task_sampling: str = "round_robin",
        vehicles_observed: int = 5,
        policy_frequency: int = 5,
        duration: float | None = None,
        scenario_configs: dict[str, dict[str, Any]] | None = None,
        render_mode: str | None = None,
    ) -> None:
        names = [scenarios] if isinstance(scenarios, str) else list(scenarios)
        super().__init__(names, task_sampling, render_mode)
        unknown = [name for name in names if name not in SCENARIOS]
        if unknown:
            raise ValueError(f"Unknown scenario(s) {unknown}; available: {list(SCENARIOS)}")
        scenario_configs = scenario_configs or {}
        extra = [name for name in scenario_configs if name not in names]
        if extra:
            raise ValueError(f"scenario_configs names scenarios that are not in the suite: {extra} (suite: {names})")
        if int(vehicles_observed) < 1:
            raise ValueError(f"vehicles_observed must be >= 1, got {vehicles_observed}")

        self.scenarios = [SCENARIOS[name] for name in names]
        self.task_envs: list[AbstractEnv] = []
        for name, scenario in zip(names, self.scenarios, strict=True):
            config = suite_config(name, int(vehicles_observed), int(policy_frequency))
            if duration is not None:
                config["duration"] = duration
            config.update(copy.deepcopy(scenario_configs.get(name, {})))
            frames = config.get("simulation_frequency", 15) / config["policy_frequency"]
            if frames < 1 or frames != int(frames):
                raise ValueError(
                    f"Scenario {name!r}: simulation_frequency {config.get('simulation_frequency', 15)} is not a multiple "
                    f"of policy_frequency {config['policy_frequency']}"
                )
            self.task_envs.append(scenario.env_class(config=config, render_mode=render_mode))

        shape = (int(vehicles_observed) * len(FEATURES),)
        for name, env in zip(names, self.task_envs, strict=True):
            if env.observation_space.shape != (int(vehicles_observed), len(FEATURES)):
                raise ValueError(
                    f"Scenario {name!r} has observation shape {env.observation_space.shape}, expected "
                    f"({vehicles_observed}, {len(FEATURES)}): its observation config was overridden"
                )
            if env.action_space.shape != (2,):
                raise ValueError(
                    f"Scenario {name!r} has action shape {env.action_space.shape}, expected (2,) "
                    "(throttle and steering): its action config was overridden"
                )
        # presence is 0/1, cos_h/sin_h in [-1, 1], x/y/vx/vy normalised and clipped to [-1, 1]
        self.observation_space = spaces.Box(-1.0, 1.0, shape=shape, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._distance = 0.0

    @property
    def scenario_env(self) -> AbstractEnv:
        """The highway-env env of the current episode's scenario."""
        return self.task_envs[self.task_id]

    def _observation(self, observation: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(observation, dtype=np.float32).reshape(-1), -1.0, 1.0)

    def _info(self, info: dict[str, Any], success: bool) -> dict[str, Any]:
        info.pop("is_success", None)  # success is defined once, by SuccessInfoWrapper from info["success"]
        info["success"] = success
        return self.task_info(info)

    def _success(self, terminated: bool, truncated: bool) -> bool:
        env, scenario = self.scenario_env, self.scenarios[self.task_id]
        vehicle = env.vehicle
        if not (terminated or truncated) or vehicle.crashed or not vehicle.on_road:
            return False
        if scenario.goal == "arrive":
            return bool(env.has_arrived(vehicle))
        if scenario.goal == "merge":
            return bool(vehicle.position[0] > MERGE_END_X)
        mean_speed = self._distance / max(env.time, 1e-9)
        return bool(truncated and env.time >= env.config["duration"] and mean_speed >= scenario.min_mean_speed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        self.start_episode(seed, options)
        observation, info = self.scenario_env.reset(seed=int(self.np_random.integers(2**31 - 1)))
        self._distance = 0.0
        return self._observation(observation), self._info(dict(info), False)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.check_can_step()
        env = self.scenario_env
        observation, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
        terminated, truncated = bool(terminated), bool(truncated)
        # forward speed held over the step (speed is signed along the heading: reversing counts negative)
        self._distance += float(env.vehicle.speed) / env.config["policy_frequency"]
        self.end_step(terminated, truncated)
        success = self._success(terminated, truncated)
        return self._observation(observation), float(reward), terminated, truncated, self._info(dict(info), success)


class HighwayScenarioEnv(HighwaySuiteEnv):
    """
    One scenario of the driving suite, with the suite's spaces and success definition (``num_tasks == 1``).

    :param scenario: Scenario name (a key of :data:`SCENARIOS`)
    :param kwargs: Passed to :class:`HighwaySuiteEnv` (``duration``, ``vehicles_observed``, ...)
    """

    def __init__(self, scenario: str = "highway", **kwargs: Any) -> None:
        super().__init__(**single_task_arguments("HighwayScenarioEnv", "scenarios", scenario, kwargs))

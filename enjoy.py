"""Replay a model trained by ``train.py`` with rl-zoo3's ``enjoy`` (MoDeC or another of the package's algorithms).

``python enjoy.py --algo modec --env sb3_modec/ToyReach-v0 -f logs/`` (every flag of rl-zoo's enjoy works:
``-n`` env steps to run, ``--exp-id`` which run, ``--load-best``, ...).

rl-zoo builds the env from the hyperparameters saved with the run (``logs/<algo>/<env>_<id>/<env>/config.yml``,
wrappers included), so no ``-conf`` is needed, and it prints the success rate of the episodes it ran from their
final ``info["is_success"]`` (set by :class:`sb3_modec.common.wrappers.SuccessInfoWrapper`). rl-zoo renders with
``render_mode="human"`` unless ``--no-render`` is given; for an env that has no human rendering (the toy env)
this script adds ``--no-render``.

rl-zoo's enjoy loads its own off-policy algorithms (by name: sac, td3, ...) with ``buffer_size=1``, as replaying
needs no replay memory; the package's algorithms are SAC-based but not on that list, so this script gives their
``load`` the same default (:func:`replay_only`); otherwise loading a model would allocate its whole training buffer
(1e6 transitions of the Dict observation by default).
"""

import sys
from typing import Any

import gymnasium as gym
import rl_zoo3
from gymnasium.envs.registration import load_env_creator
from rl_zoo3.enjoy import enjoy
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_modec.zoo import ZOO_ALGORITHMS, register_in_zoo


def replay_only(algorithm_class: type[OffPolicyAlgorithm]) -> type[OffPolicyAlgorithm]:
    """
    The algorithm class with a ``load`` that builds a one-transition replay buffer unless told otherwise.

    :param algorithm_class: An off-policy algorithm class
    """

    class ReplayOnly(algorithm_class):  # type: ignore[valid-type, misc]
        @classmethod
        def load(cls, path: Any, *args: Any, **kwargs: Any) -> OffPolicyAlgorithm:
            kwargs.setdefault("buffer_size", 1)
            return algorithm_class.load(path, *args, **kwargs)

    ReplayOnly.__name__ = ReplayOnly.__qualname__ = algorithm_class.__name__
    return ReplayOnly


def renders_for_humans(env_id: str) -> bool:
    """Whether a registered env lists ``"human"`` in its render modes (True if that cannot be told)."""
    try:
        entry_point = gym.spec(env_id).entry_point
        creator = load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
    except Exception:  # an unknown id or a missing extra: rl-zoo reports it itself
        return True
    return "human" in getattr(creator, "metadata", {}).get("render_modes", ["human"])


def default_render(argv: list[str]) -> list[str]:
    """Add ``--no-render`` when the env given with ``--env`` cannot render for humans."""
    if "--no-render" in argv or "--env" not in argv or argv.index("--env") + 1 >= len(argv):
        return argv
    env_id = argv[argv.index("--env") + 1]
    if renders_for_humans(env_id):
        return argv
    print(f"{env_id} has no human rendering: replaying with --no-render")
    return [*argv, "--no-render"]


if __name__ == "__main__":
    register_in_zoo()
    for name in ZOO_ALGORITHMS:
        if issubclass(rl_zoo3.ALGOS[name], OffPolicyAlgorithm):
            rl_zoo3.ALGOS[name] = replay_only(rl_zoo3.ALGOS[name])
    sys.argv = default_render(sys.argv)
    enjoy()

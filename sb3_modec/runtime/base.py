"""What every runtime of the package shares: one observation in, one deterministic action out (numpy + onnxruntime).

A runtime loads an exported folder (:mod:`sb3_modec.runtime.manifest`) and runs its method's deployed batch-1 pass:
its configuration choice (MoDeC's pi_ms, a baseline's gate, control nodes or path gates), then only the chosen
configuration's graph. Its sessions read the step's inputs from, and write the action to, buffers allocated once
(:class:`~sb3_modec.runtime.sessions.BoundSession`), which this base holds.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Union

import numpy as np
import onnxruntime as ort

from sb3_modec.runtime.sessions import ort_value, session_options


def check_budget(k: int, num_budgets: int) -> int:
    """A module budget K as an int, with a ``ValueError`` unless it lies in 1..N (``num_budgets``)."""
    if not 1 <= int(k) <= num_budgets:
        raise ValueError(f"the module budget K must be in 1..{num_budgets}, got {k}")
    return int(k)


def check_module_mask(mask: np.ndarray, total_modules: int) -> np.ndarray:
    """
    A module mask as an (N,) bool array, with a ``ValueError`` for a wrong shape, non-0/1 entries or no module.

    :param mask: The mask (bool, or numbers 0 / 1)
    :param total_modules: N
    """
    mask = np.asarray(mask)
    if mask.shape != (total_modules,):
        raise ValueError(f"a module mask must have shape ({total_modules},), got {mask.shape}")
    if mask.dtype != bool:  # the deployed pass's own masks are bool: no value check needed
        if not np.all((mask == 0) | (mask == 1)):
            raise ValueError("module mask entries must be 0 or 1")
        mask = mask.astype(bool)
    if not mask.any():
        raise ValueError("the module mask selects no module: K must be at least 1")
    return mask


def observation_k(observation: dict[str, np.ndarray]) -> int:
    """The module budget K of the package's Dict observation (``observation["budget"][0]``)."""
    return round(float(np.asarray(observation["budget"]).reshape(-1)[0]))


class StepRuntime(ABC):
    """
    The deployed pass of one exported model on one observation.

    Not thread-safe: the sessions share input and output buffers (one runtime per control thread).

    :param folder: The exported folder
    :param manifest: Its manifest, read and checked by the subclass
    :param threads: ONNX Runtime intra-op threads (1: the deployment setting, and the fastest at batch 1)
    """

    def __init__(self, folder: Union[str, Path], manifest: dict, threads: int = 1) -> None:
        session_options(threads)  # validates threads
        self.folder = Path(folder)
        self.manifest = manifest
        self.threads = threads
        self.observation_dim = int(manifest["observation_dim"])
        self.num_tasks = int(manifest["num_tasks"])
        self.action_dim = int(manifest["action_dim"])
        #: Calls that found no session for their configuration and ran a generic (dense) graph, as slow
        #: as the full net (stays 0 in a runtime with a session for every configuration, as DS-Net's and RL-AA's)
        self.misses = 0
        #: Calls whose configuration was bound to its session at that call, the binding's cost in that call only
        #: (a masked actor's new mask of a pattern with a session; stays 0 in the other runtimes)
        self.late_bindings = 0
        self._keep_alive: list[ort.OrtValue] = []  # values ONNX Runtime reads in place must outlive the sessions
        self._observation_buffer = np.zeros((1, self.observation_dim), np.float32)
        self._task_buffer = np.zeros((1, self.num_tasks), np.float32)
        self._action_buffer = np.zeros((1, self.action_dim), np.float32)
        #: The buffers as the sessions bind them: inputs ``observation`` and ``task``, output ``action``
        self._inputs_bound = {"observation": self._value(self._observation_buffer), "task": self._value(self._task_buffer)}
        self._action_bound = {"action": self._value(self._action_buffer)}

    def _value(self, array: np.ndarray) -> ort.OrtValue:
        return ort_value(array, self._keep_alive)

    def _write_inputs(self, observation: np.ndarray, task: np.ndarray) -> None:
        """
        Check one step's inputs and copy them into the bound buffers (as float32), which every session and selector
        of the step then reads: one check and one copy per step (at batch 1 each numpy call is a sizeable share of a
        small net's pass).

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot (any shape with ``num_tasks`` values)
        """
        observation, task = np.asarray(observation), np.asarray(task)
        if observation.size != self.observation_dim or task.size != self.num_tasks:
            raise ValueError(
                f"expected one observation of {self.observation_dim} values and a task one-hot of {self.num_tasks}, "
                f"got {observation.size} and {task.size}"
            )
        self._observation_buffer[0] = observation.reshape(-1)
        self._task_buffer[0] = task.reshape(-1)

    @abstractmethod
    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """
        The deployed pass on one state: the configuration choice for the module budget K, then that configuration.

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: The module budget K of the observation, 1..N
        :return: the deterministic action in the env's bounds, what ``model.predict(obs, deterministic=True)`` returns
        """

    def prepare_missed(self) -> int:
        """
        Build the sessions of the configurations whose calls ran the generic graph (:attr:`misses`), as a deployment
        does between episodes; later calls of them run their own session.

        :return: how many were built (0 here: a runtime with a session for every configuration misses none)
        """
        return 0

    def predict(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """:meth:`act` on the package's Dict observation, K read from ``observation["budget"][0]``."""
        return self.act(observation["observation"], observation["task"], observation_k(observation))

"""
The deployment runtime of the one-model baselines (DS-Net, RL-AA): the gate, then the chosen configuration's graph.

One step is two ONNX Runtime calls (MoDeC's is its selector, in numpy by default, measured within noise of its ONNX
graph, then one actor session):

* the **gate** (``gate.onnx``, :func:`~sb3_modec.runtime.baseline_graphs.gate_graph`): DS-Net's width gate or
  RL-AA's high-level policy on ``(state, task, K / N)``; the configurations over the budget K are masked out and the
  argmax taken, exactly :meth:`sb3_modec.nets.budget_gate.BudgetGate.select` with ``deterministic=True`` (what
  ``predict(obs, deterministic=True)`` runs with the policy's default selector ``"gate"``);
* the **configuration** (``configuration_<i>.onnx``, :func:`~sb3_modec.runtime.baseline_graphs.mlp_actor_graph`):
  only that configuration's computation, DS-Net's MLP at the chosen width (its weights sliced once at export: a
  graph per width holds its own slice, so no weights are gathered at run time: about 3.2x the full net's weights
  for the 8 default widths, each about ratio^2 of them) or RL-AA's chosen actor, then the
  deterministic action head (the mean's rows of the output layer only; the log std does not act).

Every session is built and run when the runtime loads (C + 1 sessions, C configurations), bound once to the step's
buffers like MoDeC's (:class:`~sb3_modec.runtime.sessions.BoundSession`). Written by ``python -m sb3_modec export``
(:mod:`sb3_modec.runtime.baseline_export`); numpy and onnxruntime only.
"""

from __future__ import annotations

from abc import abstractmethod
from pathlib import Path
from typing import ClassVar, Union

import numpy as np

from sb3_modec.runtime.base import StepRuntime, check_budget
from sb3_modec.runtime.manifest import check_contents, read_manifest
from sb3_modec.runtime.sessions import BoundSession, session_options

GATE_FILE = "gate.onnx"
#: Prefix of the gate's layers in the folder's weights file (``gate0.w`` ...), which the compiled backend reads
#: (:mod:`sb3_modec.runtime.compiled_baselines`; the graphs embed their own weights)
GATE_PREFIX = "gate"
REQUIRED_KEYS = ("observation_dim", "num_tasks", "action_dim", "num_budgets", "configurations")


def configuration_file(index: int) -> str:
    """File name of configuration ``index``'s graph."""
    return f"configuration_{int(index)}.onnx"


def configuration_prefix(index: int) -> str:
    """Prefix of configuration ``index``'s layers in the weights file (``configuration0.0.w`` ...)."""
    return f"configuration{int(index)}."


class BudgetedStepRuntime(StepRuntime):
    """
    The deployed pass of a DS-Net or RL-AA export on either backend (:class:`BudgetedRuntime`,
    :class:`~sb3_modec.runtime.compiled_baselines.CompiledBudgetedRuntime`): the gate's configuration within K, then
    that configuration.

    A subclass sets ``num_budgets`` (N) and provides :attr:`num_configurations` and, for the inputs in the step's
    buffers, :meth:`_choose` and :meth:`_run_configuration`.
    """

    num_budgets: int

    @property
    @abstractmethod
    def num_configurations(self) -> int:
        """Number of configurations C (0: the cheapest)."""

    @abstractmethod
    def _choose(self, k: int) -> int:
        """The gate's configuration for a module budget K (checked here)."""

    @abstractmethod
    def _run_configuration(self, index: int) -> np.ndarray:
        """A checked configuration index's deterministic action."""

    def choose(self, observation: np.ndarray, task: np.ndarray, k: int) -> int:
        """
        The configuration the gate picks for one state within the module budget K (``policy.configuration(obs)``).

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: The module budget, 1..N
        """
        self._write_inputs(observation, task)
        return self._choose(k)

    def run_configuration(self, observation: np.ndarray, task: np.ndarray, index: int) -> np.ndarray:
        """
        One configuration's deterministic action, whatever the gate would pick.

        :param index: Configuration index, 0..C - 1
        """
        if not 0 <= int(index) < self.num_configurations:
            raise ValueError(f"configuration index must be in 0..{self.num_configurations - 1}, got {index}")
        self._write_inputs(observation, task)
        return self._run_configuration(int(index))


class BudgetedRuntime(BudgetedStepRuntime):
    """
    Batch-1 deployed pass of an exported DS-Net or RL-AA policy: the gate's configuration within K, then its graph.

    :param folder: Folder written by ``python -m sb3_modec export``
    :param threads: ONNX Runtime intra-op threads
    :param prepack: Let ONNX Runtime pack the ``Gemm`` weights (off by default, as for MoDeC's runtime)
    """

    methods: ClassVar[tuple[str, ...]] = ("dsnet", "rlaa")

    def __init__(self, folder: Union[str, Path], threads: int = 1, prepack: bool = False) -> None:
        manifest = read_manifest(folder, self.methods)
        check_contents(folder, manifest, REQUIRED_KEYS, [GATE_FILE, *manifest.get("configurations", [])])
        super().__init__(folder, manifest, threads)
        self.method = str(manifest["method"])
        #: N: the largest module budget K
        self.num_budgets = int(manifest["num_budgets"])
        self._k_buffer = np.ones(1, np.int64)
        self._choice_buffer = np.zeros(1, np.int64)
        self._gate = BoundSession(
            self.folder / GATE_FILE,
            session_options(threads, prepack),
            {**self._inputs_bound, "k": self._value(self._k_buffer)},
            {"configuration": self._value(self._choice_buffer)},
        )
        self._configurations = [
            BoundSession(self.folder / name, session_options(threads, prepack), self._inputs_bound, self._action_bound)
            for name in manifest["configurations"]
        ]

    @property
    def num_configurations(self) -> int:
        """Number of configurations C (0: the cheapest)."""
        return len(self._configurations)

    def _choose(self, k: int) -> int:
        """The gate's configuration for the inputs already in the buffers."""
        self._k_buffer[0] = check_budget(k, self.num_budgets)
        self._gate.run()
        return int(self._choice_buffer[0])

    def _run_configuration(self, index: int) -> np.ndarray:
        self._configurations[index].run()
        return self._action_buffer[0].copy()

    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """The deployed pass: the gate's configuration within K, then only that configuration (see the base class)."""
        self._write_inputs(observation, task)
        self._configurations[self._choose(k)].run()
        return self._action_buffer[0].copy()

    def __repr__(self) -> str:
        return f"BudgetedRuntime({str(self.folder)!r}, {self.method}, {self.num_configurations} configurations)"

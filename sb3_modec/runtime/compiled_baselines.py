"""
The compiled backend for the four baselines, and :func:`load_compiled_runtime` for any export (the ``jit`` extra).

Each runtime loads the folder ``python -m sb3_modec export`` writes for its method, the same one the ONNX Runtime
backend loads (:mod:`sb3_modec.runtime.budgeted`, :mod:`~sb3_modec.runtime.d2nn`, :mod:`~sb3_modec.runtime.drnet`),
and reads only its ``manifest.json`` and ``weights.bin``. A step is one compiled call
(:mod:`sb3_modec.runtime.compiled_baseline_pass`): the method's configuration choice and only the chosen
configuration's products, as MoDeC's :class:`~sb3_modec.runtime.compiled.CompiledRuntime` runs pi_ms and the
selected modules. Why: a comparison on the host must time every method on the same kind of runtime, and the compiled
backend is the host's deployment runtime (``host:jit``, :class:`~sb3_modec.devices.RuntimeHostDevice`); on ONNX
Runtime each graph node costs its dispatch, which weighs on the soft-modular and cell graphs (tens of nodes) far more
than on the baselines' MLPs (a few ``Gemm``).

Nothing is prepared or missed: every configuration runs at once (:attr:`misses` and :attr:`late_bindings` stay 0).
The functions are compiled (or read from numba's cache) and run once when a runtime loads. A folder exported before
the weights file held the baselines' choice networks (DS-Net's and RL-AA's layers, D2NN's control nodes) gets a
``ValueError`` asking for a new export.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar, Union

import numpy as np

from sb3_modec.runtime import compiled_baseline_pass as kernels
from sb3_modec.runtime.base import StepRuntime, check_budget
from sb3_modec.runtime.budgeted import GATE_PREFIX, REQUIRED_KEYS, BudgetedStepRuntime, configuration_prefix
from sb3_modec.runtime.compiled import CompiledRuntime, load_soft_modular, unit_bounds
from sb3_modec.runtime.compiled_pass import mlp_entries, scratch_size, table_entry
from sb3_modec.runtime.d2nn import CONTROL_NODES_PREFIX
from sb3_modec.runtime.drnet import REQUIRED_KEYS as DRNET_KEYS
from sb3_modec.runtime.drnet import DRNetStepRuntime
from sb3_modec.runtime.manifest import check_contents, manifest_method, read_manifest
from sb3_modec.runtime.masked_actor import WEIGHTS_FILE


def _check_weights(folder: Path, manifest: dict, keys: tuple[str, ...]) -> None:
    """A ``ValueError`` where the manifest lacks a key or the weights file (asking for a new export)."""
    if "weights" not in manifest:
        raise ValueError(f"{folder} holds no weights file for the compiled backend: export the model again")
    check_contents(folder, manifest, keys, [WEIGHTS_FILE])


def _layers_entries(folder: Path, weights: dict, prefix: str) -> list[list[int]]:
    """An MLP's table entries, with a clear error where the weights file lacks it."""
    entries = mlp_entries(weights, prefix)
    if not entries:
        raise ValueError(f"{folder}: the weights hold no {prefix}0.w layers: export the model again")
    return entries


def _baseline_dims(runtime: StepRuntime, flat: np.ndarray, table: np.ndarray) -> np.ndarray:
    """The ``dims`` entries every baseline kernel reads: the step's sizes, N and whether the bounds are [-1, 1]."""
    dims = np.zeros(kernels.NUM_BASELINE_DIMS, np.int64)
    dims[[kernels.B_OBSERVATION, kernels.B_TASKS, kernels.B_BUDGETS]] = (
        runtime.observation_dim,
        runtime.num_tasks,
        int(runtime.manifest["num_budgets"]),
    )
    dims[kernels.B_UNIT_BOUNDS] = unit_bounds(flat, table, kernels.BOUNDS)
    return dims


class CompiledBudgetedRuntime(BudgetedStepRuntime):
    """
    Batch-1 deployed pass of an exported DS-Net or RL-AA policy on compiled functions: the gate's configuration
    within K, then only that configuration (the numbers of :class:`~sb3_modec.runtime.BudgetedRuntime`).

    Not thread-safe: the calls share their work space (one runtime per control thread).

    :param folder: Folder written by ``python -m sb3_modec export``
    """

    methods: ClassVar[tuple[str, ...]] = ("dsnet", "rlaa")

    def __init__(self, folder: Union[str, Path]) -> None:
        folder = Path(folder)
        manifest = read_manifest(folder, self.methods)
        _check_weights(folder, manifest, (*REQUIRED_KEYS, "feasible"))
        super().__init__(folder, manifest, threads=1)
        self._flat = np.fromfile(folder / WEIGHTS_FILE, dtype=np.float32)
        self.method = str(manifest["method"])
        #: N: the largest module budget K
        self.num_budgets = int(manifest["num_budgets"])
        weights = manifest["weights"]
        rows = [table_entry(weights, "low"), table_entry(weights, "high")]
        layout = []
        prefixes = [GATE_PREFIX] + [configuration_prefix(index) for index in range(len(manifest["configurations"]))]
        for prefix in prefixes:
            entries = _layers_entries(folder, weights, prefix)
            layout.append([len(rows), len(entries) // 2])
            rows += entries
        self._table = np.asarray(rows, dtype=np.int64)
        self._layout = np.asarray(layout, dtype=np.int64)
        self._feasible = np.asarray(manifest["feasible"], dtype=bool)
        if self._feasible.shape != (self.num_budgets, len(prefixes) - 1):
            raise ValueError(
                f"{folder}: the manifest's feasible table has shape {self._feasible.shape}, expected "
                f"({self.num_budgets}, {len(prefixes) - 1})"
            )
        dims = _baseline_dims(self, self._flat, self._table)
        inputs = np.zeros(self.observation_dim + self.num_tasks + 1, np.float32)
        work = np.zeros(2 * int(self._table[:, 1:].max()), np.float32)
        # every kernel's arguments before the step's (the weights, their table and layout) and after it (work spaces)
        self._weights = (self._flat, self._table, dims, self._layout, self._feasible)
        self._step = (self._observation_buffer, self._task_buffer)
        self._work = (inputs, work)
        # compile (or load from numba's cache) and run every function once: no step of an episode pays for it
        self._choose(self.num_budgets)
        self._run_configuration(0)
        self.act(self._observation_buffer, self._task_buffer, self.num_budgets)

    @property
    def num_configurations(self) -> int:
        """Number of configurations C (0: the cheapest)."""
        return int(self._layout.shape[0] - 1)

    def _choose(self, k: int) -> int:
        return int(kernels.gate_choice(*self._weights, *self._step, check_budget(k, self.num_budgets), *self._work))

    def _run_configuration(self, index: int) -> np.ndarray:
        flat, table, dims, layout, _ = self._weights
        kernels.configuration_action(flat, table, dims, layout, index, *self._step, *self._work, self._action_buffer)
        return self._action_buffer[0].copy()

    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """The deployed pass: the gate's configuration within K, then only that configuration (one compiled call)."""
        self._write_inputs(observation, task)
        k = check_budget(k, self.num_budgets)
        kernels.budgeted_pass(*self._weights, *self._step, k, *self._work, self._action_buffer)
        return self._action_buffer[0].copy()

    def __repr__(self) -> str:
        return f"CompiledBudgetedRuntime({str(self.folder)!r}, {self.method}, {self.num_configurations} configurations)"


class CompiledD2NNRuntime(StepRuntime):
    """
    Batch-1 deployed pass of an exported D2NN policy on compiled functions: the control nodes' mask, then only its
    modules of the soft-modular actor (the numbers of :class:`~sb3_modec.runtime.D2NNRuntime`). The model serves one
    condition (``target_budget``): the module budget K of an observation is only checked.

    :param folder: Folder written by ``python -m sb3_modec export``
    """

    methods: ClassVar[tuple[str, ...]] = ("d2nn",)

    def __init__(self, folder: Union[str, Path]) -> None:
        folder = Path(folder)
        manifest = read_manifest(folder, self.methods)
        keys = ("observation_dim", "num_tasks", "action_dim", "num_layers", "num_modules", "num_budgets", "target_budget")
        _check_weights(folder, manifest, keys)
        super().__init__(folder, manifest, threads=1)
        self.num_budgets = int(manifest["num_budgets"])
        self.target_budget = int(manifest["target_budget"])
        self.num_layers, self.num_modules = int(manifest["num_layers"]), int(manifest["num_modules"])
        self.total_modules = self.num_layers * self.num_modules
        self._flat, self._table, self._dims = load_soft_modular(folder, manifest, (CONTROL_NODES_PREFIX,))
        self._scratch = np.zeros(scratch_size(self._dims), np.float32)
        inputs = np.zeros((1, self.observation_dim + self.num_tasks), np.float32)
        work = np.zeros(2 * int(self._table[:, 1:].max()), np.float32)
        self._mask = np.zeros(self.total_modules, dtype=bool)
        # the control nodes' arguments (both kernels start with them)
        self._control_args = (self._flat, self._table, self._dims, self._observation_buffer, self._task_buffer, inputs, work)
        self._control()  # compile (or load from numba's cache) and run every function once
        self.act(self._observation_buffer, self._task_buffer, self.num_budgets)

    def _control(self) -> np.ndarray:
        kernels.control_mask(*self._control_args, self._mask)
        return self._mask.copy()

    def choose(self, observation: np.ndarray, task: np.ndarray) -> np.ndarray:
        """The (N,) bool mask the control nodes keep for one state (``policy.configuration(obs)``)."""
        self._write_inputs(observation, task)
        return self._control()

    def prepare_state(self, observation: np.ndarray, task: np.ndarray) -> int:
        """Nothing to build for any state's mask (the ONNX backend's signature): 0."""
        return 0

    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """The deployed pass: the control nodes' mask, then only its modules (one compiled call; K is only checked)."""
        check_budget(k, self.num_budgets)
        self._write_inputs(observation, task)
        kernels.d2nn_pass(*self._control_args, self._mask, self._scratch, self._action_buffer)
        return self._action_buffer[0].copy()

    def __repr__(self) -> str:
        return (
            f"CompiledD2NNRuntime({str(self.folder)!r}, target_budget={self.target_budget}, {self.num_layers} x "
            f"{self.num_modules} modules)"
        )


class CompiledDRNetRuntime(DRNetStepRuntime):
    """
    Batch-1 deployed pass of an exported DRNet policy on compiled functions: cell by cell, the gates on the cell's
    input, then only the used edges and active nodes (the numbers of :class:`~sb3_modec.runtime.DRNetRuntime`). The
    model's condition (``target_budget``) is fixed, the module budget K of an observation only checked.

    :param folder: Folder written by ``python -m sb3_modec export``
    """

    methods: ClassVar[tuple[str, ...]] = ("drnet",)

    def __init__(self, folder: Union[str, Path]) -> None:
        folder = Path(folder)
        manifest = read_manifest(folder, self.methods)
        _check_weights(folder, manifest, tuple(key for key in DRNET_KEYS if key not in ("templates", "sessions")))
        super().__init__(folder, manifest, threads=1)
        self._flat = np.fromfile(folder / WEIGHTS_FILE, dtype=np.float32)
        num_nodes, gate_layers = max(self.edge_targets) + 1, self.gate_layers
        weights = manifest["weights"]
        rows = [table_entry(weights, name) for name in ("low", "high", "stem.w", "stem.b", "mu.w", "mu.b")]
        for cell in range(self.num_cells):
            gates = _layers_entries(folder, weights, f"cell{cell}.gate")
            if len(gates) != 2 * gate_layers:
                raise ValueError(f"{folder}: cell {cell}'s gate has {len(gates) // 2} layers, the manifest says {gate_layers}")
            rows += gates
            for node in range(num_nodes):
                rows += [table_entry(weights, f"cell{cell}.node.w", node), table_entry(weights, f"cell{cell}.node.b", node)]
        self._table = np.asarray(rows, dtype=np.int64)
        self._edges = np.asarray([self.edge_sources, self.edge_targets], dtype=np.int64)
        width = int(manifest["node_width"])
        dims = _baseline_dims(self, self._flat, self._table)
        dims[[kernels.D_CELLS, kernels.D_NODES, kernels.D_WIDTH, kernels.D_GATE_LAYERS]] = (
            self.num_cells,
            num_nodes,
            width,
            gate_layers,
        )
        self._dims = dims
        self._inputs = np.zeros((1, self.observation_dim + self.num_tasks), np.float32)
        self._work = np.zeros(2 * int(self._table[:, 1:].max()), np.float32)
        self._scratch = np.zeros((num_nodes + 3) * width, np.float32)
        self._gates = np.zeros((self.num_cells, self.num_edges), dtype=bool)
        self._run()  # compile (or load from numba's cache) and run the pass once

    def _run(self) -> None:
        kernels.drnet_pass(
            self._flat,
            self._table,
            self._dims,
            self._edges,
            self._observation_buffer,
            self._task_buffer,
            self._inputs,
            self._work,
            self._scratch,
            self._gates,
            self._action_buffer,
        )

    def prepare_state(self, observation: np.ndarray, task: np.ndarray) -> int:
        """Nothing to build for any state's paths (the ONNX backend's signature): 0."""
        return 0

    def __repr__(self) -> str:
        return f"CompiledDRNetRuntime({str(self.folder)!r}, target_budget={self.target_budget}, {self.num_cells} cells)"


#: The compiled runtime class of each method, by the manifest's ``method``
COMPILED_RUNTIMES: dict[str, type[StepRuntime]] = {
    "modec": CompiledRuntime,
    "dsnet": CompiledBudgetedRuntime,
    "rlaa": CompiledBudgetedRuntime,
    "d2nn": CompiledD2NNRuntime,
    "drnet": CompiledDRNetRuntime,
}


def load_compiled_runtime(folder: Union[str, Path]) -> StepRuntime:
    """
    The compiled backend of an exported folder, picked by its manifest's method (as
    :func:`~sb3_modec.runtime.load_runtime` picks the ONNX Runtime one).

    :param folder: Folder written by ``python -m sb3_modec export`` (its manifest names one of
        :data:`~sb3_modec.runtime.manifest.METHODS`, each of which has a key here)
    """
    return COMPILED_RUNTIMES[manifest_method(read_manifest(folder))](folder)  # type: ignore[call-arg]

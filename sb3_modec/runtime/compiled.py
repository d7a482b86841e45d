"""
The deployment runtime's compiled backend: MoDeC's deployed pass as numba-compiled functions (the ``jit`` extra:
numba, and scipy for the BLAS calls numba makes).

It loads the same folder as :class:`~sb3_modec.runtime.ModularRuntime` (``python -m sb3_modec export``) and reads only
its ``manifest.json`` and ``weights.bin``: a step is pi_ms's scores and top-K, then the actor on that mask, each one
compiled call (:mod:`sb3_modec.runtime.compiled_pass`) on the weights file as it lies. Why a second backend, and
the measurements behind it (``benchmarks/latency_vs_k.py``, ``docs/results/latency_vs_k.md``):

* On ONNX Runtime every node of a template graph costs its dispatch (more when the machine's caches are cold), and
  the routing network alone is a chain of small nodes, so the pass at small K costs far more than its products; and
  a ``Gemm`` on weights it may not pack (they are bound per mask, shared by every template) runs slower than a BLAS
  ``sgemv`` on wide modules.
* Compiled, the module products are ``sgemv`` calls on the weights in place and nothing between them dispatches:
  the latency follows the selected modules' products, and any mask runs at the speed of its module count, with no
  session to build or bind (no mask is prepared, none is missed, :attr:`misses` and :attr:`late_bindings` stay 0).
* The functions are compiled when the runtime loads (seconds the first time, then read from numba's on-disk
  cache) and run once there, so no step of an episode pays for it.

BLAS threads follow the BLAS library's own setting (``OPENBLAS_NUM_THREADS``; 1 is the deployment setting at
batch 1, as the ONNX Runtime backend's one intra-op thread).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Union

import numpy as np

from sb3_modec.runtime import compiled_pass as kernels
from sb3_modec.runtime.base import check_module_mask
from sb3_modec.runtime.masked_actor import WEIGHTS_FILE
from sb3_modec.runtime.runtime import MoDeCStepRuntime, layer_count, load_manifest


def unit_bounds(flat: np.ndarray, table: np.ndarray, bounds: int) -> int:
    """1 where the action bounds at table entries ``bounds`` (low) and ``bounds + 1`` (high) are [-1, 1], else 0."""
    low, high = (flat[table[index, 0] : table[index, 0] + table[index, 2]] for index in (bounds, bounds + 1))
    return int(bool(np.all(low == -1.0) and np.all(high == 1.0)))


def load_soft_modular(folder: Path, manifest: dict, prefixes: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The weights file, its table and the ``dims`` entries of a soft-modular actor's export (MoDeC's, D2NN's), with
    the MLPs of ``prefixes`` after the modules (the first one's layers in ``SELECTOR_LAYERS``, the second's in
    ``ITERATIVE_LAYERS``).

    :return: ``(flat, table, dims)`` for :mod:`sb3_modec.runtime.compiled_pass`'s kernels
    """
    layers = [layer_count(manifest, prefix) for prefix in prefixes]
    if layers[0] == 0:
        raise ValueError(f"{folder}: the weights hold no {prefixes[0]}0.w layers: export the model again")
    weights = manifest["weights"]
    num_layers, num_modules = int(manifest["num_layers"]), int(manifest["num_modules"])
    flat = np.fromfile(folder / WEIGHTS_FILE, dtype=np.float32)
    table = kernels.weight_table(weights, num_layers, num_modules, prefixes)
    dims = np.zeros(kernels.NUM_DIMS, np.int64)
    dims[[kernels.LAYERS, kernels.MODULES, kernels.WIDTH, kernels.ROUTING]] = (
        num_layers,
        num_modules,
        int(weights["mod0.w"][1][1]),
        int(weights["rh.w"][1][1]),
    )
    dims[[kernels.OBSERVATION, kernels.TASKS, kernels.ACTIONS]] = (
        int(manifest["observation_dim"]),
        int(manifest["num_tasks"]),
        int(manifest["action_dim"]),
    )
    dims[[kernels.SELECTOR_LAYERS, kernels.ITERATIVE_LAYERS]] = (layers[0], layers[1] if len(layers) > 1 else 0)
    dims[kernels.UNIT_BOUNDS] = unit_bounds(flat, table, kernels.LOW)
    return flat, table, dims


class CompiledRuntime(MoDeCStepRuntime):
    """
    Batch-1 deployed pass of an exported MoDeC policy on numba-compiled functions: pi_ms's top-K mask (or pi_ims's
    greedy one), then only the selected modules.

    Not thread-safe: the calls share their work space (one runtime per control thread).

    :param folder: Folder written by ``python -m sb3_modec export``
    """

    def __init__(self, folder: Union[str, Path]) -> None:
        manifest = load_manifest(folder)
        super().__init__(folder, manifest, threads=1)
        self.num_layers = int(manifest["num_layers"])
        self.num_modules = int(manifest["num_modules"])
        self.total_modules = self.num_layers * self.num_modules
        iterative = layer_count(manifest, "ims")
        prefixes = ("sel", "ims") if iterative else ("sel",)
        self._flat, self._table, self._dims = load_soft_modular(self.folder, manifest, prefixes)
        self._scratch = np.zeros(kernels.scratch_size(self._dims), np.float32)
        self._selector_work = np.zeros(2 * kernels.selector_widest(self._table, self._dims), np.float32)
        selector_inputs = self.observation_dim + self.num_tasks + 1
        self._ms_inputs = np.zeros((1, selector_inputs), np.float32)
        self._ims_inputs = np.zeros((1, selector_inputs + self.total_modules), np.float32)
        self._mask = np.zeros(self.total_modules, dtype=bool)
        self._has_iterative = iterative > 0
        # compile (or load from numba's cache) and run every function once: no step of an episode pays for it
        self._run_actor(self._select(self.total_modules))
        if self._has_iterative:
            self._run_actor(self._select_iterative(1))

    def check_mask(self, mask: np.ndarray) -> np.ndarray:
        """A mask as an (N,) bool array, with a ``ValueError`` for a wrong shape, non-0/1 entries or no module."""
        return check_module_mask(mask, self.total_modules)

    def prepare(self, masks: Iterable[np.ndarray], skip_missing: bool = False) -> int:
        """
        Check masks as the ONNX backend's ``prepare`` does; there is nothing to build (any mask runs at once).

        :param masks: (N,) 0/1 masks
        :param skip_missing: Accepted for the ONNX backend's signature (no mask lacks anything here)
        :return: 0, the number of masks bound (the evaluation and calibration call it on either backend)
        """
        for mask in masks:
            self.check_mask(mask)
        return 0

    def _run_actor(self, mask: np.ndarray) -> np.ndarray:
        """The actor on the inputs in the buffers and a checked (N,) bool mask."""
        kernels.actor_pass(
            self._flat,
            self._table,
            self._dims,
            self._observation_buffer,
            self._task_buffer,
            mask,
            self._scratch,
            self._action_buffer,
        )
        return self._action_buffer[0].copy()

    def run_actor(self, observation: np.ndarray, task: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """
        The actor on one mask (any mask: none has to be prepared).

        :return: the deterministic action in the env's bounds, shape (action_dim,)
        """
        mask = self.check_mask(mask)
        self._write_inputs(observation, task)
        return self._run_actor(mask)

    def full_action(self, observation: np.ndarray, task: np.ndarray) -> np.ndarray:
        """The full net's deployed pass (every module, no selector)."""
        self._write_inputs(observation, task)
        return self._run_actor(np.ones(self.total_modules, dtype=bool))

    def _select(self, k: int) -> np.ndarray:
        """pi_ms's top-K (into a mask buffer the next call reuses), for the inputs in the buffers and a checked K."""
        kernels.select_top_k(
            self._flat,
            self._table,
            self._dims,
            self._observation_buffer,
            self._task_buffer,
            k,
            self._ms_inputs,
            self._selector_work,
            self._mask,
        )
        return self._mask

    def _select_iterative(self, k: int) -> np.ndarray:
        """pi_ims's greedy mask (into the same buffer), for the inputs in the buffers and a checked K."""
        if not self._has_iterative:
            raise ValueError(f"{self.folder} holds no pi_ims weights (ims0.w ...): export the model again")
        kernels.select_iterative(
            self._flat,
            self._table,
            self._dims,
            self._observation_buffer,
            self._task_buffer,
            k,
            self._ims_inputs,
            self._selector_work,
            self._mask,
        )
        return self._mask

    def __repr__(self) -> str:
        return f"CompiledRuntime({str(self.folder)!r}, {self.num_layers} x {self.num_modules} modules)"

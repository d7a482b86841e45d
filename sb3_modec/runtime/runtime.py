"""
The deployment runtime: batch-1 inference of MoDeC's deployed pass on ONNX Runtime, with numpy and onnxruntime only.

One step is pi_ms's scores and their top-K mask, then the actor graph *specialised* for that mask, which runs only
the selected modules (see :mod:`sb3_modec.runtime.graphs`, written by ``python -m sb3_modec export``).

Design, and the measurement behind it (numbers in ``docs/results/latency_vs_k.md``):

* A graph that gathers the selected module weights by index inputs copies the weights at every call and ran
  several times slower than graphs specialised for one mask; the dense masked pass does not fall with K at all. So every
  mask runs a graph in which each selected module is one ``Gemm`` on its own weights, read in place.
* 2^N - 1 masks cannot all be held, and building a session during an episode is a stall of milliseconds. The
  exported folder holds one small *template* graph per per-layer count pattern (624 for 4 x 4) whose module slots
  and routing indices are inputs; one session per pattern runs every mask of that pattern, each mask an
  ``IOBinding`` of the session on the selected modules' weights (views of one shared copy, no copy at run time).
  A binding per mask, not a session per mask (``SessionOptions.add_initializer``, as this runtime did before):
  sessions are built when the runtime loads, for the patterns of the masks the export saw pi_ms pick on many
  states (or of any masks given), and those masks are bound and run once, so their first call during an episode is
  not slower than the next ones; a mask pi_ms did not pick on the export's states, of a pattern with a session, is
  bound at its first call (tens of microseconds, counted in :attr:`late_bindings`) instead of running the dense
  graph; and one session serving many masks stays warm in the caches (see the results page).
* A mask of a pattern without a session runs the generic graph, the dense masked pass: correct for any mask but
  as slow as the full net. Such calls are counted in :attr:`misses` and warned about once;
  :meth:`ModularRuntime.prepare` adds sessions (e.g. for the masks seen since, between episodes).
* pi_ms (a two-layer MLP of a few thousand multiply-adds) and its top-K run in numpy by default, or as the exported
  selector graph (scores and ``TopK``) with ``selector="onnx"``: the two measured within noise of each other (the
  "selector alone" lines of the results page), so the default keeps the step at one ONNX Runtime call.
* MoDeC-I's iterative selector pi_ims runs in numpy as well (:meth:`ModularRuntime.act_iterative`): K sequential
  calls of its MLP, each on the state, the task, K and the picks so far, then the greedy next pick, in buffers
  allocated once. Its cost grows with K, the cost the one-step selector pi_ms was distilled to remove (the paper's
  point), and that is what the runtime lets a board measure. Not as an ONNX graph: K session runs (or a ``Loop``) per
  step would add ONNX Runtime's per-call overhead K times. An export written before pi_ims was exported has no
  ``ims*`` weights: :meth:`ModularRuntime.act_iterative` then raises a ``ValueError`` (export again).
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Iterable
from pathlib import Path
from typing import Union

import numpy as np
import onnxruntime as ort

from sb3_modec.runtime.base import StepRuntime, check_budget
from sb3_modec.runtime.manifest import read_manifest
from sb3_modec.runtime.masked_actor import MaskedActorRuntime, check_actor_folder

SELECTOR_FILE = "selector.onnx"


def layer_count(manifest: dict, prefix: str) -> int:
    """Linear layers of an exported MLP in the manifest's weights (``<prefix>0.w``, ``<prefix>1.w``, ...)."""
    count = 0
    while f"{prefix}{count}.w" in manifest["weights"]:
        count += 1
    return count


def load_manifest(folder: Union[str, Path]) -> dict:
    """
    Read and check a MoDeC export's manifest, with a clear ``ValueError`` for a missing, foreign or corrupt one.

    :param folder: The folder written by ``python -m sb3_modec export``
    """
    manifest = read_manifest(folder, ("modec",))
    check_actor_folder(folder, manifest, [SELECTOR_FILE])
    return manifest


class MoDeCStepRuntime(StepRuntime):
    """
    The deployed pass of a MoDeC export on either backend (:class:`ModularRuntime`,
    :class:`~sb3_modec.runtime.compiled.CompiledRuntime`): pi_ms's (or pi_ims's) mask for K, then the actor on it.

    A subclass sets ``total_modules`` (N) and provides, for the inputs in the step's buffers, :meth:`_select`,
    :meth:`_select_iterative` and :meth:`_run_actor`.
    """

    total_modules: int

    @abstractmethod
    def _select(self, k: int) -> np.ndarray:
        """pi_ms's top-K, an (N,) bool mask, for a checked K."""

    @abstractmethod
    def _select_iterative(self, k: int) -> np.ndarray:
        """pi_ims's greedy mask, an (N,) bool mask, for a checked K."""

    @abstractmethod
    def _run_actor(self, mask: np.ndarray) -> np.ndarray:
        """The actor's deterministic action on an (N,) bool mask."""

    def select(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """
        pi_ms's mask: the K best-scoring modules.

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: Number of modules, 1..N
        :return: (N,) bool mask with exactly K ones
        """
        self._write_inputs(observation, task)
        return self._select(check_budget(k, self.total_modules)).copy()

    def select_iterative(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """
        pi_ims's greedy mask (MoDeC-I): K picks, each the most likely module not chosen yet given the picks so far
        (eq. 5), as ``IterativeModuleSelector.select(deterministic=True)``.

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: Number of modules, 1..N
        :return: (N,) bool mask with exactly K ones
        """
        self._write_inputs(observation, task)
        return self._select_iterative(check_budget(k, self.total_modules)).copy()

    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """
        The deployed pass: pi_ms's top-K mask, then the actor with only those modules.

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: Number of modules, 1..N (e.g. from the device adapter pi_da)
        :return: the deterministic action in the env's bounds, what ``model.predict(obs, deterministic=True)``
            returns with the ``"ms"`` selector
        """
        self._write_inputs(observation, task)
        return self._run_actor(self._select(check_budget(k, self.total_modules)))

    def act_iterative(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """
        MoDeC-I's deployed pass: pi_ims's K sequential picks, then the actor with only those modules.

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: Number of modules, 1..N
        :return: the deterministic action in the env's bounds, what ``model.predict(obs, deterministic=True)``
            returns with the ``"ims"`` selector
        """
        self._write_inputs(observation, task)
        return self._run_actor(self._select_iterative(check_budget(k, self.total_modules)))


class ModularRuntime(MaskedActorRuntime, MoDeCStepRuntime):
    """
    Batch-1 deployed pass of an exported MoDeC policy: pi_ms's top-K mask, then only the selected modules.

    Not thread-safe: the sessions share input and output buffers (one runtime per control thread).

    :param folder: Folder written by ``python -m sb3_modec export``
    :param threads: ONNX Runtime intra-op threads (1: the deployment setting, and the fastest at batch 1)
    :param masks: Masks to bind when loading: ``None`` (default) the masks the export saw pi_ms pick, or an
        iterable of (N,) 0/1 masks (``[]``: none, every call runs the generic graph until :meth:`prepare`)
    :param max_sessions: At most this many masks are bound; :meth:`prepare` beyond it raises a ``ValueError``
    :param selector: Where pi_ms's scores and top-K are computed: ``"numpy"`` (default) or ``"onnx"`` (the selector graph)
    """

    def __init__(
        self,
        folder: Union[str, Path],
        threads: int = 1,
        masks: Union[Iterable[np.ndarray], None] = None,
        max_sessions: int = 4096,
        selector: str = "numpy",
    ) -> None:
        if selector not in ("numpy", "onnx"):
            raise ValueError(f"selector must be 'numpy' or 'onnx', got {selector!r}")
        self.selector = selector
        manifest = load_manifest(folder)
        if layer_count(manifest, "sel") == 0:
            raise ValueError(f"{folder}: the weights hold no selector layers (sel0.w ...)")
        super().__init__(folder, manifest, threads, masks, max_sessions)
        # The numpy selectors' buffers: each layer's input ends with a 1 that multiplies the bias row of its
        # weights (W stacked on b), so a layer is one np.dot, then the ReLU, in place
        inputs = self.observation_dim + self.num_tasks + 1  # (state, task, K / N)
        self._ms = self._numpy_mlp(manifest, "sel", inputs)
        self._ims = self._numpy_mlp(manifest, "ims", inputs + self.total_modules) if layer_count(manifest, "ims") else None
        self._selector = ort.InferenceSession(
            str(self.folder / SELECTOR_FILE), self._options(), providers=["CPUExecutionProvider"]
        )
        observation = np.zeros((1, self.observation_dim), np.float32)
        task = np.zeros((1, self.num_tasks), np.float32)
        feed = {"observation": observation, "task": task, "k_fraction": np.ones((1, 1), np.float32)}
        self._selector.run(None, {**feed, "k": np.array([self.total_modules], np.int64)})

    def _select(self, k: int) -> np.ndarray:
        """pi_ms's top-K as an (N,) bool mask, for the inputs in the buffers and a checked K."""
        fraction = self._fraction(k)
        if self.selector == "onnx":
            feed = {
                "observation": self._observation_buffer,
                "task": self._task_buffer,
                "k_fraction": np.array([[fraction]], dtype=np.float32),
                "k": np.array([k], np.int64),
            }
            indices = self._selector.run(["indices"], feed)[0][0]
        else:  # in place, in buffers allocated once: numpy's per-call overhead is most of this MLP's time
            weights, x, hidden = self._ms
            self._write_selector_input(x, fraction)
            out = self._run_mlp(weights, x, hidden)
            indices = np.argpartition(out, self.total_modules - k)[self.total_modules - k :]
        mask = np.zeros(self.total_modules, dtype=bool)
        mask[indices] = True
        return mask

    def _fraction(self, k: int) -> np.float32:
        """The selectors' K / N input (K checked by the caller)."""
        return np.float32(k) / np.float32(self.total_modules)

    def _numpy_mlp(self, manifest: dict, prefix: str, inputs: int) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray]]:
        """An exported MLP's stacked ``[W; b]`` weights, its input buffer (``inputs`` values and the 1) and its layers'."""
        weights = [
            np.vstack([self._arrays[f"{prefix}{i}.w"], self._arrays[f"{prefix}{i}.b"][None]])
            for i in range(layer_count(manifest, prefix))
        ]
        if weights[0].shape[0] != inputs + 1:
            raise ValueError(f"{self.folder}: {prefix}0.w has {weights[0].shape[0] - 1} inputs, expected {inputs}")
        return weights, np.ones(inputs + 1, np.float32), [np.ones(weight.shape[1] + 1, np.float32) for weight in weights]

    def _write_selector_input(self, x: np.ndarray, fraction: np.float32) -> None:
        """The (state, task, K / N) head of a selector's input buffer, from the step's input buffers."""
        x[: self.observation_dim] = self._observation_buffer[0]
        x[self.observation_dim : self.observation_dim + self.num_tasks] = self._task_buffer[0]
        x[self.observation_dim + self.num_tasks] = fraction

    @staticmethod
    def _run_mlp(weights: list[np.ndarray], x: np.ndarray, hidden: list[np.ndarray]) -> np.ndarray:
        """The MLP (ReLUs between its layers) on the input buffer ``x``, in place; returns the output (a view)."""
        last = len(weights) - 1
        for index, (weight, buffer) in enumerate(zip(weights, hidden, strict=True)):
            out = buffer[:-1]
            np.dot(x, weight, out=out)
            if index < last:
                np.maximum(out, 0.0, out=out)
            x = buffer
        return out

    def _select_iterative(self, k: int) -> np.ndarray:
        """pi_ims's greedy mask, for the inputs in the buffers and a checked K."""
        if self._ims is None:
            raise ValueError(f"{self.folder} holds no pi_ims weights (ims0.w ...): export the model again")
        fraction = self._fraction(k)
        weights, x, hidden = self._ims
        self._write_selector_input(x, fraction)
        chosen = x[-1 - self.total_modules : -1]  # m_{0:i-1}, the last inputs before the bias's 1
        chosen[:] = 0.0
        for _ in range(k):
            logits = self._run_mlp(weights, x, hidden)
            pick = int(np.argmax(np.where(chosen > 0.5, -np.inf, logits)))
            chosen[pick] = 1.0
        return chosen > 0.5

    def __repr__(self) -> str:
        return (
            f"ModularRuntime({str(self.folder)!r}, {self.num_layers} x {self.num_modules} modules, "
            f"{self.prepared} bound masks on {self.patterns} pattern sessions, threads={self.threads})"
        )

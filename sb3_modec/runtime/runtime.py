"""
The deployment runtime: batch-1 inference of MoDeC's deployed pass on ONNX Runtime, with numpy and onnxruntime only.

One step is pi_ms's scores and their top-K mask, then the actor graph *specialised* for that mask, which runs only
the selected modules (see :mod:`sb3_modec.runtime.graphs`, written by ``python -m sb3_modec export``).

Design, and the measurement behind it (numbers in ``docs/results/latency_vs_k.md``):

* A graph that gathers the selected module weights by index inputs copies the weights at every call and ran
  several times slower than graphs specialised for one mask; the dense masked pass does not fall with K at all. So every
  mask gets its own ONNX Runtime session, in which each selected module is one ``Gemm`` on its own weights.
* 2^N - 1 masks cannot all be held, and building a session during an episode is a stall of milliseconds. The
  exported folder holds one small *template* graph per per-layer count pattern (624 for 4 x 4) whose weights are
  external; a mask's session is the template with its slots bound to the selected modules' weights
  (``SessionOptions.add_initializer``: one shared copy of the weights for every session, no copy at run time).
  Sessions are built when the runtime is loaded, for the masks the export saw pi_ms pick on many states (or any
  masks given), each run once so its first call during an episode is not slower than the next ones.
* A mask without a session (one pi_ms did not pick on the export's states) runs the generic graph, the dense
  masked pass: correct for any mask but as slow as the full net. Such calls are counted in :attr:`misses` and
  warned about once; :meth:`ModularRuntime.prepare` adds sessions (e.g. for the masks seen since, between episodes).
* pi_ms (a two-layer MLP of a few thousand multiply-adds) and its top-K run in numpy by default, or as the exported
  selector graph (scores and ``TopK``) with ``selector="onnx"``: the two measured within noise of each other (the
  "selector alone" lines of the results page), so the default keeps the step at one ONNX Runtime call.
* MoDeC-I's iterative selector pi_ims is not in the runtime: it runs K sequential selector calls whose inputs
  depend on the previous picks, which on ONNX Runtime means K session runs (or a ``Loop``) per step, the cost
  the one-step selector pi_ms was distilled to remove (the paper's point); ``predict`` with ``"ims"`` runs it.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Union

import numpy as np
import onnxruntime as ort

from sb3_modec.runtime.manifest import read_manifest
from sb3_modec.runtime.masked_actor import MaskedActorRuntime, check_actor_folder

SELECTOR_FILE = "selector.onnx"


def load_manifest(folder: Union[str, Path]) -> dict:
    """
    Read and check a MoDeC export's manifest, with a clear ``ValueError`` for a missing, foreign or corrupt one.

    :param folder: The folder written by ``python -m sb3_modec export``
    """
    manifest = read_manifest(folder, ("modec",))
    check_actor_folder(folder, manifest, [SELECTOR_FILE])
    return manifest


class ModularRuntime(MaskedActorRuntime):
    """
    Batch-1 deployed pass of an exported MoDeC policy: pi_ms's top-K mask, then only the selected modules.

    Not thread-safe: the sessions share input and output buffers (one runtime per control thread).

    :param folder: Folder written by ``python -m sb3_modec export``
    :param threads: ONNX Runtime intra-op threads (1: the deployment setting, and the fastest at batch 1)
    :param masks: Masks to build sessions for when loading: ``None`` (default) the masks the export saw pi_ms pick,
        or an iterable of (N,) 0/1 masks (``[]``: none, every call runs the generic graph until :meth:`prepare`)
    :param max_sessions: At most this many mask sessions are held; :meth:`prepare` beyond it raises a ``ValueError``
    :param selector: Where pi_ms's scores and top-K are computed: ``"numpy"`` (default) or ``"onnx"`` (the selector graph)
    :param prepack: Let ONNX Runtime pack each session's ``Gemm`` weights into its own layout: faster wide modules,
        but one packed copy of its selected modules' weights per session (off by default: one shared copy for all)
    """

    def __init__(
        self,
        folder: Union[str, Path],
        threads: int = 1,
        masks: Union[Iterable[np.ndarray], None] = None,
        max_sessions: int = 4096,
        selector: str = "numpy",
        prepack: bool = False,
    ) -> None:
        if selector not in ("numpy", "onnx"):
            raise ValueError(f"selector must be 'numpy' or 'onnx', got {selector!r}")
        self.selector = selector
        manifest = load_manifest(folder)
        count = sum(1 for name in manifest["weights"] if name.startswith("sel") and name.endswith(".w"))
        if count == 0:
            raise ValueError(f"{folder}: the weights hold no selector layers (sel0.w ...)")
        super().__init__(folder, manifest, threads, masks, max_sessions, prepack)
        # The numpy selector's buffers: each layer's input ends with a 1 that multiplies the bias row of its
        # weights (W stacked on b), so a layer is one np.dot, then the ReLU, in place
        self._selector_weights = [
            np.vstack([self._arrays[f"sel{i}.w"], self._arrays[f"sel{i}.b"][None]]) for i in range(count)
        ]
        self._selector_input = np.ones(self.observation_dim + self.num_tasks + 2, np.float32)
        self._selector_hidden = [np.ones(weight.shape[1] + 1, np.float32) for weight in self._selector_weights]
        self._selector = ort.InferenceSession(
            str(self.folder / SELECTOR_FILE), self._options(), providers=["CPUExecutionProvider"]
        )
        observation = np.zeros((1, self.observation_dim), np.float32)
        task = np.zeros((1, self.num_tasks), np.float32)
        feed = {"observation": observation, "task": task, "k_fraction": np.ones((1, 1), np.float32)}
        self._selector.run(None, {**feed, "k": np.array([self.total_modules], np.int64)})

    def select(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """
        pi_ms's mask: the K best-scoring modules.

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: Number of modules, 1..N
        :return: (N,) bool mask with exactly K ones
        """
        observation, task = self._inputs(observation, task)
        return self._select(observation, task, k)

    def _select(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """pi_ms's top-K as an (N,) bool mask."""
        k = int(k)
        if not 1 <= k <= self.total_modules:
            raise ValueError(f"the number of modules K must be in 1..{self.total_modules}, got {k}")
        fraction = np.array([[np.float32(k) / np.float32(self.total_modules)]], dtype=np.float32)
        if self.selector == "onnx":
            feed = {"observation": observation, "task": task, "k_fraction": fraction, "k": np.array([k], np.int64)}
            indices = self._selector.run(["indices"], feed)[0][0]
        else:  # in place, in buffers allocated once: numpy's per-call overhead is most of this MLP's time
            x = self._selector_input
            x[: self.observation_dim] = observation[0]
            x[self.observation_dim : -2] = task[0]
            x[-2] = fraction[0, 0]
            last = len(self._selector_weights) - 1
            for index, (weight, hidden) in enumerate(zip(self._selector_weights, self._selector_hidden, strict=True)):
                out = hidden[:-1]
                np.dot(x, weight, out=out)
                if index < last:
                    np.maximum(out, 0.0, out=out)
                x = hidden
            indices = np.argpartition(out, self.total_modules - k)[self.total_modules - k :]
        mask = np.zeros(self.total_modules, dtype=bool)
        mask[indices] = True
        return mask

    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """
        The deployed pass: pi_ms's top-K mask, then the actor with only those modules.

        :param observation: One state (any shape with ``observation_dim`` values)
        :param task: The task one-hot
        :param k: Number of modules, 1..N (e.g. from the device adapter pi_da)
        :return: the deterministic action in the env's bounds, what ``model.predict(obs, deterministic=True)``
            returns with the ``"ms"`` selector
        """
        observation, task = self._inputs(observation, task)
        return self._run_actor(observation, task, self._select(observation, task, k))

    def __repr__(self) -> str:
        return (
            f"ModularRuntime({str(self.folder)!r}, {self.num_layers} x {self.num_modules} modules, "
            f"{self.prepared} mask sessions, threads={self.threads})"
        )

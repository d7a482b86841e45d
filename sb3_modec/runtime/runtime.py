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

import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Union

import numpy as np
import onnxruntime as ort

from sb3_modec.runtime.base import StepRuntime
from sb3_modec.runtime.manifest import check_contents, read_manifest
from sb3_modec.runtime.sessions import BoundSession, session_options

#: The graph files the runtime opens, relative to the folder (the templates are listed in the manifest)
SELECTOR_FILE = "selector.onnx"
GENERIC_FILE = "generic.onnx"
WEIGHTS_FILE = "weights.bin"
REQUIRED_KEYS = ("num_layers", "num_modules", "observation_dim", "num_tasks", "action_dim", "weights", "templates", "masks")


def mask_key(mask: np.ndarray) -> str:
    """A mask as a string of 0 / 1 (module j of layer l at position l * M + j), as the manifest lists masks."""
    return "".join("1" if bit else "0" for bit in (np.asarray(mask).reshape(-1) > 0.5))


def load_manifest(folder: Union[str, Path]) -> dict:
    """
    Read and check a MoDeC export's manifest, with a clear ``ValueError`` for a missing, foreign or corrupt one.

    :param folder: The folder written by ``python -m sb3_modec export``
    """
    folder = Path(folder)
    manifest = read_manifest(folder, ("modec",))
    templates = list(manifest.get("templates", {}).values())
    check_contents(folder, manifest, REQUIRED_KEYS, [SELECTOR_FILE, GENERIC_FILE, WEIGHTS_FILE, *templates])
    expected = sum(4 * int(np.prod(shape)) for _, shape in manifest["weights"].values())
    actual = (folder / WEIGHTS_FILE).stat().st_size
    if actual != expected:
        raise ValueError(
            f"{folder / WEIGHTS_FILE}: {actual} bytes, the manifest's weights need {expected} (corrupt or foreign)"
        )
    return manifest


class ModularRuntime(StepRuntime):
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
        self.prepack = prepack
        if max_sessions < 0:
            raise ValueError(f"max_sessions must be >= 0, got {max_sessions}")
        super().__init__(folder, load_manifest(folder), threads)
        self.max_sessions = max_sessions
        self.num_layers = int(self.manifest["num_layers"])
        self.num_modules = int(self.manifest["num_modules"])
        self.total_modules = self.num_layers * self.num_modules
        flat = np.fromfile(self.folder / WEIGHTS_FILE, dtype=np.float32)
        self._arrays: dict[str, np.ndarray] = {}
        for name, (offset, shape) in self.manifest["weights"].items():
            size = int(np.prod(shape))
            self._arrays[name] = flat[offset // 4 : offset // 4 + size].reshape(shape)
        self._shared = {
            name: ort.OrtValue.ortvalue_from_numpy(array)
            for name, array in self._arrays.items()
            if not name.startswith(("mod", "sel"))
        }
        count = sum(1 for name in self._arrays if name.startswith("sel") and name.endswith(".w"))
        if count == 0:
            raise ValueError(f"{self.folder}: the weights hold no selector layers (sel0.w ...)")
        # The numpy selector's buffers: each layer's input ends with a 1 that multiplies the bias row of its
        # weights (W stacked on b), so a layer is one np.dot, then the ReLU, in place
        self._selector_weights = [
            np.vstack([self._arrays[f"sel{i}.w"], self._arrays[f"sel{i}.b"][None]]) for i in range(count)
        ]
        self._selector_input = np.ones(self.observation_dim + self.num_tasks + 2, np.float32)
        self._selector_hidden = [np.ones(weight.shape[1] + 1, np.float32) for weight in self._selector_weights]
        # the session of each (N,) bool mask, by the mask's bytes, bound to the buffers
        self._sessions: dict[bytes, BoundSession] = {}
        self._selector = ort.InferenceSession(
            str(self.folder / SELECTOR_FILE), self._options(), providers=["CPUExecutionProvider"]
        )
        self._generic = ort.InferenceSession(
            str(self.folder / GENERIC_FILE), self._options(), providers=["CPUExecutionProvider"]
        )
        #: Calls that found no session for their mask and ran the generic graph; the masks they had
        self.misses = 0
        self.missed_masks: set[str] = set()
        self.calls = 0
        self._warned = False
        self._warm_generic()
        self.prepare(self.manifest["masks"] if masks is None else masks)

    def _options(self) -> ort.SessionOptions:
        # Shared weights: by default no per-session packed copy of each Gemm's weights
        return session_options(self.threads, self.prepack)

    def _warm_generic(self) -> None:
        observation = np.zeros((1, self.observation_dim), np.float32)
        task = np.zeros((1, self.num_tasks), np.float32)
        self._generic.run(None, {"observation": observation, "task": task, "mask": np.ones(self.total_modules, np.float32)})
        feed = {"observation": observation, "task": task, "k_fraction": np.ones((1, 1), np.float32)}
        self._selector.run(None, {**feed, "k": np.array([self.total_modules], np.int64)})

    def check_mask(self, mask: np.ndarray) -> np.ndarray:
        """A mask as an (N,) bool array, with a ``ValueError`` for a wrong shape, non-0/1 entries or no module."""
        mask = np.asarray(mask)
        if mask.shape != (self.total_modules,):
            raise ValueError(f"a module mask must have shape ({self.total_modules},), got {mask.shape}")
        if mask.dtype == bool:  # the deployed pass's own masks: no value check needed
            if not mask.any():
                raise ValueError("the module mask selects no module: K must be at least 1")
            return mask
        if not np.all((mask == 0) | (mask == 1)):
            raise ValueError("module mask entries must be 0 or 1")
        if not mask.any():
            raise ValueError("the module mask selects no module: K must be at least 1")
        return mask.astype(bool)

    @property
    def prepared(self) -> int:
        """Number of masks with a specialised session."""
        return len(self._sessions)

    def has_session(self, mask: np.ndarray) -> bool:
        """Whether a mask runs on its specialised session (else on the generic graph)."""
        return self._key(self.check_mask(mask)) in self._sessions

    def has_template(self, mask: np.ndarray) -> bool:
        """Whether the export has the template of this mask's per-layer module counts (so it can get a session)."""
        return self._pattern(self.check_mask(mask)) in self.manifest["templates"]

    def _pattern(self, mask: np.ndarray) -> str:
        return "".join(str(int(count)) for count in mask.reshape(self.num_layers, self.num_modules).sum(axis=1))

    def prepare(self, masks: Iterable[Union[np.ndarray, str]], skip_missing: bool = False) -> int:
        """
        Build (and run once) the specialised session of each mask that has none yet.

        :param masks: (N,) 0/1 masks, or their :func:`mask_key` strings
        :param skip_missing: Skip a mask whose count pattern has no template in the export (else a ``ValueError``)
        :return: the number of sessions built
        """
        built = 0
        for mask in masks:
            if isinstance(mask, str):
                mask = np.array([bit == "1" for bit in mask])
            mask = self.check_mask(mask)
            key = self._key(mask)
            if key in self._sessions or (skip_missing and not self.has_template(mask)):
                continue
            if len(self._sessions) >= self.max_sessions:
                raise ValueError(f"the runtime holds max_sessions={self.max_sessions} mask sessions already")
            self._sessions[key] = self._specialise(mask)
            built += 1
        return built

    def _specialise(self, mask: np.ndarray) -> BoundSession:
        """The session of one mask: its count pattern's template with the slots bound to the selected modules."""
        layer_mask = mask.reshape(self.num_layers, self.num_modules)
        pattern = self._pattern(mask)
        if pattern not in self.manifest["templates"]:
            raise ValueError(f"the export has no template for the per-layer module counts {pattern}")
        options = self._options()
        for name, value in self._shared.items():
            options.add_initializer(name, value)
        previous: Union[np.ndarray, None] = None  # active modules of the previous layer when it is partial
        for layer in range(self.num_layers):
            selected = np.flatnonzero(layer_mask[layer])
            for slot, module in enumerate(selected):
                options.add_initializer(f"l{layer}.slot{slot}.w", self._value(self._arrays[f"mod{layer}.w"][module]))
                options.add_initializer(f"l{layer}.slot{slot}.b", self._value(self._arrays[f"mod{layer}.b"][module]))
            # Routing indices; a template reads only those its pattern needs (ONNX Runtime ignores the others)
            if layer > 0 and 0 < len(selected) < self.num_modules:
                options.add_initializer(f"l{layer}.rows", self._value(selected.astype(np.int64)))
            if layer > 0 and previous is not None:
                rows = selected if len(selected) > 0 else np.arange(self.num_modules)
                pairs = np.stack(np.meshgrid(rows, previous, indexing="ij"), axis=-1).astype(np.int64)
                options.add_initializer(f"l{layer}.pairs", self._value(pairs))
            previous = selected if 0 < len(selected) < self.num_modules else None
        if previous is not None:
            options.add_initializer("final.cols", self._value(previous.astype(np.int64)))
        path = self.folder / self.manifest["templates"][pattern]
        return BoundSession(path, options, self._inputs_bound, self._action_bound)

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
            for index, (weight, hidden) in enumerate(zip(self._selector_weights, self._selector_hidden)):
                out = hidden[:-1]
                np.dot(x, weight, out=out)
                if index < last:
                    np.maximum(out, 0.0, out=out)
                x = hidden
            indices = np.argpartition(out, self.total_modules - k)[self.total_modules - k :]
        mask = np.zeros(self.total_modules, dtype=bool)
        mask[indices] = True
        return mask

    @staticmethod
    def _key(mask: np.ndarray) -> bytes:
        return mask.tobytes()

    def run_actor(self, observation: np.ndarray, task: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """
        The actor on one mask: its specialised session, or the generic graph (counted in :attr:`misses`).

        :return: the deterministic action in the env's bounds, shape (action_dim,)
        """
        observation, task = self._inputs(observation, task)
        return self._run_actor(observation, task, self.check_mask(mask))

    def _run_actor(self, observation: np.ndarray, task: np.ndarray, mask: np.ndarray) -> np.ndarray:
        self.calls += 1
        bound = self._sessions.get(self._key(mask))
        if bound is not None:
            self._write_inputs(observation, task)
            bound.run()
            return self._action_buffer[0].copy()
        self.misses += 1
        self.missed_masks.add(mask_key(mask))
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"ModularRuntime: mask {mask_key(mask)} has no specialised session; it runs the generic (dense) graph, "
                "as slow as the full net. Add sessions with prepare() (see .missed_masks)",
                stacklevel=3,
            )
        return self._generic.run(None, {"observation": observation, "task": task, "mask": mask.astype(np.float32)})[0][0]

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

    def full_action(self, observation: np.ndarray, task: np.ndarray) -> np.ndarray:
        """The full net's deployed pass (every module, no selector), on its own specialised session."""
        observation, task = self._inputs(observation, task)
        return self._run_actor(observation, task, np.ones(self.total_modules, dtype=bool))

    def __repr__(self) -> str:
        return (
            f"ModularRuntime({str(self.folder)!r}, {self.num_layers} x {self.num_modules} modules, "
            f"{self.prepared} mask sessions, threads={self.threads})"
        )

"""
The soft-modular actor on one mask, on ONNX Runtime: the sessions MoDeC's and D2NN's runtimes share (numpy + onnxruntime).

The exported folder holds the actor's weights once (``weights.bin``), one small *template* graph per per-layer count
pattern, whose module slots and routing indices are graph inputs, and the generic graph (the dense masked pass, for
any mask), see :mod:`sb3_modec.runtime.graphs`. A template runs in one session per count pattern; a mask is an
``IOBinding`` of its pattern's session, bound once to the selected modules' weights (``OrtValue`` views of the one
shared copy: no weights are copied at load or at run time) and to its routing indices. Masks are bound when they are
prepared, each run once so that its first call during an episode does not stall: when the runtime loads, the masks
the export saw the method pick (or any masks given). A mask that is not bound yet, of a pattern whose session is
built, is bound at its first call (some ``bind_ortvalue_input`` calls, two per selected module: tens of
microseconds, no session build), counted in :attr:`MaskedActorRuntime.late_bindings`. A mask of a pattern without
a session runs the generic graph, as slow as the full net, counted in :attr:`MaskedActorRuntime.misses` and warned
about once. Why one graph per pattern and mask: see :mod:`sb3_modec.runtime.runtime`.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Union

import numpy as np
import onnxruntime as ort

from sb3_modec.runtime.base import StepRuntime, check_module_mask
from sb3_modec.runtime.manifest import check_contents
from sb3_modec.runtime.sessions import WARM_RUNS, BoundSession, session_options

GENERIC_FILE = "generic.onnx"
WEIGHTS_FILE = "weights.bin"
#: What the actor's part of a manifest holds
ACTOR_KEYS = ("num_layers", "num_modules", "observation_dim", "num_tasks", "action_dim", "weights", "templates", "masks")


def mask_key(mask: np.ndarray) -> str:
    """A mask as a string of 0 / 1 (module j of layer l at position l * M + j), as the manifest lists masks."""
    return "".join("1" if bit else "0" for bit in (np.asarray(mask).reshape(-1) > 0.5))


def check_actor_folder(folder: Union[str, Path], manifest: dict, files: Sequence[str] = ()) -> None:
    """
    A ``ValueError`` where a masked actor's folder lacks a manifest key or a file, or its weights file has the wrong size.

    :param folder: The folder
    :param manifest: Its manifest
    :param files: The method's own files beside the actor's
    """
    folder = Path(folder)
    templates = list(manifest.get("templates", {}).values())
    check_contents(folder, manifest, ACTOR_KEYS, [*files, GENERIC_FILE, WEIGHTS_FILE, *templates])
    expected = sum(4 * int(np.prod(shape)) for _, shape in manifest["weights"].values())
    actual = (folder / WEIGHTS_FILE).stat().st_size
    if actual != expected:
        raise ValueError(
            f"{folder / WEIGHTS_FILE}: {actual} bytes, the manifest's weights need {expected} (corrupt or foreign)"
        )


class MaskedActorRuntime(StepRuntime):
    """
    The soft-modular actor of an exported folder on any mask: its pattern's session bound to the mask, or the generic graph.

    Subclasses read and check the manifest (:func:`check_actor_folder`) and choose the mask (:meth:`act`).

    :param folder: The exported folder
    :param manifest: Its manifest
    :param threads: ONNX Runtime intra-op threads (1: the deployment setting, and the fastest at batch 1)
    :param masks: Masks to bind when loading: ``None`` (default) the masks the manifest lists (those the export saw
        the method pick), or an iterable of (N,) 0/1 masks (``[]``: none, and no pattern session: every call runs the
        generic graph until :meth:`prepare`)
    :param max_sessions: At most this many masks are bound (prepared or bound late); :meth:`prepare` beyond it
        raises a ``ValueError``, and a mask met beyond it runs the generic graph
    """

    def __init__(
        self,
        folder: Union[str, Path],
        manifest: dict,
        threads: int = 1,
        masks: Union[Iterable[np.ndarray], None] = None,
        max_sessions: int = 4096,
    ) -> None:
        if max_sessions < 0:
            raise ValueError(f"max_sessions must be >= 0, got {max_sessions}")
        super().__init__(folder, manifest, threads)
        self.max_sessions = max_sessions
        self.num_layers = int(self.manifest["num_layers"])
        self.num_modules = int(self.manifest["num_modules"])
        self.total_modules = self.num_layers * self.num_modules
        self._full_mask = np.ones(self.total_modules, dtype=bool)
        flat = np.fromfile(self.folder / WEIGHTS_FILE, dtype=np.float32)
        self._arrays: dict[str, np.ndarray] = {}
        for name, (offset, shape) in self.manifest["weights"].items():
            size = int(np.prod(shape))
            self._arrays[name] = flat[offset // 4 : offset // 4 + size].reshape(shape)
        self._shared = {  # the initializers every template reads (the modules are bound per slot; sel*: MoDeC's pi_ms)
            name: ort.OrtValue.ortvalue_from_numpy(array)
            for name, array in self._arrays.items()
            if not name.startswith(("mod", "sel"))
        }
        #: (weight, bias) of module j of layer l at [l][j]: views of the weights, what a mask's slots are bound to
        self._modules = [
            [
                (self._value(self._arrays[f"mod{layer}.w"][j]), self._value(self._arrays[f"mod{layer}.b"][j]))
                for j in range(self.num_modules)
            ]
            for layer in range(self.num_layers)
        ]
        # each count pattern's template session with its input names, and each (N,) bool mask's binding, by its bytes
        self._pattern_sessions: dict[str, tuple[ort.InferenceSession, list[str]]] = {}
        self._bindings: dict[bytes, BoundSession] = {}
        self._generic = ort.InferenceSession(
            str(self.folder / GENERIC_FILE), self._options(), providers=["CPUExecutionProvider"]
        )
        #: The masks of the calls counted in :attr:`misses` (no pattern session: the generic graph ran)
        self.missed_masks: set[str] = set()
        self.calls = 0
        self._warned = False
        observation = np.zeros((1, self.observation_dim), np.float32)
        task = np.zeros((1, self.num_tasks), np.float32)
        self._generic.run(None, {"observation": observation, "task": task, "mask": np.ones(self.total_modules, np.float32)})
        self.prepare(self.manifest["masks"] if masks is None else masks)

    def _options(self) -> ort.SessionOptions:
        # Shared weights: no per-session packed copy of each Gemm's weights
        return session_options(self.threads)

    def check_mask(self, mask: np.ndarray) -> np.ndarray:
        """A mask as an (N,) bool array, with a ``ValueError`` for a wrong shape, non-0/1 entries or no module."""
        return check_module_mask(mask, self.total_modules)

    @property
    def prepared(self) -> int:
        """Number of bound masks (prepared, or bound at their first call)."""
        return len(self._bindings)

    @property
    def patterns(self) -> int:
        """Number of count patterns whose template session is built."""
        return len(self._pattern_sessions)

    def has_session(self, mask: np.ndarray) -> bool:
        """Whether a mask is bound to its pattern's session (else its first call binds it, or runs the generic graph)."""
        return self.session(mask) is not None

    def session(self, mask: np.ndarray) -> Union[BoundSession, None]:
        """
        A mask's binding of its pattern's session, on the runtime's input and action buffers (``None``: not bound).

        :meth:`BoundSession.run <sb3_modec.runtime.sessions.BoundSession.run>` runs it on the buffers' current
        contents, without the input checks and copies of :meth:`run_actor`: for timing the session alone.
        """
        return self._bindings.get(self._key(self.check_mask(mask)))

    def has_template(self, mask: np.ndarray) -> bool:
        """Whether the export has the template of this mask's per-layer module counts (so it can get a session)."""
        return self._pattern(self.check_mask(mask)) in self.manifest["templates"]

    def _pattern(self, mask: np.ndarray) -> str:
        return "".join(str(int(count)) for count in mask.reshape(self.num_layers, self.num_modules).sum(axis=1))

    def prepare(self, masks: Iterable[Union[np.ndarray, str]], skip_missing: bool = False) -> int:
        """
        Bind (and run once) each mask that is not bound yet, building its pattern's session where needed.

        :param masks: (N,) 0/1 masks, or their :func:`mask_key` strings
        :param skip_missing: Skip a mask whose count pattern has no template in the export (else a ``ValueError``)
        :return: the number of masks bound
        """
        bound = 0
        for mask in masks:
            if isinstance(mask, str):
                mask = np.array([bit == "1" for bit in mask])
            mask = self.check_mask(mask)
            key = self._key(mask)
            if key in self._bindings or (skip_missing and not self.has_template(mask)):
                continue
            if len(self._bindings) >= self.max_sessions:
                raise ValueError(f"the runtime holds max_sessions={self.max_sessions} bound masks already")
            self._bindings[key] = self._bind(mask, self._pattern(mask), WARM_RUNS)
            bound += 1
        return bound

    def prepare_missed(self) -> int:
        """Bind the masks of :attr:`missed_masks` (building their patterns' sessions); return how many were bound."""
        return self.prepare(sorted(self.missed_masks), skip_missing=True)

    def _pattern_session(self, pattern: str) -> tuple[ort.InferenceSession, list[str]]:
        """
        The session of a count pattern's template (built at its first use), reading the shared initializers, and the
        names of its inputs.
        """
        if pattern not in self._pattern_sessions:
            if pattern not in self.manifest["templates"]:
                raise ValueError(f"the export has no template for the per-layer module counts {pattern}")
            options = self._options()
            for name, value in self._shared.items():
                options.add_initializer(name, value)
            path = self.folder / self.manifest["templates"][pattern]
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            self._pattern_sessions[pattern] = (session, [graph_input.name for graph_input in session.get_inputs()])
        return self._pattern_sessions[pattern]

    def _bind(self, mask: np.ndarray, pattern: str, warm_runs: int) -> BoundSession:
        """A mask's binding of its pattern's session: each slot on a selected module's weights, the routing indices."""
        inputs = dict(self._inputs_bound)
        indices: dict[str, np.ndarray] = {}
        previous: Union[np.ndarray, None] = None  # active modules of the previous layer when it is partial
        for layer, layer_mask in enumerate(mask.reshape(self.num_layers, self.num_modules)):
            selected = layer_mask.nonzero()[0]
            modules = self._modules[layer]
            for slot, module in enumerate(selected):
                inputs[f"l{layer}.slot{slot}.w"], inputs[f"l{layer}.slot{slot}.b"] = modules[module]
            partial = 0 < len(selected) < self.num_modules
            if layer > 0 and partial:
                indices[f"l{layer}.rows"] = selected
            if layer > 0 and previous is not None:
                rows = selected if len(selected) > 0 else np.arange(self.num_modules)
                pairs = np.empty((len(rows), len(previous), 2), np.int64)  # (target, source) index pairs
                pairs[..., 0], pairs[..., 1] = rows[:, None], previous[None, :]
                indices[f"l{layer}.pairs"] = pairs
            previous = selected if partial else None
        if previous is not None:
            indices["final.cols"] = previous
        session, declared = self._pattern_session(pattern)
        for name in declared:  # a template declares the indices its pattern reads
            if name in indices:
                inputs[name] = self._value(indices[name].astype(np.int64, copy=False))
        missing = sorted(set(declared) - set(inputs))
        if missing:
            raise ValueError(f"the template of {pattern} reads inputs this runtime does not bind: {missing}")
        return BoundSession.on(session, {name: inputs[name] for name in declared}, self._action_bound, warm_runs)

    @staticmethod
    def _key(mask: np.ndarray) -> bytes:
        return mask.tobytes()

    def run_actor(self, observation: np.ndarray, task: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """
        The actor on one mask: its pattern's session bound to it, or the generic graph (counted in :attr:`misses`).

        :return: the deterministic action in the env's bounds, shape (action_dim,)
        """
        self._write_inputs(observation, task)
        return self._run_actor(mask)

    def _run_actor(self, mask: np.ndarray) -> np.ndarray:
        """
        The actor on the inputs in the buffers. A bool (N,) mask is looked up as it is: a bound mask was checked when
        it was bound, so only a mask without a binding (or of another type) is checked here.
        """
        self.calls += 1
        exact = isinstance(mask, np.ndarray) and mask.dtype == bool and mask.shape == (self.total_modules,)
        bound = self._bindings.get(self._key(mask)) if exact else None
        if bound is None:
            mask = self.check_mask(mask)
            bound = self._bindings.get(self._key(mask)) or self._bind_late(mask)
        if bound is not None:
            bound.run()
            return self._action_buffer[0].copy()
        self.misses += 1
        self.missed_masks.add(mask_key(mask))
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"{type(self).__name__}: mask {mask_key(mask)} has no session of its count pattern; it runs the generic "
                "(dense) graph, as slow as the full net. Add sessions with prepare() (see .missed_masks)",
                stacklevel=3,
            )
        feed = {"observation": self._observation_buffer, "task": self._task_buffer, "mask": mask.astype(np.float32)}
        return self._generic.run(None, feed)[0][0]

    def _bind_late(self, mask: np.ndarray) -> Union[BoundSession, None]:
        """A checked mask's binding made at its first call, if its pattern's session is built and the bound allows."""
        pattern = self._pattern(mask)
        if pattern not in self._pattern_sessions or len(self._bindings) >= self.max_sessions:
            return None
        bound = self._bindings[self._key(mask)] = self._bind(mask, pattern, warm_runs=0)
        self.late_bindings += 1
        return bound

    def full_action(self, observation: np.ndarray, task: np.ndarray) -> np.ndarray:
        """The full net's deployed pass (every module, no selector), on its own pattern's session."""
        self._write_inputs(observation, task)
        return self._run_actor(self._full_mask)

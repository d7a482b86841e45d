"""
The deployment runtime of D2NN: its control nodes' mask, then only the selected modules of its soft-modular actor.

D2NN's actor is MoDeC's soft-modular net, so its folder holds the same actor part as MoDeC's (weights, count-pattern
templates, generic graph; :class:`~sb3_modec.runtime.masked_actor.MaskedActorRuntime`) and, instead of pi_ms,
``control_nodes.onnx`` (:func:`~sb3_modec.runtime.baseline_graphs.logits_graph`): the control nodes' keep logits.
The mask is exactly :meth:`sb3_modec.baselines.d2nn.policies.ControlNodes.masks_from_logits` with
``deterministic=True``: a module runs where its logit is > 0, and a row that keeps none keeps its largest logit
(the first of equal ones, as torch's ``argmax``). The model serves one condition (``target_budget``): the module
budget K of an observation is only checked (1..N), as the policy checks it. The masks the export saw the control
nodes pick on its states are bound when the runtime loads (their patterns' sessions built); another mask of one of
those patterns is bound at its first call; the step is two ONNX Runtime calls (the control nodes' session and the
mask's), as MoDeC's. numpy and onnxruntime only.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import ClassVar, Union

import numpy as np

from sb3_modec.runtime.base import check_budget
from sb3_modec.runtime.manifest import check_contents, read_manifest
from sb3_modec.runtime.masked_actor import MaskedActorRuntime, check_actor_folder
from sb3_modec.runtime.sessions import BoundSession, session_options

CONTROL_NODES_FILE = "control_nodes.onnx"
#: Prefix of the control nodes' layers in the weights file (``control0.w`` ...), which the compiled backend reads
CONTROL_NODES_PREFIX = "control"


class D2NNRuntime(MaskedActorRuntime):
    """
    Batch-1 deployed pass of an exported D2NN policy (see the module docstring).

    :param folder: Folder written by ``python -m sb3_modec export``
    :param threads: ONNX Runtime intra-op threads
    :param masks: Masks to bind when loading (default: those the export saw the control nodes pick)
    :param max_sessions: At most this many bound masks
    """

    methods: ClassVar[tuple[str, ...]] = ("d2nn",)

    def __init__(
        self,
        folder: Union[str, Path],
        threads: int = 1,
        masks: Union[Iterable[np.ndarray], None] = None,
        max_sessions: int = 4096,
    ) -> None:
        manifest = read_manifest(folder, self.methods)
        check_actor_folder(folder, manifest, [CONTROL_NODES_FILE])
        check_contents(folder, manifest, ("num_budgets", "target_budget"), [])
        super().__init__(folder, manifest, threads, masks, max_sessions)
        #: N, the largest module budget K, and the condition the model was trained for
        self.num_budgets = int(manifest["num_budgets"])
        self.target_budget = int(manifest["target_budget"])
        self._logits_buffer = np.zeros((1, self.total_modules), np.float32)
        self._control_nodes = BoundSession(
            self.folder / CONTROL_NODES_FILE,
            session_options(threads),
            self._inputs_bound,
            {"logits": self._value(self._logits_buffer)},
        )

    def _choose(self) -> np.ndarray:
        """The control nodes' mask for the inputs already in the buffers."""
        self._control_nodes.run()
        logits = self._logits_buffer[0]
        mask = logits > 0
        if not mask.any():
            mask[int(np.argmax(logits))] = True
        return mask

    def choose(self, observation: np.ndarray, task: np.ndarray) -> np.ndarray:
        """The (N,) bool mask the control nodes keep for one state (``policy.configuration(obs)``)."""
        self._write_inputs(observation, task)
        return self._choose()

    def prepare_state(self, observation: np.ndarray, task: np.ndarray) -> int:
        """Bind the mask the control nodes keep on one state (if its pattern has a template)."""
        return self.prepare([self.choose(observation, task)], skip_missing=True)

    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """The deployed pass: the control nodes' mask, then only its modules (K is only checked)."""
        check_budget(k, self.num_budgets)
        self._write_inputs(observation, task)
        return self._run_actor(self._choose())

    def __repr__(self) -> str:
        return (
            f"D2NNRuntime({str(self.folder)!r}, target_budget={self.target_budget}, {self.num_layers} x "
            f"{self.num_modules} modules, {self.prepared} bound masks)"
        )

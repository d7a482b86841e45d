"""
The deployment runtime of DRNet: cell by cell, the gates on the cell's input, then only that cell's active paths.

DRNet's gates read each cell's input, so the path is chosen while the pass runs: the step is the stem's session
(the stem and cell 0's gate logits), then per cell the session of its *used-edge pattern* (the edges whose gate is
on and whose source node is active, what the cell computes: :func:`~sb3_modec.runtime.drnet_graphs.cell_graph`),
which also gives the next cell's gate logits, the last one the action: C + 1 ONNX Runtime calls, the fewest the
interleaving allows. The gates are exactly :meth:`sb3_modec.baselines.drnet.cells.DRNetNet.gate_values` in
``"deterministic"`` mode (an edge is on where its logit is > 0), what ``predict(obs, deterministic=True)`` runs; the
model's condition (``target_budget``) is fixed, the module budget K of an observation only checked.

A cell's session is its pattern's template with the cell's node weights and the next cell's gate bound by name
(one shared copy of the weights file, as MoDeC's templates). 2^E gate vectors map to the valid patterns through a
table built at load (422 patterns for 4 nodes): sessions are built when the runtime loads for the (cell, pattern)
pairs the export saw on its states; any other runs the cell's generic graph (every node, multiplied by its activity:
correct, as slow as the full cell), counted in :attr:`DRNetRuntime.misses`. numpy and onnxruntime only.
"""

from __future__ import annotations

import warnings
from abc import abstractmethod
from collections.abc import Iterable
from pathlib import Path
from typing import ClassVar, Union

import numpy as np
import onnxruntime as ort

from sb3_modec.runtime.base import StepRuntime, check_budget
from sb3_modec.runtime.manifest import check_contents, read_manifest
from sb3_modec.runtime.sessions import BoundSession, session_options

STEM_FILE = "stem.onnx"
WEIGHTS_FILE = "weights.bin"
REQUIRED_KEYS = (
    "observation_dim",
    "num_tasks",
    "action_dim",
    "num_budgets",
    "target_budget",
    "num_cells",
    "node_width",
    "edge_sources",
    "edge_targets",
    "gate_layers",
    "weights",
    "templates",
    "sessions",
)


def used_edges(gates: np.ndarray, edge_sources: list[int], edge_targets: list[int]) -> np.ndarray:
    """
    The edges a cell computes under its gates: gate on and source active (a node is active when an edge into it is
    used), as :meth:`sb3_modec.baselines.drnet.cells.DRNetNet.activity`.

    :param gates: (E,) bool
    :return: (E,) bool
    """
    used = np.zeros(len(edge_sources), dtype=bool)
    active = np.zeros(max(edge_targets) + 1, dtype=bool)
    for edge, (source, target) in enumerate(zip(edge_sources, edge_targets, strict=True)):
        used[edge] = gates[edge] and (source == 0 or active[source - 1])
        active[target] |= used[edge]
    return used


class DRNetStepRuntime(StepRuntime):
    """
    The deployed pass of a DRNet export on either backend (:class:`DRNetRuntime`,
    :class:`~sb3_modec.runtime.compiled_baselines.CompiledDRNetRuntime`): cell by cell, the gates on the cell's input,
    then only the active paths. The model's condition is fixed; the module budget K of an observation is only checked.

    A subclass sets ``_gates`` ((C, E) bool, the last pass's edge gates) and provides :meth:`_run`, the pass on the
    inputs in the step's buffers.

    :param folder: The exported folder
    :param manifest: Its manifest, read and checked by the subclass (:data:`REQUIRED_KEYS`)
    :param threads: ONNX Runtime intra-op threads
    """

    _gates: np.ndarray

    def __init__(self, folder: Union[str, Path], manifest: dict, threads: int = 1) -> None:
        super().__init__(folder, manifest, threads)
        #: N, the largest module budget K, and the condition the model was trained for
        self.num_budgets = int(manifest["num_budgets"])
        self.target_budget = int(manifest["target_budget"])
        self.num_cells = int(manifest["num_cells"])
        #: Edge e of a cell goes from edge_sources[e] (0: the cell input, i: node i - 1) into node edge_targets[e]
        self.edge_sources = [int(e) for e in manifest["edge_sources"]]
        self.edge_targets = [int(e) for e in manifest["edge_targets"]]
        self.num_edges = len(self.edge_sources)
        self.gate_layers = int(manifest["gate_layers"])

    @abstractmethod
    def _run(self) -> None:
        """The pass on the inputs in the buffers: the gates into ``_gates``, the action into the action buffer."""

    def choose(self, observation: np.ndarray, task: np.ndarray) -> np.ndarray:
        """The (C, E) bool edge gates of the pass on one state (``policy.configuration(obs)``; the pass runs to find
        them, as the gates of a cell read its input)."""
        self._write_inputs(observation, task)
        self._run()
        return self._gates.copy()

    def act(self, observation: np.ndarray, task: np.ndarray, k: int) -> np.ndarray:
        """The deployed pass: cell by cell, the gates, then only the active paths (K is only checked)."""
        check_budget(k, self.num_budgets)
        self._write_inputs(observation, task)
        self._run()
        return self._action_buffer[0].copy()


class DRNetRuntime(DRNetStepRuntime):
    """
    Batch-1 deployed pass of an exported DRNet policy (see the module docstring).

    :param folder: Folder written by ``python -m sb3_modec export``
    :param threads: ONNX Runtime intra-op threads
    :param sessions: (cell, pattern key) pairs to build sessions for when loading (default: the export's)
    :param prepack: Let ONNX Runtime pack the ``Gemm`` weights (off by default, as for MoDeC's runtime)
    """

    methods: ClassVar[tuple[str, ...]] = ("drnet",)

    def __init__(
        self,
        folder: Union[str, Path],
        threads: int = 1,
        sessions: Union[Iterable[tuple[int, str]], None] = None,
        prepack: bool = False,
    ) -> None:
        manifest = read_manifest(folder, self.methods)
        templates = [name for tails in manifest.get("templates", {}).values() for name in tails.values()]
        check_contents(folder, manifest, REQUIRED_KEYS, [STEM_FILE, WEIGHTS_FILE, *templates])
        super().__init__(folder, manifest, threads)
        self.prepack = prepack
        flat = np.fromfile(self.folder / WEIGHTS_FILE, dtype=np.float32)
        self._arrays = {
            name: flat[offset // 4 : offset // 4 + int(np.prod(shape))].reshape(shape)
            for name, (offset, shape) in manifest["weights"].items()
        }
        # the arrays every cell graph reads as they are (the head's), one OrtValue each for every session
        self._shared = {name: self._value(array) for name, array in self._arrays.items() if name.startswith("mu.")}
        width = int(manifest["node_width"])
        # x_c, the input of cell c (x_0 from the stem), and the gate logits of the next cell: bound once
        self._x = [np.zeros((1, width), np.float32) for _ in range(self.num_cells)]
        self._x_bound = [self._value(x) for x in self._x]
        self._logits = np.zeros((1, self.num_edges), np.float32)
        self._logits_bound = self._value(self._logits)
        self._used_buffer = np.zeros(self.num_edges, np.float32)
        self._used_bound = self._value(self._used_buffer)
        self._gates = np.zeros((self.num_cells, self.num_edges), dtype=bool)
        self._stem = BoundSession(
            self.folder / STEM_FILE, self._options(), self._inputs_bound, {"x": self._x_bound[0], "logits": self._logits_bound}
        )
        # every gate vector (its bits as an integer) -> its used-edge pattern's key
        self._powers = 1 << np.arange(self.num_edges)
        self._patterns = [
            "".join(
                "1" if bit else "0"
                for bit in used_edges((code >> np.arange(self.num_edges)) & 1 > 0, self.edge_sources, self.edge_targets)
            )
            for code in range(1 << self.num_edges)
        ]
        self._sessions: dict[tuple[int, str], BoundSession] = {}
        self._generic = [self._cell_session(cell, None) for cell in range(self.num_cells)]
        #: The (cell, pattern)s of the cell passes counted in :attr:`misses` (no session: the generic cell ran)
        self.missed: set[tuple[int, str]] = set()
        self._warned = False
        self.prepare([(int(cell), str(key)) for cell, key in manifest["sessions"]] if sessions is None else sessions)

    def _options(self) -> ort.SessionOptions:
        return session_options(self.threads, self.prepack)

    def _tail(self, cell: int) -> str:
        return "head" if cell == self.num_cells - 1 else "gate"

    def _cell_session(self, cell: int, pattern: Union[str, None]) -> BoundSession:
        """Cell ``cell``'s graph for a pattern (``None``: generic), its node weights and the next gate bound."""
        tail = self._tail(cell)
        if pattern is None:
            name = self.manifest["generic"][tail]
        elif pattern in self.manifest["templates"]:
            name = self.manifest["templates"][pattern][tail]
        else:
            raise ValueError(f"the export has no cell template for the used-edge pattern {pattern}")
        options = self._options()
        nodes = range(max(self.edge_targets) + 1)
        for node in nodes:
            options.add_initializer(f"node{node}.w", self._value(self._arrays[f"cell{cell}.node.w"][node]))
            options.add_initializer(f"node{node}.b", self._value(self._arrays[f"cell{cell}.node.b"][node]))
        if tail == "gate":
            for index in range(self.gate_layers):
                for part in ("w", "b"):
                    options.add_initializer(
                        f"gate{index}.{part}", self._value(self._arrays[f"cell{cell + 1}.gate{index}.{part}"])
                    )
        for shared, value in self._shared.items():
            options.add_initializer(shared, value)
        inputs = {"x": self._x_bound[cell], **({"used": self._used_bound} if pattern is None else {})}
        outputs = (
            {"action": self._action_bound["action"]}
            if tail == "head"
            else {"x_next": self._x_bound[cell + 1], "logits": self._logits_bound}
        )
        return BoundSession(self.folder / name, options, inputs, outputs)

    def prepare(self, pairs: Iterable[tuple[int, str]], skip_missing: bool = False) -> int:
        """
        Build (and run once) the session of each (cell, pattern key) pair that has none yet.

        :param skip_missing: Skip a pattern without a template in the export (else a ``ValueError``)
        :return: the number of sessions built
        """
        built = 0
        for cell, pattern in pairs:
            if not 0 <= cell < self.num_cells:
                raise ValueError(f"cell must be in 0..{self.num_cells - 1}, got {cell}")
            if (cell, pattern) in self._sessions or (skip_missing and pattern not in self.manifest["templates"]):
                continue
            self._sessions[(cell, pattern)] = self._cell_session(cell, pattern)
            built += 1
        return built

    def prepare_missed(self) -> int:
        """Build the sessions of :attr:`missed`'s (cell, pattern)s; return how many were built."""
        return self.prepare(sorted(self.missed), skip_missing=True)

    def prepare_state(self, observation: np.ndarray, task: np.ndarray) -> int:
        """Build the sessions the pass on one state runs (for patterns with a template); return how many were built."""
        gates = self.choose(observation, task)
        pairs = [(cell, self._patterns[int(np.dot(cell_gates, self._powers))]) for cell, cell_gates in enumerate(gates)]
        return self.prepare(pairs, skip_missing=True)

    @property
    def prepared(self) -> int:
        """Number of (cell, pattern) sessions."""
        return len(self._sessions)

    def _run(self) -> None:
        """The pass on the inputs in the buffers: stem, then each cell's session; the gates kept in ``_gates``."""
        self._stem.run()
        for cell in range(self.num_cells):
            gates = self._logits[0] > 0
            self._gates[cell] = gates
            pattern = self._patterns[int(np.dot(gates, self._powers))]
            bound = self._sessions.get((cell, pattern))
            if bound is None:
                self._miss(cell, pattern)
                bound = self._generic[cell]
            bound.run()

    def _miss(self, cell: int, pattern: str) -> None:
        self.misses += 1
        self.missed.add((cell, pattern))
        self._used_buffer[:] = [bit == "1" for bit in pattern]
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"DRNetRuntime: cell {cell}'s pattern {pattern} has no session; it runs the generic cell, as slow as the "
                "full cell. Add sessions with prepare() (see .missed)",
                stacklevel=4,
            )

    def __repr__(self) -> str:
        return (
            f"DRNetRuntime({str(self.folder)!r}, target_budget={self.target_budget}, {self.num_cells} cells, "
            f"{self.prepared} cell sessions)"
        )

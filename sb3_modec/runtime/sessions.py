"""ONNX Runtime sessions as every runtime of the package builds them: one thread, bound once to shared buffers, warmed.

* :func:`session_options`: the deployment setting (sequential execution, ``threads`` intra-op threads) and, by
  default, no per-session packed copy of the ``Gemm`` weights (so sessions that share initializers share memory);
* :class:`BoundSession`: a session whose inputs and outputs are bound once (``IOBinding``) to numpy buffers the
  runtime writes and reads in place: ``run_with_iobinding`` skips the per-call conversion of a feed dict (a few us
  of a step of tens), and the session is run twice when built, since the first runs allocate and an episode's
  first call must not pay for that. :meth:`BoundSession.on` binds a session that already exists: one session can
  carry several bindings (the masked actor's template session, one binding per mask).

numpy and onnxruntime only (see :mod:`sb3_modec.runtime`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Union

import numpy as np
import onnxruntime as ort

#: Runs of a session when it is built (the first ones allocate its buffers)
WARM_RUNS = 2


def session_options(threads: int = 1, prepack: bool = False) -> ort.SessionOptions:
    """
    Session options of the deployed pass.

    :param threads: Intra-op threads (1: the deployment setting, and the fastest at batch 1)
    :param prepack: Let ONNX Runtime pack each ``Gemm``'s weights into its own layout (faster wide layers, one
        packed copy per session)
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3
    options.add_session_config_entry("session.disable_prepacking", "0" if prepack else "1")
    return options


def ort_value(array: np.ndarray, keep_alive: list) -> ort.OrtValue:
    """An ``OrtValue`` reading ``array`` in place; it is appended to ``keep_alive``, which must outlive the sessions."""
    value = ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(array))
    keep_alive.append(value)  # the OrtValue holds its numpy array
    return value


class BoundSession:
    """
    A session bound once to buffers: its inputs read ``inputs``' arrays, its outputs write ``outputs``' arrays.

    :param path: The ``.onnx`` file
    :param options: Its session options (:func:`session_options`, possibly with initializers added)
    :param inputs: Input name -> ``OrtValue`` over a buffer the caller fills before :meth:`run`
    :param outputs: Output name -> ``OrtValue`` over a buffer the caller reads after :meth:`run`
    """

    def __init__(
        self,
        path: Union[str, Path],
        options: ort.SessionOptions,
        inputs: dict[str, ort.OrtValue],
        outputs: dict[str, ort.OrtValue],
    ) -> None:
        self._bind(ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"]), inputs, outputs, WARM_RUNS)

    @classmethod
    def on(
        cls,
        session: ort.InferenceSession,
        inputs: dict[str, ort.OrtValue],
        outputs: dict[str, ort.OrtValue],
        warm_runs: int = WARM_RUNS,
    ) -> BoundSession:
        """
        A new binding of an existing session (the session is shared, not copied).

        :param session: The session
        :param inputs: Input name -> ``OrtValue`` (every input the session declares)
        :param outputs: Output name -> ``OrtValue``
        :param warm_runs: Runs when bound (0: none, for a binding made during a step)
        """
        bound = cls.__new__(cls)
        bound._bind(session, inputs, outputs, warm_runs)
        return bound

    def _bind(
        self,
        session: ort.InferenceSession,
        inputs: dict[str, ort.OrtValue],
        outputs: dict[str, ort.OrtValue],
        warm_runs: int,
    ) -> None:
        self.session = session
        self.binding = session.io_binding()
        for name, value in inputs.items():
            self.binding.bind_ortvalue_input(name, value)
        for name, value in outputs.items():
            self.binding.bind_ortvalue_output(name, value)
        for _ in range(warm_runs):
            self.run()

    def run(self) -> None:
        """Run on the bound buffers."""
        self.session.run_with_iobinding(self.binding)

"""
The deployment runtime: exported graphs run with ONNX Runtime, only the chosen configuration (numpy + onnxruntime only).

``python -m sb3_modec export --model model.zip --output DIR`` writes the folder a runtime loads:
:mod:`sb3_modec.runtime.export` (MoDeC) and :mod:`sb3_modec.runtime.baseline_export` (the baselines; torch, onnx)
write it, and :func:`load_runtime` loads it with its method's runtime: :class:`ModularRuntime` (MoDeC: pi_ms, then
only the selected modules), :class:`BudgetedRuntime` (DS-Net, RL-AA: the gate, then the chosen width or actor) or
:class:`D2NNRuntime` (the control nodes, then only the modules they keep) or :class:`DRNetRuntime` (cell by cell,
the gates, then only the active paths).
Importing this package imports neither torch, gymnasium nor Stable-Baselines3, so it runs on a board with
``pip install numpy onnxruntime`` and this package's files. :mod:`sb3_modec.runtime.compiled` and
:mod:`~sb3_modec.runtime.compiled_baselines` (not imported here: the ``jit`` extra, numba and scipy) run the same
folders on numba-compiled functions instead of ONNX Runtime sessions (``load_compiled_runtime``, any method).

Layout: what runs on the board (numpy + onnxruntime): ``base`` (:class:`StepRuntime`, the step's buffers),
``sessions`` (bound, warmed sessions), ``manifest``, ``load``, ``masked_actor`` (the soft-modular actor's mask
sessions), ``runtime`` (MoDeC), ``budgeted``, ``d2nn``, ``drnet``, and with numba ``compiled`` / ``compiled_pass``
(MoDeC) and ``compiled_baselines`` / ``compiled_baseline_pass``;
what writes the folders (onnx; the ``export`` modules also torch): ``graphs`` (MoDeC's and D2NN's actor),
``baseline_graphs``, ``drnet_graphs``, ``export``, ``baseline_export``.
"""

from sb3_modec.runtime.base import StepRuntime
from sb3_modec.runtime.budgeted import BudgetedRuntime
from sb3_modec.runtime.d2nn import D2NNRuntime
from sb3_modec.runtime.drnet import DRNetRuntime
from sb3_modec.runtime.load import load_runtime
from sb3_modec.runtime.masked_actor import MaskedActorRuntime, mask_key
from sb3_modec.runtime.runtime import ModularRuntime, load_manifest

__all__ = [
    "BudgetedRuntime",
    "D2NNRuntime",
    "DRNetRuntime",
    "MaskedActorRuntime",
    "ModularRuntime",
    "StepRuntime",
    "load_manifest",
    "load_runtime",
    "mask_key",
]

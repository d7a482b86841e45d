"""The evaluation's pass on the deployment runtime: what a device with ``runs_runtime`` (``host:onnx``, ``host:jit``) times.

Every method is timed the same way there: its configuration choice and the chosen configuration's graph on ONNX
Runtime inside the timed call, the conversion of the action outside it (:class:`RuntimePass` for MoDeC,
:class:`BaselineRuntimePass` for the four baselines). The policy is exported once
(:func:`sb3_modec.runtime.export.export_runtime` or :func:`sb3_modec.runtime.baseline_export.export_baseline`, into a
temporary folder that lives as long as the policy) and its runtime is reused by every pass of that policy: a
snapshot of the weights at the first use, so an evaluation must not train the policy in between (it never does).
"""

from __future__ import annotations

import tempfile
import weakref
from collections.abc import Sequence
from typing import Optional, Union

import numpy as np
import torch as th

from sb3_modec.baselines.budgeted import BudgetedPolicy
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.evaluation.baseline_methods import BaselinePass, BaselinePolicy, step_k
from sb3_modec.evaluation.methods import PolicyPass, with_budget_k
from sb3_modec.modec.policies import MoDeCPolicy

#: States on which the export collects the masks pi_ms picks for every K (the runtime builds their sessions when it
#: loads), and at most how many of those masks (the most frequent) get a session
EXPORT_STATES = 256
EXPORT_MASKS = 1024
#: Random masks per K the random-modules method draws from on the runtime (their sessions are built once)
RANDOM_POOL = 8
#: (id(policy), threads, backend) -> runtime; an entry is dropped when its policy is garbage collected
_RUNTIMES: dict[tuple[int, int, str], object] = {}
#: id(runtime) -> K -> random masks (see random_pool), and the draws among them
_RANDOM_POOLS: dict[int, dict[int, list[np.ndarray]]] = {}
_RANDOM_DRAWS = np.random.default_rng(0)


def random_pool(runtime, k: int) -> list[np.ndarray]:
    """
    The random-modules method's masks with K modules on the runtime: :data:`RANDOM_POOL` uniformly random masks per
    K, drawn once (seeded) and prepared, so that the baseline's steps run specialised sessions as pi_ms's do.
    """
    pools = _RANDOM_POOLS.setdefault(id(runtime), {})
    if k not in pools:
        rng = np.random.default_rng(k)
        n = runtime.total_modules
        pools[k] = [np.isin(np.arange(n), rng.choice(n, k, replace=False)) for _ in range(RANDOM_POOL)]
        runtime.prepare(pools[k], skip_missing=True)
    return pools[k]


def runtime_settings(device: object) -> dict[str, object]:
    """The ``threads`` and ``backend`` of the runtime a device that ``runs_runtime`` times (:func:`policy_runtime`)."""
    return {"threads": getattr(device, "threads", 1), "backend": getattr(device, "backend", "onnx")}


def check_backend(backend: str) -> None:
    """A ``ValueError`` for a backend other than ONNX Runtime (``"onnx"``) and the compiled one (``"compiled"``)."""
    if backend not in ("onnx", "compiled"):
        raise ValueError(f"backend must be 'onnx' or 'compiled', got {backend!r}")


def compiled_runtime(folder: str):  # -> sb3_modec.runtime.StepRuntime
    """The compiled backend on an exported folder (any method's), with a ``ValueError`` naming the jit extra where it
    is missing."""
    try:
        from sb3_modec.runtime.compiled_baselines import load_compiled_runtime
    except ImportError as error:
        raise ValueError(f"the host:jit device needs the jit extra (pip install 'sb3-modec[jit]'): {error}") from error
    return load_compiled_runtime(folder)


def policy_runtime(
    policy: Union[MoDeCPolicy, BaselinePolicy],
    threads: int = 1,
    states: Optional[Sequence[dict[str, np.ndarray]]] = None,
    backend: str = "onnx",
):  # -> sb3_modec.runtime.StepRuntime
    """
    The deployment runtime of a policy, MoDeC's or a baseline's (exported on first use, then cached while the policy
    lives).

    :param policy: The policy
    :param threads: ONNX Runtime intra-op threads
    :param states: Env observations on which the export collects the masks pi_ms (or D2NN's control nodes) pick, as
        a deployment exports with ``export --env`` (the calibration passes the policy's own rollouts); ``None``:
        sampled states. Only the first call of a policy exports: later ones reuse its runtime
    :param backend: ``"onnx"`` (ONNX Runtime) or ``"compiled"`` (the compiled backend, see
        :class:`~sb3_modec.devices.RuntimeHostDevice`); every method has both
    """
    key = (id(policy), threads, backend)
    if key not in _RUNTIMES:
        check_backend(backend)
        try:
            from sb3_modec.runtime import load_runtime
            from sb3_modec.runtime.baseline_export import export_baseline
            from sb3_modec.runtime.export import export_runtime
        except ImportError as error:
            raise ValueError(
                f"the host:onnx device runs the deployment runtime, which needs the export extra "
                f"(pip install 'sb3-modec[export]'): {error}"
            ) from error
        folder = tempfile.TemporaryDirectory(prefix="sb3_modec_runtime_")
        arrays = None
        if states is not None:
            arrays = tuple(
                np.stack([np.asarray(obs[key], np.float32).reshape(-1) for obs in states]) for key in ("observation", "task")
            )
        export = export_runtime if isinstance(policy, MoDeCPolicy) else export_baseline
        report = export(policy, folder.name, states=arrays, num_states=EXPORT_STATES, max_masks=EXPORT_MASKS, check=16)  # type: ignore[operator]
        if not report.max_error < 1e-4:
            raise ValueError(f"the exported runtime differs from predict by {report.max_error:.2e}")
        runtime = compiled_runtime(folder.name) if backend == "compiled" else load_runtime(folder.name, threads=threads)
        runtime._folder_handle = folder  # type: ignore[attr-defined]  (removed with the runtime)
        _RUNTIMES[key] = runtime
        weakref.finalize(policy, _RUNTIMES.pop, key, None)
        weakref.finalize(policy, _RANDOM_POOLS.pop, id(runtime), None)
    return _RUNTIMES[key]


class RuntimePass(PolicyPass):
    """
    One batch-1 deployed pass of a policy with its current selector, run by the deployment runtime.

    Like :class:`sb3_modec.evaluation.methods.PolicyPass`: the mask defining the :class:`PassCost` is chosen
    beforehand (untimed, with the policy's device adapter, looked up once: :attr:`obs` carries ``[K, 0]``), and calling
    the object runs the pass. ``"ms"`` runs pi_ms and the actor on the runtime (K from that mask); ``"full"`` the full
    net's session; ``"random"`` and ``"fixed"`` the actor on the mask drawn beforehand (for ``"random"``, from a pool of
    random masks per K whose sessions are built once, :func:`random_pool`); ``"ims"`` pi_ims's K picks and the actor
    on the runtime (:meth:`~sb3_modec.runtime.ModularRuntime.act_iterative`). :attr:`action` holds the action in the
    policy's [-1, 1] scale, as the eager pass's.

    A mask without a session runs the generic graph, timed as it is (and counted by the runtime's ``misses``);
    :meth:`prepare_session` builds the session (the calibration does, then times the pass again).

    :param policy: The policy
    :param obs: Batch-1 Dict observation tensors
    :param runtime: The policy's runtime (:func:`policy_runtime`)
    """

    def __init__(self, policy: MoDeCPolicy, obs: dict[str, th.Tensor], runtime) -> None:
        # Not PolicyPass.__init__: its mask comes from the eager torch selector, a millisecond of torch dispatch run
        # right before the timed call, which a board running this runtime never runs (and which left every timed call
        # cache-cold). pi_ms's mask comes from the runtime's own selector instead (the same top-K, tested).
        self.policy, self.runtime, self.selector = policy, runtime, policy.selector
        self._observation = obs["observation"].cpu().numpy().astype(np.float32).reshape(1, -1)
        self._task = obs["task"].cpu().numpy().astype(np.float32).reshape(1, -1)
        self._env_action: Optional[np.ndarray] = None
        self.obs = with_budget_k(policy, obs)  # the adapter's lookup, once: the selectors below see [K, 0]
        k = int(self.obs["budget"][0, 0])
        if self.selector == "ms":
            mask = runtime.select(self._observation, self._task, k)
        elif self.selector == "random":  # one of the K's pool of random masks (see random_pool)
            pool = random_pool(runtime, k)
            mask = pool[int(_RANDOM_DRAWS.integers(len(pool)))]
        elif self.selector == "full":
            mask = np.ones(policy.total_modules, dtype=bool)
        elif self.selector == "ims":
            mask = runtime.select_iterative(self._observation, self._task, k)
        else:  # "fixed": the policy's own mask
            with th.no_grad():
                mask = policy.select_mask(self.obs, deterministic=True).cpu().numpy() > 0.5
        self._mask = mask
        self.mask = th.as_tensor(mask, dtype=th.float32)
        self.k = int(np.count_nonzero(mask))

    def prepare_session(self) -> int:
        """Build the session of this pass's mask if it has none (and its pattern a template); return how many were built."""
        return self.runtime.prepare([self._mask], skip_missing=True)

    @property
    def action(self) -> Optional[th.Tensor]:  # type: ignore[override]
        """The last call's action in the policy's [-1, 1] scale, as the eager pass's (converted outside the timing)."""
        if self._env_action is None:
            return None
        return th.as_tensor(self.policy.scale_action(self._env_action.reshape(1, -1)))

    def __call__(self) -> np.ndarray:
        runtime = self.runtime
        if self.selector == "ms":
            action = runtime.act(self._observation, self._task, self.k)
        elif self.selector == "full":
            action = runtime.full_action(self._observation, self._task)
        elif self.selector == "ims":
            action = runtime.act_iterative(self._observation, self._task, self.k)
        else:
            action = runtime.run_actor(self._observation, self._task, self._mask)
        self._env_action = action
        return action


def prepare_baseline_runtime(
    policy: BaselinePolicy,
    threads: int,
    states: Sequence[dict[str, np.ndarray]],
    export_states: Optional[Sequence[dict[str, np.ndarray]]] = None,
    backend: str = "onnx",
):
    """
    A baseline's runtime with every session its passes on ``states`` need, built before any pass is timed (as a
    deployment builds them at load): exported (on ``export_states``, default ``states``) if not yet, then the
    sessions of D2NN's masks and DRNet's cell paths on ``states`` built (DS-Net's and RL-AA's configurations all have
    sessions from the start).

    :return: the runtime (:func:`policy_runtime`)
    """
    runtime = policy_runtime(policy, threads, states=states if export_states is None else export_states, backend=backend)
    if not isinstance(policy, BudgetedPolicy):  # a session per configuration
        for state in states:
            runtime.prepare_state(state["observation"], state["task"])
    return runtime


class BaselineRuntimePass(BaselinePass):
    """
    One batch-1 pass of a baseline on its deployment runtime: its :class:`PassCost` and a closure running it.

    As :class:`~sb3_modec.evaluation.baseline_methods.BaselinePass` on the eager path: the configuration defining
    the cost is chosen beforehand (untimed), by the runtime's own choice network (the gate or the control nodes:
    the policy's ``configuration``, tested), so that no torch runs right before the timed call; its cost is the
    policy's ``pass_cost``. The module budget K is the adapter's for the step's time budget (when an adapter is set
    and the budget is > 0), also chosen beforehand, as :class:`RuntimePass` chooses MoDeC's: every method's timed
    call is its networks' step, not the adapter's lookup (which ran inside this call before, and made every timed
    step slower than the calibration's passes, which run without an adapter). Calling the object runs the pass as
    deployed: the runtime's ``act``, i.e. the choice network and the chosen configuration's graph. :attr:`action` is
    the action in the policy's [-1, 1] scale, converted outside the timing.

    :param policy: The baseline's policy
    :param observation: A Dict observation (arrays, no batch dimension)
    :param runtime: Its runtime (:func:`policy_runtime`)
    :param adapter: Device adapter turning the time budget into K (``None``: the K of the observation)
    :param on_infeasible: The adapter's ``predict_k`` setting for budgets below what K = 1 needs
    """

    def __init__(
        self,
        policy: BaselinePolicy,
        observation: dict[str, np.ndarray],
        runtime,
        adapter: Optional[DeviceAdapter] = None,
        on_infeasible: str = "raise",
    ) -> None:
        # Not BaselinePass.__init__: its configuration comes from the torch policy, right before the timed call; the
        # runtime's own choice network picks it here (the same configuration, tested). The cost is BaselinePass's.
        self.policy, self.runtime = policy, runtime
        #: The module budget K the method is given for this step
        self.k = step_k(observation, adapter, on_infeasible)
        self._observation = np.asarray(observation["observation"], np.float32).reshape(1, -1)
        self._task = np.asarray(observation["task"], np.float32).reshape(1, -1)
        if isinstance(policy, BudgetedPolicy):
            self.configuration = runtime.choose(self._observation, self._task, self.k)
        else:  # D2NN's mask, DRNet's edge gates (the K of the observation is only checked)
            self.configuration = th.as_tensor(runtime.choose(self._observation, self._task), dtype=th.float32)
        self._env_action: Optional[np.ndarray] = None

    def prepare_session(self) -> int:
        """
        Build the sessions this observation's configuration needs if it has none (D2NN's masks, DRNet's paths; DS-Net's
        and RL-AA's configurations all have sessions from the export); return how many were built.
        """
        if isinstance(self.policy, BudgetedPolicy):
            return 0
        return self.runtime.prepare_state(self._observation[0], self._task[0])

    @property
    def action(self) -> Optional[th.Tensor]:  # type: ignore[override]
        """The last call's action in the policy's [-1, 1] scale, as the eager pass's (converted outside the timing)."""
        if self._env_action is None:
            return None
        return th.as_tensor(self.policy.scale_action(self._env_action.reshape(1, -1)))

    def __call__(self) -> np.ndarray:
        self._env_action = self.runtime.act(self._observation, self._task, self.k)
        return self._env_action

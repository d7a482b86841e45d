"""
Export a baseline's policy for its deployment runtime (:func:`sb3_modec.runtime.load_runtime`): needs torch and onnx.

What each method's folder holds (beside ``manifest.json``, whose ``method`` names the runtime that loads it):

* DS-Net, RL-AA (:class:`~sb3_modec.runtime.budgeted.BudgetedRuntime`): ``gate.onnx`` and one
  ``configuration_<i>.onnx`` per configuration (a DS-Net width, an RL-AA actor);
* D2NN (:class:`~sb3_modec.runtime.d2nn.D2NNRuntime`): ``control_nodes.onnx`` and MoDeC's actor part (weights,
  count-pattern templates, generic graph: :func:`~sb3_modec.runtime.export.write_masked_actor`), with the masks
  the control nodes pick on the export's states listed for sessions at load.

A per-condition model (D2NN, DRNet) is one zip, so one folder: a set of conditions is a set of folders.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch as th

from sb3_modec.baselines.budgeted import BudgetedPolicy
from sb3_modec.baselines.d2nn.policies import D2NNPolicy
from sb3_modec.baselines.dsnet.policies import DSNetPolicy
from sb3_modec.baselines.rlaa.policies import RLAAPolicy
from sb3_modec.runtime.base import StepRuntime
from sb3_modec.runtime.baseline_graphs import gate_graph, logits_graph, mlp_actor_graph
from sb3_modec.runtime.budgeted import GATE_FILE, configuration_file
from sb3_modec.runtime.d2nn import CONTROL_NODES_FILE
from sb3_modec.runtime.export import (
    DEFAULT_STATES,
    actor_arrays,
    check_box_actions,
    check_observations,
    mlp_arrays,
    output_folder,
    sample_states,
    write_manifest,
    write_masked_actor,
)
from sb3_modec.runtime.graphs import WeightLayout, save_checked
from sb3_modec.runtime.load import load_runtime
from sb3_modec.runtime.masked_actor import mask_key

#: The policy class of each method with a baseline runtime, by the manifest's method name
BASELINE_POLICIES = {"dsnet": DSNetPolicy, "rlaa": RLAAPolicy, "d2nn": D2NNPolicy}
#: A baseline's policy (a key's class of :data:`BASELINE_POLICIES`)
BaselinePolicy = Union[BudgetedPolicy, D2NNPolicy]


@dataclass(frozen=True)
class BaselineExportReport:
    """
    What :func:`export_baseline` wrote.

    :param folder: The folder
    :param method: The manifest's method name
    :param graphs: Number of graphs written
    :param max_error: Largest ``|runtime - predict|`` over the check observations (``nan`` without a check)
    :param checked: Number of observations checked
    """

    folder: Path
    method: str
    graphs: int
    max_error: float
    checked: int


def baseline_method(policy: th.nn.Module) -> str:
    """The method name of a baseline's policy (a key of :data:`BASELINE_POLICIES`), or a ``ValueError``."""
    for name, policy_class in BASELINE_POLICIES.items():
        if isinstance(policy, policy_class):
            return name
    raise ValueError(
        f"{type(policy).__name__} has no baseline runtime; the baselines with one are {sorted(BASELINE_POLICIES)}"
    )


def _dims(policy: BaselinePolicy) -> dict[str, object]:
    observation = policy.observation_space["observation"]  # type: ignore[index]
    return dict(
        observation_dim=int(np.prod(observation.shape)),
        observation_shape=list(observation.shape),
        num_tasks=int(np.prod(policy.observation_space["task"].shape)),  # type: ignore[index]
        action_dim=int(policy.action_space.shape[0]),  # type: ignore[index]
        num_budgets=int(policy.num_budgets),
    )


def configuration_layers(policy: BudgetedPolicy, index: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """
    The layers configuration ``index`` runs, ``x @ W + b`` convention: its net at its width (DS-Net's slices), the
    output layer cut to the mean's rows (the first ``action_dim``: the log std does not act).
    """
    net, width = policy.actor.configuration_net(index)
    action_dim = int(policy.action_space.shape[0])  # type: ignore[index]
    layers = [(weight.detach().cpu().numpy().T, bias.detach().cpu().numpy()) for weight, bias in net.sliced(width)]
    weight, bias = layers[-1]
    layers[-1] = (weight[:, :action_dim], bias[:action_dim])
    return [(np.ascontiguousarray(weight, np.float32), np.ascontiguousarray(bias, np.float32)) for weight, bias in layers]


def export_budgeted(policy: BudgetedPolicy, folder: Path) -> int:
    """Write a DS-Net or RL-AA folder (see the module docstring); return the number of graphs."""
    dims = _dims(policy)
    low, high = policy.action_space.low, policy.action_space.high  # type: ignore[union-attr]
    feasible = policy.gate.feasible.cpu().numpy()
    observation_dim, num_tasks = int(dims["observation_dim"]), int(dims["num_tasks"])  # type: ignore[call-overload]
    save_checked(gate_graph(mlp_arrays(policy.gate.net), observation_dim, num_tasks, feasible), str(folder / GATE_FILE))
    names = []
    for index in range(policy.num_configurations):
        model = mlp_actor_graph(configuration_layers(policy, index), observation_dim, num_tasks, low, high)
        names.append(configuration_file(index))
        save_checked(model, str(folder / names[-1]))
    write_manifest(folder, dict(method=baseline_method(policy), **dims, configurations=names))
    return 1 + len(names)


def control_masks(policy: D2NNPolicy, states: np.ndarray, tasks: np.ndarray) -> Counter:
    """How often D2NN's control nodes (deterministic) keep each mask over the states: mask key -> count."""
    inputs = th.cat([th.as_tensor(states).flatten(1), th.as_tensor(tasks)], dim=1).to(policy.device)
    with th.no_grad():
        masks = policy.control_nodes.masks_from_logits(policy.control_nodes.net(inputs), deterministic=True)
    return Counter(mask_key(mask) for mask in masks.cpu().numpy())


def export_d2nn(policy: D2NNPolicy, folder: Path, states: tuple[np.ndarray, np.ndarray], max_masks: int) -> int:
    """Write a D2NN folder (see the module docstring); return the number of graphs."""
    layout = WeightLayout(actor_arrays(policy.actor, policy.action_space))  # type: ignore[arg-type]
    content = write_masked_actor(policy, folder, layout, control_masks(policy, *states), max_masks)
    layers = mlp_arrays(policy.control_nodes.net)
    save_checked(logits_graph(layers, content["observation_dim"], content["num_tasks"]), str(folder / CONTROL_NODES_FILE))
    write_manifest(folder, dict(method="d2nn", **content, num_budgets=policy.num_budgets, target_budget=policy.target_budget))
    return 2 + len(content["templates"])


def export_baseline(
    policy: BaselinePolicy,
    folder: Union[str, Path],
    states: Optional[tuple[np.ndarray, np.ndarray]] = None,
    num_states: int = DEFAULT_STATES,
    max_masks: int = 256,
    check: int = 64,
    seed: int = 0,
) -> BaselineExportReport:
    """
    Write the folder a baseline's runtime loads (see the module docstring), then check it against ``predict``.

    :param policy: The baseline's policy
    :param folder: Output folder (created; an existing runtime folder is replaced, any other non-empty one refused)
    :param states: ``(states, task one-hots)`` of env states on which to collect the configurations the policy
        picks, for the methods whose sessions are built per configuration (D2NN's masks; DS-Net's and RL-AA's
        configurations all get a session), else ``num_states`` sampled ones
        (:func:`~sb3_modec.runtime.export.sample_states`)
    :param num_states: Number of sampled states when ``states`` is ``None``
    :param max_masks: At most this many of D2NN's masks (the most frequent) get a session at load
    :param check: Random observations (and K) on which the runtime is compared with ``predict`` (0: no check)
    :param seed: Seed of the sampled and the check observations
    """
    method = baseline_method(policy)
    check_box_actions(policy)
    folder = output_folder(folder)
    if isinstance(policy, BudgetedPolicy):
        graphs = export_budgeted(policy, folder)
    else:
        graphs = export_d2nn(policy, folder, sample_states(policy, num_states, seed) if states is None else states, max_masks)
    max_error = float("nan")
    if check > 0:
        max_error = check_baseline_runtime(policy, load_runtime(folder), check, seed)
    return BaselineExportReport(folder, method, graphs, max_error, check)


def check_baseline_runtime(policy: BaselinePolicy, runtime: StepRuntime, count: int, seed: int = 0) -> float:
    """
    Largest ``|runtime.predict - policy.predict(deterministic=True)|`` over random observations and K, a one-model
    baseline with the selector its runtime exports (its gate).

    :param policy: The exported policy
    :param runtime: Its runtime
    :param count: Number of observations
    :param seed: Seed of the observations and K
    """
    observations = check_observations(policy, count, policy.num_budgets, seed)
    with exported_selector(policy), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a mask without a session runs the generic graph: checked as well
        errors = [
            float(np.abs(runtime.predict(obs) - policy.predict(obs, deterministic=True)[0]).max()) for obs in observations
        ]
    return float(max(errors))


@contextmanager
def exported_selector(policy: BaselinePolicy) -> Iterator[None]:
    """Run a one-model baseline with its gate (what its runtime exports), then restore its selector."""
    if not isinstance(policy, BudgetedPolicy):
        yield
        return
    saved = (policy.selector, policy.fixed_configuration)
    policy.set_selector("gate")
    try:
        yield
    finally:
        policy.set_selector(saved[0], saved[1] if saved[0] == "fixed" else None)

"""
Export a baseline's policy for its deployment runtime (:func:`sb3_modec.runtime.load_runtime`): needs torch and onnx.

What each method's folder holds (beside ``manifest.json``, whose ``method`` names the runtime that loads it):

* DS-Net, RL-AA (:class:`~sb3_modec.runtime.budgeted.BudgetedRuntime`): ``gate.onnx`` and one
  ``configuration_<i>.onnx`` per configuration (a DS-Net width, an RL-AA actor), and ``weights.bin`` with the
  gate's and every configuration's layers and the action bounds, which the compiled backend reads
  (:mod:`sb3_modec.runtime.compiled_baselines`; the graphs embed their own copies);
* D2NN (:class:`~sb3_modec.runtime.d2nn.D2NNRuntime`): ``control_nodes.onnx`` and MoDeC's actor part (weights,
  count-pattern templates, generic graph: :func:`~sb3_modec.runtime.export.write_masked_actor`), with the masks
  the control nodes pick on the export's states listed for sessions at load; the weights file also holds the
  control nodes' layers, for the compiled backend;
* DRNet (:class:`~sb3_modec.runtime.drnet.DRNetRuntime`): ``weights.bin``, ``stem.onnx``, the generic cells and
  one cell template per used-edge pattern seen on the export's states (:mod:`sb3_modec.runtime.drnet_graphs`).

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
import onnx
import torch as th

from sb3_modec.baselines.budgeted import BudgetedPolicy
from sb3_modec.baselines.d2nn.policies import D2NNPolicy
from sb3_modec.baselines.drnet.policies import DRNetPolicy
from sb3_modec.baselines.dsnet.policies import DSNetPolicy
from sb3_modec.baselines.rlaa.policies import RLAAPolicy
from sb3_modec.runtime.base import StepRuntime
from sb3_modec.runtime.baseline_graphs import gate_graph, logits_graph, mlp_actor_graph
from sb3_modec.runtime.budgeted import GATE_FILE, GATE_PREFIX, configuration_file, configuration_prefix
from sb3_modec.runtime.d2nn import CONTROL_NODES_FILE, CONTROL_NODES_PREFIX
from sb3_modec.runtime.drnet import STEM_FILE, used_edges
from sb3_modec.runtime.drnet_graphs import cell_file, cell_graph, pattern_key, stem_graph
from sb3_modec.runtime.export import (
    DEFAULT_STATES,
    MAX_TEMPLATES,
    actor_arrays,
    check_box_actions,
    check_observations,
    linear_arrays,
    mlp_arrays,
    output_folder,
    sample_states,
    write_manifest,
    write_masked_actor,
)
from sb3_modec.runtime.graphs import WEIGHTS_FILE, WeightLayout, save_checked
from sb3_modec.runtime.load import load_runtime
from sb3_modec.runtime.masked_actor import mask_key

#: The policy class of each method with a baseline runtime, by the manifest's method name
BASELINE_POLICIES = {"dsnet": DSNetPolicy, "rlaa": RLAAPolicy, "d2nn": D2NNPolicy, "drnet": DRNetPolicy}
#: A baseline's policy (a key's class of :data:`BASELINE_POLICIES`)
BaselinePolicy = Union[BudgetedPolicy, D2NNPolicy, DRNetPolicy]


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


def layer_arrays(prefix: str, layers: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """An MLP's layers as named arrays of a weights file: ``<prefix>0.w``, ``<prefix>0.b``, ``<prefix>1.w`` ..."""
    arrays = {}
    for index, (weight, bias) in enumerate(layers):
        arrays[f"{prefix}{index}.w"], arrays[f"{prefix}{index}.b"] = weight, bias
    return arrays


def export_budgeted(policy: BudgetedPolicy, folder: Path) -> int:
    """Write a DS-Net or RL-AA folder (see the module docstring); return the number of graphs."""
    dims = _dims(policy)
    low, high = policy.action_space.low, policy.action_space.high  # type: ignore[union-attr]
    feasible = policy.gate.feasible.cpu().numpy()
    observation_dim, num_tasks = int(dims["observation_dim"]), int(dims["num_tasks"])  # type: ignore[call-overload]
    gate_layers = mlp_arrays(policy.gate.net)
    save_checked(gate_graph(gate_layers, observation_dim, num_tasks, feasible), str(folder / GATE_FILE))
    arrays = {"low": np.asarray(low, np.float32), "high": np.asarray(high, np.float32)}
    arrays.update(layer_arrays(GATE_PREFIX, gate_layers))
    names = []
    for index in range(policy.num_configurations):
        layers = configuration_layers(policy, index)
        arrays.update(layer_arrays(configuration_prefix(index), layers))
        model = mlp_actor_graph(layers, observation_dim, num_tasks, low, high)
        names.append(configuration_file(index))
        save_checked(model, str(folder / names[-1]))
    layout = WeightLayout(arrays)  # the compiled backend's (sb3_modec.runtime.compiled_baselines); the graphs embed theirs
    layout.write(str(folder / WEIGHTS_FILE))
    write_manifest(
        folder,
        dict(
            method=baseline_method(policy),
            **dims,
            configurations=names,
            feasible=feasible.astype(int).tolist(),
            weights={name: [offset, list(shape)] for name, (offset, shape) in layout.entries.items()},
        ),
    )
    return 1 + len(names)


def control_masks(policy: D2NNPolicy, states: np.ndarray, tasks: np.ndarray) -> Counter:
    """How often D2NN's control nodes (deterministic) keep each mask over the states: mask key -> count."""
    inputs = th.cat([th.as_tensor(states).flatten(1), th.as_tensor(tasks)], dim=1).to(policy.device)
    with th.no_grad():
        masks = policy.control_nodes.masks_from_logits(policy.control_nodes.net(inputs), deterministic=True)
    return Counter(mask_key(mask) for mask in masks.cpu().numpy())


def export_d2nn(
    policy: D2NNPolicy, folder: Path, states: tuple[np.ndarray, np.ndarray], max_masks: int, max_templates: int
) -> int:
    """Write a D2NN folder (see the module docstring); return the number of graphs."""
    layers = mlp_arrays(policy.control_nodes.net)
    arrays = actor_arrays(policy.actor, policy.action_space)  # type: ignore[arg-type]
    layout = WeightLayout({**arrays, **layer_arrays(CONTROL_NODES_PREFIX, layers)})  # the compiled backend reads them
    content = write_masked_actor(policy, folder, layout, control_masks(policy, *states), max_masks, max_templates)
    save_checked(logits_graph(layers, content["observation_dim"], content["num_tasks"]), str(folder / CONTROL_NODES_FILE))
    write_manifest(folder, dict(method="d2nn", **content, num_budgets=policy.num_budgets, target_budget=policy.target_budget))
    return 2 + len(content["templates"])


def drnet_patterns(policy: DRNetPolicy, states: np.ndarray, tasks: np.ndarray) -> Counter:
    """How often each (cell, used-edge pattern) occurs in DRNet's deterministic pass over the states."""
    net = policy.actor.net
    obs = {"observation": th.as_tensor(states).to(policy.device), "task": th.as_tensor(tasks).to(policy.device)}
    with th.no_grad():
        gates = policy.actor.gated_params(obs, "deterministic")[2].cpu().numpy() > 0.5  # (B, C, E)
    counter: Counter = Counter()
    for sample in gates:
        for cell, cell_gates in enumerate(sample):
            counter[(cell, pattern_key(used_edges(cell_gates, net.edge_sources, net.edge_targets)))] += 1
    return counter


def export_drnet(policy: DRNetPolicy, folder: Path, states: tuple[np.ndarray, np.ndarray], max_sessions: int) -> int:
    """Write a DRNet folder (see the module docstring); return the number of graphs."""
    net, dims = policy.actor.net, _dims(policy)
    arrays: dict[str, np.ndarray] = {}
    arrays["stem.w"], arrays["stem.b"] = linear_arrays(net.stem)
    for cell in range(net.num_cells):
        for index, (weight, bias) in enumerate(mlp_arrays(net.gates[cell])):
            arrays[f"cell{cell}.gate{index}.w"], arrays[f"cell{cell}.gate{index}.b"] = weight, bias
        arrays[f"cell{cell}.node.w"] = net.node_weights[cell].detach().cpu().numpy()  # (P, W, W): x @ W, as addmm
        arrays[f"cell{cell}.node.b"] = net.node_biases[cell].detach().cpu().numpy()
    arrays["mu.w"], arrays["mu.b"] = linear_arrays(policy.actor.mu)
    arrays["low"] = np.asarray(policy.action_space.low, np.float32)  # type: ignore[union-attr]
    arrays["high"] = np.asarray(policy.action_space.high, np.float32)  # type: ignore[union-attr]
    layout = WeightLayout(arrays)
    layout.write(str(folder / WEIGHTS_FILE))
    gate_layers = len(mlp_arrays(net.gates[0]))
    observation_dim, num_tasks = int(dims["observation_dim"]), int(dims["num_tasks"])  # type: ignore[call-overload]
    save_checked(stem_graph(layout, observation_dim, num_tasks, gate_layers), str(folder / STEM_FILE))
    frequent = drnet_patterns(policy, *states)
    full = pattern_key([True] * net.num_edges)
    for cell in range(net.num_cells):
        frequent[(cell, full)] += 1  # the full-capacity path
    sessions = [pair for pair, _ in frequent.most_common(max_sessions)]
    tails = ("gate", "head") if net.num_cells > 1 else ("head",)
    edges = (net.edge_sources, net.edge_targets)
    generic = {tail: cell_file(None, tail) for tail in tails}
    for tail, name in generic.items():
        save_checked(cell_graph(layout, *edges, None, tail, gate_layers), str(folder / name))
    templates = {}
    for pattern in sorted({key for _, key in sessions}):
        templates[pattern] = {tail: cell_file(pattern, tail) for tail in tails}
        for tail, name in templates[pattern].items():
            used = [bit == "1" for bit in pattern]
            onnx.save(cell_graph(layout, *edges, used, tail, gate_layers), str(folder / name))
    write_manifest(
        folder,
        dict(
            method="drnet",
            **dims,
            target_budget=policy.target_budget,
            num_cells=net.num_cells,
            node_width=net.node_width,
            edge_sources=list(net.edge_sources),
            edge_targets=list(net.edge_targets),
            gate_layers=gate_layers,
            weights={name: [offset, list(shape)] for name, (offset, shape) in layout.entries.items()},
            templates=templates,
            generic=generic,
            sessions=[list(pair) for pair in sessions],
        ),
    )
    return 1 + len(generic) + sum(len(names) for names in templates.values())


def export_baseline(
    policy: BaselinePolicy,
    folder: Union[str, Path],
    states: Optional[tuple[np.ndarray, np.ndarray]] = None,
    num_states: int = DEFAULT_STATES,
    max_masks: int = 256,
    max_templates: int = MAX_TEMPLATES,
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
    :param max_masks: At most this many of D2NN's masks, or DRNet's (cell, pattern) pairs (the most frequent), get
        a session at load (DRNet gets templates for those pairs' patterns only: another runs its generic cell)
    :param max_templates: D2NN's count-pattern templates as MoDeC's (:func:`~sb3_modec.runtime.export.export_runtime`)
    :param check: Random observations (and K) on which the runtime is compared with ``predict`` (0: no check)
    :param seed: Seed of the sampled and the check observations
    """
    method = baseline_method(policy)
    check_box_actions(policy)
    folder = output_folder(folder)
    if isinstance(policy, BudgetedPolicy):
        graphs = export_budgeted(policy, folder)
    else:
        states = sample_states(policy, num_states, seed) if states is None else states
        if isinstance(policy, D2NNPolicy):
            graphs = export_d2nn(policy, folder, states, max_masks, max_templates)
        else:
            graphs = export_drnet(policy, folder, states, max_masks)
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

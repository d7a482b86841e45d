"""
Export a MoDeC policy for the deployment runtime (:class:`sb3_modec.runtime.ModularRuntime`): needs torch and onnx.

The folder holds ``manifest.json`` (a versioned JSON file, :func:`sb3_modec.common.json_files.write_json_file`),
``weights.bin`` (the actor's weights, once, and pi_ms's and pi_ims's for the runtime's numpy selectors),
``selector.onnx`` (pi_ms's scores), ``generic.onnx`` (the dense masked actor, for any mask) and one template per
per-layer count pattern (``actor_<counts>.onnx``), see :mod:`sb3_modec.runtime.graphs`. The manifest also lists the
masks pi_ms and pi_ims pick on ``num_states`` states for every K: the runtime builds their sessions when it loads, so
the deployed pass does not stall on them.
"""

from __future__ import annotations

import shutil
import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
import onnx
import onnxruntime
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from torch import nn

from sb3_modec.common.json_files import write_json_file
from sb3_modec.modec.policies import MoDeCActor, MoDeCPolicy
from sb3_modec.runtime.base import observation_k
from sb3_modec.runtime.graphs import (
    GENERIC_NAME,
    WEIGHTS_FILE,
    WeightLayout,
    count_patterns,
    generic_graph,
    save_checked,
    selector_graph,
    template_graph,
    template_name,
)
from sb3_modec.runtime.manifest import MANIFEST_FILE, MANIFEST_FORMAT, MANIFEST_VERSION, read_manifest
from sb3_modec.runtime.masked_actor import mask_key
from sb3_modec.runtime.runtime import SELECTOR_FILE, ModularRuntime
from sb3_modec.version import __version__

#: Default number of states on which the masks pi_ms and pi_ims pick are collected (for every K)
DEFAULT_STATES = 256
#: Templates are written for every count pattern up to this many (624 for 4 x 4), else for the listed masks' only
MAX_TEMPLATES = 1024


@dataclass(frozen=True)
class ExportReport:
    """
    What :func:`export_runtime` wrote.

    :param folder: The folder
    :param masks: Number of masks listed for sessions at load
    :param templates: Number of count-pattern templates
    :param max_error: Largest ``|runtime - predict|`` over the check observations, of MoDeC's and MoDeC-I's passes
        (``nan`` without a check)
    :param checked: Number of (observation, K) pairs checked
    """

    folder: Path
    masks: int
    templates: int
    max_error: float
    checked: int


def linear_arrays(layer: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
    """A linear layer's (W (in, out), b (out,)): the ``x @ W + b`` convention of the graphs."""
    return layer.weight.detach().cpu().numpy().T, layer.bias.detach().cpu().numpy()


def mlp_arrays(net: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`linear_arrays` of each linear layer of an MLP, input-major (its activations are ReLUs)."""
    return [linear_arrays(layer) for layer in net if isinstance(layer, nn.Linear)]


def check_box_actions(policy: BasePolicy) -> None:
    """Only Box action spaces are exported (the action head unscales a tanh into the bounds)."""
    if not isinstance(policy.action_space, spaces.Box):
        raise ValueError(f"only Box action spaces can be exported, got {policy.action_space}")


def actor_arrays(actor: MoDeCActor, action_space: spaces.Box) -> dict[str, np.ndarray]:
    """
    A soft-modular actor's weights (``x @ W + b`` convention) and the action bounds, by the names the templates use
    (:func:`~sb3_modec.runtime.graphs.template_graph`), the module weights last (the big arrays).
    """
    net = actor.base_net
    if isinstance(net.output_layer, nn.Linear):
        raise ValueError("the runtime exports the actor's base net without an output layer (MoDeCActor's)")
    arrays: dict[str, np.ndarray] = {}
    arrays["enc.w"], arrays["enc.b"] = linear_arrays(net.state_encoder)
    arrays["task.w"] = net.task_embedding.weight.detach().cpu().numpy().T
    arrays["rh.w"], arrays["rh.b"] = linear_arrays(net.routing_hidden)
    for layer, head in enumerate(net.routing_heads):
        arrays[f"head{layer}.w"], arrays[f"head{layer}.b"] = linear_arrays(head)
    for layer, condition in enumerate(net.routing_conditions, start=1):
        arrays[f"cond{layer}.w"], arrays[f"cond{layer}.b"] = linear_arrays(condition)
    arrays["mu.w"], arrays["mu.b"] = linear_arrays(actor.mu)
    arrays["low"] = np.asarray(action_space.low, dtype=np.float32)
    arrays["high"] = np.asarray(action_space.high, dtype=np.float32)
    for layer in range(net.num_layers):
        arrays[f"mod{layer}.w"] = net.module_weights[layer].detach().cpu().numpy()
        arrays[f"mod{layer}.b"] = net.module_biases[layer].detach().cpu().numpy()
    return arrays


def weight_layout(policy: MoDeCPolicy) -> WeightLayout:
    """The actor's weights and action bounds (:func:`actor_arrays`), and pi_ms's and pi_ims's for the runtime's numpy
    selectors (``sel*`` and ``ims*``)."""
    check_box_actions(policy)
    arrays = actor_arrays(policy.actor, policy.action_space)  # type: ignore[arg-type]
    modules = {name: arrays.pop(name) for name in list(arrays) if name.startswith("mod")}
    for prefix, selector in (("sel", policy.ms_selector), ("ims", policy.ims_selector)):
        for index, (weight, bias) in enumerate(mlp_arrays(selector.net)):
            arrays[f"{prefix}{index}.w"], arrays[f"{prefix}{index}.b"] = weight, bias
    return WeightLayout({**arrays, **modules})  # last: the big arrays


def output_folder(folder: Union[str, Path]) -> Path:
    """An export's folder, created; an existing runtime folder (of any method) is replaced, any other non-empty one
    refused with a ``ValueError``."""
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        try:
            read_manifest(folder)
        except ValueError:
            raise ValueError(f"{folder} exists and is not an exported runtime folder: refusing to overwrite it") from None
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def write_manifest(folder: Path, content: dict) -> None:
    """Write an export's manifest (:mod:`sb3_modec.runtime.manifest`), with the versions that wrote it."""
    exported_by = (
        f"sb3_modec {__version__}, torch {th.__version__}, onnx {onnx.__version__}, onnxruntime {onnxruntime.__version__}"
    )
    write_json_file(folder / MANIFEST_FILE, MANIFEST_FORMAT, MANIFEST_VERSION, {**content, "exported_by": exported_by})


def check_observations(
    policy: BasePolicy, count: int, num_budgets: int, seed: int = 0, ks: Optional[Sequence[int]] = None
) -> list[dict[str, np.ndarray]]:
    """
    Dict observations on which an export is compared with ``predict``: :func:`sample_states` and K uniform in 1..N.

    :param policy: The exported policy
    :param count: Number of observations
    :param num_budgets: N, the largest module budget K
    :param seed: Seed of the states and K
    :param ks: K of each observation instead
    """
    states, tasks = sample_states(policy, count, seed + 1)
    rng = np.random.default_rng(seed + 2)
    ks = list(rng.integers(1, num_budgets + 1, size=count)) if ks is None else list(ks)
    shape = policy.observation_space["observation"].shape  # type: ignore[index]
    return [
        {"observation": state.reshape(shape), "task": task, "budget": np.array([k, 0.0], np.float32)}
        for state, task, k in zip(states, tasks, ks, strict=True)
    ]


def sample_states(policy: BasePolicy, num_states: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """
    States for the mask collection when no env states are given: uniform within the observation space's finite
    bounds (standard normal where a bound is infinite), each with a random task one-hot.

    :return: (num_states, obs_dim) states and (num_states, num_tasks) one-hots, float32
    """
    rng = np.random.default_rng(seed)
    box = policy.observation_space["observation"]  # type: ignore[index]
    low, high = np.asarray(box.low, np.float64).reshape(-1), np.asarray(box.high, np.float64).reshape(-1)
    finite = np.isfinite(low) & np.isfinite(high)
    states = rng.standard_normal((num_states, low.size))
    states[:, finite] = rng.uniform(low[finite], high[finite], (num_states, int(finite.sum())))
    num_tasks = int(np.prod(policy.observation_space["task"].shape))  # type: ignore[index]
    tasks = np.eye(num_tasks)[rng.integers(num_tasks, size=num_states)]
    return states.astype(np.float32), tasks.astype(np.float32)


def selected_masks(policy: MoDeCPolicy, states: np.ndarray, tasks: np.ndarray) -> Counter:
    """How often pi_ms and pi_ims (greedy) pick each mask over the states, for every K in 1..N: mask key -> count."""
    n = policy.total_modules
    counter: Counter = Counter()
    observation = th.as_tensor(states, device=policy.device).flatten(1)
    task = th.as_tensor(tasks, device=policy.device)
    with th.no_grad():
        for k in range(1, n + 1):
            budget = th.full((len(states),), k, device=policy.device)
            one_step = policy.ms_selector.select(observation, task, budget)
            iterative = policy.ims_selector.select(observation, task, budget)[0]
            for masks in (one_step, iterative):
                counter.update(mask_key(mask) for mask in masks.cpu().numpy())
    return counter


def write_masked_actor(
    policy: BasePolicy,
    folder: Path,
    layout: WeightLayout,
    frequent: Counter,
    max_masks: int = 256,
    max_templates: int = MAX_TEMPLATES,
) -> dict:
    """
    Write a soft-modular actor's part of an export (MoDeC's, D2NN's): the weights file, the generic graph and the
    count-pattern templates, and return the manifest's entries for it.

    :param policy: The policy, its actor a :class:`~sb3_modec.modec.policies.MoDeCActor`
    :param folder: The export's folder
    :param layout: Its weights (:func:`actor_arrays`, and what else the method's runtime reads)
    :param frequent: How often the method picks each mask (by :func:`mask_key`); the full mask is added
    :param max_masks: At most this many masks (the most frequent) are listed for sessions at load (each takes
        ONNX Runtime some milliseconds to build when the runtime loads)
    :param max_templates: Templates for every count pattern if there are at most this many, else only for the
        listed masks' patterns (a mask of another pattern then always runs the generic graph)
    """
    net = policy.actor.base_net  # type: ignore[attr-defined]
    layout.write(str(folder / WEIGHTS_FILE))
    observation_dim = int(np.prod(policy.observation_space["observation"].shape))  # type: ignore[index]
    num_tasks = int(np.prod(policy.observation_space["task"].shape))  # type: ignore[index]
    action_dim = int(policy.action_space.shape[0])  # type: ignore[index]
    save_checked(generic_graph(layout, net.num_layers, observation_dim, num_tasks, action_dim), str(folder / GENERIC_NAME))
    frequent = Counter(frequent)
    frequent[mask_key(np.ones(net.num_layers * net.num_modules))] += 1  # the full net's pass
    masks = [key for key, _ in frequent.most_common(max_masks)]
    patterns = list(count_patterns(net.num_layers, net.num_modules))
    if len(patterns) > max_templates:
        patterns = sorted(
            {tuple(int(c) for c in np.array(list(key), int).reshape(net.num_layers, -1).sum(1)) for key in masks}
        )
    templates = {}
    for counts in patterns:
        name = template_name(counts)
        model = template_graph(layout, counts, observation_dim, num_tasks, action_dim)
        if counts == patterns[-1]:  # the checker reads the weights file for each graph: one template is checked
            save_checked(model, str(folder / name))
        else:
            onnx.save(model, str(folder / name))
        templates["".join(map(str, counts))] = name
    return dict(
        num_layers=net.num_layers,
        num_modules=net.num_modules,
        module_width=net.module_width,
        observation_dim=observation_dim,
        observation_shape=list(policy.observation_space["observation"].shape),  # type: ignore[index]
        num_tasks=num_tasks,
        action_dim=action_dim,
        weights={name: [offset, list(shape)] for name, (offset, shape) in layout.entries.items()},
        templates=templates,
        masks=masks,
    )


def export_runtime(
    policy: MoDeCPolicy,
    folder: Union[str, Path],
    states: Optional[tuple[np.ndarray, np.ndarray]] = None,
    num_states: int = DEFAULT_STATES,
    max_masks: int = 256,
    max_templates: int = MAX_TEMPLATES,
    check: int = 64,
    seed: int = 0,
) -> ExportReport:
    """
    Write the folder the deployment runtime loads (see the module docstring), then check it against ``predict``.

    :param policy: The policy (its pi_ms and pi_ims selectors are exported, whatever the current selector)
    :param folder: Output folder (created; an existing runtime folder is replaced, any other non-empty one refused)
    :param states: ``(states, task one-hots)`` on which to collect pi_ms's masks (e.g. env states), else
        ``num_states`` sampled ones (:func:`sample_states`)
    :param num_states: Number of sampled states when ``states`` is ``None``
    :param max_masks: At most this many masks (the most frequent) are listed for sessions at load (each takes
        ONNX Runtime some milliseconds to build when the runtime loads)
    :param max_templates: Templates for every count pattern if there are at most this many, else only for the
        listed masks' patterns (a mask of another pattern then always runs the generic graph)
    :param check: Random (observation, K) pairs on which the runtime is compared with ``predict`` (0: no check)
    :param seed: Seed of the sampled and the check observations
    """
    folder = output_folder(folder)
    layout = weight_layout(policy)
    observation_dim = int(np.prod(policy.observation_space["observation"].shape))  # type: ignore[index]
    num_tasks = int(np.prod(policy.observation_space["task"].shape))  # type: ignore[index]
    layers = mlp_arrays(policy.ms_selector.net)
    save_checked(selector_graph(layers, observation_dim, num_tasks), str(folder / SELECTOR_FILE))
    if states is None:
        states = sample_states(policy, num_states, seed)
    frequent = selected_masks(policy, *states)
    content = write_masked_actor(policy, folder, layout, frequent, max_masks, max_templates)
    write_manifest(folder, content)
    masks, templates = content["masks"], content["templates"]
    max_error = float("nan")
    if check > 0:
        runtime = ModularRuntime(folder)
        max_error = max(check_runtime(policy, runtime, check, seed, selector=selector) for selector in ("ms", "ims"))
    return ExportReport(folder, len(masks), len(templates), max_error, check)


def check_runtime(
    policy: MoDeCPolicy,
    runtime: ModularRuntime,
    count: int,
    seed: int = 0,
    ks: Optional[Sequence[int]] = None,
    selector: str = "ms",
) -> float:
    """
    Largest ``|runtime - predict(deterministic=True)|`` over random observations and K: ``runtime.act`` against the
    ``"ms"`` selector's ``predict``, or ``runtime.act_iterative`` against the ``"ims"`` selector's.

    :param policy: The exported policy
    :param runtime: Its runtime
    :param count: Number of (observation, K) pairs
    :param seed: Seed of the observations and K
    :param ks: K of each pair (default: uniform in 1..N)
    :param selector: ``"ms"`` (pi_ms, MoDeC) or ``"ims"`` (pi_ims, MoDeC-I)
    """
    if selector not in ("ms", "ims"):
        raise ValueError(f"selector must be 'ms' or 'ims', got {selector!r}")
    observations = check_observations(policy, count, policy.total_modules, seed, ks)
    saved = (policy.selector, policy.fixed_mask, policy.device_adapter, policy.on_infeasible)
    policy.set_selector(selector)
    policy.set_device_adapter(None)
    act = runtime.act if selector == "ms" else runtime.act_iterative
    errors = []
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a mask without a session runs the generic graph: checked as well
            for obs in observations:
                expected = policy.predict(obs, deterministic=True)[0]
                action = act(obs["observation"], obs["task"], observation_k(obs))
                errors.append(float(np.abs(action - expected).max()))
    finally:
        policy.set_selector(saved[0], saved[1] if saved[0] == "fixed" else None)
        policy.set_device_adapter(saved[2], saved[3])
    return max(errors)

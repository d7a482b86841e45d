"""What each part of the joint phase (Algorithm 1) costs per env step, measured by leaving it out, and the share of
that cost that is the modules' matrix products.

Usage: python benchmarks/joint_phase_costs.py [--env sb3_modec/ToyReach-v0] [--steps 20] [--repeats 7]
Writes docs/results/joint_phase_costs.md (the command, the machine and the tables).

One MoDeC model (the default 4 x 4 x 256 actor of ``benchmarks/env_throughput.py``) runs in the joint phase; timed
chunks of ``--steps`` env steps alternate, ``--repeats`` times, between the full joint step and the joint step with one
part replaced by a stand-in that costs nothing: L_RG (eq. 9) by a zero loss, the selection rewards (eq. 6) by random
rewards of the same shape, the Reptile step (eqs. 10-11) by nothing, the whole pi_ims update (the callback's joint
step) by nothing. The same model in pre-training (full-mask SAC) and SB3's SAC with an MLP actor of equal
multiply-adds are timed in the same rounds. A stand-in changes what the model learns in later chunks, so its chunks
only say what the part costs, not how training goes.

The second table times, on inputs captured from the same model's joint phase, L_RG's forward and backward pass and
the selection rewards' pass against the matrix products of the modules alone on the same rows (one ``addmm`` per
module on the rows whose mask selects it, forward and, for L_RG, backward): the part of the cost no rewrite of the
masked pass removes while it computes the same numbers.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch as th
from env_throughput import PHASES, cpu_model, equal_macs_actor
from stable_baselines3 import SAC

import sb3_modec.modec.modec as modec_module
import sb3_modec.modec.phases as phases_module
from sb3_modec import MoDeC
from sb3_modec.common.wrappers import make_modec_env
from sb3_modec.modec.ims_training import selection_rewards

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "joint_phase_costs.md"
COMMON = dict(batch_size=256, learning_starts=256, buffer_size=100_000, verbose=0, device="cpu")


def random_rewards(
    actor: Any, target: th.Tensor, observation: th.Tensor, task: th.Tensor, prefixes: th.Tensor, k: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """Stand-in for :func:`selection_rewards` (same arguments): random rewards of its shapes, no masked pass."""
    valid = th.arange(prefixes.shape[1]).unsqueeze(0) < k.unsqueeze(1)
    return th.rand(prefixes.shape[:2]) * valid, th.rand(k.shape[0])


def zero_loss(model: MoDeC) -> th.Tensor:
    """Stand-in for :meth:`MoDeC.regularization_loss`: no masked pass."""
    return th.zeros((), requires_grad=True)


#: variant -> {(module, attribute): stand-in}
LEFT_OUT: dict[str, dict[tuple[Any, str], Any]] = {
    "joint step": {},
    "without L_RG (eq. 9)": {(modec_module.MoDeC, "regularization_loss"): zero_loss},
    "without selection rewards (eq. 6)": {(phases_module, "selection_rewards"): random_rewards},
    "without Reptile step (eqs. 10-11)": {(phases_module, "reptile_step"): lambda *args: [0.0]},
    "without pi_ims update (callback)": {(phases_module.MoDeCPhaseCallback, "_joint_step"): lambda self: None},
}


def module_products(model: MoDeC, masks: th.Tensor, backward: bool) -> Callable[[], None]:
    """
    The modules' matrix products of a per-sample masked pass over ``masks``: one ``addmm`` per module on as many
    rows (random, built once) as select it, and with ``backward`` their backward pass (each module's weight a leaf of
    its own, so no gradient is gathered into the layer's stacked parameter).
    """
    net = model.actor.base_net
    layer_masks = masks.view(masks.shape[0], net.num_layers, net.num_modules)
    products = []
    for layer in range(net.num_layers):
        for module in range(net.num_modules):
            rows = int(layer_masks[:, layer, module].sum())
            if rows:
                inputs = th.randn(rows, net.module_width, requires_grad=backward)
                weight = net.module_weights[layer][module].detach().clone().requires_grad_(backward)
                bias = net.module_biases[layer][module].detach().clone().requires_grad_(backward)
                products.append((inputs, weight, bias))

    def run() -> None:
        with th.set_grad_enabled(backward):
            outputs = [th.addmm(bias, inputs, weight) for inputs, weight, bias in products]
            if backward:
                th.autograd.backward(outputs, [th.ones_like(output) for output in outputs])

    return run


def median_ms(function: Callable[[], Any], repeats: int) -> float:
    """Median wall time of a call, in ms, after two warm-up calls."""
    function()
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def module_rows(pairs: th.Tensor, num_layers: int, num_modules: int) -> tuple[int, int]:
    """
    Module-rows (a module run on a row) of a pass over distinct (state, mask) pairs, and how many there would be if
    rows that share their state and their mask up to layer l ran layer l once (a prefix trie).

    :param pairs: (P, 1 + N) distinct rows: the state's index, then the mask
    """
    as_run = int(pairs[:, 1:].sum())
    shared = 0
    for layer in range(num_layers):
        end = 1 + num_modules * (layer + 1)
        shared += int(th.unique(pairs[:, :end], dim=0)[:, end - num_modules :].sum())
    return as_run, shared


def pass_costs(model: MoDeC, repeats: int) -> tuple[list[tuple[str, float, float]], tuple[float, float]]:
    """
    (part, ms per call, ms of its module products) on inputs captured from the model's joint phase, and the mean
    module-rows per update of the rewards' pass as run and with a prefix trie (:func:`module_rows`).
    """
    captured: list[tuple[th.Tensor, ...]] = []

    def capture(actor: Any, *args: th.Tensor) -> Any:
        captured.append(args)
        return selection_rewards(actor, *args)

    phases_module.selection_rewards = capture
    model.learn(total_timesteps=10, reset_num_timesteps=False)
    phases_module.selection_rewards = selection_rewards
    batch = model.selection_buffer.sample(model.ims_batch_size)
    observations = {"observation": batch["observation"], "task": batch["task"]}

    def regularization() -> None:
        (batch["target"] - model.actor.deterministic_action(observations, batch["prefix"])).norm(dim=-1).mean().backward()

    def rewards() -> None:
        with th.no_grad():
            for inputs in captured:
                selection_rewards(model.actor, *inputs)

    def distinct_pairs(observation: th.Tensor, task: th.Tensor, prefixes: th.Tensor, k: th.Tensor) -> th.Tensor:
        """The distinct (state index, prefix) pairs the rewards' pass runs (its deduplication)."""
        valid = th.arange(prefixes.shape[1]).unsqueeze(0) < k.unsqueeze(1)
        _, state_of_row = th.unique(th.cat([observation, task], dim=1), dim=0, return_inverse=True)
        rows, columns = valid.nonzero(as_tuple=True)
        pairs = th.cat([state_of_row[rows].unsqueeze(1).float(), prefixes[rows, columns]], dim=1)
        return th.unique(pairs, dim=0)

    reward_pairs = [distinct_pairs(*inputs[1:]) for inputs in captured]
    reward_masks = [pairs[:, 1:] for pairs in reward_pairs]
    net = model.actor.base_net
    rows = [module_rows(pairs, net.num_layers, net.num_modules) for pairs in reward_pairs]
    reward_runs = [module_products(model, masks, backward=False) for masks in reward_masks]

    def reward_products() -> None:
        for run in reward_runs:
            run()

    count = len(captured)
    mean_rows = (sum(row[0] for row in rows) / count, sum(row[1] for row in rows) / count)
    return [
        (
            f"L_RG forward + backward (eq. 9), {batch['prefix'].shape[0]} picks",
            median_ms(regularization, repeats),
            median_ms(module_products(model, batch["prefix"], backward=True), repeats),
        ),
        (
            f"selection rewards (eq. 6), one update (mean {sum(m.shape[0] for m in reward_masks) / count:.0f} distinct pairs)",
            median_ms(rewards, repeats) / count,
            median_ms(reward_products, repeats) / count,
        ),
    ], mean_rows


def step_costs(env_id: str, steps: int, repeats: int, seed: int) -> tuple[dict[str, list[float]], MoDeC]:
    """ms per env step of each variant of :data:`LEFT_OUT`, of pre-training and of SAC, in alternating chunks."""
    common = dict(COMMON, seed=seed)
    joint = MoDeC("MultiInputPolicy", make_modec_env(env_id), **PHASES["joint"], **common)
    pretrain = MoDeC("MultiInputPolicy", make_modec_env(env_id), **PHASES["pretrain"], **common)
    actor_arch, _, _ = equal_macs_actor(joint)
    sac = SAC(
        "MultiInputPolicy",
        make_modec_env(env_id),
        policy_kwargs=dict(net_arch=dict(pi=actor_arch, qf=list(joint.policy.critic_kwargs["net_arch"]))),
        **common,
    )
    for model in (joint, pretrain, sac):  # fill the buffers; the joint model also fills D_ims
        model.learn(total_timesteps=common["learning_starts"] + steps)
    originals = {key: getattr(*key) for stand_ins in LEFT_OUT.values() for key in stand_ins}
    costs: dict[str, list[float]] = {
        name: [] for name in [*LEFT_OUT, "pre-training (full-mask SAC)", f"SAC, MLP {actor_arch}"]
    }
    for _ in range(repeats):
        for name in costs:
            stand_ins = LEFT_OUT.get(name, {})
            for (owner, attribute), value in originals.items():
                setattr(owner, attribute, stand_ins.get((owner, attribute), value))
            model = joint if name in LEFT_OUT else pretrain if name.startswith("pre") else sac
            start = time.perf_counter()
            model.learn(total_timesteps=steps, reset_num_timesteps=False)
            costs[name].append(1000 * (time.perf_counter() - start) / steps)
    for (owner, attribute), value in originals.items():
        setattr(owner, attribute, value)
    return costs, joint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="sb3_modec/ToyReach-v0")
    parser.add_argument("--steps", type=int, default=20, help="env steps per timed chunk")
    parser.add_argument("--repeats", type=int, default=7, help="timed chunks per variant")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--beside", default="", help="what else ran on the machine meanwhile (written to the page)")
    args = parser.parse_args()
    th.set_num_threads(1)
    start = time.perf_counter()
    costs, joint = step_costs(args.env, args.steps, args.repeats, args.seed)
    passes, (rows_as_run, rows_shared) = pass_costs(joint, args.repeats)
    medians = {name: statistics.median(values) for name, values in costs.items()}
    full = medians["joint step"]
    lines = [
        "# What the joint phase costs, part by part",
        "",
        "Produced by `benchmarks/joint_phase_costs.py` (its docstring says how); one run, medians of chunks that alternate",
        "between the variants. Compare within this page; absolute times drift with the machine.",
        "",
        f"- Command: `python {' '.join(sys.argv)}`",
        f"- Machine: {cpu_model()}, torch threads 1, torch {th.__version__}; "
        f"run time {(time.perf_counter() - start) / 60:.1f} min",
        *([f"- Beside it: {args.beside}"] if args.beside else []),
        f"- Model: MoDeC on {args.env}, actor {joint.actor.base_net.num_layers} x {joint.actor.base_net.num_modules} modules "
        f"of width {joint.actor.base_net.module_width}, batch 256, one gradient step per env step, "
        f"ims_batch_size {joint.ims_batch_size}, {joint.ims_replay_states} replayed states and "
        f"{joint.ims_samples_per_state} selections per state per pi_ims update",
        "",
        "## ms per env step",
        "",
        "| variant | ms per env step (median) | joint step minus this | chunks |",
        "|---|---:|---:|---|",
    ]
    for name, values in costs.items():
        lines.append(
            f"| {name} | {medians[name]:.1f} | {full - medians[name]:+.1f} | {', '.join(f'{value:.1f}' for value in values)} |"
        )
    lines += [
        "",
        "## The masked passes against their module products",
        "",
        "| pass | ms | of which the modules' matrix products alone | share |",
        "|---|---:|---:|---:|",
    ]
    for name, total, products in passes:
        lines.append(f"| {name} | {total:.2f} | {products:.2f} | {products / total:.0%} |")
    lines += [
        "",
        f"Module-rows (a module run on a row) of the rewards' pass, mean per update: {rows_as_run:.0f} as it runs, each",
        f"distinct (state, prefix) pair through every layer; {rows_shared:.0f} ({rows_shared / rows_as_run:.0%}) if the pairs",
        "that share their state and their mask up to layer l ran layer l once (the prefixes of one selection agree in",
        "every layer before the layer of their later picks).",
        "",
    ]
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()

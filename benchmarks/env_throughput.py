"""Raw env steps/s per task, and MoDeC training steps/s against SAC with an MLP actor of similar FLOPs.

Usage: python benchmarks/env_throughput.py [--envs toy mt3 highway] [--train-steps 60] [--repeats 3] [--threads 1]
    [--ims-train-freq 4] [--rg-batch-size 64 32] [--joint-variant r2=ims_samples_per_state:2] [--beside "what else ran"]
Writes docs/results/throughput.md, or ``--output`` (tables, MoDeC/SAC ratios of medians, the command and the machine).

Raw env speed: the base env (no wrappers), random actions, resets included, ``--env-seconds`` per task with the
task forced at every reset. Training speed: ``MoDeC("MultiInputPolicy")`` in each phase of its schedule (one model
per phase, its phase lengths set so that every timed step falls in that phase) and ``SAC("MultiInputPolicy")`` on the
same wrapped env (:func:`sb3_modec.common.wrappers.make_modec_env`), one gradient step per env step, batch 256, after
``learning_starts`` random steps; SAC's actor is an MLP with as many hidden layers as MoDeC has module layers and
a width chosen so its multiply-adds match the full MoDeC actor's; both use the same critic. Timed chunks of
``--train-steps`` steps alternate between the models ``--repeats`` times (so machine load hits all alike); the
tables give medians. The joint phase is timed with Algorithm 1's pi_ims update after every env step and, as an
extra column, with ``ims_train_freq=--ims-train-freq``, and one more per ``--rg-batch-size`` (L_RG on that many
picks, at that ``ims_train_freq``). The whole-schedule rate combines the per-phase medians
with the env's phase lengths in ``zoo_configs/modec.yml`` (total steps over the sum of steps / rate per phase).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
import yaml
from stable_baselines3 import SAC

import sb3_modec
from sb3_modec import MoDeC
from sb3_modec.common.wrappers import make_modec_env

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "throughput.md"
ZOO_CONFIG = ROOT / "zoo_configs" / "modec.yml"

#: name -> (gymnasium id, kwargs for the raw-speed env, kwargs for the training env)
ENVS: dict[str, tuple[str, dict[str, Any], dict[str, Any]]] = {
    "toy": ("sb3_modec/ToyReach-v0", {}, {}),
    "mt3": ("sb3_modec/MetaWorld-MT3-v0", {}, {}),
    "mt10": ("sb3_modec/MetaWorld-MT10-v0", {}, {}),
    "highway": ("sb3_modec/HighwaySuite-v0", {}, {}),
}


def raw_env_speed(env_id: str, seconds: float, seed: int, **kwargs: Any) -> list[tuple[str, float, float]]:
    """(task name, steps/s, mean episode length) of the base env for each task, random actions."""
    build_start = time.perf_counter()
    env = gym.make(env_id, **kwargs).unwrapped
    build_seconds = time.perf_counter() - build_start
    print(f"{env_id}: built in {build_seconds:.1f} s", flush=True)
    env.action_space.seed(seed)
    num_tasks = int(getattr(env, "num_tasks", 1))
    names = list(getattr(env, "task_names", [env_id]))
    rows = []
    env.reset(seed=seed)
    for task_id in range(num_tasks):
        steps, episodes, start = 0, 0, time.perf_counter()
        while time.perf_counter() - start < seconds or episodes == 0:
            env.reset(options={"task_id": task_id})
            done = False
            while not done:
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                steps, done = steps + 1, terminated or truncated
            episodes += 1
        rate = steps / (time.perf_counter() - start)
        rows.append((names[task_id], rate, steps / episodes))
        print(f"  {names[task_id]:28s} {rate:8.1f} steps/s  (mean episode length {steps / episodes:.1f})", flush=True)
    env.close()
    return rows


def mlp_flops(input_dim: int, output_dim: int, layers: int, width: int) -> int:
    """Multiply-adds of an MLP with ``layers`` hidden layers of ``width``."""
    return input_dim * width + (layers - 1) * width * width + width * output_dim


def mlp_width(input_dim: int, output_dim: int, layers: int, target_flops: int) -> int:
    """Width w of an MLP (``layers`` hidden layers of w) whose multiply-adds are closest to ``target_flops``."""
    return min(range(8, 4097), key=lambda width: abs(mlp_flops(input_dim, output_dim, layers, width) - target_flops))


def equal_macs_actor(modec: Any) -> tuple[list[int], int, int]:
    """
    The hidden layers of an MLP actor of about the multiply-adds of MoDeC's full-mask actor (as many layers as it has
    module layers), with MoDeC's and the MLP's multiply-adds.

    :param modec: A MoDeC model
    """
    base_net = modec.actor.base_net
    action_dim = int(np.prod(modec.action_space.shape))
    modec_flops = base_net.flops() + 2 * base_net.output_dim * action_dim  # full mask, + the mu and log_std heads
    input_dim = sum(int(np.prod(space.shape)) for space in modec.observation_space.spaces.values())
    layers = base_net.num_layers
    width = mlp_width(input_dim, 2 * action_dim, layers, modec_flops)
    return [width] * layers, modec_flops, mlp_flops(input_dim, 2 * action_dim, layers, width)


#: MoDeC constructor arguments that put every timed step in one phase of the schedule
PHASES: dict[str, dict[str, int]] = {
    "pretrain": dict(pretrain_steps=10**9, joint_steps=0, distill_steps=0),
    "joint": dict(pretrain_steps=0, joint_steps=10**9, distill_steps=0),
    "distill": dict(pretrain_steps=0, joint_steps=0, distill_steps=10**9),
}


#: breakdown label -> the (end of the source path, function name) pairs whose cumulative time is reported
PROFILED: dict[str, tuple[tuple[str, str], ...]] = {
    "learn (all)": (("stable_baselines3/common/off_policy_algorithm.py", "learn"),),
    "gradient step (train)": (("sb3_modec/common/multitask_sac.py", "train"), ("stable_baselines3/sac/sac.py", "train")),
    "  L_RG forward (eq. 9)": (("sb3_modec/modec/modec.py", "regularization_loss"),),
    "pi_ims update (callback)": (("sb3_modec/modec/phases.py", "_joint_step"),),
    "  selection rewards (eq. 6)": (("sb3_modec/modec/ims_training.py", "selection_rewards"),),
    "  Reptile step (eqs. 10-11)": (("sb3_modec/modec/ims_training.py", "reptile_step"),),
    "pi_ims selections (rollouts + updates)": (("sb3_modec/nets/selectors.py", "select"),),
    "pi_ms update (callback)": (("sb3_modec/modec/phases.py", "_distill_step"),),
}


def profiled_breakdown(model: Any, steps: int) -> dict[str, float]:
    """Milliseconds per env step spent in each function of :data:`PROFILED`, over one cProfile'd chunk."""
    profiler = cProfile.Profile()
    profiler.enable()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    breakdown = {}
    for label, functions in PROFILED.items():
        seconds = sum(
            row[3] for key, row in stats.items() if any(key[0].endswith(path) and key[2] == name for path, name in functions)
        )
        breakdown[label] = 1000 * seconds / steps
    return breakdown


def zoo_schedule(env_id: str) -> dict[str, int]:
    """Phase lengths of an env's entry in zoo_configs/modec.yml."""
    entry = yaml.load(ZOO_CONFIG.read_text(), Loader=yaml.UnsafeLoader)[env_id]  # the zoo's own loader (!!float)
    return {phase: int(entry[f"{phase}_steps"]) for phase in PHASES}


def schedule_rate(medians: dict[str, float], schedule: dict[str, int], joint: str = "MoDeC joint") -> float:
    """Steps/s over a whole schedule: total steps over the time each phase takes at its median rate."""
    seconds = sum(steps / medians[joint if phase == "joint" else f"MoDeC {phase}"] for phase, steps in schedule.items())
    return sum(schedule.values()) / seconds


def train_speed(
    env_id: str,
    steps: int,
    repeats: int,
    seed: int,
    phases: list[str],
    ims_train_freq: int,
    rg_batch_sizes: list[int] | None = None,
    joint_variants: dict[str, dict[str, Any]] | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """Median training steps/s of MoDeC (per phase) and SAC on the wrapped env, plus the actors' multiply-adds."""
    common = dict(batch_size=256, learning_starts=256, buffer_size=100_000, seed=seed, verbose=0, device="cpu")
    variants = {f"MoDeC {phase}": PHASES[phase] for phase in phases}
    if "joint" in phases and ims_train_freq > 1:
        variants[f"MoDeC joint f{ims_train_freq}"] = dict(PHASES["joint"], ims_train_freq=ims_train_freq)
    for rg_batch_size in (rg_batch_sizes or []) if "joint" in phases else []:
        name = f"MoDeC joint f{ims_train_freq}-rg{rg_batch_size}"
        variants[name] = dict(PHASES["joint"], ims_train_freq=ims_train_freq, rg_batch_size=rg_batch_size)
    for label, arguments in (joint_variants or {}).items() if "joint" in phases else []:
        variants[f"MoDeC joint f{ims_train_freq}-{label}"] = dict(PHASES["joint"], ims_train_freq=ims_train_freq, **arguments)
    models: dict[str, Any] = {
        name: MoDeC("MultiInputPolicy", make_modec_env(env_id, **kwargs), **arguments, **common)
        for name, arguments in variants.items()
    }
    modec = next(iter(models.values()))
    base_net = modec.actor.base_net
    actor_arch, modec_flops, sac_flops = equal_macs_actor(modec)
    critic_arch = list(modec.policy.critic_kwargs["net_arch"])
    models["SAC"] = SAC(
        "MultiInputPolicy",
        make_modec_env(env_id, **kwargs),
        policy_kwargs=dict(net_arch=dict(pi=actor_arch, qf=critic_arch)),
        **common,
    )
    models["SAC fused Adam"] = SAC(
        "MultiInputPolicy",
        make_modec_env(env_id, **kwargs),
        policy_kwargs=dict(net_arch=dict(pi=actor_arch, qf=critic_arch), optimizer_kwargs=dict(fused=True)),
        **common,
    )
    rates: dict[str, list[float]] = {name: [] for name in models}
    for model in models.values():  # fill the buffer with learning_starts random steps (not timed)
        model.learn(total_timesteps=common["learning_starts"])
    for _ in range(repeats):
        for name, model in models.items():
            start = time.perf_counter()
            model.learn(total_timesteps=steps, reset_num_timesteps=False)
            rates[name].append(steps / (time.perf_counter() - start))
    breakdowns = {name: profiled_breakdown(model, steps) for name, model in models.items()}
    medians = {name: statistics.median(values) for name, values in rates.items()}
    summary = ", ".join(f"{name} {medians[name]:.1f}" for name in models)
    print(f"{env_id}: steps/s {summary}; runs {dict((k, [round(r, 1) for r in v]) for k, v in rates.items())}", flush=True)
    for model in models.values():
        model.get_env().close()
    schedule = zoo_schedule(env_id)
    schedule_rates = {}
    if all(f"MoDeC {phase}" in medians for phase in PHASES):
        schedule_rates["schedule"] = schedule_rate(medians, schedule)
        for name in medians:
            if name.startswith("MoDeC joint f"):
                schedule_rates[f"schedule {name.rsplit(' ', 1)[1]}"] = schedule_rate(medians, schedule, joint=name)
    return {
        "medians": medians,
        "runs": rates,
        "breakdowns": breakdowns,
        "schedule": schedule,
        "schedule_rates": schedule_rates,
        "modec_flops": modec_flops,
        "sac_flops": sac_flops,
        "sac_arch": actor_arch,
        "modec_arch": f"{base_net.num_layers} x {base_net.num_modules} modules of width {base_net.module_width}",
        "critic": critic_arch,
    }


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """``LABEL=KEY:VALUE[,KEY:VALUE]`` -> (label, {key: value}), each value read as YAML (ints, floats, ...)."""
    label, _, assignments = spec.partition("=")
    pairs = [assignment.partition(":") for assignment in assignments.split(",") if assignment]
    if not label or not pairs or any(not key or not separator for key, separator, _ in pairs):
        raise ValueError(f"--joint-variant expects LABEL=KEY:VALUE[,KEY:VALUE], got {spec!r}")
    return label, {key: yaml.safe_load(value) for key, _, value in pairs}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def write_report(args: argparse.Namespace, raw: dict[str, list], trained: dict[str, dict], total_seconds: float) -> None:
    lines = [
        "# Env and training throughput",
        "",
        "Produced by `benchmarks/env_throughput.py`; single runs on a shared machine: compare ratios within this run,",
        "treat absolute figures as orders of magnitude.",
        "",
        f"- Command: `python {' '.join(sys.argv)}`",
        f"- Machine: {cpu_model()}, nproc {os.cpu_count()}, torch threads {th.get_num_threads()}, "
        f"Python {platform.python_version()}, torch {th.__version__}, SB3 {stable_baselines3.__version__}, "
        f"sb3-modec {sb3_modec.__version__}",
        f"- Arguments: { {key: value for key, value in vars(args).items() if key not in ('load_start', 'beside', 'output')} }",
        f"- Total run time: {total_seconds / 60:.1f} min; 1-minute load average at start / end (this run adds about 1): "
        f"{args.load_start:.2f} / {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores",
        *([f"- Beside it: {args.beside}"] if args.beside else []),
        "",
        "## Raw env steps/s (base env, random actions, one task forced per measurement)",
        "",
        "| env | task | steps/s | mean episode length |",
        "|---|---|---:|---:|",
    ]
    for name, rows in raw.items():
        for task, rate, length in rows:
            lines.append(f"| {ENVS[name][0]} | {task} | {rate:.0f} | {length:.1f} |")
    lines += [
        "",
        f"## Training steps/s (env steps with one gradient step each, batch 256; median of {args.repeats} chunks "
        f"of {args.train_steps} steps)",
        "",
        "MoDeC is timed in each phase of its schedule (pretrain: full-mask L_MTRL; joint: + iterative selector and",
        "L_RG; distill: distillation into the one-step selector, actor not trained), SAC with an MLP actor of about",
        "the same multiply-adds (MACs) as MoDeC's full-mask actor and the same critic, with SB3's default optimizer. The",
        "ratio columns are MoDeC / SAC.",
        "",
    ]
    phases = (
        [name.split(" ", 1)[1] for name in next(iter(trained.values()))["medians"] if name.startswith("MoDeC")]
        if trained
        else []
    )
    schedules = list(next(iter(trained.values()))["schedule_rates"]) if trained else []
    header = "| env | SAC | " + " | ".join(f"MoDeC {phase} | ratio" for phase in phases + schedules)
    lines += [header + " | actors (MACs) | critic |", "|---|---:|" + "---:|---:|" * len(phases + schedules) + "---|---|"]
    for name, result in trained.items():
        medians = result["medians"]
        rates = [medians["MoDeC " + phase] for phase in phases] + list(result["schedule_rates"].values())
        cells = " | ".join(f"{rate:.1f} | {rate / medians['SAC']:.2f}" for rate in rates)
        lines.append(
            f"| {ENVS[name][0]} | {medians['SAC']:.1f} | {cells} | MoDeC {result['modec_arch']} ({result['modec_flops']:,}); "
            f"SAC MLP {result['sac_arch']} ({result['sac_flops']:,}) | {result['critic']} |"
        )
    lines += [
        "",
        "The same MoDeC rates against SAC with `optimizer_kwargs=dict(fused=True)` (SB3's SAC with the fused Adam that",
        "the package's policies use by default, sb3_modec/common/optimizers.py; its temperature optimizer stays SB3's):",
        "",
        "| env | SAC fused Adam | " + " | ".join(f"{phase} ratio" for phase in phases + schedules) + " |",
        "|---|---:|" + "---:|" * len(phases + schedules),
    ]
    for name, result in trained.items():
        medians = result["medians"]
        fused = medians["SAC fused Adam"]
        rates = [medians["MoDeC " + phase] for phase in phases] + list(result["schedule_rates"].values())
        lines.append(f"| {ENVS[name][0]} | {fused:.1f} | " + " | ".join(f"{rate / fused:.2f}" for rate in rates) + " |")
    if schedules:
        lines += [
            "",
            "'joint fN': the joint phase with `ims_train_freq=N` (pi_ims selects and takes its Reptile step every N env",
            "steps, from the N states acted on since its last update). 'schedule': the whole pretrain / joint / distill",
            "schedule of the env's zoo entry ("
            + "; ".join(f"{ENVS[name][0]} {result['schedule']}" for name, result in trained.items())
            + "), from the per-phase medians; 'schedule fN' with the joint phase at `ims_train_freq=N`. 'fN-rgB': also",
            "L_RG on minibatches of B picks (`rg_batch_size=B`; pi_ims's updates keep `ims_batch_size`).",
            *(
                f"'fN-{label}': also {', '.join(f'`{key}={value}`' for key, value in arguments.items())}."
                for label, arguments in args.joint_variants.items()
            ),
        ]
    lines += [
        "",
        "## Where a training step's time goes (ms per env step, one extra cProfile'd chunk per model)",
        "",
        "Cumulative time in each function over the chunk, divided by its env steps; indented rows are part of the",
        "row above. cProfile slows Python-heavy code, so these add up to more than the timed chunks above: read",
        "them as shares. 'gradient step' is SAC's `train` (critic, actor and temperature losses); in the joint",
        "phase it includes L_RG's forward and backward pass through the per-sample-mask actor, of which the",
        "forward is listed.",
    ]
    for name, result in trained.items():
        models = list(result["breakdowns"])
        lines += ["", f"{ENVS[name][0]}:", "", "| | " + " | ".join(models) + " |", "|---|" + "---:|" * len(models)]
        for label in PROFILED:
            values = [result["breakdowns"][model].get(label, 0.0) for model in models]
            if any(values):
                cells = " | ".join(f"{value:.1f}" if value else "" for value in values)
                lines.append(f"| {label.strip() if not label.startswith(' ') else '- ' + label.strip()} | {cells} |")
    lines += ["", "Per-chunk steps/s:", ""]
    for name, result in trained.items():
        runs = "; ".join(f"{model} {[round(r, 1) for r in values]}" for model, values in result["runs"].items())
        lines.append(f"- {ENVS[name][0]}: {runs}")
    lines.append("")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines))
    print(f"wrote {args.output}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["toy", "mt3", "highway"], choices=list(ENVS))
    parser.add_argument("--env-seconds", type=float, default=3.0, help="raw-speed measurement time per task")
    parser.add_argument("--train-steps", type=int, default=60, help="env steps per timed training chunk")
    parser.add_argument("--phases", nargs="+", default=list(PHASES), choices=list(PHASES), help="MoDeC phases to time")
    parser.add_argument("--repeats", type=int, default=3, help="timed chunks per model")
    parser.add_argument(
        "--ims-train-freq", type=int, default=4, help="also time the joint phase with this ims_train_freq (1: skip)"
    )
    parser.add_argument(
        "--rg-batch-size",
        type=int,
        nargs="*",
        default=[],
        help="also time that joint phase with L_RG on each of these minibatch sizes",
    )
    parser.add_argument(
        "--joint-variant",
        dest="joint_variants",
        action="append",
        default=[],
        metavar="LABEL=KEY:VALUE[,KEY:VALUE]",
        help="also time the joint phase (at --ims-train-freq) with these MoDeC arguments, e.g. r2=ims_samples_per_state:2",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-train", action="store_true", help="only measure the raw envs")
    parser.add_argument("--beside", default="", help="what else ran on the machine meanwhile (written to the page)")
    parser.add_argument("--output", type=Path, default=RESULTS, help="the page to write")
    args = parser.parse_args()
    args.joint_variants = dict(parse_variant(spec) for spec in args.joint_variants)
    th.set_num_threads(args.threads)
    args.load_start = os.getloadavg()[0]
    start = time.perf_counter()
    raw = {name: raw_env_speed(ENVS[name][0], args.env_seconds, args.seed, **ENVS[name][1]) for name in args.envs}
    trained = {}
    if not args.no_train:
        for name in args.envs:
            trained[name] = train_speed(
                ENVS[name][0],
                args.train_steps,
                args.repeats,
                args.seed,
                args.phases,
                args.ims_train_freq,
                args.rg_batch_size,
                args.joint_variants,
                **ENVS[name][2],
            )
    write_report(args, raw, trained, time.perf_counter() - start)


if __name__ == "__main__":
    main()

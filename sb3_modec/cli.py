"""
Command line: ``python -m sb3_modec demo | evaluate | calibrate | export`` (``python -m sb3_modec <command> --help``).

- ``demo``: train MoDeC on the toy env with its phase schedule, then print the constrained-evaluation table;
- ``evaluate``: constrained evaluation of saved models on devices: the paper's tables, CSV / JSON and plots;
- ``calibrate``: fit a device adapter (time budget -> K) on a device, optionally saving the raw (K, latency) samples
  as a profiled-device file (``--device profiled:<file>`` replays them elsewhere);
- ``export``: the folder the deployment runtime (:mod:`sb3_modec.runtime`) loads: the configuration choice and the
  actor as ONNX graphs (MoDeC's pi_ms and modules; a baseline's gate, control nodes and configurations);
- ``compare``: an experiment's methods x seeds trained as Ray Tune trials, evaluated, and aggregated over seeds.
"""

from __future__ import annotations

import argparse
import importlib.util
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Union

import numpy as np
import torch as th
from rl_zoo3.utils import StoreDict

from sb3_modec.common.wrappers import make_modec_env
from sb3_modec.devices import Device, load_device
from sb3_modec.devices.calibration import DEFAULT_MEASURED_SECONDS, save_latency_samples
from sb3_modec.evaluation.constrained import DEFAULT_NUM_BUDGETS, ON_INFEASIBLE_CELLS, evaluate_constrained
from sb3_modec.evaluation.methods import (
    EVAL_PENALTY,
    EVAL_QUANTILE,
    EVAL_SAMPLES_PER_K,
    MEASURED_QUANTILE,
    METHOD_SUFFIXES,
    EvaluationMethod,
    Method,
    calibrate_method,
    modec_methods,
)
from sb3_modec.evaluation.models import load_methods, load_model
from sb3_modec.evaluation.report import markdown_table, random_policy_line, write_report
from sb3_modec.evaluation.states import DEFAULT_NUM_STATES
from sb3_modec.modec import MoDeC

TOY_ENV = "sb3_modec/ToyReach-v0"
DEFAULT_DEVICES = "orin,xavier_nx,nano,host:onnx"
#: The simulated boards of the demo's table (its host rows: :func:`demo_devices`)
DEMO_BOARDS = "orin,xavier_nx,nano"


def parse_models(specs: Sequence[str], selectors: Sequence[str] = tuple(METHOD_SUFFIXES)) -> list[EvaluationMethod]:
    """
    ``PATH`` or ``NAME=PATH`` -> the methods of each model (:func:`~sb3_modec.evaluation.models.load_methods`: a
    MoDeC or baseline zip, or a directory of per-condition models); a lone unnamed model is called MoDeC, others by
    their file name.
    """
    names: set[str] = set()
    methods: list[EvaluationMethod] = []
    for spec in specs:
        name, _, path = spec.rpartition("=")
        name = name or ("MoDeC" if len(specs) == 1 else Path(path).stem)
        if name in names:
            raise ValueError(f"two models are called {name!r}: name them with --model NAME=PATH")
        names.add(name)
        methods += load_methods(name, path, selectors)
    return methods


def parse_numbers(text: str, what: str) -> list[float]:
    """``"8,10,12"`` -> ``[8.0, 10.0, 12.0]``, with an error naming ``what`` for an empty list or a non-number."""
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise ValueError(f"empty list of budgets for {what}")
    try:
        return [float(item) for item in items]
    except ValueError:
        raise ValueError(f"budgets for {what} must be numbers of ms separated by commas, got {text!r}") from None


def parse_budgets(text: Union[str, None]) -> Union[list[float], dict[str, list[float]], None]:
    """``"8,10,12"`` (every device) or ``"orin=8,10;nano=40,46"`` (per device name); ``None`` derives them."""
    if text is None:
        return None
    if "=" not in text:
        return parse_numbers(text, "every device")
    budgets = {}
    for part in (part.strip() for part in text.split(";") if part.strip()):
        device, separator, numbers = part.partition("=")
        if not separator or not device.strip():
            raise ValueError(f"per-device budgets must read DEVICE=B1,B2;DEVICE=..., got {part!r}")
        budgets[device.strip()] = parse_numbers(numbers, device.strip())
    return budgets


def parse_devices(text: str, seed: int) -> list[Device]:
    """``"orin,host"`` -> devices (see :func:`sb3_modec.devices.load_device` for the specifications)."""
    specs = [spec.strip() for spec in text.split(",") if spec.strip()]
    if not specs:
        raise ValueError("no devices given (e.g. --devices orin,xavier_nx,nano,host)")
    return [load_device(spec, seed=seed) for spec in specs]


def parse_selectors(text: str) -> list[str]:
    selectors = [selector.strip() for selector in text.split(",") if selector.strip()]
    unknown = [selector for selector in selectors if selector not in METHOD_SUFFIXES]
    if unknown or not selectors:
        raise ValueError(f"unknown or no methods {unknown or text!r}: choose from {list(METHOD_SUFFIXES)}")
    return selectors


def demo_devices() -> tuple[str, list[str]]:
    """
    The demo's devices: the simulated boards, then the host's deployment runtime on each backend whose extra is
    installed: ``host:jit`` (the compiled backend, the host's runtime: its latency follows K,
    ``docs/results/latency_vs_k.md``) and ``host:onnx`` (the ONNX Runtime graphs a board runs with ``onnxruntime``
    alone); with neither, the eager torch pass (``host``).

    :return: the comma-separated device specs, and a line for each host runtime left out for a missing extra
    """

    def installed(*packages: str) -> bool:
        return all(importlib.util.find_spec(package) is not None for package in packages)

    hosts, missing = [], []
    exported = installed("onnx", "onnxruntime")  # both backends load the export's folder (written and checked)
    if exported and installed("numba", "scipy"):
        hosts.append("host:jit")
    else:
        missing.append("The export and jit extras (onnx, onnxruntime, numba, scipy) are not all installed: no host:jit rows")
    if exported:
        hosts.append("host:onnx")
    else:
        missing.append("The export extra (onnx, onnxruntime) is not installed: no host:onnx rows")
    if not hosts:
        hosts.append("host")
        missing.append("The host rows time the eager torch pass")
    return ",".join([DEMO_BOARDS, *hosts]), missing


def demo(args: argparse.Namespace) -> None:
    """Train MoDeC on the toy env with its phase schedule, then print its constrained evaluation."""
    th.set_num_threads(args.threads)
    model = MoDeC(
        "MultiInputPolicy",
        make_modec_env(TOY_ENV),
        pretrain_steps=args.timesteps * 5 // 8,
        joint_steps=args.timesteps // 4,
        distill_steps=args.timesteps - args.timesteps * 5 // 8 - args.timesteps // 4,
        policy_kwargs=dict(module_width=64, net_arch=[128, 128]),
        learning_starts=500,
        learning_rate=1e-3,
        seed=args.seed,
    )
    start = time.perf_counter()
    model.learn(args.timesteps, progress_bar=args.progress)
    print(f"Trained MoDeC on {TOY_ENV} for {args.timesteps} steps in {time.perf_counter() - start:.0f} s", flush=True)
    start = time.perf_counter()
    devices, missing = demo_devices()
    for line in missing:
        print(line, flush=True)
    results = evaluate_constrained(
        modec_methods(model.policy),
        parse_devices(devices, args.seed),
        TOY_ENV,
        n_episodes=args.episodes,
        num_budgets=args.num_budgets,
        seed=args.seed,
        progress_bar=args.progress,
    )
    print(f"Constrained evaluation ({args.episodes} episodes per cell) in {time.perf_counter() - start:.0f} s:\n")
    print(markdown_table(results))
    print("\n" + random_policy_line(results.random_policy))
    print(
        "\nBudgets are derived from each device's calibration (the toy net runs far below the paper's ms budgets); "
        "simulated devices model latency from the pass's cost, they are not measurements on the boards."
    )


def evaluate(args: argparse.Namespace) -> None:
    """Constrained evaluation of saved models: write the report and print the table."""
    th.set_num_threads(args.threads)
    devices = parse_devices(args.devices, args.seed)
    budgets = parse_budgets(args.budgets)
    selectors = parse_selectors(args.methods)
    methods = parse_models(args.model, selectors)
    results = evaluate_constrained(
        methods,
        devices,
        args.env,
        budgets,
        n_episodes=args.episodes,
        num_budgets=args.num_budgets,
        samples_per_k=args.samples_per_k,
        penalty=args.penalty,
        quantile=args.quantile,
        safety_margin=args.safety_margin,
        on_infeasible=args.on_infeasible,
        seed=args.seed,
        progress_bar=not args.no_progress,
        num_states=args.num_states,
        online_adapter=args.online_adapter,
        moving_budgets=[spec.strip() for spec in (args.moving_budgets or "").split(";") if spec.strip()],
        reference=args.reference,
        env_kwargs=args.env_kwargs,
        calibration_seconds=args.calibration_seconds,
    )
    paths = write_report(results, args.output, command=args.command_line)
    print(markdown_table(results))
    print("\n" + random_policy_line(results.random_policy))
    print(f"\nReport, CSV, JSON and plots written to {args.output}: {', '.join(path.name for path in paths.values())}")


def calibrate(args: argparse.Namespace) -> None:
    """Fit the device adapter of a model's pass on one device and save it (and the raw samples)."""
    th.set_num_threads(args.threads)
    device = parse_devices(args.device, args.seed)[0]
    model = load_model(args.model, algorithms=["modec"])
    method = Method(args.selector, model.policy, args.selector)
    env = make_modec_env(args.env, num_modules=model.policy.total_modules)
    calibration = calibrate_method(
        method,
        device,
        env,
        args.samples_per_k,
        args.penalty,
        args.safety_margin,
        args.seed,
        quantile=args.quantile,
        min_seconds=args.calibration_seconds,
    )
    calibration.adapter.save(args.output)
    print(f"{device.description}\n{calibration.adapter}\nDevice adapter written to {args.output}")
    if args.samples:
        metadata = dict(model=args.model, selector=args.selector, command=args.command_line)
        save_latency_samples(args.samples, device, calibration.samples, metadata)
        print(f"Raw (K, latency) samples written to {args.samples}: replay them with --device profiled:{args.samples}")


def export(args: argparse.Namespace) -> None:
    """Write the deployment runtime's folder and check its actions against ``predict`` on random observations."""
    model = load_model(args.model)
    if not isinstance(model, MoDeC):  # a baseline: one zip (a per-condition model too) -> one folder
        from sb3_modec.runtime.baseline_export import export_baseline  # torch + onnx: only for this command

        states = None if args.env is None else env_states(args.env, model.policy.num_budgets, args.states, args.seed)
        baseline = export_baseline(
            model.policy, args.output, states=states, num_states=args.states, check=args.check, seed=args.seed
        )
        print(f"Exported the {baseline.method} model to {baseline.folder}: {baseline.graphs} graphs")
        if baseline.checked:
            print(f"Max |runtime - predict| over {baseline.checked} random observations and K: {baseline.max_error:.2e}")
        return
    from sb3_modec.runtime.export import export_runtime  # torch + onnx: only for this command

    states = None
    if args.env is not None:
        states = env_states(args.env, model.policy.total_modules, args.states, args.seed)
    report = export_runtime(model.policy, args.output, states=states, num_states=args.states, check=args.check, seed=args.seed)
    print(
        f"Exported to {report.folder}: {report.templates} count-pattern templates, {report.masks} masks pi_ms picked "
        f"on {args.states} states (sessions built when the runtime loads)"
    )
    if report.checked:
        print(
            f"Max |runtime - predict| (pi_ms's and pi_ims's passes) over {report.checked} random observations and K: "
            f"{report.max_error:.2e}"
        )


def env_states(env_id: str, num_modules: int, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` (state, task one-hot) pairs visited by random actions in the env (on which an export collects the
    configurations its runtime builds sessions for)."""
    env = make_modec_env(env_id, num_modules=num_modules)
    env.action_space.seed(seed)
    states, tasks = [], []
    obs, _ = env.reset(seed=seed)
    while len(states) < count:
        states.append(np.asarray(obs["observation"], np.float32).reshape(-1))
        tasks.append(np.asarray(obs["task"], np.float32))
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    return np.stack(states), np.stack(tasks)


def compare(args: argparse.Namespace) -> None:
    """Train an experiment's methods x seeds as Ray Tune trials, evaluate them and write the tables over seeds."""
    from sb3_modec.compare import run_comparison, train_comparison  # imports Ray (the compare extra) only here

    if args.train_only:
        _, folder, outcome = train_comparison(args.experiment, args.output, args.address, max_failures=args.max_failures)
        print(
            f"Trials in {folder / 'trials'}: {len(outcome.finished)} finished ({len(outcome.trained)} trained now, "
            f"{outcome.wall_s:.0f} s), {len(outcome.failed)} failed; rerun without --train-only to evaluate"
        )
        if outcome.failed:
            raise ValueError(f"{len(outcome.failed)} trials failed for good: {', '.join(outcome.failed)}")
        return
    run = run_comparison(
        args.experiment,
        args.output,
        address=args.address,
        max_failures=args.max_failures,
        command=args.command_line,
        train=not args.evaluate_only,
        parallel_evaluation=not args.serial_evaluation,
        fresh_evaluation=args.fresh_evaluation,
    )
    print(run.report.read_text())
    print(f"Report and JSON written to {run.report.parent}")
    if run.trials.failed:
        raise ValueError(f"{len(run.trials.failed)} trials failed for good: {', '.join(run.trials.failed)}")


def add_calibration_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default=TOY_ENV, help="gymnasium id the model was trained on (default: %(default)s)")
    parser.add_argument("--samples-per-k", type=int, default=EVAL_SAMPLES_PER_K, help="calibration samples per K")
    parser.add_argument("--penalty", type=float, default=EVAL_PENALTY, help="p of eq. 13 (<= 0)")
    parser.add_argument(
        "--quantile",
        type=float,
        default=None,
        help=f"latency percentile the calibration targets, in (0, 1) (default: {EVAL_QUANTILE} on a simulated device, "
        f"{MEASURED_QUANTILE} on a measured one)",
    )
    parser.add_argument(
        "--safety-margin",
        type=float,
        default=None,
        help="fixed headroom, a fraction of the latency (default: measured from the device's latency spread)",
    )
    parser.add_argument(
        "--calibration-seconds",
        type=float,
        default=None,
        help=f"least time a measured device's calibration samples (default: {DEFAULT_MEASURED_SECONDS:g} s; "
        "simulated devices take --samples-per-k rounds)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (host timings depend on it)")


def main(argv: Union[Sequence[str], None] = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m sb3_modec", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)

    demo_parser = commands.add_parser("demo", help="train on the toy env and print a constrained evaluation")
    demo_parser.add_argument("--timesteps", type=int, default=8000, help="split 5/8 pretrain, 2/8 joint, 1/8 distill")
    demo_parser.add_argument("--episodes", type=int, default=20, help="episodes per (device, budget, method)")
    demo_parser.add_argument("--num-budgets", type=int, default=3, help="time budgets per device")
    demo_parser.add_argument("--seed", type=int, default=0)
    demo_parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for this small net)")
    demo_parser.add_argument("--progress", action="store_true", help="show progress bars")
    demo_parser.set_defaults(func=demo)

    evaluate_parser = commands.add_parser("evaluate", help="constrained evaluation: tables, CSV / JSON, plots")
    evaluate_parser.add_argument(
        "--model",
        action="append",
        required=True,
        help="PATH or NAME=PATH (repeat for more): a MoDeC, DS-Net or RL-AA zip, or a D2NN / DRNet zip or directory "
        "of zips (one per target_budget)",
    )
    evaluate_parser.add_argument("--devices", default=DEFAULT_DEVICES, help="comma-separated (default: %(default)s)")
    evaluate_parser.add_argument(
        "--env-kwargs",
        nargs="+",
        action=StoreDict,
        default={},
        help="kwargs of the evaluation env, as rl-zoo takes them (key:value), e.g. goal_set:\"'held_out'\" for the "
        "Meta-World goals held out from training",
    )
    evaluate_parser.add_argument(
        "--budgets",
        help="ms for every device (8,10,12) or per device (orin=8,10;nano=40,46); "
        "default: derived from each device's calibration",
    )
    evaluate_parser.add_argument("--num-budgets", type=int, default=DEFAULT_NUM_BUDGETS, help="derived budgets")
    evaluate_parser.add_argument(
        "--methods", default=",".join(METHOD_SUFFIXES), help="selectors of the MoDeC models (default: %(default)s)"
    )
    evaluate_parser.add_argument(
        "--reference",
        help="method whose calibration derives the budgets (default: the first adaptive method); 'all': the range "
        "of every adaptive method",
    )
    evaluate_parser.add_argument("--episodes", type=int, default=30, help="episodes per (device, budget, method)")
    evaluate_parser.add_argument(
        "--on-infeasible",
        choices=ON_INFEASIBLE_CELLS,
        default="skip",
        help="budgets below what K=1 needs: skip the cell, or run K=1 and count violations",
    )
    evaluate_parser.add_argument(
        "--moving-budgets",
        help="rows whose budget moves within an episode, ';'-separated: walk (over each device's budget range), "
        "walk:LOW-HIGH[:STEP], schedule:STEP=MS,STEP=MS[@PERIOD]",
    )
    evaluate_parser.add_argument(
        "--online-adapter",
        action="store_true",
        help="refit each adaptive method's device adapter from the latency of every step it runs",
    )
    evaluate_parser.add_argument("--output", required=True, help="folder for the report, CSV, JSON and plots")
    evaluate_parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    add_calibration_arguments(evaluate_parser)
    evaluate_parser.add_argument(
        "--num-states",
        type=int,
        default=DEFAULT_NUM_STATES,
        help="env states each per-condition model (D2NN, DRNet) is timed on (adaptive methods calibrate in their episodes)",
    )
    evaluate_parser.set_defaults(func=evaluate)

    calibrate_parser = commands.add_parser("calibrate", help="fit a device adapter (time budget -> K) on a device")
    calibrate_parser.add_argument("--model", required=True, help="saved model (.zip)")
    calibrate_parser.add_argument(
        "--device",
        required=True,
        help="host:onnx (deployment runtime), host:jit (its compiled backend), host, host:cuda, orin, xavier_nx, nano, "
        "a .yml profile",
    )
    calibrate_parser.add_argument("--output", required=True, help="device adapter JSON to write")
    calibrate_parser.add_argument("--samples", help="also write the raw (K, latency) samples (a profiled-device file)")
    calibrate_parser.add_argument("--selector", choices=["ms", "ims", "random"], default="ms", help="pass to calibrate")
    add_calibration_arguments(calibrate_parser)
    calibrate_parser.set_defaults(func=calibrate)

    export_parser = commands.add_parser("export", help="write the deployment runtime's folder (ONNX graphs + manifest)")
    export_parser.add_argument("--model", required=True, help="saved MoDeC or baseline model (.zip; one per condition)")
    export_parser.add_argument("--output", required=True, help="folder to write (an existing export is replaced)")
    export_parser.add_argument(
        "--env", help="collect the masks pi_ms (or D2NN's control nodes) pick on states of this env (default: sampled)"
    )
    export_parser.add_argument("--states", type=int, default=256, help="states on which the masks are collected")
    export_parser.add_argument("--check", type=int, default=64, help="random observations to compare with predict")
    export_parser.add_argument("--seed", type=int, default=0)
    export_parser.set_defaults(func=export)

    compare_parser = commands.add_parser("compare", help="methods x seeds as Ray Tune trials, then the paper's tables")
    compare_parser.add_argument("experiment", help="experiment YAML file (see experiments/)")
    compare_parser.add_argument("--output", help="output folder (default: comparisons/<experiment name>)")
    compare_parser.add_argument("--address", help="address of an existing Ray cluster (default: a local Ray)")
    compare_parser.add_argument("--max-failures", type=int, default=1, help="retries of a failed trial")
    stages = compare_parser.add_mutually_exclusive_group()
    stages.add_argument(
        "--train-only", action="store_true", help="train the unfinished trials, do not evaluate (a rerun evaluates)"
    )
    stages.add_argument(
        "--evaluate-only",
        action="store_true",
        help="train nothing: evaluate the finished trials, report the others as not trained",
    )
    compare_parser.add_argument(
        "--serial-evaluation",
        action="store_true",
        help="evaluate the seeds one after another in this process (default: as parallel Ray tasks when every "
        "device is simulated; a measured device always runs in this process)",
    )
    compare_parser.add_argument(
        "--fresh-evaluation",
        action="store_true",
        help="evaluate every seed again (default: a seed whose results an earlier run kept in OUTPUT/evaluations/ "
        "is reused when its code, models, budgets and settings are the same)",
    )
    compare_parser.set_defaults(func=compare)

    args = parser.parse_args(argv)
    args.command_line = "python -m sb3_modec " + shlex.join(argv)
    try:
        args.func(args)
    except ValueError as error:
        parser.exit(2, f"python -m sb3_modec {args.command}: error: {error}\n")

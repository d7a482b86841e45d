"""Static vs online device adapter under an injected slowdown, measured in one run.

Usage::

    python benchmarks/online_adapter.py --model PATH.zip [--devices host,orin] [--slowdowns 1.25,2] [--episodes 40]
    python benchmarks/online_adapter.py --untrained-width 1024 --devices host,nano  # a net whose latency follows K

For each device: MoDeC (pi_ms) is calibrated once on the undisturbed device (``calibrate_method``'s defaults:
in its own episodes, 99th-percentile targets), then every derived budget runs two cells: the static
adapter, and an ``OnlineDeviceAdapter`` started from the same calibration. From step ``--slow-from`` of each cell the
device's latency is multiplied by the slowdown (``SlowedDevice``: the inner device still times or models the pass,
its latency is scaled, as another process on the core or a throttled clock would). Per-step violations are
counted against the step's budget before the slowdown, during the adaptation window (the online adapter's
``window`` steps after it) and after it. Writes ``docs/results/online_adapter.md`` (or ``--output``) with the command,
the machine and its load.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch as th

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.devices import Device, PassCost, load_device
from sb3_modec.devices.calibration import latency_targets
from sb3_modec.devices.online_adapter import DEFAULT_REFIT_EVERY, DEFAULT_WINDOW, OnlineDeviceAdapter
from sb3_modec.evaluation import Method, run_cell
from sb3_modec.evaluation.budget_derivation import derive_budgets
from sb3_modec.evaluation.methods import calibrate_method

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "online_adapter.md"
ENV_ID = "sb3_modec/ToyReach-v0"


class SlowedDevice(Device):
    """
    A device whose latency is multiplied by ``factor`` from its ``slow_from``-th call on (an injected slowdown).

    :param inner: The device that times or models the pass
    :param factor: Slowdown factor
    :param slow_from: Index of the first slowed call
    """

    def __init__(self, inner: Device, factor: float, slow_from: int) -> None:
        super().__init__(name=inner.name, simulated=inner.simulated)
        self.inner, self.factor, self.slow_from = inner, factor, slow_from
        # the evaluation builds the deployment runtime's pass for a device that runs it (host:onnx, host:jit)
        self.runs_runtime = getattr(inner, "runs_runtime", False)
        self.threads, self.backend = getattr(inner, "threads", 1), getattr(inner, "backend", "onnx")
        self.log: list[tuple[int, float]] = []

    @property
    def description(self) -> str:
        return f"{self.inner.description}, {self.factor}x slower from step {self.slow_from}"

    def latency_ms(self, cost: PassCost, run_pass: Callable[[], object]) -> float:
        latency = self.inner.latency_ms(cost, run_pass)
        if len(self.log) >= self.slow_from:
            latency *= self.factor
        self.log.append((cost.k, latency))
        return latency


def rate(values: np.ndarray) -> str:
    return "-" if len(values) == 0 else f"{100 * values.mean():.1f}%"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", help="MoDeC model trained on the toy env (train.py)")
    source.add_argument(
        "--untrained-width",
        type=int,
        help="an untrained 4 x 4 MoDeC actor of this module width instead (latency does not depend on training)",
    )
    parser.add_argument("--devices", default="host,orin")
    parser.add_argument("--slowdowns", default="1.25,2")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--num-budgets", type=int, default=5)
    parser.add_argument("--slow-from", type=int, default=200, help="first slowed step of each cell")
    parser.add_argument("--window", type=int, default=DEFAULT_WINDOW)
    parser.add_argument("--refit-every", type=int, default=DEFAULT_REFIT_EVERY)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    parser.add_argument("--beside", default="", help="what else ran on the machine meanwhile (written to the page)")
    args = parser.parse_args()
    th.set_num_threads(1)
    if args.model is not None:
        model = MoDeC.load(args.model, device="cpu")
        model_text = f"Model `{args.model}`"
    else:
        policy_kwargs = dict(module_width=args.untrained_width, net_arch=[64])
        model = MoDeC("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=policy_kwargs, seed=args.seed)
        model_text = f"An untrained MoDeC (4 x 4 modules of width {args.untrained_width}, seed {args.seed})"
    method = Method("MoDeC", model.policy, "ms")
    env = make_modec_env(ENV_ID, num_modules=model.policy.total_modules)
    slowdowns = [float(value) for value in args.slowdowns.split(",")]
    start, load_before = time.time(), os.getloadavg()
    rows, calibrations = [], []
    for spec in args.devices.split(","):
        device = load_device(spec.strip(), seed=args.seed)
        calibration = calibrate_method(method, device, env, seed=args.seed)
        adapter = calibration.adapter
        fit = latency_targets(calibration.samples)
        targets, medians = fit.targets_ms, fit.medians_ms
        calibrations.append(
            f"| {device.label} | {medians[1]:.4g} - {medians[max(medians)]:.4g} | {targets[1]:.4g} - "
            f"{targets[max(targets)]:.4g} | {fit.model} | {100 * calibration.safety_margin:.1f}% |"
        )
        for factor in slowdowns:
            for budget in derive_budgets(adapter, args.num_budgets):
                result = {}
                for kind in ("static", "online"):
                    cell_adapter = adapter
                    if kind == "online":
                        cell_adapter = OnlineDeviceAdapter(adapter, window=args.window, refit_every=args.refit_every)
                    slowed = SlowedDevice(device, factor, args.slow_from)
                    run_cell(method, slowed, env, budget, args.episodes, args.seed, cell_adapter)
                    ks = np.array([k for k, _ in slowed.log])
                    violated = np.array([latency > np.float32(budget) for _, latency in slowed.log])
                    after = args.slow_from + args.window
                    result[kind] = dict(
                        before=violated[: args.slow_from],
                        window=violated[args.slow_from : after],
                        after=violated[after:],
                        k_before=ks[: args.slow_from].mean(),
                        k_after=ks[after:].mean() if len(ks) > after else float("nan"),
                    )
                fits = "yes" if factor * targets[1] <= budget else "no"
                static, online = result["static"], result["online"]
                rows.append(
                    f"| {device.label} | {factor:g}x | {budget:.4g} ms | {fits} | {rate(static['before'])} | "
                    f"{rate(static['after'])} | {static['k_after']:.1f} | {rate(online['before'])} | "
                    f"{rate(online['window'])} | {rate(online['after'])} | {online['k_before']:.1f} -> "
                    f"{online['k_after']:.1f} | {len(online['after'])} |"
                )
                print(rows[-1], flush=True)
    minutes = (time.time() - start) / 60
    lines = [
        "# Online device adapter under an injected slowdown",
        "",
        f"Command: `python {' '.join(sys.argv)}` ({minutes:.1f} min).",
        "",
        f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch {th.__version__} (1 thread). Load average {load_before[0]:.1f} at the start and "
        f"{os.getloadavg()[0]:.1f} at the end. Beside it: {args.beside or 'not stated (--beside)'}.",
        "",
        f"{model_text} (MoDeC, pi_ms), env `{ENV_ID}`, {args.episodes} episodes per cell, seed {args.seed}. "
        "Each device is calibrated once, undisturbed (`calibrate_method`'s defaults: in the method's own episodes, "
        "32 samples per K on a simulated device and at least 30 s of samples on a measured one, 99th-percentile "
        "targets, see `sb3_modec/devices/calibration.py`). Then each budget "
        "runs a cell with the static adapter and one with an online adapter started from the same calibration "
        f"(window {args.window} steps, refit every {args.refit_every}). From step {args.slow_from} of each cell the "
        "device's latency is multiplied by the slowdown. Violation rates are per step, against the budget, "
        f"before the slowdown, and after the adaptation window (from step {args.slow_from} + {args.window}); the online "
        "adapter's rate during the window is shown too. 'K=1 fits after' says whether the slowed K = 1 still meets "
        "the budget (calibration target x slowdown <= budget): where it does not, no adapter can meet the budget "
        "and the online one runs K = 1 and counts the violation. Simulated devices are labelled so.",
        "",
        "| Device | Median latency K=1 - K=N (ms) | Targets K=1 - K=N (ms) | Noise model | Measured margin (median over K) |",
        "|---|---|---|---|---|",
        *calibrations,
        "",
        "| Device | Slowdown | Budget | K=1 fits after | Static: before | Static: after window | Static K after | "
        "Online: before | Online: in window | Online: after window | Online K before -> after | Steps after window |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines))
    print(f"Written to {args.output}")


if __name__ == "__main__":
    main()

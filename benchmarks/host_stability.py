"""How steady the host's speed is over a minute: the deployed pass at K = 1 and at K = N, window by window.

Usage: python benchmarks/host_stability.py [--seconds 60] [--window 2] [--output docs/results/host_stability.md]

A calibration on the host lasts a few seconds and the evaluation's cells follow it over a minute or more, so the
host's targets hold only as long as its speed does. This script times the runtime's actor (``ModularRuntime``, an
untrained 4 x 4 toy actor of width 64, one intra-op thread) at K = 1 and K = N, alternating call by call, with a few
microseconds of numpy work between calls (a control loop does more), and reports per window of ``--window`` seconds
the median and 99th percentile of each, with the CPU time the hypervisor stole from the VM in that window
(``/proc/stat``). The summary gives the ratio of the slowest to the fastest window's median: a static calibration
cannot hold a 1% violation target on a machine whose typical pass changes by more than its safety margin between
calibration and evaluation, which the online adapter (``OnlineDeviceAdapter``) is meant to absorb.
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from latency_vs_k import ENV_ID, machine_load  # noqa: E402

from sb3_modec import MoDeC  # noqa: E402
from sb3_modec.common.wrappers import make_modec_env  # noqa: E402
from sb3_modec.runtime import ModularRuntime  # noqa: E402
from sb3_modec.runtime.export import export_runtime  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "host_stability.md"


def stolen_fraction(before: list[int], after: list[int]) -> float:
    """Share of the CPU time between two ``/proc/stat`` ``cpu`` rows that the hypervisor stole (its 8th field)."""
    delta = np.array(after) - np.array(before)
    return float(delta[7] / max(delta.sum(), 1))


def cpu_times() -> list[int]:
    """The aggregate ``cpu`` row of ``/proc/stat`` (user, nice, system, idle, iowait, irq, softirq, steal, ...)."""
    with open("/proc/stat") as stat:
        return [int(value) for value in stat.readline().split()[1:]]


def measure(seconds: float, window: float, seed: int) -> list[dict[str, float]]:
    """Per window: medians and 99th percentiles (us) of the K = 1 and K = N actor calls, and the stolen CPU share."""
    env = make_modec_env(ENV_ID, num_modules=16)
    model = MoDeC("MultiInputPolicy", env, policy_kwargs=dict(module_width=64, net_arch=[32]), seed=seed)
    obs, _ = env.reset(seed=seed)
    one = np.zeros(16, dtype=bool)
    one[0] = True
    masks = {"K = 1": one, "K = N": np.ones(16, dtype=bool)}
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        export_runtime(model.policy, folder, num_states=1, check=0)
        runtime = ModularRuntime(folder, masks=list(masks.values()))
        filler = np.random.default_rng(seed).random(2000)
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            times: dict[str, list[float]] = {name: [] for name in masks}
            before, window_end = cpu_times(), time.perf_counter() + window
            while time.perf_counter() < window_end:
                for name, mask in masks.items():
                    start = time.perf_counter()
                    runtime.run_actor(obs["observation"], obs["task"], mask)
                    times[name].append(time.perf_counter() - start)
                    filler.sum()  # the control loop's own work between two passes
            row = {"stolen": stolen_fraction(before, cpu_times())}
            for name, values in times.items():
                latencies = 1e6 * np.array(values)
                row[f"{name} median"], row[f"{name} q99"] = float(np.median(latencies)), float(np.quantile(latencies, 0.99))
            rows.append(row)
    return rows


def report(rows: list[dict[str, float]], command: str, load_before: str, load_after: str) -> str:
    """The Markdown page: the command, the load, the window table and the drift summary."""
    names = ("K = 1", "K = N")
    lines = [
        "# Host stability: how much the host's speed drifts within a minute",
        "",
        f"Command: `{command}`",
        "",
        f"What ran beside it: at the start, {load_before}. At the end, {load_after}.",
        "",
        "Each row is one window; the deployed actor (ONNX Runtime, one thread, batch 1, untrained 4 x 4 toy actor of "
        "width 64) is timed at K = 1 and K = N alternately, with a little numpy work between calls.",
        "",
        "| window | K = 1 median (us) | K = 1 q99 (us) | K = N median (us) | K = N q99 (us) | CPU stolen |",
        "|---|---|---|---|---|---|",
    ]
    for index, row in enumerate(rows):
        cells = [f"{row[f'{name} {stat}']:.1f}" for name in names for stat in ("median", "q99")]
        lines.append(f"| {index} | " + " | ".join(cells) + f" | {100 * row['stolen']:.1f}% |")
    lines.append("")
    for name in names:
        medians = np.array([row[f"{name} median"] for row in rows])
        q99 = np.array([row[f"{name} q99"] for row in rows])
        lines.append(
            f"- {name}: window medians {medians.min():.1f}-{medians.max():.1f} us (slowest / fastest "
            f"{medians.max() / medians.min():.2f}x); window 99th percentiles {q99.min():.1f}-{q99.max():.1f} us; the "
            f"slowest window's median is {medians.max() / np.median(medians):.2f}x the median window's."
        )
    stolen = np.array([row["stolen"] for row in rows])
    lines.append(f"- CPU stolen by the hypervisor: {100 * stolen.mean():.1f}% on average, {100 * stolen.max():.1f}% at most.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="total time (s)")
    parser.add_argument("--window", type=float, default=2.0, help="window length (s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    if not args.seconds > 0 or not 0 < args.window <= args.seconds:
        raise ValueError(f"need 0 < window <= seconds, got window={args.window}, seconds={args.seconds}")
    command = "python benchmarks/host_stability.py " + " ".join(sys.argv[1:])
    load_before = machine_load()
    rows = measure(args.seconds, args.window, args.seed)
    args.output.write_text(report(rows, command.strip(), load_before, machine_load()))
    print(f"written to {args.output}")


if __name__ == "__main__":
    main()

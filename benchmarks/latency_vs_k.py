"""Batch-1 latency of MoDeC's actor for every module budget K: the deployment runtime, the eager torch pass and the
floor (the selected modules' matmuls alone), beside the FLOPs; and the deployed pass with pi_ms against the full net.

Usage: python benchmarks/latency_vs_k.py [--widths 64 256 1024] [--rounds 20] [--masks-per-k 24]
Writes docs/results/latency_vs_k.md (tables, the issue's targets met or missed, the command, what ran beside it).

Every timed call is one batch-1 pass. In every round each column runs all its (K, mask) calls one after the other,
in a shuffled order of the (K, mask) pairs, as a control loop runs its policy step after step; the columns take turns
round by round, so a change of the machine's load spreads over all of them. (Interleaving every call with the other
columns' made each one cache-cold: after the eager torch pass, about 1 ms of Python and torch dispatch, the runtime's
calls took 1.5-3x as long as in a loop of their own.) Each K's masks are distinct, so that every mask's session runs
once per round: K = N has a single mask, and running it once per mask slot (``--masks-per-k`` times a round, as the
first versions of this script did) kept its session warmer than any other K's, which made K = N look cheaper than
K = N - 1 (width 64: 65 against 111 us per call in a run of that version; in a loop of their own the two sessions
took the same time). The columns run in an order drawn afresh each round (with the selectors as a block of their own):
in a fixed order, the first column to touch a round's bindings ran them cold after the previous round's eager column
and the next one ran the same bindings warm, and the other way round with the two columns swapped
(``docs/results/latency_vs_k_rerun_fast_vm.md``). Each cell is the median over rounds x that K's masks. The deployed
passes and the full nets' passes run once per K in their column's turn (N calls in a row, as every other column runs
its calls): timed as one call per round instead, the full net's pass ran cold after the other columns, and the
speed-up of the deployed pass over it read 1.5-3x too high (compiled backend, width 256: 6.1x).
"""

from __future__ import annotations

import os
from itertools import pairwise

# The floor is one single-threaded batch-1 BLAS call per module, as the runtime runs one intra-op thread: pin the BLAS
# libraries' threads before numpy loads them (a multithreaded BLAS on a shared machine measured many times slower).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402
import onnxruntime  # noqa: E402
import scipy  # noqa: E402
import torch as th  # noqa: E402
from onnx import TensorProto, helper  # noqa: E402

from sb3_modec import MoDeC  # noqa: E402
from sb3_modec.common.wrappers import make_modec_env  # noqa: E402
from sb3_modec.runtime import ModularRuntime  # noqa: E402
from sb3_modec.runtime.compiled import CompiledRuntime  # noqa: E402
from sb3_modec.runtime.export import export_runtime  # noqa: E402
from sb3_modec.runtime.graphs import IR_VERSION, OPSET_VERSION  # noqa: E402
from sb3_modec.runtime.sessions import ort_value, session_options  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "latency_vs_k.md"
#: check key -> column title of the summary table
TARGETS = {
    "ratio": "runtime(N/4) <= 1.3 x FLOPs ratio x runtime(N)",
    "runtime monotone": "runtime monotone (1.05)",
    "floor": "runtime(N) <= 1.5 x floor",
    "eager monotone": "eager monotone (1.05)",
    "speedup": "deployed N/4 faster than full",
    "speedup 2x": "deployed N/4 >= 2x full",
}
ENV_ID = "sb3_modec/ToyReach-v0"
#: Columns that run once per K in a round (the same call whatever the mask): the deployed passes and the full nets
ONCE_PER_K = ("deployed", "full", "compiled deployed", "compiled full")


def machine_load() -> str:
    """The load average and the busiest other processes (the machine is shared: say what ran beside the run)."""
    load = " / ".join(f"{value:.1f}" for value in os.getloadavg())
    rows = subprocess.run(["ps", "-eo", "pid,pcpu,args", "--sort=-pcpu"], capture_output=True, text=True, check=False).stdout
    mine = str(os.getpid())
    busy = []
    for line in rows.splitlines()[1:]:
        pid, cpu, command = [*line.split(None, 2), "", ""][:3]
        if pid != mine and float(cpu or 0) >= 10 and "ps -eo" not in command:
            busy.append(f"{cpu}% `{command.strip()[:90]}`")
    return f"load average (1 / 5 / 15 min) {load}; other processes >= 10% CPU: " + ("; ".join(busy[:6]) or "none")


def floor_call(x: np.ndarray, weights: list[np.ndarray]) -> None:
    """The selected modules' matmuls alone: one plain numpy (BLAS) batch-1 matmul per module."""
    for weight in weights:
        x @ weight


def distinct(masks: list[np.ndarray]) -> list[np.ndarray]:
    """The masks without repeats (first occurrence kept): each mask's session then runs once per round."""
    return list({mask.tobytes(): mask for mask in masks}.values())


def gemm_chain(modules: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray, keep_alive: list) -> Callable[[], None]:
    """
    The selected modules' ``Gemm``s alone on ONNX Runtime: one session chaining them (``y = y W + b``, batch 1) on
    the same weights, shared as the runtime shares them (``add_initializer``, no packed copy), bound to buffers as
    the runtime's sessions are: ONNX Runtime's own floor.

    :param modules: (W (in, out), b (out,)) of each selected module
    :param x: The (1, in) input
    :param keep_alive: Receives the ``OrtValue``s, which must outlive the session
    :return: a closure running the session on the bound buffers
    """
    width = x.shape[1]
    options = session_options()
    nodes, initializers, output = [], [], "x"
    for index, (weight, bias) in enumerate(modules):
        for name, array in ((f"w{index}", weight), (f"b{index}", bias)):
            initializers.append(helper.make_tensor(name, TensorProto.FLOAT, array.shape, np.zeros(array.size, np.float32)))
            options.add_initializer(name, ort_value(array, keep_alive))
        nodes.append(helper.make_node("Gemm", [output, f"w{index}", f"b{index}"], [f"y{index}"]))
        output = f"y{index}"
    graph = helper.make_graph(
        nodes,
        "gemm_chain",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, width])],
        [helper.make_tensor_value_info(output, TensorProto.FLOAT, [1, width])],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET_VERSION)])
    model.ir_version = IR_VERSION
    session = onnxruntime.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    binding = session.io_binding()
    binding.bind_ortvalue_input("x", ort_value(x, keep_alive))
    result = np.zeros((1, width), np.float32)
    binding.bind_ortvalue_output(output, ort_value(result, keep_alive))
    keep_alive.append(session)
    session.run_with_iobinding(binding)
    expected = x
    for weight, bias in modules:
        expected = expected @ weight + bias
    assert np.allclose(result, expected, rtol=1e-4, atol=1e-4 * float(np.abs(expected).max())), "the Gemm chain is wrong"
    return lambda: session.run_with_iobinding(binding)


def sibling(mask: np.ndarray, num_layers: int) -> np.ndarray:
    """A mask with the same per-layer counts on other modules (each layer's bits rolled by one; equal where a layer
    has none or all of its modules)."""
    return np.roll(mask.reshape(num_layers, -1), 1, axis=1).reshape(-1)


def first_calls(
    folder: str, masks: dict[int, list[np.ndarray]], observation: np.ndarray, task: np.ndarray, num_layers: int
) -> dict[str, dict[int, float]]:
    """
    What a mask the runtime was not prepared for costs, medians (us) per K over the masks that differ from their
    sibling: its first call when a sibling (same count pattern) was prepared, so it is bound at that call ("late");
    its second call ("bound"); and its call on a runtime with no session of its pattern (the generic graph).
    """
    late = ModularRuntime(folder, masks=[])
    bare = ModularRuntime(folder, masks=[])
    timings: dict[str, dict[int, list[float]]] = {name: {} for name in ("late", "bound", "generic")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the generic graph's warning, expected here
        for k, k_masks in masks.items():
            for mask in k_masks:
                other = sibling(mask, num_layers)
                if np.array_equal(other, mask):
                    continue
                late.prepare([other])
                for name, runner in (("late", late), ("bound", late), ("generic", bare)):
                    start = time.perf_counter()
                    runner.run_actor(observation, task, mask)
                    timings[name].setdefault(k, []).append(time.perf_counter() - start)
    assert bare.late_bindings == 0 and late.misses == 0
    return {name: {k: float(np.median(v)) * 1e6 for k, v in per_k.items()} for name, per_k in timings.items()}


def measure(width: int, rounds: int, masks_per_k: int, seed: int) -> dict:
    """Medians (us) per K of the runtime's actor, the eager actor, the floor, the deployed pass with pi_ms; FLOPs."""
    env = make_modec_env(ENV_ID, num_modules=16)
    model = MoDeC("MultiInputPolicy", env, policy_kwargs=dict(module_width=width, net_arch=[32]), seed=seed)
    policy = model.policy.set_training_mode(False) or model.policy
    actor, net = policy.actor, policy.actor.base_net
    n = net.total_modules
    raw, _ = env.reset(seed=seed)
    obs = {key: th.as_tensor(value).unsqueeze(0) for key, value in raw.items()}
    observation, task = raw["observation"].astype(np.float32)[None], raw["task"].astype(np.float32)[None]
    rng = np.random.default_rng(seed)
    masks = {
        k: distinct([np.isin(np.arange(n), rng.choice(n, k, replace=False)) for _ in range(masks_per_k)])
        for k in range(1, n + 1)
    }
    with tempfile.TemporaryDirectory() as folder:
        export_runtime(policy, folder, num_states=1, max_masks=1, check=0)
        runtime = ModularRuntime(folder, masks=[])
        onnx_selector = ModularRuntime(folder, masks=[], selector="onnx")
        compiled = CompiledRuntime(folder)
        selector_timings: dict[str, list[float]] = {"numpy": [], "onnx": []}
        selected = {k: runtime.select(observation, task, k) for k in range(1, n + 1)}  # pi_ms's masks on this state
        runtime.prepare([mask for k in masks for mask in masks[k]] + list(selected.values()) + [np.ones(n, bool)])
        modules = [
            net.module_weights[layer][j].detach().numpy() for layer in range(net.num_layers) for j in range(net.num_modules)
        ]
        biases = [
            net.module_biases[layer][j].detach().numpy() for layer in range(net.num_layers) for j in range(net.num_modules)
        ]
        x = np.random.default_rng(seed).standard_normal((1, width)).astype(np.float32)
        keep_alive: list = []
        sessions = {k: [runtime.session(mask) for mask in masks[k]] for k in masks}
        chains = {
            k: [gemm_chain([(modules[i], biases[i]) for i in np.flatnonzero(mask)], x, keep_alive) for mask in masks[k]]
            for k in masks
        }
        runtime.run_actor(observation, task, masks[1][0])  # fills the bound input buffers the sessions read
        columns = ("runtime", "session", "eager", "gemms", "floor", "deployed", "full", "compiled", "compiled deployed")
        columns += ("compiled full",)
        timings = {column: {k: [] for k in masks} for column in columns}
        torch_masks = {k: [th.as_tensor(mask, dtype=th.float32) for mask in masks[k]] for k in masks}
        floor_weights = {k: [[modules[i] for i in np.flatnonzero(mask)] for mask in masks[k]] for k in masks}
        with th.inference_mode():
            calls = {
                "runtime": lambda k, index: runtime.run_actor(observation, task, masks[k][index]),
                "session": lambda k, index: sessions[k][index].run(),
                "gemms": lambda k, index: chains[k][index](),
                "eager": lambda k, index: actor(obs, deterministic=True, mask=torch_masks[k][index]),
                "floor": lambda k, index: floor_call(x, floor_weights[k][index]),
                "deployed": lambda k, index: runtime.act(observation, task, k),  # pi_ms + the actor on its mask
                "full": lambda k, index: runtime.full_action(observation, task),  # every module, no selector
                "compiled": lambda k, index: compiled.run_actor(observation, task, masks[k][index]),
                "compiled deployed": lambda k, index: compiled.act(observation, task, k),
                "compiled full": lambda k, index: compiled.full_action(observation, task),
            }

            def run_column(column: str, order: list[tuple[int, int]], keep: bool) -> None:
                """One column's calls in a row, in the round's order of the (K, mask) pairs (deployed: once per K)."""
                call = calls[column]
                for k, index in order:
                    if column in ONCE_PER_K and index > 0:
                        continue
                    start = time.perf_counter()
                    call(k, index)
                    elapsed = time.perf_counter() - start
                    if keep:
                        timings[column][k].append(elapsed)

            def run_selectors(order: list[tuple[int, int]], keep: bool) -> None:
                for name, chooser in (("numpy", runtime), ("onnx", onnx_selector)):
                    start = time.perf_counter()
                    chooser.select(observation, task, n // 4)
                    if keep:
                        selector_timings[name].append(time.perf_counter() - start)

            blocks = [*(partial(run_column, column) for column in calls), run_selectors]
            pairs = [(k, index) for k in masks for index in range(len(masks[k]))]
            for round_index in range(rounds + 5):  # 5 warm-up rounds, not kept
                order = [pairs[i] for i in rng.permutation(len(pairs))]
                for block in rng.permutation(len(blocks)):  # an order drawn per round (see the module docstring)
                    blocks[block](order, round_index >= 5)
        assert runtime.misses == 0 and runtime.late_bindings == 0
        unprepared = first_calls(folder, masks, observation, task, net.num_layers)
    medians = {
        column: {k: float(np.median(values)) * 1e6 for k, values in per_k.items() if values}
        for column, per_k in timings.items()
    }
    flops = {k: float(np.mean([net.flops(th.as_tensor(mask, dtype=th.float32)) for mask in masks[k]])) for k in masks}
    selectors = {name: float(np.median(values)) * 1e6 for name, values in selector_timings.items()}
    full_deployed = {  # the full net's deployed pass, over all its calls (one per K slot of a round)
        name: float(np.median([t for values in timings[column].values() for t in values])) * 1e6
        for name, column in (("runtime", "full"), ("compiled", "compiled full"))
    }
    return dict(medians=medians, flops=flops, full_deployed=full_deployed, n=n, selectors=selectors, unprepared=unprepared)


def monotone(values: dict[int, float], tolerance: float = 1.05) -> tuple[bool, list[int]]:
    """Whether each K's median is at most ``tolerance`` x the next K's; the K's where it is not."""
    ks = sorted(values)
    bad = [k for k, nxt in pairwise(ks) if values[k] > tolerance * values[nxt]]
    return not bad, bad


def backend_checks(latency: dict[int, float], deployed: dict[int, float], full: float, result: dict) -> dict[str, bool]:
    """The targets for one backend's actor column, its deployed pass at K = N/4 and its full net's deployed pass."""
    flops, n, floor = result["flops"], result["n"], result["medians"]["floor"]
    quarter = n // 4
    return {
        "ratio": latency[quarter] / latency[n] <= 1.3 * flops[quarter] / flops[n],
        "runtime monotone": monotone(latency)[0],
        "floor": latency[n] <= 1.5 * floor[n],
        "eager monotone": monotone(result["medians"]["eager"])[0],
        "speedup": full / deployed[quarter] > 1.0,
        "speedup 2x": full / deployed[quarter] >= 2.0,
    }


def verdict(ok: bool) -> str:
    return "**met**" if ok else "**missed**"


def backend_lines(name: str, latency: dict[int, float], deployed: dict[int, float], full: float, result: dict) -> list[str]:
    """The targets' lines for one backend (``name``: the column)."""
    flops, n, floor = result["flops"], result["n"], result["medians"]["floor"]
    quarter = n // 4
    checks = backend_checks(latency, deployed, full, result)
    flops_ratio = flops[quarter] / flops[n]
    _, bad = monotone(latency)
    return [
        f"- {name}: latency(K = N/4) / latency(K = N) = {latency[quarter] / latency[n]:.2f}; FLOPs ratio {flops_ratio:.2f}; "
        f"bound 1.3 x FLOPs ratio = {1.3 * flops_ratio:.2f}: {verdict(checks['ratio'])}.",
        f"- {name}: median monotone in K (each K <= 1.05 x the next): {verdict(checks['runtime monotone'])}"
        + (f" (exceeded after K = {bad})" if bad else "")
        + ".",
        f"- {name}: latency(K = N) / floor(K = N) = {latency[n] / floor[n]:.2f} (target <= 1.5 at widths >= 256): "
        f"{verdict(checks['floor'])}.",
        f"- {name}: deployed pass with pi_ms at K = N/4 {deployed[quarter]:.1f} us; the full net's deployed pass (every "
        f"module, no selector) {full:.1f} us; speed-up {full / deployed[quarter]:.2f}x.",
    ]


def section(width: int, result: dict) -> tuple[list[str], dict[str, dict[str, bool]]]:
    medians, flops, n = result["medians"], result["flops"], result["n"]
    quarter = n // 4
    runtime, session, gemms = (medians[c] for c in ("runtime", "session", "gemms"))
    eager, floor, deployed = (medians[c] for c in ("eager", "floor", "deployed"))
    compiled, compiled_deployed = medians["compiled"], medians["compiled deployed"]
    lines = [
        f"## module width {width}",
        "",
        "| K | runtime (us) | runtime / K=N | session alone (us) | eager torch (us) | "
        "ONNX Runtime Gemms alone (us) | floor (us) | runtime / floor | FLOPs (MACs) | FLOPs / K=N | "
        "deployed pass with pi_ms (us) | compiled (us) | compiled / K=N | compiled / floor | "
        "compiled deployed pass with pi_ms (us) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k in sorted(runtime):
        lines.append(
            f"| {k} | {runtime[k]:.1f} | {runtime[k] / runtime[n]:.2f} | {session[k]:.1f} | {eager[k]:.1f} | "
            f"{gemms[k]:.1f} | {floor[k]:.1f} | {runtime[k] / floor[k]:.2f} | {flops[k]:.0f} | {flops[k] / flops[n]:.2f} | "
            f"{deployed[k]:.1f} | {compiled[k]:.1f} | {compiled[k] / compiled[n]:.2f} | {compiled[k] / floor[k]:.2f} | "
            f"{compiled_deployed[k]:.1f} |"
        )
    full = result["full_deployed"]
    checks = {
        "ONNX Runtime": backend_checks(runtime, deployed, full["runtime"], result),
        "compiled": backend_checks(compiled, compiled_deployed, full["compiled"], result),
    }
    _, eager_bad = monotone(eager)
    lines += [
        "",
        *backend_lines("runtime (ONNX Runtime)", runtime, deployed, full["runtime"], result),
        *backend_lines("compiled", compiled, compiled_deployed, full["compiled"], result),
        f"- eager torch median monotone in K: {verdict(checks['compiled']['eager monotone'])}"
        + (f" (exceeded after K = {eager_bad})" if eager_bad else "")
        + ".",
        f"- a mask the runtime was not prepared for, K = N/4 (medians over that K's masks; one call each): bound at its "
        f"first call, since a mask of its count pattern was prepared, {result['unprepared']['late'][quarter]:.1f} us; its "
        f"second call {result['unprepared']['bound'][quarter]:.1f} us; with no session of its pattern (the generic graph) "
        f"{result['unprepared']['generic'][quarter]:.1f} us. (The compiled backend prepares nothing: every mask is its "
        "column.)",
        f"- selector alone (pi_ms's scores and top-K, K = N/4): numpy {result['selectors']['numpy']:.1f} us, ONNX Runtime "
        f"session {result['selectors']['onnx']:.1f} us.",
        f"- at K = N, of the runtime's {runtime[n]:.1f} us: the Python call around the session (input checks and copies) "
        f"{runtime[n] - session[n]:.1f} us, the session's nodes other than the module Gemms (state encoding, routing, "
        f"mixing, action head) {session[n] - gemms[n]:.1f} us, the module Gemms {gemms[n]:.1f} us "
        f"({gemms[n] / floor[n]:.2f} x the numpy floor); the session alone is {session[n] / floor[n]:.2f} x the floor, "
        f"its Gemms alone at K = N/4 {gemms[quarter] / gemms[n]:.2f} of K = N's.",
        f"- where the runtime's time goes: a fixed part of about {runtime[1] - floor[1]:.0f} us (runtime(K=1) - floor(K=1): "
        f"f(s), the module's mixing, the action head and the session call: K = 1 runs no routing), then "
        f"{(runtime[n] - runtime[1]) / (n - 1):.1f} us per added module against the floor's "
        f"{(floor[n] - floor[1]) / (n - 1):.1f} us; compiled: {compiled[1] - floor[1]:.0f} us, then "
        f"{(compiled[n] - compiled[1]) / (n - 1):.1f} us per added module.",
        "",
    ]
    return lines, checks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--widths", type=int, nargs="+", default=[64, 256, 1024])
    parser.add_argument("--rounds", type=int, default=20, help="timed rounds (each: every K, every mask, every column)")
    parser.add_argument(
        "--masks-per-k",
        type=int,
        default=24,
        help="random masks drawn per K (repeats are dropped); at width 64 a draw of 8 made K = 3 costlier than K = 4 "
        "(docs/results/latency_vs_k_24_masks.md)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    th.set_num_threads(1)
    before = machine_load()
    started = time.perf_counter()
    body: list[str] = []
    summary = [
        "## Targets by width",
        "",
        "| width | backend | " + " | ".join(TARGETS.values()) + " |",
        "|---" * (len(TARGETS) + 2) + "|",
    ]
    for width in args.widths:
        lines, checks = section(width, measure(width, args.rounds, args.masks_per_k, args.seed))
        body += lines
        for backend, backend_checks_ in checks.items():
            marks = " | ".join("met" if backend_checks_[key] else "missed" for key in TARGETS)
            summary.append(f"| {width} | {backend} | {marks} |")
        print("\n".join(lines), flush=True)
    body += [*summary, ""]
    after = machine_load()
    header = [
        "# Actor latency vs module budget K (host CPU, batch 1)",
        "",
        f"Command: `python {' '.join(sys.argv)}` ({time.perf_counter() - started:.0f} s)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores shared with other jobs; "
        f"torch {th.__version__} (1 thread), numpy {np.__version__} (BLAS threads {os.environ['OPENBLAS_NUM_THREADS']}), "
        f"ONNX Runtime {onnxruntime.__version__} (CPUExecutionProvider, 1 intra-op thread).",
        "",
        f"What ran beside it: at the start, {before}. At the end, {after}.",
        "",
        "Net: the 4 x 4 soft-modular actor (untrained) on the toy env's spaces, deterministic action, batch 1. Columns:",
        "",
        "- **runtime**: the deployment runtime (`sb3_modec.runtime.ModularRuntime.run_actor`): the ONNX Runtime session "
        "of the mask's count pattern, bound to the mask, which runs only the selected modules (one Gemm each, weights "
        "shared, not copied);",
        "- **eager torch**: `MoDeCActor(obs, deterministic=True, mask=mask)` (the training / `predict` path);",
        "- **session alone**: the runtime's pattern session on the mask's binding (`ModularRuntime.session(mask)"
        ".run()`), without `run_actor`'s input checks and copies;",
        "- **ONNX Runtime Gemms alone**: the selected modules' `Gemm`s and nothing else, chained in one ONNX Runtime "
        "session on the same shared weights, bound to buffers (ONNX Runtime's own floor);",
        "- **floor**: the selected modules' matmuls alone, one numpy `x @ W` per module on the same weights, batch 1;",
        "- **deployed pass with pi_ms**: `ModularRuntime.act`: pi_ms's scores and the top-K in numpy, then the actor on "
        "that mask (the whole step a board runs; pi_ms untrained, its mask on one env state);",
        "- **compiled**: the compiled backend (`sb3_modec.runtime.compiled.CompiledRuntime.run_actor`, numba "
        f"{numba.__version__}, its module products BLAS calls through scipy {scipy.__version__}) on the same export and mask; "
        "**compiled deployed pass with pi_ms**: its `act` (pi_ms's scores and top-K compiled too, then the actor).",
        "",
        f"{args.masks_per_k} random masks drawn per K, repeats dropped (K = N: one mask); each cell is the median of "
        f"{args.rounds} rounds x that K's masks; in every round each column runs all its calls in a row (in a shuffled "
        "order of the (K, mask) pairs, each mask once), as a control loop runs its policy, and the columns take turns "
        "in an order drawn afresh each round (the selectors as a block of their own); the deployed passes and the full "
        "nets' deployed passes (every module, no selector) run once per K in their column's turn.",
        "",
        "Targets (for the deployment runtime, checked for each backend): latency(K = N/4) <= 1.3 x (FLOPs ratio) x "
        "latency(K = N) at widths 256 "
        "and 1024; the median monotone in K (each K's at most 1.05 x the next K's); latency(K = N) <= 1.5 x the floor at "
        "widths >= 256; the eager column monotone too; the deployed pass at K = N/4 faster than the full net's, >= 2x at "
        "width 256.",
        "",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(header + body))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

"""Reports of a constrained evaluation: Markdown tables laid out like the paper's Tables 1-3, CSV / JSON, PNG plots."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Optional, Union

import numpy as np

from sb3_modec.common.budgets import MovingBudget
from sb3_modec.devices.calibration import DEFAULT_MEASURED_SECONDS
from sb3_modec.evaluation.episodes import EpisodeStats
from sb3_modec.evaluation.results import Budget, CellResult, ConstrainedResults

MISSING = "-"
#: Columns of the CSV file, one row per (device, budget, method)
CSV_FIELDS = (
    "device",
    "budget_ms",
    "moving_budget",
    "method",
    "feasible",
    "online_adapter",
    "model",
    "note",
    "episodes",
    "success_rate",
    "success_ci95",
    "mean_return",
    "steps",
    "violations",
    "violation_rate",
    "generic_steps",
    "mean_flops",
    "mean_latency_ms",
    "mean_k",
)


def format_flops(flops: float) -> str:
    """Multiply-adds with a K / M / G suffix, as the paper's tables print FLOPs (``92M``)."""
    for threshold, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "K")):
        if flops >= threshold:
            return f"{flops / threshold:.3g}{suffix}"
    return f"{flops:.3g}"


def format_success(cell: CellResult) -> str:
    """``57.5 ± 9.9%`` (the CI half-width is 0 when every episode has the same outcome)."""
    if cell.episodes is None:
        return MISSING
    half_width = cell.episodes.success_ci95
    ci = "n/a" if math.isnan(half_width) else f"{100 * half_width:.1f}"
    return f"{100 * cell.episodes.success_rate:.1f} ± {ci}%"


def format_budget(budget_ms: Budget) -> str:
    """``2.5 ms``, or a moving budget's label (``walk 2-4 ms``)."""
    return budget_ms.label if isinstance(budget_ms, MovingBudget) else f"{budget_ms:.4g} ms"


def _rows(results: ConstrainedResults, columns: Sequence[tuple[str, object]]) -> list[str]:
    """Table rows, device x budget, with ``columns`` per method: (name, function of a cell -> text)."""
    header = ["Device", "Constraint"] + [f"{method}: {name}" for method in results.methods for name, _ in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for device, budgets in results.budgets.items():
        for row, budget in enumerate(budgets):
            texts = [device if row == 0 else "", format_budget(budget)]
            for method in results.methods:
                cell = results.cell(device, budget, method)
                missing = cell.note or MISSING
                texts += [missing if cell.episodes is None else fn(cell) for _, fn in columns]  # type: ignore[operator]
            lines.append("| " + " | ".join(texts) + " |")
    return lines


def markdown_table(results: ConstrainedResults) -> str:
    """
    The paper's table layout: rows device x constraint, per method success rate ± 95% CI, FLOPs, violation rate.

    A ``-`` cell is a budget the method cannot meet (below what K = 1 needs on that device); a ``no model`` cell
    is a budget no model of a per-condition method fits.

    :param results: The evaluation's results
    """
    columns = [
        ("Success rate", format_success),
        ("FLOPs", lambda cell: format_flops(cell.mean_flops)),
        ("Violation", lambda cell: f"{100 * cell.violation_rate:.1f}%"),
    ]
    return "\n".join(_rows(results, columns))


def ran_on_runtime(results: ConstrainedResults) -> bool:
    """Whether some cell's passes ran on a deployment runtime (so that its generic-graph steps were counted)."""
    return any(cell.generic_steps is not None for cell in results.cells)


def details_table(results: ConstrainedResults) -> str:
    """
    The other per-cell numbers: mean return, mean latency (ms) and mean K; where some cell ran on the deployment
    runtime, also its steps on the runtime's generic graph (``-``: a cell whose passes did not run on a runtime).

    :param results: The evaluation's results
    """
    columns = [
        ("Return", lambda cell: f"{cell.episodes.mean_return:.1f}"),
        ("Latency", lambda cell: f"{cell.mean_latency_ms:.3g} ms"),
        ("K", lambda cell: f"{cell.mean_k:.1f}" + (f" ({cell.model})" if cell.model else "")),
    ]
    if ran_on_runtime(results):
        columns.append(("Generic", lambda cell: MISSING if cell.generic_steps is None else str(cell.generic_steps)))
    return "\n".join(_rows(results, columns))


def calibration_table(results: ConstrainedResults) -> str:
    """
    One row per (device, adaptive method): the calibrated latency range and the budget K = 1 needs; one row per
    (device, model) of a per-condition method, with the budget the model needs.

    :param results: The evaluation's results
    """
    lines = [
        "| Device | Method | Samples (states) | Measured / modelled latency (ms) | Safety margin | "
        "Budget K=1 needs (ms, with the margin) |",
        "|---|---|---|---|---|---|",
    ]
    for calibration in results.calibrations:
        latencies = [latency for _, latency in calibration.samples]
        how = "measured" if calibration.margin_derived else "fixed"
        method = calibration.method
        needs = f"{calibration.min_budget_ms:.4g}"
        if calibration.target_budget is not None:
            method, needs = f"{method} (target_budget={calibration.target_budget})", f"{needs} (the model's pass)"
        lines.append(
            f"| {calibration.device} | {method} | {len(latencies)} ({calibration.num_states}) "
            f"| {min(latencies):.4g} - {max(latencies):.4g} | {100 * calibration.safety_margin:.1f}% ({how}) "
            f"| {needs} |"
        )
    return "\n".join(lines)


def random_policy_line(stats: Optional[EpisodeStats]) -> str:
    """The sentence under a table that states the random-action floor (empty without one)."""
    if stats is None:
        return ""
    ci95 = stats.success_ci95
    spread = "" if np.isnan(ci95) else f" ± {100 * ci95:.1f}"
    return (
        f"Uniform random actions, {len(stats.successes)} episodes from the cells' first-reset seed: "
        f"{100 * stats.success_rate:.1f}{spread}% success (mean return {stats.mean_return:.1f})."
    )


def markdown_report(results: ConstrainedResults, command: Optional[str] = None, plots: Sequence[str] = ()) -> str:
    """
    A full Markdown report: the command, the settings, the devices, the tables and the plots.

    :param results: The evaluation's results
    :param command: The command that produced them, shown at the top
    :param plots: File names of PNG plots to embed (relative to the report)
    """
    settings = results.settings
    lines = ["# Constrained evaluation", ""]
    if command:
        lines += ["```bash", command, "```", ""]
    margin = settings.get("safety_margin")
    margin_text = (
        "a safety margin measured from each device's latency spread (the calibration table gives it)"
        if margin is None
        else f"a fixed safety margin of {100 * margin:.0f}% of the latency"
    )
    seconds = DEFAULT_MEASURED_SECONDS if settings.get("min_seconds") is None else settings["min_seconds"]
    online = settings.get("online_adapter")
    online_text = (
        f" Online adapter: each cell's pi_da refits itself from the latency of its steps ({online or 'default settings'})."
        if online is not None
        else ""
    )
    lines += [
        f"Env `{settings.get('env_id')}`, {settings.get('episodes')} episodes per cell (seed {settings.get('seed')}). "
        f"Device adapters fitted on at least {settings.get('samples_per_k')} latency samples per K (a measured device: "
        f"rounds for at least {seconds:g} s; the calibration table gives the count), taken in the method's own "
        "episodes by the evaluation's steps (each step times one K, round-robin, and applies its action), "
        "on a high latency percentile with penalty "
        f"p = {settings.get('penalty')} (eq. 13) and {margin_text}.{online_text} A step over its budget is a "
        "violation: the previous action is applied (the zero action at an episode's first step). A moving budget "
        "('walk ...', 'schedule ...') changes at every step and each step is held to its own. "
        "FLOPs are multiply-adds of one pass (selector + masked actor).",
        "",
        "Devices (simulated devices model latency from the pass's cost; they are not measurements on the boards):",
        "",
    ]
    for label, description in results.devices.items():
        derived = " Budgets derived from the calibration." if results.derived_budgets[label] else ""
        lines.append(f"- **{label}**: {description}.{derived}")
    generic = (
        " (Generic: its steps on the deployment runtime's generic graph, a configuration without a specialised "
        "session, as slow as the full net; the runtime builds the missing sessions between episodes)"
        if ran_on_runtime(results)
        else ""
    )
    lines += [
        "",
        markdown_table(results),
        "",
        *([random_policy_line(results.random_policy), ""] if results.random_policy is not None else []),
        f"Mean return, latency and K of each cell{generic}:",
        "",
        details_table(results),
    ]
    lines += ["", "Calibration:", "", calibration_table(results), ""]
    lines += [f"![{Path(plot).stem}]({plot})" for plot in plots]
    return "\n".join(lines) + "\n"


#: Decimals of the calibration samples' latencies (ms) in ``results.json``: 1 ns, the timer's resolution
SAMPLE_DECIMALS = 6


def compact_dict(results: ConstrainedResults) -> dict:
    """:meth:`ConstrainedResults.to_dict` with the calibration samples' latencies to :data:`SAMPLE_DECIMALS` decimals."""
    data = results.to_dict()
    for calibration in data["calibrations"]:
        calibration["samples"] = [[k, round(latency, SAMPLE_DECIMALS)] for k, latency in calibration["samples"]]
    return data


def write_json(results: ConstrainedResults, path: Union[str, Path]) -> None:
    """
    Every number of the evaluation (cells, calibration samples, settings) as compact JSON (no indentation; latencies of
    the samples to :data:`SAMPLE_DECIMALS` decimals, :func:`compact_dict`): a host calibration keeps 30 s of samples
    per method, a few hundred thousand per evaluation, which indented JSON made many times larger. ``report.md`` and
    ``results.csv`` are the human-readable views.
    """
    write_compact_json(compact_dict(results), path)


def write_compact_json(data: dict, path: Union[str, Path]) -> None:
    """
    ``data`` as JSON without indentation (values JSON cannot hold written as their ``str``), as every results file.

    :param data: JSON-ready values
    :param path: The file to write
    """
    Path(path).write_text(json.dumps(data, separators=(",", ":"), default=str))


def write_csv(results: ConstrainedResults, path: Union[str, Path]) -> None:
    """One CSV row per (device, budget, method) cell."""
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for cell in results.cells:
            writer.writerow(cell.to_dict())


def _figure(num_devices: int) -> tuple[object, np.ndarray]:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    from matplotlib import pyplot as plt

    figure, axes = plt.subplots(1, num_devices, figsize=(4.2 * num_devices, 3.4), squeeze=False)
    return figure, axes[0]


def _save(figure: object, path: Union[str, Path]) -> None:
    from matplotlib import pyplot as plt

    figure.tight_layout()  # type: ignore[attr-defined]
    figure.savefig(path, dpi=80)  # type: ignore[attr-defined]
    plt.close(figure)  # type: ignore[arg-type]


def plot_success_vs_budget(results: ConstrainedResults, path: Union[str, Path]) -> None:
    """
    Success rate (± 95% CI) against the time budget, one panel per device, one line per method.

    :param results: The evaluation's results
    :param path: PNG file to write
    """
    figure, axes = _figure(len(results.budgets))
    for axis, (device, budgets) in zip(axes, results.budgets.items(), strict=True):
        for method in results.methods:
            cells = [results.cell(device, budget, method) for budget in budgets if not isinstance(budget, MovingBudget)]
            points = [(cell.budget_ms, cell.episodes) for cell in cells if cell.episodes is not None]
            if points:
                x = np.array([budget for budget, _ in points])
                y = np.array([100 * stats.success_rate for _, stats in points])
                half = np.array([100 * np.nan_to_num(stats.success_ci95) for _, stats in points])
                error = [np.minimum(half, y), np.minimum(half, 100 - y)]  # the CI clipped to [0, 100]
                axis.errorbar(x, y, yerr=error, marker="o", capsize=3, alpha=0.8, label=method)
        axis.set_title(device)
        axis.set_xlabel("time budget (ms)")
        axis.set_ylabel("success rate (%)")
        axis.set_ylim(-5, 105)
    axes[-1].legend(fontsize="small")
    _save(figure, path)


def plot_latency_vs_k(results: ConstrainedResults, path: Union[str, Path]) -> None:
    """
    Calibration samples: latency against the number of modules K, one panel per device, medians per method.

    :param results: The evaluation's results
    :param path: PNG file to write
    """
    from matplotlib.ticker import FormatStrFormatter, MaxNLocator

    devices = list(results.devices)
    figure, axes = _figure(len(devices))
    for axis, device in zip(axes, devices, strict=True):
        for calibration in (c for c in results.calibrations if c.device == device):
            samples = np.array(calibration.samples)
            ks = np.unique(samples[:, 0])
            medians = [np.median(samples[samples[:, 0] == k, 1]) for k in ks]
            label = calibration.method + ("" if calibration.target_budget is None else f" t={calibration.target_budget}")
            (line,) = axis.plot(ks, medians, marker="o", label=f"{label} (median)")
            axis.scatter(samples[:, 0], samples[:, 1], s=6, alpha=0.3, color=line.get_color())
        axis.set_title(device)
        axis.set_xlabel("active modules K")
        axis.set_ylabel("latency (ms, log scale)")
        axis.set_yscale("log")  # host timings have a long tail
        axis.yaxis.set_major_formatter(FormatStrFormatter("%.3g"))
        axis.yaxis.set_minor_formatter(FormatStrFormatter("%.3g"))
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[-1].legend(fontsize="small")
    _save(figure, path)


def write_report(results: ConstrainedResults, output: Union[str, Path], command: Optional[str] = None) -> dict[str, Path]:
    """
    Write ``report.md``, ``results.json``, ``results.csv``, ``success_vs_budget.png`` and ``latency_vs_k.png``.

    :param results: The evaluation's results
    :param output: Folder to write into (created if needed)
    :param command: The command that produced the results, shown at the top of the report
    :return: The paths written, by kind
    """
    folder = Path(output)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": folder / "results.json",
        "csv": folder / "results.csv",
        "success_plot": folder / "success_vs_budget.png",
        "latency_plot": folder / "latency_vs_k.png",
        "report": folder / "report.md",
    }
    write_json(results, paths["json"])
    write_csv(results, paths["csv"])
    plot_success_vs_budget(results, paths["success_plot"])
    plot_latency_vs_k(results, paths["latency_plot"])
    plots = [paths["success_plot"].name, paths["latency_plot"].name]
    paths["report"].write_text(markdown_report(results, command, plots))
    return paths

"""Aggregation of a comparison's per-seed evaluations (:mod:`sb3_modec.compare.seed_evaluation`) over seeds, in the
paper's table layout.

Per (device, budget, method), the success rate is the mean over seeds with a 95% confidence interval of that mean
(Student t over the seeds' success rates), FLOPs and violation rate are means over seeds. A cell that some seed could
not run is not filled in with the other seeds' numbers: it shows why (``-``: the budget is below what K = 1 needs on
that seed's calibration; ``no model``: no per-condition model of that seed fits the budget; ``not trained``: the
seed's trials of the method failed), with the seeds when only some of them are concerned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
from scipy import stats

from sb3_modec.compare.experiment import Experiment
from sb3_modec.evaluation.report import MISSING, format_budget, format_flops
from sb3_modec.evaluation.results import NO_MODEL, ConstrainedResults

#: A cell a seed could not run because the method has no model of that seed (its trials failed)
NOT_TRAINED = "not trained"


@dataclass(frozen=True)
class AggregateCell:
    """
    One (device, budget, method) cell over seeds.

    :param device: Device label
    :param budget_ms: Time budget (ms)
    :param method: Method name
    :param success_rates: Success rate of each seed that ran the cell
    :param violation_rates: Violation rate of each such seed
    :param mean_flops: Mean multiply-adds of each such seed's steps
    :param mean_latency_ms: Mean step latency of each such seed
    :param infeasible_seeds: Seeds for which the budget was below what K = 1 needs
    :param no_model_seeds: Seeds none of whose per-condition models fits the budget
    :param untrained_seeds: Evaluated seeds without a model of the method (its trials failed)
    :param models: Seed -> the per-condition model that ran the cell (``"target_budget=16"``)
    """

    device: str
    budget_ms: float
    method: str
    success_rates: list[float]
    violation_rates: list[float]
    mean_flops: list[float]
    mean_latency_ms: list[float]
    infeasible_seeds: list[int]
    no_model_seeds: list[int] = field(default_factory=list)
    untrained_seeds: list[int] = field(default_factory=list)
    models: dict[int, str] = field(default_factory=dict)

    @property
    def success_mean(self) -> float:
        return float(np.mean(self.success_rates)) if self.success_rates else float("nan")

    @property
    def success_ci95(self) -> float:
        """Half-width of the 95% CI of the mean success rate over seeds (nan with fewer than 2 seeds)."""
        n = len(self.success_rates)
        if n < 2:
            return float("nan")
        return float(stats.t.ppf(0.975, n - 1) * np.std(self.success_rates, ddof=1) / math.sqrt(n))

    @property
    def missing(self) -> Optional[str]:
        """
        Why the cell is not filled in (``None``: every evaluated seed ran it): ``-``, ``no model`` or ``not trained``
        when no seed ran it for that one reason, else each reason with its seeds (``no model (seeds [2])``).
        """
        why = ((MISSING, self.infeasible_seeds), (NO_MODEL, self.no_model_seeds), (NOT_TRAINED, self.untrained_seeds))
        reasons = [(text, seeds) for text, seeds in why if seeds]
        if not reasons:
            return None
        if len(reasons) == 1 and not self.success_rates:
            return reasons[0][0]
        return "; ".join(f"{text} (seeds {seeds})" for text, seeds in reasons)

    def to_dict(self) -> dict[str, Any]:
        def clean(value: float) -> Optional[float]:
            return None if math.isnan(value) else value

        return {
            "device": self.device,
            "budget_ms": self.budget_ms,
            "method": self.method,
            "missing": self.missing,
            "success_mean": None if self.missing else clean(self.success_mean),
            "success_ci95_over_seeds": None if self.missing else clean(self.success_ci95),
            "success_rates": self.success_rates,
            "violation_rates": self.violation_rates,
            "mean_flops": self.mean_flops,
            "mean_latency_ms": self.mean_latency_ms,
            "infeasible_seeds": self.infeasible_seeds,
            "no_model_seeds": self.no_model_seeds,
            "untrained_seeds": self.untrained_seeds,
            "models": {str(seed): model for seed, model in self.models.items()},
        }


def aggregate(experiment: Experiment, per_seed: dict[int, ConstrainedResults]) -> list[AggregateCell]:
    """Cells over seeds, in table order (device x budget x method)."""
    if not per_seed:
        return []
    first = next(iter(per_seed.values()))
    cells = []
    for device, budgets in first.budgets.items():
        for budget in budgets:
            for method in (spec.name for spec in experiment.methods):
                values: dict[str, list[float]] = {"success": [], "violation": [], "flops": [], "latency": []}
                seeds: dict[str, list[int]] = {"infeasible": [], "no model": [], "untrained": []}
                models = {}
                for seed, results in per_seed.items():
                    if method not in results.methods:
                        seeds["untrained"].append(seed)
                        continue
                    cell = results.cell(device, budget, method)
                    if cell.episodes is None:
                        seeds["infeasible" if cell.note is None else "no model"].append(seed)
                        continue
                    values["success"].append(cell.episodes.success_rate)
                    values["violation"].append(cell.violation_rate)
                    values["flops"].append(cell.mean_flops)
                    values["latency"].append(cell.mean_latency_ms)
                    if cell.model is not None:
                        models[seed] = cell.model
                cells.append(
                    AggregateCell(
                        device,
                        budget,
                        method,
                        values["success"],
                        values["violation"],
                        values["flops"],
                        values["latency"],
                        seeds["infeasible"],
                        seeds["no model"],
                        seeds["untrained"],
                        models,
                    )
                )
    return cells


def format_cell_success(cell: AggregateCell) -> str:
    """``57.5 ± 9.9%`` over seeds; why not when some seed could not run the cell (:attr:`AggregateCell.missing`)."""
    if cell.missing is not None:
        return cell.missing
    ci = "n/a" if math.isnan(cell.success_ci95) else f"{100 * cell.success_ci95:.1f}"
    return f"{100 * cell.success_mean:.1f} ± {ci}%"


def aggregate_table(experiment: Experiment, cells: list[AggregateCell]) -> str:
    """
    The paper's layout over seeds: rows device x constraint; per method success (mean ± 95% CI over seeds), mean
    FLOPs and violation rate, and the mean step latency when the experiment asks for it (``report_latency``).
    """
    columns = ["Success", "FLOPs", "Violation"] + (["Latency"] if experiment.report_latency else [])
    methods = [spec.name for spec in experiment.methods]
    header = ["Device", "Constraint"] + [f"{method}: {column}" for method in methods for column in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    by_key = {(cell.device, cell.budget_ms, cell.method): cell for cell in cells}
    rows = sorted({(cell.device, cell.budget_ms) for cell in cells}, key=lambda row: (_order(cells, row[0]), row[1]))
    previous = None
    for device, budget in rows:
        texts = ["" if device == previous else device, format_budget(budget)]
        previous = device
        for method in methods:
            cell = by_key[(device, budget, method)]
            if cell.missing is not None:
                texts += [cell.missing] * len(columns)
                continue
            texts += [
                format_cell_success(cell),
                format_flops(float(np.mean(cell.mean_flops))),
                f"{100 * float(np.mean(cell.violation_rates)):.1f}%",
            ]
            if experiment.report_latency:
                texts.append(f"{float(np.mean(cell.mean_latency_ms)):.3f} ms")
        lines.append("| " + " | ".join(texts) + " |")
    return "\n".join(lines)


def _order(cells: list[AggregateCell], device: str) -> int:
    """Position of a device in the cells (the experiment's order)."""
    return [cell.device for cell in cells].index(device)


def reference_wins(
    experiment: Experiment, cells: list[AggregateCell], strict: bool = False
) -> tuple[int, int, list[tuple[str, float]]]:
    """
    In how many (device, budget) rows the reference method's mean success is >= (``strict``: >) every other
    method's.

    Rows where the reference cannot run are not counted; a method that cannot run a row does not beat it.

    :return: (rows won, rows counted, the rows lost as (device, budget))
    """
    by_row: dict[tuple[str, float], dict[str, AggregateCell]] = {}
    for cell in cells:
        by_row.setdefault((cell.device, cell.budget_ms), {})[cell.method] = cell
    won, counted, lost = 0, 0, []
    for row, row_cells in by_row.items():
        reference = row_cells[experiment.reference]
        if reference.missing is not None:
            continue
        counted += 1
        others = [cell.success_mean for name, cell in row_cells.items() if name != experiment.reference and not cell.missing]
        if all(reference.success_mean > other if strict else reference.success_mean >= other for other in others):
            won += 1
        else:
            lost.append(row)
    return won, counted, lost


def uncontested_rows(experiment: Experiment, cells: list[AggregateCell]) -> int:
    """Rows the reference method runs and no other method does (it wins them by default)."""
    rows = {(cell.device, cell.budget_ms) for cell in cells}
    by_key = {(cell.device, cell.budget_ms, cell.method): cell for cell in cells}
    return sum(
        by_key[(*row, experiment.reference)].missing is None
        and all(by_key[(*row, spec.name)].missing for spec in experiment.methods if spec.name != experiment.reference)
        for row in rows
    )


def plot_success(experiment: Experiment, cells: list[AggregateCell], folder: Path, split: Optional[str] = None) -> list[Path]:
    """One success-vs-budget PNG per device (and evaluation split), a line per method with its 95% CI over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for device in dict.fromkeys(cell.device for cell in cells):
        figure, axis = plt.subplots(figsize=(5, 3.5))
        for method in (spec.name for spec in experiment.methods):
            points = [c for c in cells if c.device == device and c.method == method and c.missing is None]
            if points:
                axis.errorbar(
                    [c.budget_ms for c in points],
                    [100 * c.success_mean for c in points],
                    yerr=[0 if math.isnan(c.success_ci95) else 100 * c.success_ci95 for c in points],
                    marker="o",
                    capsize=3,
                    label=method,
                )
        title = device if split is None else f"{device}, {split}"
        axis.set(xlabel="time budget (ms)", ylabel="success rate (%)", title=title, ylim=(-5, 105))
        axis.legend(fontsize=7)
        figure.tight_layout()
        name = device if split is None else f"{device}_{split}"
        path = folder / f"success_vs_budget_{''.join(ch if ch.isalnum() else '_' for ch in name)}.png"
        figure.savefig(path, dpi=120)
        plt.close(figure)
        paths.append(path)
    return paths

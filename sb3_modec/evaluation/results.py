"""Results of a constrained evaluation: one calibration per (device, method), one cell per (device, budget, method)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional, Union

from sb3_modec.common.budgets import MovingBudget
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.evaluation.episodes import EpisodeStats

#: A row's time budget: ms, or a budget that moves within the episode (labelled by its ``label``)
Budget = Union[float, MovingBudget]


def budget_to_json(budget: Budget) -> Union[float, str]:
    """A budget as JSON: its ms, or a moving budget's label."""
    return budget.label if isinstance(budget, MovingBudget) else budget


@dataclass(frozen=True)
class Calibration:
    """
    Few-shot calibration of one method on one device: an adaptive method's device adapter, or the latency target of
    one model of a per-condition method (:mod:`sb3_modec.evaluation.baseline_methods`: ``adapter`` is ``None``).

    :param device: Device label (says "simulated" for simulated devices)
    :param method: Method name
    :param samples: Raw (K, latency_ms) samples
    :param adapter: The device adapter fitted on them (with the safety margin); ``None`` for a per-condition model
    :param safety_margin: The safety margin of the fit (the spread factor minus 1)
    :param margin_derived: Whether the margin was measured from the samples' spread (or given as a constant)
    :param num_states: Number of distinct env states the passes ran on
    :param quantile: The latency percentile the adapter targets
    :param target_budget: A per-condition model's condition K_target (``None`` for an adaptive method)
    :param latency_target_ms: A per-condition model's calibrated latency: the same high-percentile target the
        adapters fit (the budget the model needs on the device)
    """

    device: str
    method: str
    samples: list[tuple[int, float]]
    adapter: Optional[DeviceAdapter]
    safety_margin: float = 0.0
    margin_derived: bool = False
    num_states: int = 1
    quantile: Optional[float] = None
    target_budget: Optional[int] = None
    latency_target_ms: Optional[float] = None

    @property
    def min_budget_ms(self) -> float:
        """The least budget the calibrated method (or model) meets: what K = 1 needs, or the model's target."""
        if self.adapter is None:
            assert self.latency_target_ms is not None
            return self.latency_target_ms
        assert self.adapter.min_budget_ms is not None
        return float(self.adapter.min_budget_ms)

    def to_dict(self) -> dict[str, Any]:
        if self.adapter is None:
            latencies = [latency for _, latency in self.samples]
            low, high = min(latencies), max(latencies)
        else:
            low, high = self.adapter.latency_range_ms or (None, None)
        return {
            "device": self.device,
            "method": self.method,
            "target_budget": self.target_budget,
            "latency_target_ms": self.latency_target_ms,
            "penalty": None if self.adapter is None else self.adapter.penalty,
            "safety_margin": self.safety_margin,
            "safety_margin_derived": self.margin_derived,
            "num_states": self.num_states,
            "quantile": self.quantile,
            "min_budget_ms": self.min_budget_ms,
            "latency_range_ms": [low, high],
            "samples": [[k, latency] for k, latency in self.samples],
        }


#: The note of a cell no model of a per-condition method fits (shown in the tables)
NO_MODEL = "no model"


@dataclass(frozen=True)
class CellResult:
    """
    Outcome of one (device, budget, method) cell.

    :param device: Device label
    :param budget_ms: Time budget c (ms), or the moving budget of the row
    :param method: Method name
    :param episodes: Success and return per episode (``None`` for an infeasible budget that was skipped)
    :param steps: Env steps
    :param violations: Steps over budget (the previous action was applied)
    :param mean_flops: Mean multiply-adds of the steps' passes
    :param mean_latency_ms: Mean latency of the steps
    :param mean_k: Mean number of active modules
    :param feasible: Whether K = 1 meets the budget according to the method's adapter (at some step, for a moving one)
    :param online_adapter: Whether the method's adapter refitted itself from the steps' latencies
    :param model: The model of a per-condition method that ran the cell (``"target_budget=8"``)
    :param generic_steps: Steps whose pass found no specialised session on the deployment runtime and ran its
        generic (dense) graph, as slow as the full net: the first thing to look at when a host cell violates its
        budget (``None``: the passes did not run on a runtime). Between episodes the runtime builds the sessions of
        the configurations that missed, so these are the steps of configurations first met in their episode
    :param note: Why a cell without episodes has none, shown in the tables (``"no model"``: no model of a
        per-condition method fits the budget); ``None``: the budget is infeasible (``-``)
    """

    device: str
    budget_ms: Budget
    method: str
    episodes: Optional[EpisodeStats]
    steps: int = 0
    violations: int = 0
    mean_flops: float = float("nan")
    mean_latency_ms: float = float("nan")
    mean_k: float = float("nan")
    feasible: bool = True
    online_adapter: bool = False
    model: Optional[str] = None
    note: Optional[str] = None
    generic_steps: Optional[int] = None

    @property
    def violation_rate(self) -> float:
        """Fraction of steps over budget."""
        return self.violations / self.steps if self.steps else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """The cell as JSON-ready values: ``None`` for what an infeasible cell or a single episode cannot give."""
        stats = self.episodes
        values = {
            "success_rate": None if stats is None else stats.success_rate,
            "success_ci95": None if stats is None else stats.success_ci95,
            "mean_return": None if stats is None else stats.mean_return,
            "violation_rate": self.violation_rate,
            "mean_flops": self.mean_flops,
            "mean_latency_ms": self.mean_latency_ms,
            "mean_k": self.mean_k,
        }
        moving = isinstance(self.budget_ms, MovingBudget)
        return {
            "device": self.device,
            "budget_ms": None if moving else self.budget_ms,
            "moving_budget": self.budget_ms.label if moving else None,  # type: ignore[union-attr]
            "method": self.method,
            "feasible": self.feasible,
            "online_adapter": self.online_adapter,
            "model": self.model,
            "note": self.note,
            "episodes": 0 if stats is None else len(stats.successes),
            "steps": self.steps,
            "violations": self.violations,
            "generic_steps": self.generic_steps,
            **{key: None if value is None or math.isnan(value) else value for key, value in values.items()},
        }


@dataclass
class ConstrainedResults:
    """
    Every number of a constrained evaluation.

    :param methods: Method names, in table order
    :param devices: Device label -> description
    :param budgets: Device label -> time budgets (ms)
    :param derived_budgets: Device label -> whether its budgets were derived from the calibration
    :param cells: One result per (device, budget, method)
    :param calibrations: One calibration per (device, adaptive method)
    :param settings: The evaluation's settings (env, episodes, seed, calibration samples per K, penalty)
    :param random_policy: Uniform random actions over as many episodes as a cell, from the same first-reset seed
        (:func:`~sb3_modec.evaluation.episodes.random_policy_episodes`); ``None``: not run
    """

    methods: list[str]
    devices: dict[str, str]
    budgets: dict[str, list[Budget]]
    derived_budgets: dict[str, bool]
    cells: list[CellResult] = field(default_factory=list)
    calibrations: list[Calibration] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    random_policy: Optional[EpisodeStats] = None

    def cell(self, device: str, budget_ms: Budget, method: str) -> CellResult:
        """The result of one cell (``device`` is the device label)."""
        for cell in self.cells:
            if cell.device == device and cell.budget_ms == budget_ms and cell.method == method:
                return cell
        raise KeyError(f"no cell for device {device!r}, budget {budget_ms} ms, method {method!r}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": self.settings,
            "methods": self.methods,
            "devices": [
                {
                    "label": label,
                    "description": description,
                    "budgets_ms": [budget_to_json(budget) for budget in self.budgets[label]],
                    "budgets_derived_from_calibration": self.derived_budgets[label],
                }
                for label, description in self.devices.items()
            ],
            "cells": [cell.to_dict() for cell in self.cells],
            "calibrations": [calibration.to_dict() for calibration in self.calibrations],
            "random_policy": None if self.random_policy is None else self.random_policy.to_dict(),
        }

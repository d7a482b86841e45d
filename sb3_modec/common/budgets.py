"""
Time budgets that move within an episode: a schedule, or a bounded random walk.

A fixed budget per episode tests the adapter once per episode. A deployed robot's budget changes while it acts
(another task takes the accelerator, the control rate rises near an obstacle), and MoDeC's claim is that it adapts
K at every step. :class:`BudgetWrapper <sb3_modec.common.wrappers.BudgetWrapper>` takes one of these objects as its
``time_budget_ms`` and puts the step's own budget into every observation, and the constrained evaluation counts a
step as a violation against that step's budget.

Both kinds are immutable descriptions; the per-episode state (step index, walk position) lives in the wrapper,
and a walk draws from the wrapper's seeded generator, so ``reset(seed=...)`` makes it reproducible.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Optional

import numpy as np


class MovingBudget(ABC):
    """A time budget (ms) that changes from step to step within an episode."""

    @property
    @abstractmethod
    def bounds(self) -> tuple[float, float]:
        """Lowest and highest budget it can give (ms)."""

    @property
    @abstractmethod
    def label(self) -> str:
        """Row label for reports, saying that the budget moves (e.g. ``"walk 2-4 ms"``)."""

    @abstractmethod
    def start(self, rng: np.random.Generator) -> float:
        """Budget of an episode's first step."""

    @abstractmethod
    def advance(self, step: int, previous: float, rng: np.random.Generator) -> float:
        """
        Budget of step ``step`` (>= 1) of the episode.

        :param step: Index of the step within the episode
        :param previous: Budget of the previous step
        :param rng: The wrapper's generator
        """

    def __str__(self) -> str:
        return self.label


@dataclass(frozen=True)
class ScheduledBudget(MovingBudget):
    """
    A piecewise-constant schedule: ``points = [(0, 2.0), (50, 4.0)]`` gives 2 ms for steps 0-49, then 4 ms.

    :param points: (first step, budget ms) pairs; steps strictly increasing, the first at step 0
    :param period: Repeat the schedule every ``period`` steps (``None``: the last budget holds to the end)
    """

    points: tuple[tuple[int, float], ...]
    period: Optional[int] = None

    def __post_init__(self) -> None:
        points = tuple((int(step), float(budget)) for step, budget in self.points)
        object.__setattr__(self, "points", points)
        if not points or points[0][0] != 0:
            raise ValueError(f"a budget schedule needs points (step, ms) starting at step 0, got {list(points)}")
        steps = [step for step, _ in points]
        if any(b <= a for a, b in pairwise(steps)):
            raise ValueError(f"budget schedule steps must increase strictly, got {steps}")
        if any(not budget > 0 for _, budget in points):
            raise ValueError(f"scheduled budgets must be > 0 ms, got {[budget for _, budget in points]}")
        if self.period is not None and self.period <= steps[-1]:
            raise ValueError(f"the schedule's period ({self.period}) must exceed its last step ({steps[-1]})")

    @property
    def bounds(self) -> tuple[float, float]:
        budgets = [budget for _, budget in self.points]
        return min(budgets), max(budgets)

    @property
    def label(self) -> str:
        values = "/".join(f"{budget:.4g}" for _, budget in self.points)
        every = f" every {self.period} steps" if self.period is not None else ""
        return f"schedule {values} ms{every}"

    def budget_at(self, step: int) -> float:
        """Budget of step ``step`` of an episode."""
        if self.period is not None:
            step %= self.period
        budget = self.points[0][1]
        for first, value in self.points:
            if first > step:
                break
            budget = value
        return budget

    def start(self, rng: np.random.Generator) -> float:
        return self.budget_at(0)

    def advance(self, step: int, previous: float, rng: np.random.Generator) -> float:
        return self.budget_at(step)


@dataclass(frozen=True)
class RandomWalkBudget(MovingBudget):
    """
    A bounded random walk: starts uniformly in ``[low, high]``, then moves by ``U(-max_step, max_step)`` ms per
    step, reflected at the bounds (so it never leaves them and does not stick to them as clipping would).

    :param low: Lowest budget (ms, > 0)
    :param high: Highest budget (ms, > low)
    :param max_step: Largest change per step (ms, in (0, high - low]); default a tenth of the range
    """

    low: float
    high: float
    max_step: Optional[float] = None

    def __post_init__(self) -> None:
        if not 0 < self.low < self.high:
            raise ValueError(f"a random-walk budget needs 0 < low < high, got {self.low} and {self.high}")
        step = (self.high - self.low) / 10 if self.max_step is None else float(self.max_step)
        if not 0 < step <= self.high - self.low:
            raise ValueError(f"max_step must be in (0, high - low = {self.high - self.low:.4g}] ms, got {self.max_step}")
        object.__setattr__(self, "max_step", step)

    @property
    def bounds(self) -> tuple[float, float]:
        return float(self.low), float(self.high)

    @property
    def label(self) -> str:
        return f"walk {self.low:.4g}-{self.high:.4g} ms"

    def start(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))

    def advance(self, step: int, previous: float, rng: np.random.Generator) -> float:
        budget = previous + float(rng.uniform(-self.max_step, self.max_step))  # type: ignore[operator]
        if budget > self.high:
            budget = 2 * self.high - budget
        elif budget < self.low:
            budget = 2 * self.low - budget
        return float(min(max(budget, self.low), self.high))  # one reflection suffices: max_step <= high - low


def parse_moving_budget(spec: str, default_range: Optional[Sequence[float]] = None) -> MovingBudget:
    """
    A moving budget from a command-line specification.

    - ``walk:LOW-HIGH`` or ``walk:LOW-HIGH:STEP``: :class:`RandomWalkBudget` (ms);
    - ``walk`` or ``walk::STEP``: a walk over ``default_range`` (the device's budget range, given by the caller);
    - ``schedule:STEP=MS,STEP=MS`` with an optional ``@PERIOD``: :class:`ScheduledBudget`.

    :param spec: The specification
    :param default_range: (low, high) for a walk without explicit bounds
    """
    kind, _, rest = spec.strip().partition(":")
    try:
        if kind == "walk":
            bounds, _, step = rest.partition(":")
            if bounds:
                low, separator, high = bounds.partition("-")
                if not separator:
                    raise ValueError("bounds must read LOW-HIGH")
                low_ms, high_ms = float(low), float(high)
            elif default_range is not None:
                low_ms, high_ms = (float(value) for value in default_range)
            else:
                raise ValueError("give the bounds, walk:LOW-HIGH")
            return RandomWalkBudget(low_ms, high_ms, float(step) if step else None)
        if kind == "schedule":
            points, _, period = rest.partition("@")
            pairs = [item.split("=") for item in points.split(",") if item.strip()]
            if not pairs or any(len(pair) != 2 for pair in pairs):
                raise ValueError("points must read STEP=MS,STEP=MS")
            return ScheduledBudget(tuple((int(step), float(ms)) for step, ms in pairs), int(period) if period else None)
    except ValueError as error:
        raise ValueError(f"moving budget {spec!r}: {error}") from None
    raise ValueError(f"moving budget {spec!r}: expected walk:LOW-HIGH[:STEP], walk or schedule:STEP=MS,...[@PERIOD]")

"""
Which cells of an ``evaluate`` report a method wins, and whether each method's FLOPs fall with the budget.

Reads the ``results.json`` that ``python -m sb3_modec evaluate --output DIR`` writes (or it gzipped,
``results.json.gz``, as the results pages keep it) and prints Markdown:

- per (device, budget) row: the reference method's success rate against every other method's, and whether it
  beats each (strictly higher success rate), ties, or loses; a cell without episodes (``-`` infeasible, ``no model``)
  counts as "not run", a win for whichever method ran;
- per (device, method): the mean FLOPs at each budget, and whether they fall with the budget (non-increasing as
  the budget decreases, within :data:`TOLERANCE`, and lower at the lowest budget than at the highest).

Usage: ``python benchmarks/compare_cells.py docs/results/baselines_toy/results.json.gz --reference MoDeC``
"""

from __future__ import annotations

import argparse
import gzip
import json
from itertools import pairwise
from pathlib import Path
from typing import Any

#: Relative FLOPs difference between neighbouring budgets still counted as "not rising" (a step or two of an episode
#: choosing another configuration moves a cell's mean by a few multiply-adds)
TOLERANCE = 0.005


def summarise(data: dict[str, Any], reference: str) -> str:
    """The Markdown summary of one evaluation's cells (see the module docstring)."""
    methods = data["methods"]
    if reference not in methods:
        raise ValueError(f"reference method {reference!r} is not one of {methods}")
    cells = {(c["device"], c["budget_ms"], c["method"]): c for c in data["cells"] if c["budget_ms"] is not None}
    others = [method for method in methods if method != reference]
    lines = [
        f"| Device | Budget (ms) | {reference} | " + " | ".join(others) + f" | {reference} beats every other |",
        "|---|---|---|" + "---|" * len(others) + "---|",
    ]
    wins = rows = 0
    for device in data["devices"]:
        for budget in (b for b in device["budgets_ms"] if not isinstance(b, str)):
            ours = cells[(device["label"], budget, reference)]["success_rate"]
            texts, beats = [], True
            for method in others:
                theirs = cells[(device["label"], budget, method)]["success_rate"]
                texts.append("not run" if theirs is None else f"{100 * theirs:.1f}%")
                if theirs is not None and (ours is None or ours <= theirs):
                    beats = False
            rows += 1
            wins += int(beats)
            ours_text = "not run" if ours is None else f"{100 * ours:.1f}%"
            lines.append(
                f"| {device['label']} | {budget:.4g} | {ours_text} | " + " | ".join(texts) + f" | {'yes' if beats else 'no'} |"
            )
    lines += ["", f"{reference} beats every other method in {wins} of {rows} rows.", ""]
    lines += ["| Device | Method | mean FLOPs per budget (low -> high) | falls with the budget |", "|---|---|---|---|"]
    for device in data["devices"]:
        budgets = sorted(b for b in device["budgets_ms"] if not isinstance(b, str))
        for method in methods:
            flops = [cells[(device["label"], b, method)]["mean_flops"] for b in budgets]
            run = [value for value in flops if value is not None]
            falls = len(run) >= 2 and all(a <= b * (1 + TOLERANCE) for a, b in pairwise(run)) and run[0] < run[-1]
            texts = ["not run" if value is None else f"{value:.0f}" for value in flops]
            verdict = "yes" if falls else ("fewer than 2 cells run" if len(run) < 2 else "no")
            lines.append(f"| {device['label']} | {method} | {', '.join(texts)} | {verdict} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", help="results.json (or results.json.gz) of an evaluate run")
    parser.add_argument("--reference", default="MoDeC", help="the method compared with the others")
    args = parser.parse_args()
    path = Path(args.results)
    text = gzip.decompress(path.read_bytes()).decode() if path.suffix == ".gz" else path.read_text()
    print(summarise(json.loads(text), args.reference))


if __name__ == "__main__":
    main()

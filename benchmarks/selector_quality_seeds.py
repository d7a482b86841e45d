"""Compare two training settings over seeds from the per-seed tables of ``benchmarks/selector_quality.py``.

Usage:
    python benchmarks/selector_quality_seeds.py --baseline runs/base/s0.md runs/base/s1.md ... \
        --candidate runs/rg64/s0.md runs/rg64/s1.md ... --names defaults rg64

Prints a markdown table: per K and selector (pi_ims, pi_ms, random masks), the mean success and mean Dist(K) of each
setting over its seeds, and the difference of the Dist(K) means (candidate - baseline) with a 95% CI (Welch's t
over the two sets of seeds). The tables must come from models trained with the same seeds, in the same order.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from scipy import stats

SELECTORS = {"ims": "pi_ims", "ms": "pi_ms", "random": "random"}


def read_table(path: Path) -> dict[int, dict[str, tuple[float, float]]]:
    """K -> selector -> (success %, Dist(K)) from one page of selector_quality.py."""
    lines = [line for line in path.read_text().splitlines() if line.startswith("| ")]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    table: dict[int, dict[str, tuple[float, float]]] = {}
    for line in lines[1:]:
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        row = dict(zip(header, cells, strict=True))
        table[int(row["K"])] = {
            name: (float(row[f"{name} success"].split()[0]), float(row[f"{name} Dist(K)"])) for name in SELECTORS
        }
    return table


def welch_interval(candidate: list[float], baseline: list[float]) -> tuple[float, float, float]:
    """Difference of means (candidate - baseline) and its 95% CI by Welch's t."""
    difference = statistics.mean(candidate) - statistics.mean(baseline)
    var_c, var_b = statistics.variance(candidate) / len(candidate), statistics.variance(baseline) / len(baseline)
    spread = (var_c + var_b) ** 0.5
    if spread == 0:
        return difference, difference, difference
    dof = (var_c + var_b) ** 2 / (var_c**2 / (len(candidate) - 1) + var_b**2 / (len(baseline) - 1))
    half = float(stats.t.ppf(0.975, dof)) * spread
    return difference, difference - half, difference + half


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", type=Path, nargs="+", required=True, help="per-seed pages of the baseline")
    parser.add_argument("--candidate", type=Path, nargs="+", required=True, help="per-seed pages of the candidate")
    parser.add_argument("--names", nargs=2, default=["baseline", "candidate"])
    args = parser.parse_args()
    if len(args.baseline) != len(args.candidate) or len(args.baseline) < 2:
        parser.error("give the same number (>= 2) of per-seed pages for both settings")
    baseline = [read_table(path) for path in args.baseline]
    candidate = [read_table(path) for path in args.candidate]
    base, cand = args.names
    print(
        f"| K | selector | success {base} (per seed) | success {cand} (per seed) | Dist(K) {base} (mean) | "
        f"Dist(K) {cand} (mean) | Dist(K) {cand} - {base} (95% CI) |"
    )
    print("|---|---|---|---|---:|---:|---|")
    for k in sorted(baseline[0]):
        for name, label in SELECTORS.items():
            success_b = [table[k][name][0] for table in baseline]
            success_c = [table[k][name][0] for table in candidate]
            dist_b = [table[k][name][1] for table in baseline]
            dist_c = [table[k][name][1] for table in candidate]
            difference, low, high = welch_interval(dist_c, dist_b)
            print(
                f"| {k} | {label} | {' / '.join(f'{s:.0f}' for s in success_b)} | "
                f"{' / '.join(f'{s:.0f}' for s in success_c)} | {statistics.mean(dist_b):.4f} | "
                f"{statistics.mean(dist_c):.4f} | {difference:+.4f} [{low:+.4f}, {high:+.4f}] |"
            )


if __name__ == "__main__":
    main()

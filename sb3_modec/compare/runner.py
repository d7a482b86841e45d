"""``python -m sb3_modec compare EXPERIMENT.yml``: train every (method, seed) as a Ray Tune trial, evaluate, aggregate.

Writes to the output folder: ``report.md`` (the command, the trials, the wall-clock times, the table over seeds,
in which rows the reference method beats every other method), ``results.json`` (every per-seed number, the
aggregated cells and the trials; per split with ``eval_splits``), one ``success_vs_budget_<device>.png`` per device
(and split), ``trials/`` and
``ray/`` (the trials' models and Tune's run state, which a rerun or a resume reads), ``evaluations/`` (each
seed's results as it finished, which a rerun reuses where nothing they depend on changed:
:mod:`sb3_modec.compare.seed_store`), and ``models/`` (per seed, a directory of links to a per-condition method's
per-target models, as ``evaluate --model NAME=DIR`` takes them).
"""

from __future__ import annotations

import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

from sb3_modec.compare.aggregate import aggregate, aggregate_table, plot_success, reference_wins, uncontested_rows
from sb3_modec.compare.experiment import Experiment, load_experiment, slug
from sb3_modec.compare.seed_evaluation import budgets_by_device, evaluate_seeds, runs_in_parallel
from sb3_modec.compare.seed_store import SeedStore
from sb3_modec.compare.trials import TrialOutcome, train_trials, trial_specs
from sb3_modec.evaluation.episodes import EpisodeStats
from sb3_modec.evaluation.report import compact_dict, random_policy_line, write_compact_json


@dataclass(frozen=True)
class ComparisonRun:
    """
    What :func:`run_comparison` did and wrote.

    :param experiment: The experiment
    :param trials: The training stage's outcome
    :param report: Path of the Markdown report
    :param results: Path of the JSON results
    :param evaluation_s: Wall-clock seconds of the evaluation
    """

    experiment: Experiment
    trials: TrialOutcome
    report: Path
    results: Path
    evaluation_s: float


def train_comparison(
    experiment_path: Union[str, Path],
    output: Union[str, Path, None] = None,
    address: Optional[str] = None,
    num_cpus: Optional[int] = None,
    max_failures: int = 1,
    verbose: int = 1,
    train: bool = True,
) -> tuple[Experiment, Path, TrialOutcome]:
    """
    The training stage alone (``compare --train-only``, e.g. on a cluster whose evaluation runs elsewhere): check the
    experiment file, then train its unfinished trials.

    :param train: ``False`` (``compare --evaluate-only``): train nothing, only collect the finished trials (e.g. to
        evaluate them while another process is still training the others)
    :return: The experiment, the output folder and the training stage's outcome
    """
    experiment = load_experiment(experiment_path)
    folder = Path(output) if output is not None else Path("comparisons") / experiment.name
    folder.mkdir(parents=True, exist_ok=True)
    specs = trial_specs(experiment, folder)
    if not train:
        finished = {spec.name: spec for spec in specs if spec.finished}
        return experiment, folder, TrialOutcome(finished, untrained=[spec.name for spec in specs if not spec.finished])
    outcome = train_trials(specs, folder, address=address, num_cpus=num_cpus, max_failures=max_failures, verbose=verbose)
    return experiment, folder, outcome


def run_comparison(
    experiment_path: Union[str, Path],
    output: Union[str, Path, None] = None,
    address: Optional[str] = None,
    num_cpus: Optional[int] = None,
    max_failures: int = 1,
    verbose: int = 1,
    command: Optional[str] = None,
    train: bool = True,
    parallel_evaluation: bool = True,
    fresh_evaluation: bool = False,
) -> ComparisonRun:
    """
    Run a comparison (see the module docstring); the experiment file is checked before anything starts.

    :param experiment_path: The experiment YAML file
    :param output: Output folder (default: ``comparisons/<experiment name>``)
    :param address: Address of an existing Ray cluster (``None``: a local Ray)
    :param num_cpus: CPUs of a local Ray (default: the machine's cores)
    :param max_failures: Retries of a failed trial
    :param verbose: 0 silent, 1 progress (Tune's and the evaluation's)
    :param command: The command line recorded in the report and the JSON (default: this process's ``sys.argv``)
    :param train: ``False``: evaluate the finished trials only, the others are reported as not trained (see
        :func:`train_comparison`)
    :param parallel_evaluation: Evaluate the seeds as parallel Ray tasks (on the cluster with ``address``) when
        every device is simulated; ``False``: in this process, one seed after another
        (:mod:`sb3_modec.compare.seed_evaluation`)
    :param fresh_evaluation: Evaluate every seed again, even those whose kept results match (``evaluations/``)
    """
    command = shlex.join(sys.argv) if command is None else command
    experiment, folder, outcome = train_comparison(experiment_path, output, address, num_cpus, max_failures, verbose, train)
    start = time.perf_counter()
    ray_settings = dict(parallel=parallel_evaluation, address=address, num_cpus=num_cpus)
    evaluations = evaluate_splits(experiment, outcome, folder, verbose > 0, ray_settings, fresh_evaluation)
    evaluation_s = time.perf_counter() - start
    evaluated_now = len(evaluations[0].per_seed) - len(evaluations[0].reused) if evaluations else 0
    parallel = runs_in_parallel(experiment, parallel_evaluation, evaluated_now)
    results: dict[str, Any] = {
        "experiment": str(experiment_path),
        "command": command,
        "trials": {name: spec.folder for name, spec in outcome.finished.items()},
        "failed_trials": outcome.failed,
        "trained_now": outcome.trained,
        "untrained_trials": outcome.untrained,
        "training_wall_s": outcome.wall_s,
        "evaluation_wall_s": evaluation_s,
    }
    for evaluation in evaluations:
        numbers = {
            "reused_seeds": evaluation.reused,
            "random_policy": None if evaluation.random_policy is None else evaluation.random_policy.to_dict(),
            "aggregated": [cell.to_dict() for cell in evaluation.cells],
            "per_seed": {str(seed): compact_dict(seed_results) for seed, seed_results in evaluation.per_seed.items()},
        }
        if evaluation.split is None:
            results.update(numbers)
        else:
            results.setdefault("splits", {})[evaluation.split] = {"env_kwargs": evaluation.env_kwargs, **numbers}
    results_path = folder / "results.json"
    write_compact_json(results, results_path)
    report_path = folder / "report.md"
    report_path.write_text(_report(experiment, experiment_path, outcome, evaluations, evaluation_s, command, parallel))
    return ComparisonRun(experiment, outcome, report_path, results_path, evaluation_s)


@dataclass(frozen=True)
class SplitEvaluation:
    """
    The evaluation of every seed in one split (``split`` ``None``: the experiment has no ``eval_splits``).

    :param split: The split's name
    :param env_kwargs: The evaluation env's kwargs in it
    :param per_seed: Seed -> its results
    :param cells: The cells over seeds
    :param plots: The success-vs-budget plots
    :param random_policy: Uniform random actions over a cell's episodes (the first seed's evaluation ran them; they do
        not depend on the models), ``None`` when no seed was evaluated
    :param reused: The seeds whose results an earlier invocation kept (:mod:`sb3_modec.compare.seed_store`)
    """

    split: Optional[str]
    env_kwargs: dict[str, Any]
    per_seed: dict[int, Any]
    cells: list
    plots: list[Path]
    random_policy: Optional[EpisodeStats]
    reused: list[int]


def evaluate_splits(
    experiment: Experiment,
    outcome: TrialOutcome,
    folder: Path,
    progress_bar: bool,
    ray_settings: Optional[dict[str, Any]] = None,
    fresh: bool = False,
) -> list[SplitEvaluation]:
    """
    Evaluate and aggregate every seed once per evaluation split (once without ``eval_splits``). Derived budgets come
    from the first split and are given to the others, so that a row is the same budget in every split's table.

    :param ray_settings: ``parallel``, ``address`` and ``num_cpus`` of :func:`evaluate_seeds`
    :param fresh: Reuse no kept seed results (each split keeps its own in ``folder/evaluations/<split>``)
    """
    splits: dict[Optional[str], dict[str, Any]] = dict(experiment.eval_splits) or {None: {}}
    budgets = None
    evaluations = []
    for split, split_kwargs in splits.items():
        env_kwargs = {**experiment.env_kwargs, **split_kwargs}
        store = SeedStore(folder / "evaluations" / ("all" if split is None else slug(split)), fresh)
        per_seed = evaluate_seeds(
            experiment, outcome.finished, folder, progress_bar, env_kwargs, budgets, **(ray_settings or {}), store=store
        )
        if budgets is None and experiment.budgets is None and per_seed:
            budgets = budgets_by_device(experiment, next(iter(per_seed.values())))
        cells = aggregate(experiment, per_seed)
        plots = plot_success(experiment, cells, folder, split) if cells else []
        random_policy = next(iter(per_seed.values())).random_policy if per_seed else None
        evaluations.append(SplitEvaluation(split, env_kwargs, per_seed, cells, plots, random_policy, sorted(store.reused)))
    return evaluations


def _report(
    experiment: Experiment,
    experiment_path: Union[str, Path],
    outcome: TrialOutcome,
    evaluations: list[SplitEvaluation],
    evaluation_s: float,
    command: str,
    parallel: bool,
) -> str:
    """The Markdown report of a comparison."""
    evaluated = sorted({seed for evaluation in evaluations for seed in evaluation.per_seed})
    reused = sorted({seed for evaluation in evaluations for seed in evaluation.reused})
    if evaluated and reused == evaluated:
        how = "(no seed evaluated now"
    else:
        how = "(the seeds as parallel Ray tasks" if parallel else "(in the driver, one seed after another"
    if reused:
        how += (
            f"; the results of seeds {reused} are those an earlier invocation kept in `evaluations/`, with the same"
            " code, models, budgets and settings: `--fresh-evaluation` evaluates them again"
        )
    how += ")"
    lines = [
        f"# Comparison `{experiment.name}` on {experiment.env}",
        "",
        f"Command: `{command}` (experiment file `{experiment_path}`).",
        "",
        f"- Trials: {len(outcome.finished)} finished ({len(outcome.trained)} trained by this invocation in "
        f"{outcome.wall_s:.0f} s wall clock), {len(outcome.failed)} failed; {experiment.n_timesteps} env steps each, "
        f"seeds {experiment.seeds}.",
        f"- Evaluation: {experiment.episodes} episodes per cell and seed, start states from seed {experiment.eval_seed}, "
        f"seeds evaluated {evaluated}, {evaluation_s:.0f} s wall clock {how}"
        + ("." if not experiment.eval_splits else f", once per split ({', '.join(experiment.eval_splits)})."),
        "- Budgets: "
        + (
            "given in the experiment file."
            if experiment.budgets is not None
            else f"{experiment.num_budgets} per device, derived from every seed's calibration "
            + (
                "of every adaptive method (the union of their ranges"
                if experiment.budget_range == "all"
                else f"of the reference method ({experiment.reference}'s range"
            )
            + "; the lowest is what K = 1 needs on the slowest seed's)."
        ),
        "- Success: mean over seeds ± 95% CI of that mean (Student t over the seeds); FLOPs: multiply-adds of the "
        "pass; violation: steps over the budget (the previous action is applied). `-`: budget below what K = 1 "
        "needs on the method's calibration; `no model`: no per-condition model fits the budget; `not trained`: "
        "the seed has no model of the method (its trials failed or were not trained); with the seeds concerned when "
        "not all are. A per-condition method whose seed lacks some targets' models runs the targets it has.",
    ]
    if outcome.failed:
        lines += ["", "## Failed trials", ""] + [f"- `{name}`: {error}" for name, error in outcome.failed.items()]
    if outcome.untrained:
        lines += ["", "## Trials not trained yet (evaluated without them: `--evaluate-only`)", ""]
        lines += [f"- `{name}`" for name in outcome.untrained]
    for evaluation in evaluations:
        lines += _table_section(experiment, evaluation)
    return "\n".join(lines) + "\n"


def _table_section(experiment: Experiment, evaluation: SplitEvaluation) -> list[str]:
    """One split's table, the rows the reference wins, its plots."""
    cells = evaluation.cells
    title = "## Table" if evaluation.split is None else f"## Table: {evaluation.split} (env kwargs {evaluation.env_kwargs})"
    if not cells:
        return ["", title, "", "No seed has a model of the reference method: nothing was evaluated."]
    won, counted, lost = reference_wins(experiment, cells)
    strictly, _, _ = reference_wins(experiment, cells, strict=True)
    lines = ["", title, "", aggregate_table(experiment, cells), ""]
    if evaluation.random_policy is not None:
        lines += [random_policy_line(evaluation.random_policy), ""]
    lines.append(
        f"{experiment.reference} has a mean success >= every other method's in {won} of {counted} rows "
        f"(> in {strictly}); rows it cannot run are not counted, a method that cannot run a row does not beat it "
        f"({uncontested_rows(experiment, cells)} rows no other method runs)."
        + ("" if not lost else " Rows where it does not: " + ", ".join(f"{d} at {b:.4g} ms" for d, b in lost) + ".")
    )
    return [*lines, "", *(f"![{path.stem}]({path.name})" for path in evaluation.plots)]

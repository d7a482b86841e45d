"""The comparison runner: a tiny experiment end to end through Ray, a rerun that trains nothing, bad files."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
import yaml

pytest.importorskip("ray")

import sb3_modec.compare.runner as runner_module
import sb3_modec.compare.seed_evaluation as seed_evaluation
from sb3_modec.cli import main
from sb3_modec.common.wrappers import make_modec_env
from sb3_modec.compare import load_experiment, run_comparison, train_comparison
from sb3_modec.compare.aggregate import aggregate, aggregate_table, reference_wins, uncontested_rows
from sb3_modec.compare.seed_evaluation import evaluate_seeds
from sb3_modec.compare.seed_store import SeedStore
from sb3_modec.compare.trials import METRICS_FILE, MODEL_FILE, TrialOutcome, run_fields, trial_specs
from sb3_modec.devices import load_device
from sb3_modec.evaluation.episodes import EpisodeStats, UniformRandomPolicy, evaluate_episodes
from sb3_modec.evaluation.report import compact_dict
from sb3_modec.evaluation.results import NO_MODEL, CellResult, ConstrainedResults

ZOO_CONFIGS = Path(__file__).parents[1] / "zoo_configs"
ZOO_CONFIG = ZOO_CONFIGS / "modec.yml"
TINY = {
    "pretrain_steps": 60,
    "joint_steps": 30,
    "distill_steps": 30,
    "learning_starts": 40,
    "policy_kwargs": "dict(module_width=16, routing_width=16, net_arch=[32, 32], ims_arch=[32], ms_arch=[16])",
}
TINY_D2NN = {"learning_starts": 40, "policy_kwargs": "dict(module_width=32, routing_width=16, net_arch=[32, 32])"}


def write_experiment(folder: Path, **changes) -> Path:
    experiment = {
        "env": "sb3_modec/ToyReach-v0",
        "n_timesteps": 120,
        "seeds": [0],
        "devices": ["orin"],
        "budgets": "derived",
        "num_budgets": 2,
        "episodes": 2,
        "methods": {
            "MoDeC": {"algo": "modec", "config": str(ZOO_CONFIG), "hyperparams": TINY},
            "random modules": {"algo": "modec", "config": str(ZOO_CONFIG), "hyperparams": TINY, "selector": "random"},
            "D2NN": {"algo": "d2nn", "config": str(ZOO_CONFIGS / "d2nn.yml"), "hyperparams": TINY_D2NN, "targets": [8, 16]},
        },
        **changes,
    }
    path = folder / "tiny.yml"
    path.write_text(yaml.safe_dump(experiment, sort_keys=False))
    return path


# A local Ray, 3 trainings in its worker processes, the evaluation and a rerun: 2-4 min on the 2-core machine when
# nothing else runs, and past the suite's 5-min default when other jobs share the cores (a CI run timed out at 300 s)
@pytest.mark.timeout(900)
def test_tiny_comparison_end_to_end_then_rerun_skips_training(tmp_path):
    path = write_experiment(tmp_path)
    output = tmp_path / "out"
    first = run_comparison(path, output, num_cpus=1, verbose=0)
    # MoDeC and "random modules" share one training recipe, D2NN trains one model per target: 3 trials, 3 methods
    assert sorted(first.trials.trained) == sorted(first.trials.finished) and len(first.trials.finished) == 3
    assert not first.trials.failed
    assert sum("d2nn-target" in name for name in first.trials.finished) == 2
    report = first.report.read_text()
    assert "| Device | Constraint | MoDeC: Success" in report and "orin (simulated)" in report
    assert "D2NN: Success" in report
    results = json.loads(first.results.read_text())
    assert len(results["aggregated"]) == 2 * 3  # 2 budgets x 3 methods on one device
    assert set(results["per_seed"]) == {"0"}
    assert list(output.glob("success_vs_budget_*.png"))
    assert results["reused_seeds"] == [] and (output / "evaluations" / "all" / "seed0.pkl").is_file()
    # the random-action floor: the cells' episode count, reproducible from the evaluation seed
    env = make_modec_env("sb3_modec/ToyReach-v0")
    expected = evaluate_episodes(UniformRandomPolicy(env.action_space, seed=0), env, 2, seed=0)
    assert results["random_policy"]["successes"] == expected.successes.tolist()
    assert f"Uniform random actions, 2 episodes from the cells' first-reset seed: {100 * expected.success_rate:.1f}" in report
    # D2NN is one per-condition method over the seed's two models: each cell ran one of them, or none fits
    (seed,) = results["per_seed"].values()
    assert {c["target_budget"] for c in seed["calibrations"] if c["method"] == "D2NN"} == {8, 16}
    for cell in (cell for cell in results["aggregated"] if cell["method"] == "D2NN"):
        ran = cell["models"].get("0")
        assert (ran in {"target_budget=8", "target_budget=16"} and cell["missing"] is None) or (
            ran is None and cell["missing"] == NO_MODEL and cell["success_mean"] is None
        )

    second = run_comparison(path, output, num_cpus=1, verbose=0, command="python -m sb3_modec compare tiny.yml")
    assert second.trials.trained == [] and sorted(second.trials.finished) == sorted(first.trials.finished)
    rerun = json.loads(second.results.read_text())
    assert rerun["aggregated"] == results["aggregated"]
    assert rerun["reused_seeds"] == [0]  # nothing it depends on changed: the kept results of seed 0
    assert "the results of seeds [0] are those an earlier invocation kept" in second.report.read_text()
    assert rerun["command"] == "python -m sb3_modec compare tiny.yml"
    assert "Command: `python -m sb3_modec compare tiny.yml`" in second.report.read_text()
    _, _, outcome = train_comparison(path, output, num_cpus=1, verbose=0)  # --train-only: nothing left to train
    assert outcome.trained == [] and len(outcome.finished) == 3


@pytest.mark.timeout(900)
def test_seeds_evaluated_as_parallel_ray_tasks_equal_the_drivers_evaluation(tmp_path):
    """On simulated devices the seeds run as parallel Ray tasks, each calibrating its reference again on a fresh
    device: every number equals the driver's evaluation, which reuses the calibrations the budgets came from."""
    methods = {
        "MoDeC": {"algo": "modec", "config": str(ZOO_CONFIG), "hyperparams": TINY},
        "random modules": {"algo": "modec", "config": str(ZOO_CONFIG), "hyperparams": TINY, "selector": "random"},
        "D2NN": {"algo": "d2nn", "config": str(ZOO_CONFIGS / "d2nn.yml"), "hyperparams": TINY_D2NN, "targets": [16]},
    }
    path = write_experiment(tmp_path, seeds=[0, 1], methods=methods, devices=["orin", "nano"])
    experiment, output, outcome = train_comparison(path, tmp_path / "out", num_cpus=2, verbose=0)
    assert len(outcome.finished) == 4 and not outcome.failed
    assert seed_evaluation.runs_in_parallel(experiment, True, 2) and not seed_evaluation.runs_in_parallel(experiment, True, 1)
    threads = th.get_num_threads()
    th.set_num_threads(1)  # as the tasks run
    try:
        serial = evaluate_seeds(experiment, outcome.finished, output, progress_bar=False)
    finally:
        th.set_num_threads(threads)
    kept = SeedStore(tmp_path / "kept")
    parallel = evaluate_seeds(experiment, outcome.finished, output, progress_bar=False, parallel=True, num_cpus=2, store=kept)
    assert sorted(serial) == sorted(parallel) == [0, 1]
    for seed in (0, 1):
        assert compact_dict(parallel[seed]) == compact_dict(serial[seed])
    assert parallel[0].random_policy is not None and parallel[1].random_policy is None
    # each task's results were kept as it finished: a rerun reuses both seeds and starts no task
    store = SeedStore(tmp_path / "kept")
    again = evaluate_seeds(experiment, outcome.finished, output, progress_bar=False, parallel=True, num_cpus=2, store=store)
    assert kept.reused == [] and store.reused == [0, 1]
    assert {seed: compact_dict(results) for seed, results in again.items()} == {
        seed: compact_dict(results) for seed, results in parallel.items()
    }


def test_evaluate_only_trains_nothing_and_reports_the_untrained_trials(tmp_path):
    run = run_comparison(write_experiment(tmp_path), tmp_path / "out", num_cpus=1, verbose=0, train=False)
    assert run.trials.finished == {} and run.trials.trained == [] and len(run.trials.untrained) == 3
    report = run.report.read_text()
    assert "## Trials not trained yet" in report and "No seed has a model of the reference method" in report
    assert json.loads(run.results.read_text())["untrained_trials"] == run.trials.untrained


def test_a_finished_trial_of_another_run_is_not_skipped_but_refused(tmp_path):
    """The folder name holds neither the env steps nor the env: a finished trial of other steps must not count."""
    path = write_experiment(tmp_path)
    output = tmp_path / "out"
    (spec, *_) = trial_specs(load_experiment(path), output)
    folder = Path(spec.folder)
    folder.mkdir(parents=True)
    (folder / MODEL_FILE).write_bytes(b"")
    (folder / METRICS_FILE).write_text(json.dumps({**run_fields(spec), "n_timesteps": 8000}))
    with pytest.raises(ValueError, match=r"holds a finished run with n_timesteps 8000 \(the experiment: 120\)"):
        run_comparison(path, output, num_cpus=1, verbose=0)
    (folder / METRICS_FILE).write_text(json.dumps(run_fields(spec)))  # the same run: skipped as finished
    assert spec.name in train_comparison(path, output, verbose=0, train=False)[2].finished


def synthetic_results(seed: int, d2nn_cells: dict[float, tuple], device: str = "orin") -> ConstrainedResults:
    """One seed's results on one device: MoDeC succeeds 50% everywhere, D2NN as given per budget."""
    cells = []
    for budget, d2nn in d2nn_cells.items():
        modec = EpisodeStats(np.array([True, False]), np.array([1.0, 0.0]))
        cells.append(CellResult(device, budget, "MoDeC", modec, steps=10))
        stats = None if d2nn[0] is None else EpisodeStats(np.arange(2) < d2nn[0], np.zeros(2))
        cells.append(CellResult(device, budget, "D2NN", stats, steps=10, model=d2nn[1], note=d2nn[2]))
    budgets = list(d2nn_cells)
    return ConstrainedResults(["MoDeC", "D2NN"], {device: device}, {device: budgets}, {device: True}, cells)


def test_cells_a_seed_could_not_run_are_reported_not_filled_in(tmp_path):
    path = write_experiment(
        tmp_path,
        methods={
            "MoDeC": {"algo": "modec", "config": str(ZOO_CONFIG)},
            "D2NN": {"algo": "d2nn", "config": str(ZOO_CONFIGS / "d2nn.yml"), "targets": [5, 16]},
        },
    )
    experiment = load_experiment(path)
    per_seed = {  # budget 1: no model in either seed; 2: no model in seed 1 only; 3: both ran (D2NN 100% > 50%)
        0: synthetic_results(0, {1.0: (None, None, NO_MODEL), 2.0: (2, "target_budget=5", None), 3.0: (2, "t16", None)}),
        1: synthetic_results(1, {1.0: (None, None, NO_MODEL), 2.0: (None, None, NO_MODEL), 3.0: (2, "t16", None)}),
    }
    cells = {cell.budget_ms: cell for cell in aggregate(experiment, per_seed) if cell.method == "D2NN"}
    assert cells[1.0].missing == NO_MODEL and cells[2.0].missing == "no model (seeds [1])" and cells[3.0].missing is None
    assert cells[2.0].to_dict()["success_mean"] is None and cells[2.0].to_dict()["models"] == {"0": "target_budget=5"}
    table = aggregate_table(experiment, aggregate(experiment, per_seed))
    assert "| no model | no model | no model |" in table and "no model (seeds [1])" in table
    # MoDeC's rows: D2NN cannot run 1 (no seed) nor 2 (not every seed), so MoDeC wins them; it loses 3 (50% < 100%)
    assert reference_wins(experiment, aggregate(experiment, per_seed)) == (2, 3, [("orin", 3.0)])
    assert uncontested_rows(experiment, aggregate(experiment, per_seed)) == 2
    # a seed with no D2NN model at all (its trials failed) is "not trained", not left out of the mean
    del per_seed[1].methods[1]
    assert next(c for c in aggregate(experiment, per_seed) if c.method == "D2NN" and c.budget_ms == 3.0).missing == (
        "not trained (seeds [1])"
    )


D2NN = str(ZOO_CONFIGS / "d2nn.yml")
DSNET = str(ZOO_CONFIGS / "dsnet.yml")


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"methods": {"X": {"algo": "nope", "config": str(ZOO_CONFIG)}}}, "unknown algorithm 'nope'"),
        ({"env": "sb3_modec/NoSuchEnv-v0"}, "not a registered gymnasium id"),
        ({"budgets": [1.0, -2.0]}, "budget -2.0"),
        ({"seeds": []}, "seeds must be a non-empty list"),
        ({"devices": ["not_a_board"]}, "unknown device"),
        ({"methods": {"X": {"algo": "modec", "config": "missing.yml"}}}, "not found"),
        ({"methods": {"X": {"algo": "modec", "config": str(ZOO_CONFIG), "selector": "best"}}}, "unknown selector"),
        ({"methods": {"X": {"algo": "dsnet", "config": DSNET, "selector": "ims"}}}, "selector applies to modec"),
        ({"methods": {"X": {"algo": "dsnet", "config": DSNET, "targets": [4]}}}, "targets apply to the per-condition"),
        ({"methods": {"X": {"algo": "d2nn", "config": D2NN}}}, "is per-condition: give its condition grid as targets"),
        ({"methods": {"X": {"algo": "d2nn", "config": D2NN, "targets": [5, 17]}}}, r"target 17 must be .* in 1\.\.16"),
        ({"methods": {"X": {"algo": "drnet", "config": D2NN, "targets": [0]}}}, r"target 0 must be .* in 1\.\.16"),
        ({"methods": {"X": {"algo": "d2nn", "config": D2NN, "targets": []}}}, "targets must be a non-empty list"),
        ({"methods": {"X": {"algo": "d2nn", "config": D2NN, "targets": [8, 8]}}}, "targets repeat"),
        (
            {"methods": {"X": {"algo": "d2nn", "config": D2NN, "targets": [8], "hyperparams": {"target_budget": 8}}}},
            "not target_budget in hyperparams",
        ),
        (
            {"env": "sb3_modec/MetaWorld-MT1-v0", "methods": {"X": {"algo": "d2nn", "config": D2NN, "targets": [8]}}},
            "has no entry for sb3_modec/MetaWorld-MT1-v0",
        ),
        ({"budget_range": "widest"}, r"budget_range must be one of \['reference', 'all'\], got 'widest'"),
        ({"budget_range": "all", "budgets": [1.0, 2.0]}, "budget_range applies to derived budgets only"),
        ({"eval_splits": ["seen", "unseen"]}, "eval_splits must be a non-empty mapping of split name -> env kwargs"),
        ({"eval_splits": {"unseen": 3}}, "eval_splits: split 'unseen' must be a mapping of gym.make kwargs"),
        ({"eval_splits": {"unseen": {"goal_set": "held_out"}}}, "split 'unseen': sb3_modec/ToyReach-v0 does not build"),
        ({"env_kwargs": [1]}, "env_kwargs must be a mapping"),
    ],
)
def test_malformed_experiment_fails_before_any_trial(tmp_path, changes, message):
    path = write_experiment(tmp_path, **changes)
    with pytest.raises(ValueError, match=message):
        run_comparison(path, tmp_path / "out", num_cpus=1, verbose=0)
    assert not (tmp_path / "out" / "trials").exists()


def test_missing_env_key_is_named(tmp_path):
    path = write_experiment(tmp_path)
    data = yaml.safe_load(path.read_text())
    del data["env"]
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match="missing key 'env'"):
        load_experiment(path)


def fake_seed_calibrations(monkeypatch, ranges: dict[int, tuple[float, float]]) -> list:
    """
    Seeds' methods and calibrations for :func:`evaluate_seeds`, without models: every seed has "random modules",
    MoDeC (both adaptive) and D2NN, and an adaptive method's calibration on seed s needs ``ranges[s][0]`` ms for K = 1
    and ``ranges[s][1]`` for K = N. Returns the list of calibrations made: (seed, device name, method names).
    """
    calibrated = []

    def methods(experiment, finished, seed, output):
        return [
            SimpleNamespace(name=name, adaptive=adaptive, seed=seed)
            for name, adaptive in (("random modules", True), ("MoDeC", True), ("D2NN", False))
        ]

    def calibrate(methods, device, envs, seed):
        calibrated.append((methods[0].seed, device.name, [method.name for method in methods]))
        low, high = ranges[methods[0].seed]
        adapter = SimpleNamespace(min_budget_ms=low, latency_range_ms=(0.9 * low, high))
        return {method.name: SimpleNamespace(adapter=adapter, samples=[(1, low), (16, high)]) for method in methods}

    monkeypatch.setattr(seed_evaluation, "load_models", methods)
    monkeypatch.setattr(seed_evaluation, "has_reference_model", lambda experiment, finished, seed: True)
    monkeypatch.setattr(seed_evaluation, "method_envs", lambda methods, env_id, env_kwargs: {})
    monkeypatch.setattr(seed_evaluation, "calibrate_adaptive", calibrate)
    return calibrated


@pytest.mark.parametrize("budget_range, expected", [(None, ["MoDeC"]), ("all", ["MoDeC", "random modules"])])
def test_budget_range_chooses_whose_calibration_derives_the_budgets(tmp_path, monkeypatch, budget_range, expected):
    """``budget_range: all`` derives the budgets over every adaptive method's range (evaluate's ``--reference all``);
    by default over the reference method's, which evaluate_seeds puts first. The seed's evaluation reuses those
    calibrations and their devices."""
    changes = {} if budget_range is None else {"budget_range": budget_range}
    experiment = load_experiment(write_experiment(tmp_path, **changes))
    assert experiment.budget_range == (budget_range or "reference")
    calibrated = fake_seed_calibrations(monkeypatch, {0: (1.0, 2.0)})
    calls = []

    def fake_evaluate(methods, devices, env_id, **kwargs):
        calls.append(([method.name for method in methods], [device.name for device in devices], kwargs))
        return synthetic_results(0, {1.0: (2, None, None)}, device=load_device("orin").label)

    monkeypatch.setattr(seed_evaluation, "evaluate_constrained", fake_evaluate)
    evaluate_seeds(experiment, {}, tmp_path, progress_bar=False)
    assert calibrated == [(0, "orin", expected)]
    ((names, devices, kwargs),) = calls
    assert names == ["MoDeC", "random modules", "D2NN"] and devices == ["orin"]
    assert kwargs["budgets"] == {"orin": [1.0, 2.0]} and kwargs["check_feasible"]
    assert sorted(kwargs["calibrations"]["orin"]) == sorted(expected)


def test_derived_budgets_afford_k1_on_every_seeds_calibration(tmp_path, monkeypatch):
    """Every seed is calibrated before any cell runs; the budgets run from the slowest seed's K = 1 need to the
    largest calibrated latency, and every seed's evaluation gets them (checked for feasibility) with its own
    calibrations. (Derived from the first seed's alone, seed 1's K = 1 would miss the lowest budget.)"""
    experiment = load_experiment(write_experiment(tmp_path, seeds=[0, 1, 2]))
    calibrated = fake_seed_calibrations(monkeypatch, {0: (1.0, 3.0), 1: (1.5, 2.5), 2: (1.2, 3.5)})
    calls = []

    def fake_evaluate(methods, devices, env_id, **kwargs):
        seed = methods[0].seed
        calls.append((seed, kwargs["budgets"], kwargs["check_feasible"], kwargs["calibrations"]["orin"]["MoDeC"]))
        return synthetic_results(seed, {1.5: (2, None, None)}, device=load_device("orin").label)

    monkeypatch.setattr(seed_evaluation, "evaluate_constrained", fake_evaluate)
    per_seed = evaluate_seeds(experiment, {}, tmp_path, progress_bar=False)
    assert [seed for seed, _, _ in calibrated] == [0, 1, 2] and sorted(per_seed) == [0, 1, 2]
    assert [(seed, budgets, check) for seed, budgets, check, _ in calls] == [
        (seed, {"orin": [1.5, 3.5]}, True) for seed in (0, 1, 2)
    ]
    assert [calibration.adapter.min_budget_ms for *_, calibration in calls] == [1.0, 1.5, 1.2]


def test_parallel_evaluation_with_given_budgets_loads_no_model_in_the_driver(tmp_path, monkeypatch):
    """With budgets given and every device simulated, the Ray tasks load their seeds' models and the driver loads
    none; a seed is evaluated when a trial of its reference finished (here seed 1's did not: it is left out)."""
    experiment = load_experiment(write_experiment(tmp_path, seeds=[0, 1, 2], budgets=[1.0, 2.0]))
    reference = experiment.methods[0]
    finished = {experiment.trial_name(training, seed): None for training in reference.trainings for seed in (0, 2)}
    loaded, tasks = [], []
    monkeypatch.setattr(seed_evaluation, "load_models", lambda *args: loaded.append(args) or [])
    monkeypatch.setattr(
        seed_evaluation,
        "_evaluate_in_ray",
        lambda experiment, finished, output, seeds, first, *args, **kwargs: (
            tasks.append((seeds, first)) or dict.fromkeys(seeds)
        ),
    )
    evaluate_seeds(experiment, finished, tmp_path, progress_bar=False, parallel=True)
    assert not loaded and tasks == [([0, 2], 0)]


def test_kept_seed_results_are_reused_only_while_nothing_they_depend_on_changed(tmp_path, monkeypatch):
    """Each seed's results are kept as it finishes. A later evaluation reuses a seed whose code, models, budgets and
    settings are the same; it evaluates again a seed whose model changed, every seed under other budgets, every seed
    with ``fresh``, and, with a warning, a seed whose kept file cannot be read."""
    experiment = load_experiment(write_experiment(tmp_path, seeds=[0, 1]))
    specs = trial_specs(experiment, tmp_path / "out")
    for spec in specs:
        Path(spec.folder).mkdir(parents=True)
        (Path(spec.folder) / MODEL_FILE).write_bytes(spec.name.encode())
    finished = {spec.name: spec for spec in specs}
    fake_seed_calibrations(monkeypatch, {0: (1.0, 2.0), 1: (1.2, 2.0)})
    evaluated = []

    def fake_evaluate(methods, devices, env_id, **kwargs):  # a new evaluation's numbers differ from the one before
        evaluated.append(methods[0].seed)
        return synthetic_results(methods[0].seed, {1.2: (len(evaluated) % 3, None, None)}, device=load_device("orin").label)

    monkeypatch.setattr(seed_evaluation, "evaluate_constrained", fake_evaluate)
    kept = tmp_path / "kept"

    def evaluate(**kwargs):
        store = SeedStore(kept, fresh=kwargs.pop("fresh", False))
        results = evaluate_seeds(experiment, finished, tmp_path, progress_bar=False, store=store, **kwargs)
        return {seed: compact_dict(seed_results) for seed, seed_results in results.items()}, store.reused

    first, reused = evaluate()
    assert (
        evaluated == [0, 1]
        and reused == []
        and sorted(path.name for path in kept.iterdir())
        == [
            "seed0.json",
            "seed0.pkl",
            "seed1.json",
            "seed1.pkl",
        ]
    )
    again, reused = evaluate()
    assert evaluated == [0, 1] and reused == [0, 1] and again == first
    (Path(finished[experiment.trial_name(experiment.methods[0].trainings[0], 1)].folder) / MODEL_FILE).write_bytes(b"new")
    changed, reused = evaluate()
    assert evaluated == [0, 1, 1] and reused == [0] and changed[0] == first[0] and changed[1] != first[1]
    evaluate(budgets={"orin": [1.2, 1.5]})
    assert evaluated == [0, 1, 1, 0, 1]
    evaluate(fresh=True)
    assert evaluated == [0, 1, 1, 0, 1, 0, 1]
    (kept / "seed0.pkl").write_bytes(b"not a pickle")
    with pytest.warns(UserWarning, match="kept results of seed 0 .* cannot be read"):
        _, reused = evaluate()
    assert evaluated == [0, 1, 1, 0, 1, 0, 1, 0] and reused == [1]


def test_eval_splits_evaluate_every_seed_once_per_split_on_the_first_splits_budgets(tmp_path, monkeypatch):
    """Each split's evaluation gets env_kwargs merged with the split's; budgets derived in the first split are given
    to the second (checked for feasibility only where derived); the report and the JSON have a table per split."""
    splits = {"seen": {}, "unseen": {"goal_radius": 0.05}}
    path = write_experiment(tmp_path, seeds=[0, 1], env_kwargs={"num_tasks": 4}, eval_splits=splits)
    experiment = load_experiment(path)
    assert experiment.eval_splits == splits
    fake_seed_calibrations(monkeypatch, {0: (1.0, 2.0), 1: (1.5, 2.0)})
    calls = []

    def fake_evaluate(methods, devices, env_id, **kwargs):
        calls.append((kwargs["env_kwargs"], kwargs["budgets"], kwargs["check_feasible"]))
        successes = 2 if kwargs["env_kwargs"].get("goal_radius") is None else 1  # the second split: lower success
        return synthetic_results(0, {1.5: (successes, None, None), 2.0: (2, None, None)}, device=load_device("orin").label)

    monkeypatch.setattr(seed_evaluation, "evaluate_constrained", fake_evaluate)
    monkeypatch.setattr(runner_module, "train_comparison", lambda *args: (experiment, tmp_path / "out", TrialOutcome()))
    (tmp_path / "out").mkdir()
    run = run_comparison(path, tmp_path / "out", verbose=0, command="compare tiny.yml", parallel_evaluation=False)
    derived = {"orin": [1.5, 2.0]}
    assert calls == [
        ({"num_tasks": 4}, derived, True),  # seen: derived from both seeds' calibrations
        ({"num_tasks": 4}, derived, True),
        ({"num_tasks": 4, "goal_radius": 0.05}, derived, False),  # unseen, both seeds on the seen split's budgets
        ({"num_tasks": 4, "goal_radius": 0.05}, derived, False),
    ]
    results = json.loads(run.results.read_text())
    assert "aggregated" not in results and set(results["splits"]) == {"seen", "unseen"}
    assert results["splits"]["unseen"]["env_kwargs"] == {"num_tasks": 4, "goal_radius": 0.05}
    d2nn = {split: next(c for c in results["splits"][split]["aggregated"] if c["method"] == "D2NN") for split in splits}
    assert d2nn["seen"]["success_rates"] == [1.0, 1.0] and d2nn["unseen"]["success_rates"] == [0.5, 0.5]
    report = run.report.read_text()
    assert "## Table: seen (env kwargs {'num_tasks': 4})" in report and "## Table: unseen" in report
    assert "once per split (seen, unseen)" in report
    assert (tmp_path / "out" / "success_vs_budget_orin__simulated__unseen.png").exists()


@pytest.mark.parametrize(
    "flags, parallel, fresh",
    [([], True, False), (["--serial-evaluation"], False, False), (["--fresh-evaluation"], True, True)],
)
def test_compare_cli_evaluates_seeds_in_parallel_unless_asked_not_to(tmp_path, monkeypatch, capsys, flags, parallel, fresh):
    """``compare`` passes ``--serial-evaluation``, ``--fresh-evaluation`` and ``--evaluate-only`` on to
    :func:`run_comparison`."""
    import sb3_modec.compare as compare_package

    calls = []
    report = tmp_path / "report.md"
    report.write_text("the report")

    def fake_run(path, output, **kwargs):
        calls.append(kwargs)
        return SimpleNamespace(report=report, trials=TrialOutcome())

    monkeypatch.setattr(compare_package, "run_comparison", fake_run)
    main(["compare", str(write_experiment(tmp_path)), "--evaluate-only", *flags])
    ((kwargs,),) = [calls]
    assert kwargs["parallel_evaluation"] is parallel and kwargs["fresh_evaluation"] is fresh and kwargs["train"] is False
    assert "the report" in capsys.readouterr().out


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "experiments").glob("*.yml")), ids=lambda path: path.name)
def test_the_shipped_experiment_files_parse(path):
    """Every experiment file of the repository passes the checks a run makes before its first trial."""
    experiment = load_experiment(path)
    assert experiment.name == path.stem and experiment.methods and experiment.seeds

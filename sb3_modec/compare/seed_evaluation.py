"""Evaluation of a comparison's trained models, seed by seed, under the same devices, budgets and start states.

Every seed's models are evaluated by :func:`sb3_modec.evaluation.evaluate_constrained` under the same devices,
budgets, episodes and start states (the experiment's ``eval_seed``), each method calibrated on each device as
``evaluate`` does it.

Derived budgets come from every seed's calibration of the experiment's reference method (``budget_range: all``: of
every adaptive method, spanning their union, as ``evaluate --reference all`` does), measured before any cell runs:
from the largest of the seeds' K = 1 needs to the largest calibrated latency of any seed (:func:`shared_budgets`).
Every seed is evaluated on them, so that all seeds' cells line up, and every seed's reference can run at the lowest.
An experiment with ``eval_splits`` (e.g. seen and unseen goals) evaluates every seed once per split, with the
budgets of the first split, so that the splits' cells line up too.

Where the seeds run:

- **In the driver, one seed after another**, when a device is measured (the host): its passes are timed for real,
  and passes timed side by side on shared cores would measure each other.
- **As parallel Ray tasks, one CPU and one torch thread per seed** (``parallel=True``) when every device is
  simulated: their latencies are modelled, so nothing a seed measures depends on what runs beside it. Each task loads
  its seed's models and evaluates them with the shared budgets. It calibrates its reference again on a fresh device
  of the same seed: a simulated device's calibration is a function of that seed, so the task's equals the one the
  budgets came from, and its cells equal the driver's (a test checks this).

Given a :class:`~sb3_modec.compare.seed_store.SeedStore`, each seed's results are kept as soon as the seed is done,
and a seed whose kept results match (same code, models, budgets and settings) is not evaluated again: an
interrupted evaluation goes on from the seeds it finished.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional

from sb3_modec.compare.experiment import Experiment, slug
from sb3_modec.compare.seed_store import SeedStore, seed_fingerprint
from sb3_modec.compare.trials import MODEL_FILE, TrialSpec, start_ray
from sb3_modec.devices import Device, load_device
from sb3_modec.evaluation.budget_derivation import derive_shared_budgets, warn_if_within_noise
from sb3_modec.evaluation.constrained import calibrate_adaptive, evaluate_constrained, method_envs
from sb3_modec.evaluation.methods import EvaluationMethod, Method
from sb3_modec.evaluation.models import load_methods
from sb3_modec.evaluation.results import Calibration, ConstrainedResults


def load_models(experiment: Experiment, finished: dict[str, TrialSpec], seed: int, output: Path) -> list[EvaluationMethod]:
    """
    The evaluation methods of one seed, each through :func:`~sb3_modec.evaluation.models.load_methods` (the
    ``evaluate`` command's loader): a MoDeC model with the method's selector, a DS-Net / RL-AA model, and for a
    per-condition method (D2NN, DRNet) the directory ``output/models/<method>/seed<seed>/`` of links to that seed's
    per-target models (one :class:`~sb3_modec.evaluation.baseline_methods.PerConditionMethod`; the targets whose
    trial failed are left out, so the cells only they would fit are ``no model``). A method with no finished model
    for the seed is left out.
    """
    methods: list[EvaluationMethod] = []
    for spec in experiment.methods:
        models = {
            training.target: Path(finished[name].folder) / MODEL_FILE
            for training in spec.trainings
            if (name := experiment.trial_name(training, seed)) in finished
        }
        if not models:
            continue
        if not spec.per_condition:
            (loaded,) = load_methods(spec.name, str(models[None]), selectors=[spec.selector])
            methods.append(replace(loaded, name=spec.name) if isinstance(loaded, Method) else loaded)
            continue
        folder = output / "models" / slug(spec.name) / f"seed{seed}"
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        for target, model in models.items():
            (folder / f"target{target}.zip").symlink_to(model.resolve())
        methods += load_methods(spec.name, str(folder))
    return methods


def seed_methods(experiment: Experiment, finished: dict[str, TrialSpec], seed: int, output: Path) -> list[EvaluationMethod]:
    """One seed's methods (:func:`load_models`), the reference first."""
    methods = load_models(experiment, finished, seed, output)
    return sorted(methods, key=lambda method: method.name != experiment.reference)


def has_reference_model(experiment: Experiment, finished: dict[str, TrialSpec], seed: int) -> bool:
    """Whether a trial of the seed's reference method has finished, so that :func:`load_models` would load it."""
    (reference,) = [spec for spec in experiment.methods if spec.name == experiment.reference]
    return any(experiment.trial_name(training, seed) in finished for training in reference.trainings)


def runs_in_parallel(experiment: Experiment, parallel: bool, num_seeds: int) -> bool:
    """Whether :func:`evaluate_seeds` runs the seeds as parallel Ray tasks: asked, several seeds, all devices simulated."""
    return parallel and num_seeds > 1 and all(load_device(spec).simulated for spec in experiment.devices)


def evaluate_seeds(
    experiment: Experiment,
    finished: dict[str, TrialSpec],
    output: Path,
    progress_bar: bool = True,
    env_kwargs: Optional[dict[str, Any]] = None,
    budgets: Optional[dict[str, list[float]]] = None,
    parallel: bool = False,
    address: Optional[str] = None,
    num_cpus: Optional[int] = None,
    store: Optional[SeedStore] = None,
) -> dict[int, ConstrainedResults]:
    """
    Evaluate every seed's models (see the module docstring); seeds whose reference model failed are left out.

    :param experiment: The experiment
    :param finished: The finished trials, by name
    :param output: The comparison's output folder (the per-condition methods' model directories go there)
    :param progress_bar: Show the evaluation's progress (bars in the driver, a line per seed with parallel tasks)
    :param env_kwargs: Kwargs of the evaluation env (default: the experiment's ``env_kwargs``; one split's with
        ``eval_splits``)
    :param budgets: Budgets (ms) by device name, derived for an earlier split (:func:`budgets_by_device`); default:
        the experiment's, or derived from every seed's calibration (:func:`calibrate_references`)
    :param parallel: Run the seeds as parallel Ray tasks when every device is simulated (:func:`runs_in_parallel`)
    :param address: Address of an existing Ray cluster for the parallel tasks (``None``: a local Ray)
    :param num_cpus: CPUs of a local Ray (default: the machine's cores)
    :param store: Where each seed's results are kept as it finishes, and taken from when their fingerprint matches
        (:mod:`sb3_modec.compare.seed_store`; the budgets are derived first, as they are part of it); ``None``: keep
        nothing
    :return: Seed -> its results
    """
    env_kwargs = experiment.env_kwargs if env_kwargs is None else env_kwargs
    derive = budgets is None and experiment.budgets is None
    chosen: Any = experiment.budgets if budgets is None else budgets
    seeds = [seed for seed in experiment.seeds if has_reference_model(experiment, finished, seed)]
    # the driver loads a seed's models to derive the budgets, or to evaluate it; a Ray task loads its seed's own
    methods_by_seed = {seed: seed_methods(experiment, finished, seed, output) for seed in seeds} if derive else {}
    prepared = {}
    if derive and seeds:
        prepared = {seed: calibrate_references(experiment, methods, env_kwargs) for seed, methods in methods_by_seed.items()}
        chosen = shared_budgets(experiment, list(prepared.values()))
    # every seed's reference meets budgets derived from every seed's calibration; another split's, not always
    settings = dict(env_kwargs=env_kwargs, budgets=chosen, check_feasible=experiment.budgets is not None or derive)
    first = next(iter(seeds), None)  # the random-action floor does not depend on the models: once
    fingerprints: dict[int, dict[str, Any]] = {}
    results: dict[int, ConstrainedResults] = {}
    if store is not None:  # each seed's fingerprint once: its models are hashed for the lookup, not again to keep
        fingerprints = {seed: seed_fingerprint(experiment, finished, seed, settings, seed == first) for seed in seeds}
        results = {seed: kept for seed in seeds if (kept := store.load(seed, fingerprints[seed])) is not None}

    def keep(seed: int, seed_results: ConstrainedResults) -> None:
        if store is not None:
            store.save(seed, fingerprints[seed], seed_results)

    todo = [seed for seed in seeds if seed not in results]
    if runs_in_parallel(experiment, parallel, len(todo)):
        results.update(
            _evaluate_in_ray(experiment, finished, output, todo, first, settings, progress_bar, address, num_cpus, keep)
        )
        todo = []
    for seed in todo:
        devices, calibrations = prepared.get(seed, (experiment.devices, None))
        methods = methods_by_seed[seed] if seed in methods_by_seed else seed_methods(experiment, finished, seed, output)
        results[seed] = evaluate_seed(
            experiment,
            methods,
            devices,
            random_reference=seed == first,
            progress_bar=progress_bar,
            calibrations=calibrations,
            **settings,
        )
        keep(seed, results[seed])
    return {seed: results[seed] for seed in seeds}


def evaluate_seed(
    experiment: Experiment,
    methods: list[EvaluationMethod],
    devices: list[Any],
    env_kwargs: dict[str, Any],
    budgets: Any,
    check_feasible: bool,
    random_reference: bool,
    progress_bar: bool,
    calibrations: Optional[dict[str, dict[str, Calibration]]] = None,
) -> ConstrainedResults:
    """One seed's :func:`~sb3_modec.evaluation.evaluate_constrained` with the experiment's settings."""
    return evaluate_constrained(
        methods,
        devices,
        experiment.env,
        budgets=budgets,
        n_episodes=experiment.episodes,
        num_budgets=experiment.num_budgets,
        seed=experiment.eval_seed,
        progress_bar=progress_bar,
        env_kwargs=env_kwargs,
        check_feasible=check_feasible,
        random_reference=random_reference,
        calibrations=calibrations,
    )


def _seed_task(
    experiment: Experiment, finished: dict[str, TrialSpec], seed: int, output: Path, random_reference: bool, settings: dict
) -> ConstrainedResults:
    """A Ray task: load one seed's models and evaluate them on one torch thread, on the experiment's devices."""
    import torch as th

    th.set_num_threads(1)
    methods = seed_methods(experiment, finished, seed, output)
    return evaluate_seed(
        experiment, methods, experiment.devices, random_reference=random_reference, progress_bar=False, **settings
    )


def _evaluate_in_ray(
    experiment: Experiment,
    finished: dict[str, TrialSpec],
    output: Path,
    seeds: list[int],
    first: Optional[int],
    settings: dict[str, Any],
    progress_bar: bool,
    address: Optional[str],
    num_cpus: Optional[int],
    keep: Callable[[int, ConstrainedResults], None],
) -> dict[int, ConstrainedResults]:
    """
    The seeds as parallel Ray tasks, one CPU each (see the module docstring); a line per seed as it finishes, whose
    results are kept then.
    """
    import ray

    start = time.perf_counter()
    start_ray(address, num_cpus, verbose=int(progress_bar))
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_seed_task)
        refs = {task.remote(experiment, finished, seed, output, seed == first, settings): seed for seed in seeds}
        results = {}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            seed = refs[done[0]]
            results[seed] = ray.get(done[0])
            keep(seed, results[seed])
            if progress_bar:
                print(f"seed {seed} evaluated ({len(results)}/{len(seeds)}, {time.perf_counter() - start:.0f} s)", flush=True)
    finally:
        ray.shutdown()
    return {seed: results[seed] for seed in seeds}


def calibrate_references(
    experiment: Experiment, methods: list[EvaluationMethod], env_kwargs: Optional[dict[str, Any]]
) -> tuple[list[Device], dict[str, dict[str, Calibration]]]:
    """
    One seed's calibrations of the methods that derive the budgets (the reference; every adaptive method with
    ``budget_range: all``) on every device, as :func:`~sb3_modec.evaluation.evaluate_constrained` would measure them
    first: the seed's evaluation reuses both the calibrations and the devices (a simulated device's jitter goes on
    from where they left it).

    Why before any cell: budgets derived from one seed's calibration need not fit another seed's. On the host a later
    seed's calibration can come out slower than the first's at every K (the machine's speed moves), and then that
    seed's K = 1 misses every budget. Derived from every seed's (:func:`shared_budgets`), the lowest budget affords
    K = 1 on every seed's calibration, which its evaluation then uses.

    :param experiment: The experiment
    :param methods: The seed's methods
    :param env_kwargs: Kwargs of the evaluation env
    :return: The seed's devices, and device name -> method name -> calibration
    """
    derive = [m for m in methods if m.adaptive and (experiment.budget_range == "all" or m.name == experiment.reference)]
    envs = method_envs(derive, experiment.env, env_kwargs)
    devices = [load_device(spec, seed=experiment.eval_seed) for spec in experiment.devices]
    calibrations = {device.name: calibrate_adaptive(derive, device, envs, seed=experiment.eval_seed) for device in devices}
    return devices, calibrations


def shared_budgets(
    experiment: Experiment, prepared: list[tuple[list[Device], dict[str, dict[str, Calibration]]]]
) -> dict[str, list[float]]:
    """
    Every device's ``num_budgets`` budgets over all seeds' calibrations (:func:`calibrate_references`), by device
    name (:func:`~sb3_modec.evaluation.budget_derivation.derive_shared_budgets`: a seed's calibrations are a group).
    """
    budgets = {}
    for device in prepared[0][0]:
        groups = [list(calibrations[device.name].values()) for _, calibrations in prepared]
        adapters = [[calibration.adapter for calibration in group] for group in groups]
        budgets[device.name] = derive_shared_budgets(adapters, experiment.num_budgets)  # type: ignore[arg-type]
        warn_if_within_noise(budgets[device.name], [c.samples for group in groups for c in group], device.label)
    return budgets


def budgets_by_device(experiment: Experiment, results: ConstrainedResults) -> dict[str, list[float]]:
    """An evaluation's budgets (ms) by device name, as an experiment's ``budgets`` gives them."""
    names = {load_device(spec).label: load_device(spec).name for spec in experiment.devices}
    return {names[label]: values for label, values in results.budgets.items()}

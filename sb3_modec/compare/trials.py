"""Training runs of a comparison as Ray Tune trials: one per (training recipe, seed), a recipe per target of a
per-condition method.

Each trial trains through :func:`sb3_modec.zoo.zoo_train`, the code path of ``train.py``, with the recipe's zoo
config and overrides, one torch thread and one Ray CPU. Its folder ``<output>/trials/<trial name>/`` ends with
``model.zip`` and ``metrics.json``; ``metrics.json`` is written last, so a folder that has it is a finished trial.

- A rerun skips the finished trials (it starts no Ray at all when every trial is finished).
- An interrupted run resumes with Tune's restore (``<output>/ray/<run name>``, the run name fixed by the set of
  trials still to run), so Tune's bookkeeping of the run carries over.
- A failed trial is retried ``max_failures`` times (``FailureConfig``); one that keeps failing is returned in
  :attr:`TrialOutcome.failed` with its error, and the comparison reports it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from sb3_modec.compare.experiment import Experiment, Training

MODEL_FILE = "model.zip"
METRICS_FILE = "metrics.json"


@dataclass(frozen=True)
class TrialSpec:
    """
    One training run.

    :param name: Folder name of the trial
    :param folder: Absolute path of the trial's folder
    :param env: Gymnasium id
    :param n_timesteps: Env steps
    :param seed: Seed of the run
    :param training: The training recipe
    """

    name: str
    folder: str
    env: str
    n_timesteps: int
    seed: int
    training: Training

    @property
    def finished(self) -> bool:
        """Whether the trial's model and metrics are on disk."""
        return (Path(self.folder) / METRICS_FILE).is_file() and (Path(self.folder) / MODEL_FILE).is_file()

    def zoo_arguments(self) -> list[str]:
        """``train.py`` arguments of the run (rl-zoo's ``-params`` values are Python literals)."""
        arguments = [
            "--algo",
            self.training.algo,
            "--env",
            self.env,
            "-conf",
            str(self.training.config),
            "-n",
            str(self.n_timesteps),
            "--seed",
            str(self.seed),
            "--num-threads",
            "1",
            "-f",
            str(Path(self.folder) / "zoo"),
        ]
        if self.training.hyperparams:
            arguments += ["-params", *[f"{key}:{value!r}" for key, value in self.training.hyperparams.items()]]
        return arguments


@dataclass
class TrialOutcome:
    """
    What the training stage left: the finished trials and the ones that failed for good.

    :param finished: Trial name -> spec, for every trial with its model on disk
    :param failed: Trial name -> error text
    :param trained: Names of the trials this invocation trained (the others were already finished)
    :param wall_s: Wall-clock seconds of the training stage
    :param untrained: Names of the unfinished trials this invocation did not train (``compare --evaluate-only``)
    """

    finished: dict[str, TrialSpec] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    trained: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    untrained: list[str] = field(default_factory=list)


def trial_specs(experiment: Experiment, output: Path) -> list[TrialSpec]:
    """
    Every (training recipe, seed) trial of an experiment, with its folder under ``output/trials``, seed by seed (Tune
    starts them in this order, so a run stopped early has whole seeds of every method rather than every seed of
    the first methods).
    """
    specs = [
        TrialSpec(
            name=experiment.trial_name(training, seed),
            folder=str((output / "trials" / experiment.trial_name(training, seed)).resolve()),
            env=experiment.env,
            n_timesteps=experiment.n_timesteps,
            seed=seed,
            training=training,
        )
        for seed in experiment.seeds
        for training in experiment.trainings.values()
    ]
    for spec in specs:
        check_finished(spec)
    return specs


def run_fields(spec: TrialSpec) -> dict[str, Any]:
    """What defines a trial's run, as its ``metrics.json`` records it (JSON values)."""
    fields = {
        "algo": spec.training.algo,
        "env": spec.env,
        "seed": spec.seed,
        "n_timesteps": spec.n_timesteps,
        "hyperparams": spec.training.hyperparams,
    }
    return json.loads(json.dumps(fields, default=str))


def check_finished(spec: TrialSpec) -> None:
    """
    A finished trial is skipped only if its recorded run is the one the experiment asks for: the folder name does
    not hold the env nor the env steps, so another experiment's run in the same ``--output`` raises a ``ValueError``.
    (Entries an older ``metrics.json`` lacks are not compared.)
    """
    if not spec.finished:
        return
    with open(Path(spec.folder) / METRICS_FILE) as file:
        recorded = json.load(file)
    expected = run_fields(spec)
    differ = {key: (recorded[key], value) for key, value in expected.items() if key in recorded and recorded[key] != value}
    if differ:
        text = ", ".join(f"{key} {was!r} (the experiment: {now!r})" for key, (was, now) in differ.items())
        raise ValueError(f"trial folder {spec.folder} holds a finished run with {text}; give another --output")


def run_trial(spec: TrialSpec) -> dict[str, Any]:
    """
    Train one trial (unless finished) and return its metrics.

    :param spec: The trial
    """
    folder = Path(spec.folder)
    if spec.finished:
        with open(folder / METRICS_FILE) as file:
            return json.load(file)
    import torch as th

    from sb3_modec.zoo import zoo_train

    th.set_num_threads(1)
    zoo_folder = folder / "zoo"
    if zoo_folder.exists():  # a half-written earlier attempt: start the run again
        shutil.rmtree(zoo_folder)
    start = time.perf_counter()
    zoo_train(spec.zoo_arguments())
    wall_s = time.perf_counter() - start
    env_name = spec.env.replace("/", "-")
    models = sorted(zoo_folder.glob(f"{spec.training.algo}/*/{env_name}.zip"))
    if len(models) != 1:
        raise RuntimeError(f"trial {spec.name}: expected one trained model under {zoo_folder}, found {models}")
    shutil.copyfile(models[0], folder / MODEL_FILE)
    metrics = {"trial": spec.name, **run_fields(spec), "config": str(spec.training.config), "wall_s": wall_s}
    with open(folder / METRICS_FILE, "w") as file:
        json.dump(metrics, file, indent=2, default=str)
    return metrics


def _tune_trainable(config: dict[str, Any]) -> None:
    """Ray Tune function trainable: train the trial of ``config["trial"]`` and report its metrics."""
    from ray import tune

    metrics = run_trial(config["trial"])
    tune.report({"wall_s": float(metrics["wall_s"]), "finished": 1})


def start_ray(address: Optional[str], num_cpus: Optional[int], verbose: int) -> None:
    """
    Connect to the Ray cluster at ``address``, or start a local Ray with ``num_cpus`` CPUs (default: the machine's).

    :param verbose: 0: the workers' output stays in their logs; 1: it is printed here too
    """
    import ray

    ray.init(
        address=address,
        num_cpus=None if address else (num_cpus or os.cpu_count()),
        include_dashboard=False,
        log_to_driver=verbose > 0,
        ignore_reinit_error=True,
    )


def train_trials(
    specs: list[TrialSpec],
    output: Path,
    address: Optional[str] = None,
    num_cpus: Optional[int] = None,
    max_failures: int = 1,
    verbose: int = 1,
) -> TrialOutcome:
    """
    Train the unfinished trials with Ray Tune (see the module docstring).

    :param specs: Every trial of the experiment
    :param output: The comparison's output folder (Tune's run state goes to ``output/ray``)
    :param address: Address of an existing Ray cluster (``None``: start Ray locally)
    :param num_cpus: CPUs of a local Ray (default: the machine's cores); ignored with ``address``
    :param max_failures: Retries of a failed trial
    :param verbose: Tune's verbosity (0 silent, 1 progress)
    """
    outcome = TrialOutcome(finished={spec.name: spec for spec in specs if spec.finished})
    pending = [spec for spec in specs if not spec.finished]
    if not pending:
        return outcome
    import ray
    from ray import tune

    start = time.perf_counter()
    for spec in pending:
        Path(spec.folder).mkdir(parents=True, exist_ok=True)
    run_name = "train-" + hashlib.sha1(" ".join(sorted(spec.name for spec in pending)).encode()).hexdigest()[:8]
    storage = str((output / "ray").resolve())
    trainable = tune.with_resources(_tune_trainable, {"cpu": 1})
    start_ray(address, num_cpus, verbose)
    try:
        run_path = os.path.join(storage, run_name)
        if tune.Tuner.can_restore(run_path):
            tuner = tune.Tuner.restore(run_path, trainable, resume_unfinished=True, restart_errored=True)
        else:
            tuner = tune.Tuner(
                trainable,
                param_space={"trial": tune.grid_search(pending)},
                tune_config=tune.TuneConfig(num_samples=1),
                run_config=tune.RunConfig(
                    name=run_name,
                    storage_path=storage,
                    failure_config=tune.FailureConfig(max_failures=max_failures),
                    verbose=verbose,
                ),
            )
        grid = tuner.fit()
        for result in grid:
            spec = result.config["trial"]
            if result.error is not None or not spec.finished:
                outcome.failed[spec.name] = f"{type(result.error).__name__}: {result.error}"
    finally:
        ray.shutdown()
    for spec in pending:
        if spec.finished:
            outcome.finished[spec.name] = spec
            outcome.trained.append(spec.name)
        elif spec.name not in outcome.failed:
            outcome.failed[spec.name] = "the trial left no model (see its log under the ray folder)"
    outcome.wall_s = time.perf_counter() - start
    return outcome

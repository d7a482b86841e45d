"""A comparison's per-seed evaluation results, kept on disk as each seed finishes, so that a rerun of ``compare``
(after an interruption, or to re-aggregate) evaluates only the seeds whose results it lacks.

Each evaluated seed leaves ``seed<N>.pkl`` (its :class:`~sb3_modec.evaluation.results.ConstrainedResults`) beside
``seed<N>.json``, the fingerprint of everything its numbers depend on (:func:`seed_fingerprint`): the package's
source, the seed's model files, the env and its kwargs, the devices, the budgets the seeds share, the episodes,
the evaluation seed, the methods and whether the seed runs the random-action floor. A rerun reuses a seed only when
its fingerprint is equal; any difference evaluates it again and replaces the files.

- Why the package's source: a result kept by other code is not what this code would measure.
- Derived budgets on a measured device (the host) differ from run to run, so a rerun evaluates every seed again:
  reused seeds' cells would sit on other budgets than the new seeds'. On simulated devices the budgets, and so the
  fingerprints, repeat.
- A kept result that cannot be read is evaluated again, with a warning (it is this runner's own file, not input).
- ``fresh=True`` (``compare --fresh-evaluation``) evaluates every seed again.

The pickles are written by this runner into its own output folder and read back only from there; do not load an
output folder from an untrusted source (pickle runs code), as with any SB3 model file.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import pickle
import warnings
from pathlib import Path
from typing import Any, Optional

from sb3_modec.compare.experiment import Experiment
from sb3_modec.compare.trials import MODEL_FILE, TrialSpec
from sb3_modec.evaluation.results import ConstrainedResults


@functools.lru_cache(maxsize=1)
def package_source_hash() -> str:
    """SHA-1 over the package's Python sources (path and content of every ``sb3_modec/**/*.py``)."""
    root = Path(__file__).parents[1]
    digest = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def seed_fingerprint(
    experiment: Experiment,
    finished: dict[str, TrialSpec],
    seed: int,
    settings: dict[str, Any],
    random_reference: bool,
) -> dict[str, Any]:
    """
    What one seed's evaluation depends on, as JSON values (see the module docstring).

    :param experiment: The experiment
    :param finished: The finished trials, by name
    :param seed: The seed
    :param settings: The evaluation's env kwargs, shared budgets and feasibility check (``evaluate_seed``'s)
    :param random_reference: Whether the seed's evaluation runs the random-action floor
    """
    models = {
        name: hashlib.sha1((Path(finished[name].folder) / MODEL_FILE).read_bytes()).hexdigest()
        for spec in experiment.methods
        for training in spec.trainings
        if (name := experiment.trial_name(training, seed)) in finished
    }
    fingerprint = {
        "source": package_source_hash(),
        "models": models,
        "env": experiment.env,
        "devices": experiment.devices,
        "episodes": experiment.episodes,
        "num_budgets": experiment.num_budgets,
        "eval_seed": experiment.eval_seed,
        "reference": experiment.reference,
        "budget_range": experiment.budget_range,
        "methods": [dataclasses.asdict(spec) for spec in experiment.methods],
        "settings": settings,
        "random_reference": random_reference,
    }
    return json.loads(json.dumps(fingerprint, default=str))


class SeedStore:
    """
    The per-seed results of one evaluation split, in ``folder`` (see the module docstring).

    :param folder: Where the seeds' files go (created on the first save)
    :param fresh: Reuse nothing: every seed is evaluated again (its files are replaced)
    """

    def __init__(self, folder: Path, fresh: bool = False) -> None:
        self.folder = folder
        self.fresh = fresh
        self.reused: list[int] = []

    def _paths(self, seed: int) -> tuple[Path, Path]:
        return self.folder / f"seed{seed}.pkl", self.folder / f"seed{seed}.json"

    def load(self, seed: int, fingerprint: dict[str, Any]) -> Optional[ConstrainedResults]:
        """The seed's kept results if their fingerprint equals ``fingerprint`` (recorded in :attr:`reused`), else ``None``."""
        results_path, fingerprint_path = self._paths(seed)
        if self.fresh or not results_path.is_file() or not fingerprint_path.is_file():
            return None
        try:
            if json.loads(fingerprint_path.read_text()) != fingerprint:
                return None
            with open(results_path, "rb") as file:
                results = pickle.load(file)
        except (OSError, ValueError, EOFError, pickle.UnpicklingError, AttributeError, ImportError) as error:
            warnings.warn(f"kept results of seed {seed} in {self.folder} cannot be read ({error!r}); evaluating it again")
            return None
        if not isinstance(results, ConstrainedResults):
            warnings.warn(f"{results_path} holds a {type(results).__name__}, not a seed's results; evaluating it again")
            return None
        self.reused.append(seed)
        return results

    def save(self, seed: int, fingerprint: dict[str, Any], results: ConstrainedResults) -> None:
        """Keep one seed's results; the fingerprint is written last, so a half-written pair is never reused."""
        results_path, fingerprint_path = self._paths(seed)
        self.folder.mkdir(parents=True, exist_ok=True)
        fingerprint_path.unlink(missing_ok=True)
        with open(results_path, "wb") as file:
            pickle.dump(results, file)
        fingerprint_path.write_text(json.dumps(fingerprint, indent=1))

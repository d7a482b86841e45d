"""Loading the saved models an evaluation runs: MoDeC and the four baselines, recognised from the zip itself."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_modec.baselines import D2NN, RLAA, DRNet, DSNet
from sb3_modec.evaluation.baseline_methods import BaselineMethod, PerConditionMethod
from sb3_modec.evaluation.methods import METHOD_SUFFIXES, EvaluationMethod, modec_methods
from sb3_modec.modec import MoDeC

#: Algorithm name (``train.py --algo``) -> class, for every model the evaluation runs
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"modec": MoDeC, "dsnet": DSNet, "d2nn": D2NN, "drnet": DRNet, "rlaa": RLAA}
#: The baselines trained for one condition (``target_budget``): a set of models makes one method
PER_CONDITION_ALGORITHMS = ("d2nn", "drnet")


def model_file(path: str) -> Path:
    """The ``.zip`` of ``path`` (the suffix may be left out, as with SB3's ``load``), or a ``ValueError``."""
    file = Path(path)
    if file.is_file():
        return file
    if file.with_name(file.name + ".zip").is_file():
        return file.with_name(file.name + ".zip")
    raise ValueError(f"model file not found: {path}")


def model_algorithm(path: str) -> str:
    """
    The algorithm (a key of :data:`ALGORITHMS`) that saved a model, read from the zip's ``data`` entry without
    unpickling anything: the module of its policy class, which each algorithm's ``MultiInputPolicy`` alias names.

    :param path: The ``.zip`` file
    :return: ``"modec"``, ``"dsnet"``, ``"d2nn"``, ``"drnet"`` or ``"rlaa"``
    """
    file = model_file(path)
    try:
        with zipfile.ZipFile(file) as archive:
            data = json.loads(archive.read("data"))
        module = data["policy_class"]["__module__"]
    except Exception as error:  # not a zip, no data entry, not JSON, no policy class
        raise ValueError(f"{path} is not a saved SB3 model: {type(error).__name__}: {error}") from error
    for name, algorithm in ALGORITHMS.items():
        if algorithm.policy_aliases["MultiInputPolicy"].__module__ == module:
            return name
    raise ValueError(
        f"{path} was saved by an algorithm the evaluation does not know (policy module {module!r}); "
        f"it runs {sorted(ALGORITHMS)}"
    )


def load_model(path: str, algorithms: Optional[Sequence[str]] = None) -> BaseAlgorithm:
    """
    Load a saved MoDeC or baseline model on the CPU, recognising its algorithm (:func:`model_algorithm`), with a
    clear error for a missing, corrupt or foreign file.

    :param path: The ``.zip`` file (the suffix may be left out, as with SB3's ``load``)
    :param algorithms: The algorithms accepted (default: all of :data:`ALGORITHMS`), e.g. ``["modec"]``
    """
    name = model_algorithm(path)
    if algorithms is not None and name not in algorithms:
        raise ValueError(f"{path} is a {name} model; this command takes {list(algorithms)}")
    try:
        return ALGORITHMS[name].load(str(model_file(path)), device="cpu")
    except Exception as error:  # SB3 raises zipfile, pickle, torch or key errors for a bad file
        raise ValueError(f"could not load a {name} model from {path}: {type(error).__name__}: {error}") from error


def load_methods(name: str, path: str, selectors: Sequence[str] = tuple(METHOD_SUFFIXES)) -> list[EvaluationMethod]:
    """
    The evaluation methods of ``--model NAME=PATH``.

    - a MoDeC zip: one method per selector (:func:`~sb3_modec.evaluation.methods.modec_methods`);
    - a DS-Net or RL-AA zip: one :class:`~sb3_modec.evaluation.baseline_methods.BaselineMethod` (the selectors are
      MoDeC's and do not apply);
    - a D2NN or DRNet zip, or a directory of such zips (one per ``target_budget``, every ``*.zip`` directly in
      it): one :class:`~sb3_modec.evaluation.baseline_methods.PerConditionMethod`.

    :param name: The method's name in the tables
    :param path: A ``.zip`` file or a directory of per-condition models
    :param selectors: The selectors of a MoDeC model
    """
    folder = Path(path)
    if folder.is_dir():
        files = sorted(folder.glob("*.zip"))
        if not files:
            raise ValueError(f"model directory {path} holds no .zip models (give one per target_budget)")
        kinds = {str(file): model_algorithm(str(file)) for file in files}
        wrong = {file: kind for file, kind in kinds.items() if kind not in PER_CONDITION_ALGORITHMS}
        if wrong:
            raise ValueError(
                f"model directory {path} must hold per-condition models {PER_CONDITION_ALGORITHMS} only, "
                f"found {sorted(set(wrong.values()))} in {sorted(wrong)}"
            )
        if len(set(kinds.values())) > 1:
            raise ValueError(f"model directory {path} mixes algorithms {sorted(set(kinds.values()))}")
        return [PerConditionMethod(name, [load_model(str(file)).policy for file in files])]  # type: ignore[list-item]
    kind = model_algorithm(path)
    policy = load_model(path).policy
    if kind == "modec":
        return modec_methods(policy, name, selectors)  # type: ignore[return-value,arg-type]
    if kind in PER_CONDITION_ALGORITHMS:
        return [PerConditionMethod(name, [policy])]  # type: ignore[list-item]
    return [BaselineMethod(name, policy)]  # type: ignore[arg-type]

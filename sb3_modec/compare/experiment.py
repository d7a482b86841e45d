"""Experiment files of the comparison runner: what to train (methods x seeds), and how to evaluate it.

An experiment is one YAML mapping (see ``experiments/`` at the top of the repository)::

    env: sb3_modec/ToyReach-v0        # gymnasium id, trained and evaluated on
    n_timesteps: 8000                 # env steps of every training run
    seeds: [0, 1, 2]                  # one training run per (training, seed), and per target of a per-condition method
    devices: [orin, xavier_nx, nano, host:onnx]
    budgets: derived                  # or a list of ms for every device, or {device name: [ms, ...]}
    num_budgets: 5                    # budgets per device when derived
    budget_range: reference           # derived budgets span the reference's calibrated range, or "all": every method's
    episodes: 30                      # evaluation episodes per cell
    eval_seed: 0                      # seed of the evaluation's first reset: the same start states for every model
    reference: MoDeC                  # the method the tables compare against (default: the first one)
    env_kwargs: {}                    # kwargs of the evaluation env (gym.make)
    eval_splits:                      # optional: evaluate every model once per split (kwargs on top of env_kwargs)
      seen: {}                        #   e.g. Meta-World: the goals of training
      unseen: {goal_set: held_out}    #   and the goals held out from them (the paper's seen / unseen, Table 3)
    methods:
      MoDeC:       {algo: modec, config: ../zoo_configs/modec.yml, selector: ms}
      MoDeC-I:     {algo: modec, config: ../zoo_configs/modec.yml, selector: ims}
      MoDeC-O:     {algo: modec, config: ../zoo_configs/modec.yml, hyperparams: {kd_weight: 0.0, ms_rl_weight: 1.0}}
      DS-Net:      {algo: dsnet, config: ../zoo_configs/dsnet.yml}
      RL-AA:       {algo: rlaa, config: ../zoo_configs/rlaa.yml}
      D2NN:        {algo: d2nn, config: ../zoo_configs/d2nn.yml, targets: [5, 16]}
      DRNet:       {algo: drnet, config: ../zoo_configs/drnet.yml, targets: [4, 16]}

Each method names the rl-zoo algorithm (any of :data:`EVALUATED_ALGORITHMS`), its zoo config (a path relative to
the experiment file), hyperparameter overrides (rl-zoo's ``-params``) and, for MoDeC only, the selector it is
evaluated with. A per-condition method (D2NN, DRNet: one model per condition) names its condition grid,
``targets``: the values of its ``target_budget`` hyperparameter, module budgets in 1..N (N: ``num_modules`` of
the BudgetWrapper in the zoo config's entry); it is trained once per (target, seed) and evaluated as one method
whose cells each run the model of the largest target that fits (see
:mod:`sb3_modec.evaluation.baseline_methods`). Methods with the same training (algorithm, config, overrides) share
their training runs: MoDeC and MoDeC-I above are one model per seed, evaluated with two selectors. Every problem
in the file is reported before any training starts.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn, Optional, Union

import yaml

from sb3_modec.common.wrappers import MAX_TIME_BUDGET_MS
from sb3_modec.evaluation.methods import METHOD_SUFFIXES

#: Algorithms whose trained models the constrained evaluation can run
EVALUATED_ALGORITHMS = ("modec", "dsnet", "rlaa", "d2nn", "drnet")
#: The algorithms trained for one condition: a method of one of them names its grid of ``targets``
PER_CONDITION_ALGORITHMS = ("d2nn", "drnet")
#: The hyperparameter of a per-condition algorithm that sets its condition (see ``zoo_configs/d2nn.yml``)
TARGET_HYPERPARAMETER = "target_budget"
EXPERIMENT_KEYS = {
    "env",
    "n_timesteps",
    "seeds",
    "devices",
    "budgets",
    "num_budgets",
    "episodes",
    "eval_seed",
    "reference",
    "budget_range",
    "methods",
    "env_kwargs",
    "report_latency",
    "eval_splits",
}
METHOD_KEYS = {"algo", "config", "hyperparams", "selector", "targets"}
#: Values of ``budget_range``: derived budgets over the reference method's calibrated range, or over the range of
#: every adaptive method (``evaluate --reference all``)
BUDGET_RANGES = ("reference", "all")


@dataclass(frozen=True)
class Training:
    """
    One training recipe: what a trial runs for each seed.

    :param algo: rl-zoo algorithm name
    :param config: Zoo config file (absolute path)
    :param hyperparams: Overrides of the config's entry (rl-zoo's ``-params``)
    """

    algo: str
    config: Path
    hyperparams: dict[str, Any] = field(default_factory=dict)

    @property
    def target(self) -> Optional[int]:
        """The condition (``target_budget``) of a per-condition recipe, ``None`` for a one-model one."""
        target = self.hyperparams.get(TARGET_HYPERPARAMETER)
        return None if target is None or self.algo not in PER_CONDITION_ALGORITHMS else int(target)

    @property
    def key(self) -> str:
        """
        Short stable identifier of the recipe: a hash of the algorithm, the zoo config's *content* (not its path, so
        that checkouts in other folders share the trials) and the overrides.
        """
        config = hashlib.sha1(self.config.read_bytes()).hexdigest()
        text = json.dumps([self.algo, config, self.hyperparams], sort_keys=True, default=str)
        return hashlib.sha1(text.encode()).hexdigest()[:8]


@dataclass(frozen=True)
class MethodSpec:
    """
    A column group of the tables: its training recipes and the selector its models are evaluated with.

    A one-model method (MoDeC, DS-Net, RL-AA) has one recipe; a per-condition method (D2NN, DRNet) one per target
    of its grid, the recipe with ``target_budget`` set to that target.

    :param name: Name shown in the tables
    :param trainings: The training recipes (one, or one per target)
    :param selector: Selector of the evaluation of a MoDeC model (see
        :data:`sb3_modec.evaluation.methods.METHOD_SUFFIXES`)
    """

    name: str
    trainings: tuple[Training, ...]
    selector: str = "ms"

    @property
    def algo(self) -> str:
        return self.trainings[0].algo

    @property
    def per_condition(self) -> bool:
        """Whether the method is a set of per-condition models (D2NN, DRNet)."""
        return self.algo in PER_CONDITION_ALGORITHMS


@dataclass(frozen=True)
class Experiment:
    """
    A parsed, validated experiment file (see the module docstring for the fields).

    :param name: Experiment name (the file's stem)
    """

    name: str
    env: str
    n_timesteps: int
    seeds: list[int]
    devices: list[str]
    methods: list[MethodSpec]
    budgets: Union[list[float], dict[str, list[float]], None] = None
    num_budgets: int = 5
    episodes: int = 30
    eval_seed: int = 0
    reference: str = ""
    budget_range: str = "reference"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    report_latency: bool = False
    eval_splits: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def trainings(self) -> dict[str, Training]:
        """The distinct training recipes, by key, in method order."""
        return {training.key: training for method in self.methods for training in method.trainings}

    def trial_name(self, training: Training, seed: int) -> str:
        """
        Folder name of one training run: the first method using the recipe, its target (per-condition methods), the
        recipe's key, the seed.
        """
        method = next(method for method in self.methods if training in method.trainings)
        target = "" if training.target is None else f"-target{training.target}"
        return f"{slug(method.name)}{target}-{training.key}-seed{seed}"


def slug(name: str) -> str:
    """A method's name as a folder name: lower case, runs of other characters than letters and digits as ``_``."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower() or "method"


def _fail(path: Path, message: str) -> NoReturn:
    raise ValueError(f"experiment {path}: {message}")


def _seeds(path: Path, value: Any) -> list[int]:
    """Check the ``seeds`` entry: distinct integers."""
    if not isinstance(value, list) or not value or not all(isinstance(s, int) and not isinstance(s, bool) for s in value):
        _fail(path, f"seeds must be a non-empty list of integers, got {value!r}")
    if len(set(value)) != len(value):
        _fail(path, f"seeds repeat: {value}")
    return [int(seed) for seed in value]


def _device_names(path: Path, devices: Any) -> list[str]:
    """Check the ``devices`` entry (each one must load) and return the devices' names."""
    from sb3_modec.devices import load_device

    if not isinstance(devices, list) or not devices:
        _fail(path, f"devices must be a non-empty list, got {devices!r}")
    names = []
    for spec in devices:
        try:
            names.append(load_device(spec).name)
        except ValueError as error:
            _fail(path, str(error))
    return names


def _budgets(path: Path, value: Any, device_names: list[str]) -> Union[list[float], dict[str, list[float]], None]:
    """Check the ``budgets`` entry: ``derived`` / missing, a list of ms, or {device name: list of ms}."""
    if value is None or value == "derived":
        return None
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(device_names))
        if unknown:
            _fail(path, f"budgets name devices {unknown}, the experiment's devices are called {device_names}")
        return {str(device): _budget_list(path, budgets, str(device)) for device, budgets in value.items()}
    return _budget_list(path, value, "every device")


def _budget_list(path: Path, value: Any, what: str) -> list[float]:
    if not isinstance(value, list) or not value:
        _fail(path, f"budgets for {what} must be a non-empty list of ms, got {value!r}")
    budgets = []
    for budget in value:
        if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not 0 < budget <= MAX_TIME_BUDGET_MS:
            _fail(path, f"budget {budget!r} for {what} must be a number of ms in (0, {MAX_TIME_BUDGET_MS}]")
        budgets.append(float(budget))
    return budgets


def _env_kwargs(path: Path, value: Any, what: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        _fail(path, f"{what} must be a mapping of gym.make kwargs, got {value!r}")
    return {str(key): item for key, item in value.items()}


def _eval_splits(path: Path, value: Any, env: str, env_kwargs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """
    Check ``eval_splits``: split name -> env kwargs on top of ``env_kwargs``. Each split's env is built once here,
    so that a kwarg the env does not take fails before any training.
    """
    import gymnasium as gym

    if value is None:
        return {}
    if not isinstance(value, dict) or not value:
        _fail(path, f"eval_splits must be a non-empty mapping of split name -> env kwargs, got {value!r}")
    splits = {}
    for name, kwargs in value.items():
        if not isinstance(name, str) or not name.strip():
            _fail(path, f"eval_splits: split names must be non-empty strings, got {name!r}")
        splits[name] = _env_kwargs(path, kwargs, f"eval_splits: split {name!r}")
        try:
            gym.make(env, **{**env_kwargs, **splits[name]}).close()
        except (TypeError, ValueError) as error:
            _fail(path, f"eval_splits: split {name!r}: {env} does not build with {splits[name]}: {error}")
    return splits


def _method(path: Path, name: str, value: Any, known_algorithms: list[str], env: str) -> MethodSpec:
    if not isinstance(value, dict):
        _fail(path, f"method {name!r} must be a mapping with keys {sorted(METHOD_KEYS)}, got {value!r}")
    unknown = sorted(set(value) - METHOD_KEYS)
    if unknown:
        _fail(path, f"method {name!r} has unknown keys {unknown} (known: {sorted(METHOD_KEYS)})")
    algo = value.get("algo")
    if algo not in known_algorithms:
        _fail(path, f"method {name!r}: unknown algorithm {algo!r} (known: {known_algorithms})")
    if algo not in EVALUATED_ALGORITHMS:
        _fail(path, f"method {name!r}: the constrained evaluation cannot run {algo!r} models ({EVALUATED_ALGORITHMS})")
    if "config" not in value:
        _fail(path, f"method {name!r} needs a zoo config file (config: path relative to the experiment file)")
    config = (path.parent / str(value["config"])).resolve()
    if not config.is_file():
        _fail(path, f"method {name!r}: zoo config {config} not found")
    hyperparams = value.get("hyperparams") or {}
    if not isinstance(hyperparams, dict):
        _fail(path, f"method {name!r}: hyperparams must be a mapping, got {hyperparams!r}")
    if "selector" in value and algo != "modec":
        _fail(path, f"method {name!r}: selector applies to modec methods only, not to {algo!r}")
    selector = value.get("selector", "ms")
    if selector not in METHOD_SUFFIXES:
        _fail(path, f"method {name!r}: unknown selector {selector!r} (choose from {list(METHOD_SUFFIXES)})")
    training = Training(str(algo), config, dict(hyperparams))
    if algo not in PER_CONDITION_ALGORITHMS:
        if "targets" in value:
            _fail(path, f"method {name!r}: targets apply to the per-condition algorithms {PER_CONDITION_ALGORITHMS} only")
        return MethodSpec(str(name), (training,), selector)
    if TARGET_HYPERPARAMETER in hyperparams:
        _fail(path, f"method {name!r}: give its conditions as targets: [...], not {TARGET_HYPERPARAMETER} in hyperparams")
    targets = _targets(path, name, value.get("targets"), _num_modules(path, name, config, env, hyperparams))
    trainings = tuple(Training(str(algo), config, {**hyperparams, TARGET_HYPERPARAMETER: target}) for target in targets)
    return MethodSpec(str(name), trainings, selector)


def _targets(path: Path, name: str, value: Any, num_modules: int) -> list[int]:
    """Check a per-condition method's ``targets``: distinct integer module budgets in 1..N."""
    if value is None:
        _fail(path, f"method {name!r} is per-condition: give its condition grid as targets: [K, ...] (K in 1..{num_modules})")
    if not isinstance(value, list) or not value:
        _fail(path, f"method {name!r}: targets must be a non-empty list of module budgets, got {value!r}")
    for target in value:
        if isinstance(target, bool) or not isinstance(target, int) or not 1 <= target <= num_modules:
            _fail(path, f"method {name!r}: target {target!r} must be an integer module budget in 1..{num_modules}")
    if len(set(value)) != len(value):
        _fail(path, f"method {name!r}: targets repeat: {value}")
    return sorted(int(target) for target in value)


def _num_modules(path: Path, name: str, config: Path, env: str, hyperparams: dict[str, Any]) -> int:
    """N, the largest module budget: ``num_modules`` of the BudgetWrapper in the zoo config's entry for ``env``."""
    with open(config) as file:
        entries = yaml.safe_load(file) or {}
    if env not in entries:
        _fail(path, f"method {name!r}: zoo config {config} has no entry for {env}")
    wrappers = hyperparams.get("env_wrapper", entries[env].get("env_wrapper")) or []
    for wrapper in wrappers if isinstance(wrappers, list) else [wrappers]:
        if isinstance(wrapper, dict):
            for class_path, kwargs in wrapper.items():
                if class_path.endswith("BudgetWrapper") and "num_modules" in (kwargs or {}):
                    return int(kwargs["num_modules"])
    _fail(path, f"method {name!r}: the {env} entry of {config} has no BudgetWrapper with num_modules (needed for N)")


def load_experiment(path: Union[str, Path], known_algorithms: Optional[list[str]] = None) -> Experiment:
    """
    Read and validate an experiment file.

    :param path: The YAML file
    :param known_algorithms: rl-zoo algorithm names a method may use (default: the package's, see
        :data:`sb3_modec.zoo.ZOO_ALGORITHMS`)
    :return: The experiment
    """
    import gymnasium as gym

    import sb3_modec.envs  # noqa: F401  (registers the env ids)
    from sb3_modec.zoo import ZOO_ALGORITHMS

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"experiment file not found: {path}")
    with open(path) as file:
        data = yaml.safe_load(file)
    if not isinstance(data, dict):
        _fail(path, "expected a YAML mapping")
    unknown = sorted(set(data) - EXPERIMENT_KEYS)
    if unknown:
        _fail(path, f"unknown keys {unknown} (known: {sorted(EXPERIMENT_KEYS)})")
    for key in ("env", "n_timesteps", "seeds", "devices", "methods"):
        if key not in data:
            _fail(path, f"missing key {key!r}")
    if data["env"] not in gym.registry:
        _fail(path, f"env {data['env']!r} is not a registered gymnasium id")
    for key in ("n_timesteps", "episodes", "num_budgets"):
        if key in data and (isinstance(data[key], bool) or not isinstance(data[key], int) or data[key] < 1):
            _fail(path, f"{key} must be an integer >= 1, got {data[key]!r}")
    seeds = _seeds(path, data["seeds"])
    devices = [str(spec) for spec in data["devices"]] if isinstance(data["devices"], list) else data["devices"]
    device_names = _device_names(path, devices)
    methods_data = data["methods"]
    if not isinstance(methods_data, dict) or not methods_data:
        _fail(path, "methods must be a non-empty mapping of method name -> {algo, config, hyperparams, selector}")
    algorithms = list(ZOO_ALGORITHMS) if known_algorithms is None else known_algorithms
    methods = [_method(path, name, value, algorithms, str(data["env"])) for name, value in methods_data.items()]
    reference = str(data.get("reference", methods[0].name))
    if reference not in {method.name for method in methods}:
        _fail(path, f"reference {reference!r} is not one of the methods {[method.name for method in methods]}")
    budget_range = str(data.get("budget_range", "reference"))
    if budget_range not in BUDGET_RANGES:
        _fail(path, f"budget_range must be one of {list(BUDGET_RANGES)}, got {data['budget_range']!r}")
    budgets = _budgets(path, data.get("budgets"), device_names)
    if "budget_range" in data and budgets is not None:
        _fail(path, "budget_range applies to derived budgets only: remove it or set budgets: derived")
    env_kwargs = _env_kwargs(path, data.get("env_kwargs"), "env_kwargs")
    eval_splits = _eval_splits(path, data.get("eval_splits"), str(data["env"]), env_kwargs)
    return Experiment(
        name=path.stem,
        env=str(data["env"]),
        n_timesteps=int(data["n_timesteps"]),
        seeds=seeds,
        devices=devices,
        methods=methods,
        budgets=budgets,
        num_budgets=int(data.get("num_budgets", 5)),
        episodes=int(data.get("episodes", 30)),
        eval_seed=int(data.get("eval_seed", 0)),
        reference=reference,
        budget_range=budget_range,
        env_kwargs=env_kwargs,
        report_latency=bool(data.get("report_latency", False)),
        eval_splits=eval_splits,
    )

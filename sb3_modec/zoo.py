"""rl-zoo3 integration: register the package's algorithms (``modec``, ...) and their Optuna hyperparameter samplers."""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module
from typing import Any

#: Base architectures (layers x modules per layer) with the same N = 16, so one BudgetWrapper serves all
ARCHITECTURES = {"2x8": (2, 8), "4x4": (4, 4), "8x2": (8, 2)}


def convert_modec_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn sampled (or stored trial) parameters into MoDeC constructor arguments.

    :param sampled_params: Output of :func:`sample_modec_params` (or an Optuna trial's params)
    """
    from rl_zoo3.hyperparams_opt import convert_offpolicy_params

    params = dict(sampled_params)
    num_layers, num_modules = ARCHITECTURES[params.pop("architecture")]
    module_width = params.pop("module_width")
    hyperparams = convert_offpolicy_params(params)
    hyperparams["policy_kwargs"].update(num_layers=num_layers, num_modules=num_modules, module_width=module_width)
    return hyperparams


def sample_modec_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for MoDeC: SAC's search space (rl-zoo's) plus the base architecture and module width.

    :param trial: Optuna trial
    :param n_actions: Action dimension (unused, rl-zoo's signature)
    :param n_envs: Number of envs (unused, rl-zoo's signature)
    :param additional_args: rl-zoo's extra arguments (unused)
    """
    sampled = {
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.0001, 0.03, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 0.002, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 6, 9),
        "train_freq": trial.suggest_int("train_freq", 1, 4),
        "tau": trial.suggest_float("tau", 0.001, 0.08, log=True),
        "net_arch": trial.suggest_categorical("net_arch", ["small", "medium"]),
        "architecture": trial.suggest_categorical("architecture", list(ARCHITECTURES)),
        "module_width": trial.suggest_categorical("module_width", [64, 128, 256]),
    }
    trial.set_user_attr("gamma", 1 - sampled["one_minus_gamma"])
    trial.set_user_attr("batch_size", 2 ** sampled["batch_size_pow"])
    return convert_modec_params(sampled)


#: rl-zoo algorithm name -> "module:ClassName" of the SB3 algorithm class (imported when registered)
ZOO_ALGORITHMS = {
    "modec": "sb3_modec.modec:MoDeC",
    "d2nn": "sb3_modec.baselines.d2nn:D2NN",
    "drnet": "sb3_modec.baselines.drnet:DRNet",
    "dsnet": "sb3_modec.baselines.dsnet:DSNet",
    "rlaa": "sb3_modec.baselines.rlaa:RLAA",
}
#: rl-zoo algorithm name -> (Optuna sampler, converter of sampled or stored trial parameters), for ``-optimize``
ZOO_SAMPLERS: dict[str, tuple[Callable[..., dict[str, Any]], Callable[[dict[str, Any]], dict[str, Any]]]] = {
    "modec": (sample_modec_params, convert_modec_params),
}


def register_in_zoo() -> None:
    """
    Put the package's algorithms into rl-zoo3's algorithm table and Optuna samplers.

    Call it before ``rl_zoo3.train.train()`` or ``rl_zoo3.enjoy.enjoy()`` builds its parser (as ``train.py`` and
    ``enjoy.py`` do): rl-zoo fixes ``--algo``'s choices from its ``ALGOS`` table then. Every entry of
    :data:`ZOO_ALGORITHMS` and :data:`ZOO_SAMPLERS` is registered.
    """
    import rl_zoo3
    import rl_zoo3.enjoy
    import rl_zoo3.exp_manager
    import rl_zoo3.train
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    import sb3_modec.envs  # noqa: F401  (registers the env ids)

    for name, target in ZOO_ALGORITHMS.items():
        module, _, class_name = target.partition(":")
        rl_zoo3.ALGOS[name] = getattr(import_module(module), class_name)
    for module in (rl_zoo3.train, rl_zoo3.exp_manager, rl_zoo3.enjoy):  # each bound the table at its import
        module.ALGOS = rl_zoo3.ALGOS
    for name, (sampler, converter) in ZOO_SAMPLERS.items():
        HYPERPARAMS_SAMPLER[name] = sampler
        HYPERPARAMS_CONVERTER[name] = converter


def zoo_train(argv: list[str]) -> None:
    """
    ``python train.py ARGS``: register the package's algorithms, then run rl-zoo3's ``train()`` on ``argv``.

    The one code path of every training run, from the command line (``train.py``) or from a comparison trial
    (:mod:`sb3_modec.compare`).

    :param argv: rl-zoo3's command-line arguments (without the program name)
    """
    import sys

    from rl_zoo3.train import train

    register_in_zoo()
    saved = sys.argv
    sys.argv = [saved[0] if saved else "train.py", *argv]
    try:
        train()
    finally:
        sys.argv = saved

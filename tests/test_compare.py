"""The comparison runner: a tiny experiment end to end through Ray, a rerun that trains nothing, bad files."""

from pathlib import Path

import pytest
import yaml

pytest.importorskip("ray")

from sb3_modec.compare import load_experiment, run_comparison

ZOO_CONFIG = Path(__file__).parents[1] / "zoo_configs" / "modec.yml"
TINY = {
    "pretrain_steps": 60,
    "joint_steps": 30,
    "distill_steps": 30,
    "learning_starts": 40,
    "policy_kwargs": "dict(module_width=16, routing_width=16, net_arch=[32, 32], ims_arch=[32], ms_arch=[16])",
}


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
            "MoDeC-O": {
                "algo": "modec",
                "config": str(ZOO_CONFIG),
                "hyperparams": {**TINY, "kd_weight": 0.0, "ms_rl_weight": 1.0},
            },
            "random modules": {"algo": "modec", "config": str(ZOO_CONFIG), "hyperparams": TINY, "selector": "random"},
        },
        **changes,
    }
    path = folder / "tiny.yml"
    path.write_text(yaml.safe_dump(experiment))
    return path


def test_tiny_comparison_end_to_end_then_rerun_skips_training(tmp_path):
    path = write_experiment(tmp_path)
    output = tmp_path / "out"
    first = run_comparison(path, output, num_cpus=1, verbose=0)
    # MoDeC and "random modules" share one training recipe: two trials for three methods
    assert sorted(first.trials.trained) == sorted(first.trials.finished) and len(first.trials.finished) == 2
    assert not first.trials.failed
    report = first.report.read_text()
    assert "| Device | Constraint | MoDeC: Success" in report and "orin (simulated)" in report
    results = yaml.safe_load(first.results.read_text())  # JSON is YAML
    assert len(results["aggregated"]) == 2 * 3  # 2 budgets x 3 methods on one device
    assert set(results["per_seed"]) == {"0"}
    assert list(output.glob("success_vs_budget_*.png"))

    second = run_comparison(path, output, num_cpus=1, verbose=0, command="python -m sb3_modec compare tiny.yml")
    assert second.trials.trained == [] and sorted(second.trials.finished) == sorted(first.trials.finished)
    rerun = yaml.safe_load(second.results.read_text())
    assert rerun["aggregated"] == results["aggregated"]
    assert rerun["command"] == "python -m sb3_modec compare tiny.yml"
    assert "Command: `python -m sb3_modec compare tiny.yml`" in second.report.read_text()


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

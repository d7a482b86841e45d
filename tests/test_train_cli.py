"""rl-zoo users: train.py trains (and tunes) MoDeC, enjoy.py replays what train.py trained; both in subprocesses."""

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest

from sb3_modec import MoDeC, make_modec_env

ROOT = Path(__file__).resolve().parents[1]
ENV_ID = "sb3_modec/ToyReach-v0"
#: A tiny actor and a short schedule that still runs all three phases (-params overrides zoo_configs/modec.yml)
TINY = [
    "-params",
    "pretrain_steps:150",
    "joint_steps:80",
    "distill_steps:70",
    "learning_starts:100",
    "policy_kwargs:dict(module_width=16, routing_width=16, net_arch=[32, 32])",
]


def run_script(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / script), "--algo", "modec", "--env", ENV_ID, "--num-threads", "1", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    """The folder of a train.py run of 300 steps (logs/ inside it)."""
    folder = tmp_path_factory.mktemp("zoo")
    result = run_script("train.py", "-n", "300", "-f", "logs", "--seed", "0", "--eval-freq", "-1", *TINY, cwd=folder)
    assert result.returncode == 0, result.stderr[-3000:]
    return folder


def test_train_py_leaves_a_loadable_model(trained_run):
    saved = list((trained_run / "logs" / "modec").glob("sb3_modec-ToyReach-v0_*/sb3_modec-ToyReach-v0.zip"))
    assert len(saved) == 1
    model = MoDeC.load(saved[0])
    assert model.num_timesteps == 300 and model.phase_at(model.num_timesteps) == "done"
    assert (model.pretrain_steps, model.joint_steps, model.distill_steps) == (150, 80, 70)
    obs, _ = make_modec_env(ENV_ID).reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)


def test_enjoy_py_replays_the_trained_model_with_its_success_rate(trained_run):
    result = run_script("enjoy.py", "-f", "logs/", "-n", "200", cwd=trained_run)
    assert result.returncode == 0, result.stderr[-3000:]
    output = result.stdout
    assert "Loading logs/modec/sb3_modec-ToyReach-v0_1/sb3_modec-ToyReach-v0.zip" in output
    assert "no human rendering: replaying with --no-render" in output
    episodes = int(re.search(r"^(\d+) Episodes$", output, re.MULTILINE).group(1))
    success_rate = float(re.search(r"^Success rate: (\d+\.\d+)%$", output, re.MULTILINE).group(1))
    assert 4 <= episodes <= 200  # 200 steps of episodes of at most 50 steps
    assert success_rate in {round(100 * successes / episodes, 2) for successes in range(episodes + 1)}


def test_train_py_optimize_writes_a_study_with_trials(tmp_path):
    storage = tmp_path / "study.log"
    result = run_script(
        "train.py",
        "-n",
        "300",
        "-optimize",
        "--n-trials",
        "1",
        "--n-jobs",
        "1",
        "--sampler",
        "random",
        "--pruner",
        "none",
        "--n-evaluations",
        "1",
        "--eval-episodes",
        "2",
        "-f",
        str(tmp_path / "logs"),
        "--storage",
        str(storage),
        "--study-name",
        "modec-test",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    journal = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage)))
    trials = optuna.load_study(study_name="modec-test", storage=journal).trials
    assert len(trials) == 1
    assert all(trial.state == optuna.trial.TrialState.COMPLETE and trial.value is not None for trial in trials)
    for trial in trials:  # the MoDeC sampler's search space (sb3_modec.zoo), not SAC's alone
        assert {"architecture", "module_width", "learning_rate", "batch_size_pow"} <= set(trial.params)


def test_enjoy_py_loads_the_package_algorithms_with_a_one_transition_buffer(trained_run):
    """rl-zoo's enjoy gives buffer_size=1 only to its own off-policy algorithms; enjoy.py does it for the package's."""
    spec = importlib.util.spec_from_file_location("enjoy_script", ROOT / "enjoy.py")
    assert spec is not None and spec.loader is not None
    enjoy_script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(enjoy_script)
    saved = next((trained_run / "logs" / "modec").glob("sb3_modec-ToyReach-v0_*/sb3_modec-ToyReach-v0.zip"))
    replayed = enjoy_script.replay_only(MoDeC).load(saved)
    assert isinstance(replayed, MoDeC) and replayed.replay_buffer.buffer_size == 1
    assert MoDeC.load(saved).replay_buffer.buffer_size == MoDeC.load(saved).buffer_size > 1  # a plain load keeps its own
    assert enjoy_script.replay_only(MoDeC).load(saved, buffer_size=10).replay_buffer.buffer_size == 10

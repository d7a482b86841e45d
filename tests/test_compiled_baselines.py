"""The baselines on the compiled backend: the same folders as ONNX Runtime's, predict's actions and choices, bad input."""

import json
import time

import numpy as np
import pytest

pytest.importorskip("onnxruntime", reason="needs the [export] extra: pip install -e .[export]")
pytest.importorskip("onnx", reason="needs the [export] extra: pip install -e .[export]")
pytest.importorskip("numba", reason="needs the [jit] extra: pip install -e .[jit]")
pytest.importorskip("scipy", reason="needs the [jit] extra: pip install -e .[jit]")

from budgeted_helpers import SMALL_POLICY
from test_baseline_runtime import D2NN_POLICY, DRNET_POLICY, ENV_ID, HIGH, LOW, env_observations, env_states, scaled_env

from sb3_modec import make_modec_env
from sb3_modec.baselines import D2NN, RLAA, DRNet, DSNet
from sb3_modec.runtime import load_runtime
from sb3_modec.runtime.baseline_export import export_baseline
from sb3_modec.runtime.compiled_baselines import (
    CompiledBudgetedRuntime,
    CompiledD2NNRuntime,
    CompiledDRNetRuntime,
    load_compiled_runtime,
)
from sb3_modec.runtime.manifest import MANIFEST_FILE

#: Each method's model (DS-Net and DRNet with action bounds other than [-1, 1]: the action head unscales) and the
#: compiled runtime its export loads with
CASES = {
    "dsnet": (lambda: DSNet("MultiInputPolicy", scaled_env(), policy_kwargs=SMALL_POLICY, seed=0), CompiledBudgetedRuntime),
    "rlaa": (
        lambda: RLAA("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=SMALL_POLICY, seed=0),
        CompiledBudgetedRuntime,
    ),
    "d2nn": (
        lambda: D2NN("MultiInputPolicy", make_modec_env(ENV_ID), target_budget=8, policy_kwargs=D2NN_POLICY, seed=0),
        CompiledD2NNRuntime,
    ),
    "drnet": (
        lambda: DRNet("MultiInputPolicy", scaled_env(), target_budget=16, policy_kwargs=DRNET_POLICY, seed=0),
        CompiledDRNetRuntime,
    ),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def exported(request, tmp_path_factory):
    """An untrained baseline and its export (a runtime must reproduce predict whatever the weights)."""
    make_model, runtime_class = CASES[request.param]
    model = make_model()
    folder = tmp_path_factory.mktemp("export") / request.param
    export_baseline(model.policy, folder, states=env_states(64), max_templates=0, check=0)
    return request.param, model, folder, runtime_class


def test_compiled_runtime_matches_predict_the_policys_choice_and_the_onnx_backend(exported):
    method, model, folder, runtime_class = exported
    runtime, onnx_runtime = load_compiled_runtime(folder), load_runtime(folder)
    assert type(runtime) is runtime_class
    choices = set()
    for obs in env_observations(64):
        action = runtime.predict(obs)
        np.testing.assert_allclose(action, model.predict(obs, deterministic=True)[0], atol=1e-5)
        np.testing.assert_allclose(action, onnx_runtime.predict(obs), atol=1e-5)
        if method in ("dsnet", "rlaa"):
            choice = runtime.choose(obs["observation"], obs["task"], int(obs["budget"][0]))
            assert choice == model.policy.configuration(obs)
        else:  # D2NN's kept modules, DRNet's edge gates
            choice = runtime.choose(obs["observation"], obs["task"])
            np.testing.assert_array_equal(choice, model.policy.configuration(obs).numpy() > 0.5)
            choice = choice.tobytes()
        choices.add(choice)
    assert len(choices) > 1  # the state or the budget changes what runs
    if method in ("dsnet", "drnet"):
        assert np.all(action >= LOW) and np.all(action <= HIGH)
    assert runtime.misses == 0 and runtime.late_bindings == 0  # nothing to build: every configuration runs at once
    if method in ("dsnet", "rlaa"):  # each configuration's pass is the ONNX backend's graph of it
        obs = env_observations(1)[0]
        for index in range(runtime.num_configurations):
            np.testing.assert_allclose(
                runtime.run_configuration(obs["observation"], obs["task"], index),
                onnx_runtime.run_configuration(obs["observation"], obs["task"], index),
                atol=1e-5,
            )


def test_compiled_runtime_bad_inputs(exported, tmp_path):
    method, _, folder, _ = exported
    runtime = load_compiled_runtime(folder)
    obs = env_observations(1)[0]
    for k in (0, 17):
        with pytest.raises(ValueError, match=r"K must be in 1\.\.16"):
            runtime.act(obs["observation"], obs["task"], k)
    with pytest.raises(ValueError, match="expected one observation"):
        runtime.act(obs["observation"][:-1], obs["task"], 4)
    if method in ("dsnet", "rlaa"):
        with pytest.raises(ValueError, match="configuration index must be in"):
            runtime.run_configuration(obs["observation"], obs["task"], runtime.num_configurations)
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    old = tmp_path / "old"  # an export from before the weights file held what the compiled backend reads
    old.mkdir()
    (old / MANIFEST_FILE).write_text(json.dumps({key: value for key, value in manifest.items() if key != "weights"}))
    with pytest.raises(ValueError, match="export the model again"):
        load_compiled_runtime(old)
    if method in ("dsnet", "d2nn"):  # the weights file without the choice network's layers
        prefix = "gate" if method == "dsnet" else "control"
        weights = {name: entry for name, entry in manifest["weights"].items() if not name.startswith(prefix)}
        (old / MANIFEST_FILE).write_text(json.dumps({**manifest, "weights": weights}))
        (old / "weights.bin").write_bytes((folder / "weights.bin").read_bytes())
        with pytest.raises(ValueError, match=rf"no {prefix}0\.w layers: export the model again"):
            load_compiled_runtime(old)
    with pytest.raises(ValueError, match=r"no manifest\.json"):
        load_compiled_runtime(tmp_path)


def test_dsnet_compiled_latency_follows_the_width(tmp_path):
    """On the compiled backend a DS-Net width costs its products: the narrowest configuration of a wide net runs in
    well under half the widest's time (on ONNX Runtime, their graphs' node dispatch weighs more at this size)."""
    policy_kwargs = dict(actor_arch=[512, 512], net_arch=[32, 32], gate_arch=[16])
    model = DSNet("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=policy_kwargs, seed=0)
    runtime = load_compiled_runtime(export_baseline(model.policy, tmp_path / "wide", check=0).folder)
    obs = env_observations(1)[0]
    timings = {0: [], runtime.num_configurations - 1: []}
    for _ in range(300):
        for index, values in timings.items():
            start = time.perf_counter()
            runtime.run_configuration(obs["observation"], obs["task"], index)
            values.append(time.perf_counter() - start)
    narrowest, widest = (np.median(values) for values in timings.values())
    assert narrowest < 0.5 * widest

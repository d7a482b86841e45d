"""The compiled backend of the deployment runtime: the same actions as predict and as the ONNX Runtime backend, any mask
without a session, latency that follows K."""

import time

import numpy as np
import pytest
import torch as th

pytest.importorskip("numba", reason="needs the [jit] extra: pip install -e .[jit]")
pytest.importorskip("onnx", reason="needs the [export] extra: pip install -e .[export]")

from test_runtime import env_observations, peaked_routing_export, tiny_model

from sb3_modec.runtime import ModularRuntime
from sb3_modec.runtime.compiled import CompiledRuntime
from sb3_modec.runtime.export import check_runtime, export_runtime


@pytest.fixture(scope="module")
def model():
    return tiny_model()


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("compiled") / "export"
    export_runtime(model.policy, folder, num_states=4, max_masks=8, check=0)
    return folder


@pytest.mark.parametrize("selector", ["ms", "ims"])
def test_compiled_runtime_matches_predict(model, exported, selector):
    """pi_ms's (MoDeC) and pi_ims's (MoDeC-I) deployed pass against the policy's predict, over states and every K."""
    runtime = CompiledRuntime(exported)
    assert check_runtime(model.policy, runtime, 48, seed=3, selector=selector) < 1e-5
    assert runtime.misses == 0 and runtime.late_bindings == 0


@pytest.mark.filterwarnings("ignore:.*no session of its count pattern")  # the ONNX backend's masks not exported
def test_every_mask_matches_the_eager_actor_and_the_onnx_backend(model, exported):
    """Random masks of every K (bypassed, partial and full layers), none prepared: the eager sparse pass's action, and
    the ONNX Runtime backend's mask for mask and selection for selection."""
    compiled, onnx_backend = CompiledRuntime(exported), ModularRuntime(exported)
    rng = np.random.default_rng(0)
    actor = model.policy.actor
    for k in range(1, 17):
        obs = env_observations(1, seed=k)[0]
        observation, task = obs["observation"], obs["task"]
        for _ in range(4):
            mask = np.isin(np.arange(16), rng.choice(16, k, replace=False))
            with th.no_grad():
                tensors = {key: th.as_tensor(value).unsqueeze(0) for key, value in obs.items()}
                expected = actor(tensors, deterministic=True, mask=th.as_tensor(mask, dtype=th.float32))[0].numpy()
            np.testing.assert_allclose(compiled.run_actor(observation, task, mask), expected, atol=1e-5)
        np.testing.assert_array_equal(compiled.select(observation, task, k), onnx_backend.select(observation, task, k))
        np.testing.assert_array_equal(
            compiled.select_iterative(observation, task, k), onnx_backend.select_iterative(observation, task, k)
        )
        np.testing.assert_allclose(compiled.act(observation, task, k), onnx_backend.act(observation, task, k), atol=1e-5)
    np.testing.assert_allclose(compiled.full_action(observation, task), onnx_backend.full_action(observation, task), atol=1e-5)


def test_peaked_routing_stays_finite(tmp_path):
    """Peaked routing (:func:`test_runtime.peaked_routing_export`): the compiled pass as torch."""
    observation, mask, expected = peaked_routing_export(tmp_path / "export")
    action = CompiledRuntime(tmp_path / "export").run_actor(observation["observation"], observation["task"], mask)
    np.testing.assert_allclose(action, expected, atol=1e-5)


def test_bad_inputs(exported):
    runtime = CompiledRuntime(exported)
    obs = env_observations(1)[0]
    observation, task = obs["observation"], obs["task"]
    for k in (0, 17):
        with pytest.raises(ValueError, match=r"module budget K must be in 1\.\.16"):
            runtime.act(observation, task, k)
    with pytest.raises(ValueError, match="selects no module"):
        runtime.run_actor(observation, task, np.zeros(16))
    with pytest.raises(ValueError, match="0 or 1"):
        runtime.run_actor(observation, task, np.full(16, 0.5))
    with pytest.raises(ValueError, match="shape"):
        runtime.run_actor(observation, task, np.ones(8))
    with pytest.raises(ValueError, match="expected one observation"):
        runtime.act(observation[:-1], task, 4)


def test_compiled_latency_follows_k(tmp_path):
    """Width 256: the K = N / 4 pass takes well under half the K = N one (ratio of medians in one run, K interleaved;
    the multiply-adds ratio is about 0.26), and K = N / 2 lies between them."""
    model = tiny_model(module_width=256)
    export_runtime(model.policy, tmp_path / "wide", num_states=1, max_masks=1, check=0)
    runtime = CompiledRuntime(tmp_path / "wide")
    rng = np.random.default_rng(0)
    masks = {k: [np.isin(np.arange(16), rng.choice(16, k, replace=False)) for _ in range(4)] for k in (4, 8, 16)}
    obs = env_observations(1)[0]
    timings: dict[int, list[float]] = {k: [] for k in masks}
    for _ in range(60):
        for k in masks:
            for mask in masks[k]:
                start = time.perf_counter()
                runtime.run_actor(obs["observation"], obs["task"], mask)
                timings[k].append(time.perf_counter() - start)
    medians = {k: np.median(values) for k, values in timings.items()}
    assert medians[4] < 0.5 * medians[16]
    assert medians[4] < medians[8] < medians[16]


def test_host_jit_device_times_the_compiled_pass(model):
    """host:jit gives MoDeC's methods the compiled backend's pass (the full net's too), with the eager pass's actions
    (the baselines': tests/test_compiled_baselines.py)."""
    from sb3_modec import make_modec_env
    from sb3_modec.devices import load_device
    from sb3_modec.evaluation.methods import Method, PolicyPass, calibrate_method, make_pass, using_method
    from sb3_modec.evaluation.runtime_pass import RuntimePass, policy_runtime

    device = load_device("host:jit")
    assert device.name == "host-jit" and "numba" in device.description
    for selector in ("ms", "full", "ims", "random"):
        with using_method(Method(selector, model.policy, selector)):
            for obs in env_observations(4):
                tensors, _ = model.policy.obs_to_tensor(obs)
                step = make_pass(model.policy, tensors, device)
                assert isinstance(step, RuntimePass) and isinstance(step.runtime, CompiledRuntime)
                assert device.latency_ms(step.cost, step) > 0
                if selector == "random":
                    assert step.k == int(obs["budget"][0])
                    continue
                eager = PolicyPass(model.policy, tensors)
                eager()
                np.testing.assert_allclose(step.action.numpy(), eager.action.numpy(), atol=1e-5)
    assert policy_runtime(model.policy, backend="compiled") is not policy_runtime(model.policy)  # one per backend
    calibration = calibrate_method(
        Method("MoDeC", model.policy, "ms"), device, make_modec_env("sb3_modec/ToyReach-v0"), samples_per_k=1, min_seconds=0
    )
    assert calibration.device == "host-jit" and [k for k, _ in calibration.samples] == list(range(1, 17))
    with pytest.raises(ValueError, match="backend must be 'onnx' or 'compiled'"):
        policy_runtime(model.policy, backend="tvm")


def test_the_demo_times_every_host_runtime_whose_extras_are_installed(monkeypatch):
    """The demo's host rows: host:jit and host:onnx with every extra; a missing extra drops its rows and says so."""
    import importlib.util

    from sb3_modec import cli

    assert cli.demo_devices() == ("orin,xavier_nx,nano,host:jit,host:onnx", [])
    find_spec = importlib.util.find_spec
    for hidden, hosts in (("numba", "host:onnx"), ("onnxruntime", "host")):
        monkeypatch.setattr(
            importlib.util, "find_spec", lambda name, hidden=hidden: None if name == hidden else find_spec(name)
        )
        devices, missing = cli.demo_devices()
        assert devices == f"orin,xavier_nx,nano,{hosts}"
        assert missing and all("not" in line or "eager" in line for line in missing)
        assert any(hidden in line for line in missing)

"""The deployment runtime: the exported folder, actions equal to predict, latency that follows K, no torch needed."""

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch as th

pytest.importorskip("onnxruntime", reason="needs the [runtime] extra: pip install -e .[runtime]")
pytest.importorskip("onnx", reason="needs the [export] extra: pip install -e .[export]")

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.cli import main
from sb3_modec.runtime import ModularRuntime, mask_key
from sb3_modec.runtime import runtime as runtime_module
from sb3_modec.runtime.export import check_runtime, export_runtime

ENV_ID = "sb3_modec/ToyReach-v0"
REPO = Path(__file__).resolve().parents[1]


def tiny_model(module_width: int = 16, **kwargs) -> MoDeC:
    """Untrained: the runtime must reproduce predict whatever the weights."""
    policy_kwargs = dict(module_width=module_width, routing_width=16, net_arch=[32, 32], **kwargs)
    return MoDeC("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=policy_kwargs, seed=0)


def env_observations(n: int, num_modules: int = 16, seed: int = 0) -> list[dict[str, np.ndarray]]:
    env = make_modec_env(ENV_ID, num_modules=num_modules)
    rng = np.random.default_rng(seed)
    observations = []
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        observations.append({**obs, "budget": np.array([rng.integers(1, num_modules + 1), 0.0], dtype=np.float32)})
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
        if terminated or truncated:
            obs, _ = env.reset()
    return observations


@contextmanager
def no_sessions(runtime: ModularRuntime) -> Iterator[None]:
    """The runtime without its pattern sessions, bindings and record of missed masks inside the block (restored after)."""
    saved = dict(runtime._bindings), dict(runtime._pattern_sessions), set(runtime.missed_masks)
    runtime._bindings.clear()
    runtime._pattern_sessions.clear()
    runtime.missed_masks.clear()
    try:
        yield
    finally:
        runtime._bindings.clear()
        runtime._pattern_sessions.clear()
        runtime.missed_masks.clear()
        runtime._bindings.update(saved[0])
        runtime._pattern_sessions.update(saved[1])
        runtime.missed_masks.update(saved[2])


@pytest.fixture(scope="module")
def model() -> MoDeC:
    return tiny_model()


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("runtime") / "export"
    report = export_runtime(model.policy, folder, num_states=8, check=16)
    assert report.templates == 624 and report.checked == 16  # every count pattern of 4 x 4 modules
    assert report.max_error < 1e-5
    return folder


def test_runtime_matches_predict_over_observations_and_k(model, exported):
    model.policy.set_selector("ms")
    observations = env_observations(96)
    runtime = ModularRuntime(exported)
    masks = [runtime.select(obs["observation"], obs["task"], int(obs["budget"][0])) for obs in observations]
    runtime.prepare(masks[:48])  # half the masks bound, the others bound at their first call or on the generic graph
    for obs, mask in zip(observations, masks, strict=True):
        assert mask.sum() == int(obs["budget"][0])
        expected = model.predict(obs, deterministic=True)[0]
        np.testing.assert_allclose(runtime.predict(obs), expected, atol=1e-5)
    assert runtime.calls == 96 and runtime.misses <= 48
    onnx_selector = ModularRuntime(exported, masks=[], selector="onnx")  # the selector graph picks the same masks
    for obs, mask in zip(observations, masks, strict=True):
        np.testing.assert_array_equal(onnx_selector.select(obs["observation"], obs["task"], int(obs["budget"][0])), mask)
    with pytest.warns(UserWarning, match="no session of its count pattern"):  # no pattern session: generic graph
        bare = ModularRuntime(exported, masks=[])
        np.testing.assert_allclose(
            bare.predict(observations[0]), model.predict(observations[0], deterministic=True)[0], atol=1e-5
        )
    assert bare.misses == 1 and bare.missed_masks == {mask_key(masks[0])}
    assert bare.prepare_missed() == 1 and bare.prepare_missed() == 0  # bound once (between episodes)
    np.testing.assert_allclose(bare.predict(observations[0]), model.predict(observations[0], deterministic=True)[0], atol=1e-5)
    assert bare.misses == 1  # its session ran
    np.testing.assert_allclose(
        runtime.full_action(observations[0]["observation"], observations[0]["task"]),
        model.policy.predict({**observations[0], "budget": np.array([16, 0.0], np.float32)}, deterministic=True)[0],
        atol=1e-5,
    )


def test_an_unprepared_mask_of_a_built_pattern_is_bound_at_its_first_call(model, exported):
    """A mask that was not prepared runs on its pattern's session (bound at its first call), not on the generic graph;
    its action is predict's with that mask, and its second call reuses the binding."""
    runtime = ModularRuntime(exported, masks=[])
    prepared = np.zeros(16, bool)
    prepared[[0, 1, 4, 9]] = True  # counts 2, 1, 1, 0
    other = np.zeros(16, bool)
    other[[2, 3, 7, 10]] = True  # the same counts, other modules and routing indices
    runtime.prepare([prepared])
    assert runtime.patterns == 1 and runtime.prepared == 1
    try:
        for obs in env_observations(4, seed=5):
            model.policy.set_selector("fixed", th.as_tensor(other, dtype=th.float32))
            expected = model.predict(obs, deterministic=True)[0]
            np.testing.assert_allclose(runtime.run_actor(obs["observation"], obs["task"], other), expected, atol=1e-5)
    finally:
        model.policy.set_selector("ms")
    assert runtime.misses == 0 and runtime.late_bindings == 1 and runtime.prepared == 2 and runtime.patterns == 1


def test_iterative_selector_matches_predict_with_ims(model, exported, tmp_path, monkeypatch):
    """MoDeC-I on the runtime: pi_ims's K greedy picks in numpy are the eager selector's, and the action is predict's
    with the "ims" selector; an export without pi_ims's weights says so."""

    from sb3_modec.runtime import export as export_module

    runtime = ModularRuntime(exported)
    model.policy.set_selector("ims")
    try:
        for obs in env_observations(24, seed=3):
            k = int(obs["budget"][0])
            tensors = {key: th.as_tensor(value).unsqueeze(0) for key, value in obs.items()}
            with th.no_grad():
                eager = model.policy.ims_selector.select(tensors["observation"], tensors["task"], th.tensor([k]))[0][0]
            mask = runtime.select_iterative(obs["observation"], obs["task"], k)
            np.testing.assert_array_equal(mask, eager.numpy() > 0.5)
            expected = model.predict(obs, deterministic=True)[0]
            np.testing.assert_allclose(runtime.act_iterative(obs["observation"], obs["task"], k), expected, atol=1e-5)
        assert check_runtime(model.policy, runtime, 8, selector="ims") < 1e-5
    finally:
        model.policy.set_selector("ms")
    with pytest.raises(ValueError, match=r"K must be in 1..16, got 17"):
        runtime.select_iterative(obs["observation"], obs["task"], 17)
    with pytest.raises(ValueError, match="selector must be 'ms' or 'ims'"):
        check_runtime(model.policy, runtime, 1, selector="full")

    def without_ims(policy):  # the layout of an export written before pi_ims was exported
        arrays = original(policy).arrays
        return export_module.WeightLayout({name: array for name, array in arrays.items() if not name.startswith("ims")})

    original = export_module.weight_layout
    monkeypatch.setattr(export_module, "weight_layout", without_ims)
    export_runtime(model.policy, tmp_path / "old", num_states=2, max_masks=1, check=0)
    old = ModularRuntime(tmp_path / "old", masks=[])
    assert old.act(obs["observation"], obs["task"], 2).shape == expected.shape  # pi_ms still runs
    with pytest.raises(ValueError, match="no pi_ims weights"):
        old.act_iterative(obs["observation"], obs["task"], 2)


def test_every_k_and_layer_pattern_matches(model, exported):
    """Bypassed layers, full layers, partial layers: one mask of each K (selected at random), exactly as predict."""
    runtime = ModularRuntime(exported, masks=[])
    rng = np.random.default_rng(1)
    for k in range(1, 17):
        for _ in range(3):
            mask = np.zeros(16)
            mask[rng.choice(16, k, replace=False)] = 1
            runtime.prepare([mask])
            obs = env_observations(1, seed=k)[0]
            model.policy.set_selector("fixed", mask)
            expected = model.predict(obs, deterministic=True)[0]
            np.testing.assert_allclose(runtime.run_actor(obs["observation"], obs["task"], mask), expected, atol=1e-5)
    model.policy.set_selector("ms")
    assert runtime.misses == 0


def test_modelled_operators_are_the_graphs(model, exported):
    """What the simulated devices model is what the runtime runs: for every count pattern, the policy's
    ``PassCost.num_kernels`` of the full-net selector is the number of operators of the pattern's graph."""
    import onnx

    from sb3_modec.runtime.graphs import count_patterns, template_name

    manifest = json.loads((exported / "manifest.json").read_text())
    for counts in count_patterns(4, 4):
        graph = onnx.load(str(exported / manifest["templates"]["".join(map(str, counts))]), load_external_data=False).graph
        assert manifest["templates"]["".join(map(str, counts))] == template_name(counts)
        mask = th.zeros(16)
        for layer, count in enumerate(counts):
            mask[layer * 4 : layer * 4 + count] = 1
        operators = sum(node.op_type != "Identity" for node in graph.node)
        assert operators == model.policy.pass_cost(mask, "full").num_kernels, counts
    # one module per layer reads a single source everywhere: no routing network runs at all
    one_per_layer = onnx.load(str(exported / template_name((1, 1, 1, 1))), load_external_data=False).graph
    assert not {"Softmax", "MatMul"} & {node.op_type for node in one_per_layer.node}


def test_bad_folders_and_inputs(exported, tmp_path):
    with pytest.raises(ValueError, match="not found"):
        ModularRuntime(tmp_path / "nothing")
    with pytest.raises(ValueError, match="no manifest"):
        ModularRuntime(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "something-else", "version": 1}))
    with pytest.raises(ValueError, match="not a MoDeC runtime manifest"):
        ModularRuntime(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable MoDeC runtime manifest"):
        ModularRuntime(tmp_path)
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    for path in exported.iterdir():
        (corrupt / path.name).write_bytes(path.read_bytes())
    weights = (corrupt / "weights.bin").read_bytes()
    (corrupt / "weights.bin").write_bytes(weights[:-4])
    with pytest.raises(ValueError, match="corrupt or foreign"):
        ModularRuntime(corrupt)
    (corrupt / "weights.bin").write_bytes(weights)
    (corrupt / "actor_4444.onnx").unlink()
    with pytest.raises(ValueError, match="missing"):
        ModularRuntime(corrupt)
    runtime = ModularRuntime(exported, masks=[])
    obs = env_observations(1)[0]
    with pytest.raises(ValueError, match=r"K must be in 1\.\.16"):
        runtime.act(obs["observation"], obs["task"], 0)
    for dtype in (float, bool):  # a bool (N,) mask is looked up first, checked when it has no session
        with pytest.raises(ValueError, match="selects no module"):
            runtime.run_actor(obs["observation"], obs["task"], np.zeros(16, dtype))
        with pytest.raises(ValueError, match="shape"):
            runtime.run_actor(obs["observation"], obs["task"], np.ones(8, dtype))
    with pytest.raises(ValueError, match="0 or 1"):
        runtime.run_actor(obs["observation"], obs["task"], np.full(16, 0.5))
    mask = np.arange(16) % 3 == 0
    runtime.prepare([mask])
    expected = runtime.run_actor(obs["observation"], obs["task"], mask)
    for given in (mask.astype(np.float32), mask.tolist()):  # every form of a prepared mask runs its session
        assert np.array_equal(runtime.run_actor(obs["observation"], obs["task"], given), expected)
    assert runtime.misses == 0
    with pytest.raises(ValueError, match="expected one observation"):
        runtime.act(np.zeros(3), obs["task"], 4)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="refusing to overwrite"):
        export_runtime(tiny_model().policy, other, check=0)
    assert (other / "notes.txt").is_file()


BLOCKED_IMPORT = """
import importlib.abc, json, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "gymnasium", "stable_baselines3", "onnx", "rl_zoo3"):
            raise ImportError("blocked on the board: " + name)
        return None
sys.meta_path.insert(0, Block())
import numpy as np
from sb3_modec.runtime import load_runtime
runtime = load_runtime(sys.argv[1])
data = json.load(open(sys.argv[2]))
actions = [runtime.act(np.array(o), np.array(t), k).tolist() for o, t, k in zip(data["obs"], data["task"], data["k"])]
loaded = sorted(name for name in sys.modules if name.split(".")[0] in ("torch", "gymnasium", "stable_baselines3"))
print(json.dumps({"actions": actions, "loaded": loaded}))
"""


def run_on_board(folder: Path, observations: list[dict[str, np.ndarray]], tmp_path: Path) -> tuple[np.ndarray, list]:
    """An export's runtime actions on the observations in a subprocess that cannot import torch, gymnasium, SB3 or
    onnx (a board with numpy and onnxruntime), and the blocked packages it loaded anyway."""
    data = {
        "obs": [obs["observation"].tolist() for obs in observations],
        "task": [obs["task"].tolist() for obs in observations],
        "k": [int(obs["budget"][0]) for obs in observations],
    }
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "inputs.json").write_text(json.dumps(data))
    script = tmp_path / "board.py"
    script.write_text(BLOCKED_IMPORT)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run(
        [sys.executable, "-W", "ignore", str(script), str(folder), str(tmp_path / "inputs.json")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    output = json.loads(result.stdout.strip().splitlines()[-1])
    return np.array(output["actions"]), output["loaded"]


def test_runtime_runs_without_torch_gymnasium_or_sb3(model, exported, tmp_path):
    observations = env_observations(8)
    actions, loaded = run_on_board(exported, observations, tmp_path)
    assert loaded == []
    model.policy.set_selector("ms")
    expected = np.stack([model.predict(obs, deterministic=True)[0] for obs in observations])
    np.testing.assert_allclose(actions, expected, atol=1e-5)


def test_latency_falls_with_k_and_no_first_call_stall(tmp_path, monkeypatch):
    """
    Width 256: the K = N/4 pass is faster than the K = N one (a ratio of medians in one run, K interleaved), and the
    first call of each prepared mask is no stall.

    A stall is a session built, a mask bound or a session first run inside the episode: once ``prepare`` has run,
    no session may be constructed and no mask bound (counted), and the first call of a mask is compared with the
    steady calls that also follow another mask's call (a call repeated on one mask is cache-hot and up to ~4x faster)
    in the rounds right after them. The bound is 5x: a first call finds the mask's weights out of the caches since
    ``prepare`` (a bound of 3x failed once in CI, on a slow stretch of the VM), where a session's build or first run
    costs milliseconds.
    """
    model = tiny_model(module_width=256)
    export_runtime(model.policy, tmp_path / "wide", num_states=1, check=0)
    rng = np.random.default_rng(0)
    masks = {k: [np.isin(np.arange(16), rng.choice(16, k, replace=False)) for _ in range(4)] for k in (4, 16)}
    runtime = ModularRuntime(tmp_path / "wide", masks=[])
    runtime.prepare(masks[4] + masks[16][:1])

    def no_session(*args, **kwargs):
        raise AssertionError("a session was built during the episode")

    monkeypatch.setattr(runtime_module.ort, "InferenceSession", no_session)
    obs = env_observations(1)[0]
    observation, task = obs["observation"], obs["task"]
    first_calls, timings = [], {4: [], 16: []}
    for round_index in range(100):
        for k in (4, 16):
            for mask in masks[k][:1] if k == 16 else masks[k]:
                start = time.perf_counter()
                runtime.run_actor(observation, task, mask)
                elapsed = time.perf_counter() - start
                (first_calls if round_index == 0 and k == 4 else timings[k]).append(elapsed)
    assert runtime.misses == 0 and runtime.late_bindings == 0
    # against the calls right after them (a shared machine's speed drifts over seconds)
    assert np.median(first_calls) < 5.0 * np.median(timings[4][:40])
    assert np.median(timings[4]) < 0.8 * np.median(timings[16])


def test_cli_export(model, tmp_path, capsys):
    model.save(tmp_path / "model.zip")
    main(
        [
            "export",
            "--model",
            str(tmp_path / "model.zip"),
            "--output",
            str(tmp_path / "out"),
            "--env",
            ENV_ID,
            "--states",
            "8",
            "--check",
            "8",
        ]
    )
    printed = capsys.readouterr().out
    assert (tmp_path / "out" / "manifest.json").is_file()
    error = float(printed.split("random observations and K: ")[1].split()[0])
    assert error < 1e-5
    assert check_runtime(model.policy, ModularRuntime(tmp_path / "out"), 8) < 1e-5


def test_host_onnx_device_times_the_runtime_pass(model):
    """host:onnx gives the evaluation the runtime's pass (the full net's too), with the eager pass's actions."""
    from sb3_modec.devices import load_device
    from sb3_modec.evaluation.methods import Method, PolicyPass, calibrate_method, make_pass, using_method
    from sb3_modec.evaluation.runtime_pass import RuntimePass, policy_runtime

    device = load_device("host:onnx")
    observations = env_observations(6)
    for selector in ("ms", "full", "ims", "random"):
        with using_method(Method(selector, model.policy, selector)):
            for obs in observations:
                tensors, _ = model.policy.obs_to_tensor(obs)
                step = make_pass(model.policy, tensors, device)
                assert isinstance(step, RuntimePass) and type(make_pass(model.policy, tensors)) is PolicyPass
                assert device.latency_ms(step.cost, step) > 0
                eager = PolicyPass(model.policy, tensors)
                if selector == "random":  # one of the runtime's pool of random masks, K as asked
                    assert step.k == int(obs["budget"][0])
                    continue
                eager()
                np.testing.assert_allclose(step.action.numpy(), eager.action.numpy(), atol=1e-5)
    runtime = policy_runtime(model.policy)
    assert runtime is policy_runtime(model.policy)  # exported once per policy
    for selector in ("ms", "ims", "random"):  # each step looks the adapter up once (the calibration checks it)
        calibration = calibrate_method(
            Method("MoDeC", model.policy, selector), device, make_modec_env(ENV_ID), samples_per_k=1, min_seconds=0
        )
        assert calibration.device == "host-onnx" and [k for k, _ in calibration.samples] == list(range(1, 17))


def peaked_routing_export(folder: Path) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """
    An export whose routing probabilities fall below float32's range (a logit gap of 200 toward source 0 of every
    target), and a mask of the unlikely sources, which the pass must renormalise over their logits.

    :return: an observation, the mask and torch's (finite) action on them
    """
    model = tiny_model()
    net = model.policy.actor.base_net
    with th.no_grad():
        for head in net.routing_heads:
            head.bias.copy_(200.0 * (th.arange(head.bias.numel()) % net.num_modules == 0).float())
    export_runtime(model.policy, folder, num_states=2, max_masks=1, check=0)
    observation = env_observations(1)[0]
    mask = np.isin(np.arange(16), [1, 6, 11, 14])
    obs_tensor = {key: th.as_tensor(value).unsqueeze(0) for key, value in observation.items()}
    with th.no_grad():
        expected = model.policy.actor(obs_tensor, deterministic=True, mask=th.as_tensor(mask, dtype=th.float32))[0].numpy()
    assert np.isfinite(expected).all()
    return observation, mask, expected


def test_peaked_routing_stays_finite_on_the_generic_and_specialised_graphs(tmp_path):
    """Peaked routing (:func:`peaked_routing_export`): the generic graph and the specialised session as torch."""
    observation, mask, expected = peaked_routing_export(tmp_path / "export")
    with pytest.warns(UserWarning, match="no session of its count pattern"):
        generic = ModularRuntime(tmp_path / "export", masks=[]).run_actor(
            observation["observation"], observation["task"], mask
        )
    specialised = ModularRuntime(tmp_path / "export", masks=[mask]).run_actor(
        observation["observation"], observation["task"], mask
    )
    for action in (generic, specialised):
        np.testing.assert_allclose(action, expected, atol=1e-5)


def test_cells_count_the_steps_on_the_generic_graph(model):
    """A cell on host:onnx reports how many of its steps found no session and ran the generic graph (and the
    report shows it): 0 while the mask has its session, every step of an episode once it has none, and none after
    it (the runtime builds the session between episodes); a simulated cell has no count."""
    from sb3_modec.devices import load_device
    from sb3_modec.evaluation import run_cell
    from sb3_modec.evaluation.methods import Method
    from sb3_modec.evaluation.report import details_table
    from sb3_modec.evaluation.results import ConstrainedResults
    from sb3_modec.evaluation.runtime_pass import policy_runtime

    method, device = Method("MoDeC", model.policy, "ms"), load_device("host:onnx")
    runtime = policy_runtime(model.policy)
    with_sessions = run_cell(method, device, make_modec_env(ENV_ID), 100.0, 1)  # K = N: the full mask's session
    with no_sessions(runtime):
        without_sessions = run_cell(method, device, make_modec_env(ENV_ID), 100.0, 1)
    with no_sessions(runtime):  # the full mask's session is built after the first episode, before the second
        two_episodes = run_cell(method, device, make_modec_env(ENV_ID), 100.0, 2)
        assert runtime.prepared == 1 and runtime.patterns == 1
    simulated = run_cell(method, load_device("orin"), make_modec_env(ENV_ID), 100.0, 1)
    assert with_sessions.generic_steps == 0 and with_sessions.steps > 0
    assert without_sessions.generic_steps == without_sessions.steps > 0
    assert two_episodes.generic_steps == without_sessions.steps < two_episodes.steps  # the first episode's steps only
    assert simulated.generic_steps is None and without_sessions.to_dict()["generic_steps"] == without_sessions.steps
    labels = [without_sessions.device, simulated.device]
    results = ConstrainedResults(
        ["MoDeC"], dict.fromkeys(labels, ""), {label: [100.0] for label in labels}, dict.fromkeys(labels, False),
        [without_sessions, simulated],
    )  # fmt: skip
    assert f"| {without_sessions.steps} |" in details_table(results) and "| - |" in details_table(results)


def test_calibration_builds_a_missing_session_after_the_pass_and_times_it_again(model):
    """A calibration pass that found no session for its mask ran the generic graph: the session is built after the
    timed call (nothing extra runs before a timed pass) and the pass is timed again, so each sample is the pass later
    steps run; so is a pass whose mask was bound at that call (its pattern had a session); a cell's step is not timed
    again."""
    from sb3_modec.devices import Device, load_device
    from sb3_modec.evaluation import run_cell
    from sb3_modec.evaluation.methods import Method, calibrate_method
    from sb3_modec.evaluation.runtime_pass import policy_runtime

    class MissRecorder(Device):
        def __init__(self) -> None:
            super().__init__(name="host-onnx", simulated=False)
            self.inner, self.runs_runtime, self.threads, self.missed, self.late = load_device("host:onnx"), True, 1, [], []

        @property
        def description(self) -> str:
            return self.inner.description

        def latency_ms(self, cost, run_pass):
            before, late = run_pass.runtime.misses, run_pass.runtime.late_bindings
            latency = self.inner.latency_ms(cost, run_pass)
            self.missed.append(run_pass.runtime.misses > before)
            self.late.append(run_pass.runtime.late_bindings > late)
            return latency

    method, device = Method("MoDeC", model.policy, "ms"), MissRecorder()
    runtime = policy_runtime(model.policy)
    with no_sessions(runtime):
        late_before = runtime.late_bindings
        calibration = calibrate_method(method, device, make_modec_env(ENV_ID), samples_per_k=2, min_seconds=0)
        built = runtime.patterns  # a mask of a pattern met before is bound at its first call: no generic pass
        assert built > 0 and sum(device.missed) == built <= runtime.prepared  # one generic pass per pattern met
        late = sum(device.late)  # timed calls that bound a mask of a pattern met before
        retimed = built + late  # a pass on a new session, or on a mask bound at that call
        assert late > 0 and runtime.late_bindings - late_before >= late  # (or in an episode's untimed first pass)
        assert len(device.missed) == 16 * (2 + 2) + retimed  # warmup and sample rounds, plus one retiming each
        assert all(not device.missed[i + 1] for i, missed in enumerate(device.missed) if missed)  # retimed on it
        assert len(calibration.samples) == 32
    with no_sessions(runtime):
        device.missed = []
        cell = run_cell(method, device, make_modec_env(ENV_ID), 100.0, 1)
        assert cell.generic_steps == cell.steps == len(device.missed) and not runtime.patterns


def test_an_episodes_first_pass_runs_once_untimed_on_the_runtime(model):
    """A cell on host:onnx warms the runtime on each episode's first observation (one untimed pass, then the timed
    one), as a controller does before its control clock starts: one extra runtime call per episode, not per step."""
    from sb3_modec.devices import load_device
    from sb3_modec.evaluation import run_cell
    from sb3_modec.evaluation.methods import Method
    from sb3_modec.evaluation.runtime_pass import policy_runtime

    method = Method("MoDeC", model.policy, "ms")
    runtime = policy_runtime(model.policy)
    calls = runtime.calls
    cell = run_cell(method, load_device("host:onnx"), make_modec_env(ENV_ID), 100.0, 2)
    assert cell.steps > 2 and runtime.calls - calls == cell.steps + 2


def test_a_passes_cost_is_counted_after_its_timed_call(model):
    """On the runtime the analytical cost (``RuntimePass.cost``: torch ops) is not counted before the timed call: a
    measuring device never reads it, so it is counted when the step records it; a device that reads it still gets it."""
    from sb3_modec.devices import Device, load_device
    from sb3_modec.evaluation import run_cell
    from sb3_modec.evaluation.methods import Method

    class CostRecorder(Device):
        def __init__(self, read_cost: bool) -> None:
            super().__init__(name="host-onnx", simulated=False)
            self.inner, self.runs_runtime, self.threads = load_device("host:onnx"), True, 1
            self.read_cost, self.counted_before, self.ks = read_cost, [], []

        @property
        def description(self) -> str:
            return self.inner.description

        def latency_ms(self, cost, run_pass):
            self.counted_before.append("cost" in vars(run_pass))  # the cached count, if it ran
            if self.read_cost:
                self.ks.append((cost.k, run_pass.k))
            return self.inner.latency_ms(cost, run_pass)

    method = Method("MoDeC", model.policy, "ms")
    measuring, reading = CostRecorder(read_cost=False), CostRecorder(read_cost=True)
    cell = run_cell(method, measuring, make_modec_env(ENV_ID), 100.0, 2)
    assert len(measuring.counted_before) == cell.steps > 2 and not any(measuring.counted_before)
    assert cell.mean_flops > 0  # counted after the call, for the step's record
    run_cell(method, reading, make_modec_env(ENV_ID), 100.0, 1)
    assert reading.ks and all(k == expected for k, expected in reading.ks)

"""The baselines' deployment runtimes: the exported folders, actions equal to predict, the choice equal to the policy's."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

pytest.importorskip("onnxruntime", reason="needs the [runtime] extra: pip install -e .[runtime]")
pytest.importorskip("onnx", reason="needs the [export] extra: pip install -e .[export]")

import onnx
from budgeted_helpers import SMALL_POLICY
from test_runtime import run_on_board

from sb3_modec import make_modec_env
from sb3_modec.baselines import D2NN, RLAA, DRNet, DSNet
from sb3_modec.cli import main
from sb3_modec.runtime import BudgetedRuntime, D2NNRuntime, DRNetRuntime, ModularRuntime, load_runtime
from sb3_modec.runtime.baseline_export import export_baseline
from sb3_modec.runtime.budgeted import GATE_FILE, configuration_file
from sb3_modec.runtime.d2nn import CONTROL_NODES_FILE
from sb3_modec.runtime.drnet import STEM_FILE, used_edges
from sb3_modec.runtime.drnet_graphs import pattern_key

ENV_ID = "sb3_modec/ToyReach-v0"
#: Action bounds other than [-1, 1]: the graphs' action head rescales and clips
LOW, HIGH = np.array([-2.0, 0.5], np.float32), np.array([3.0, 1.5], np.float32)
D2NN_POLICY = dict(module_width=16, routing_width=16, net_arch=[32, 32])
DRNET_POLICY = dict(node_width=16, gate_width=8, net_arch=[32, 32])


def env_observations(n: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Env states of random-action rollouts, each with a random module budget K in 1..16."""
    env = make_modec_env(ENV_ID)
    rng = np.random.default_rng(seed)
    observations = []
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        observations.append({**obs, "budget": np.array([rng.integers(1, 17), 0.0], dtype=np.float32)})
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
        if terminated or truncated:
            obs, _ = env.reset()
    return observations


@pytest.fixture(scope="module", params=[DSNet, RLAA], ids=["dsnet", "rlaa"])
def budgeted(request, tmp_path_factory):
    """An untrained one-model baseline and its export (the runtime must reproduce predict whatever the weights)."""
    model = request.param("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=SMALL_POLICY, seed=0)
    folder = tmp_path_factory.mktemp("export") / "runtime"
    report = export_baseline(model.policy, folder, check=16)
    assert report.graphs == 1 + model.policy.num_configurations and report.max_error < 1e-5
    return model, folder


def test_budgeted_runtime_matches_predict_and_the_gate(budgeted):
    model, folder = budgeted
    runtime = load_runtime(folder)
    assert isinstance(runtime, BudgetedRuntime) and runtime.num_configurations == model.policy.num_configurations
    errors, chosen = [], set()
    for obs in env_observations(64):
        index = runtime.choose(obs["observation"], obs["task"], int(obs["budget"][0]))
        assert index == model.policy.configuration(obs)
        chosen.add(index)
        errors.append(np.abs(runtime.predict(obs) - model.predict(obs, deterministic=True)[0]).max())
    assert max(errors) < 1e-5
    assert len(chosen) > 1  # the budget changes what runs
    obs = env_observations(1)[0]
    for index in range(runtime.num_configurations):  # each configuration's graph is that configuration's pass
        model.policy.set_selector("fixed", index)
        expected = model.predict(obs, deterministic=True)[0]
        np.testing.assert_allclose(runtime.run_configuration(obs["observation"], obs["task"], index), expected, atol=1e-5)
    model.policy.set_selector("gate")


def test_budgeted_runtime_bad_input(budgeted, tmp_path):
    _, folder = budgeted
    runtime = BudgetedRuntime(folder)
    obs = env_observations(1)[0]
    with pytest.raises(ValueError, match=r"K must be in 1\.\.16"):
        runtime.act(obs["observation"], obs["task"], 17)
    with pytest.raises(ValueError, match="configuration index"):
        runtime.run_configuration(obs["observation"], obs["task"], runtime.num_configurations)
    with pytest.raises(ValueError, match="expected one observation"):
        runtime.act(np.zeros(3), obs["task"], 4)
    with pytest.raises(ValueError, match=r"export of a (dsnet|rlaa) model"):
        ModularRuntime(folder)
    (folder / "gate.onnx").rename(tmp_path / "gate.onnx")
    try:
        with pytest.raises(ValueError, match="missing"):
            BudgetedRuntime(folder)
    finally:
        (tmp_path / "gate.onnx").rename(folder / "gate.onnx")


def scaled_env() -> gym.Env:
    """The toy env with the action bounds :data:`LOW`, :data:`HIGH`."""
    return gym.wrappers.RescaleAction(make_modec_env(ENV_ID), LOW, HIGH)


def test_budgeted_runtime_unscales_into_the_action_bounds(tmp_path):
    """Bounds other than [-1, 1]: the graphs' action head unscales tanh(mean) as SB3's predict does."""
    model = DSNet("MultiInputPolicy", scaled_env(), policy_kwargs=SMALL_POLICY, seed=0)
    runtime = load_runtime(export_baseline(model.policy, tmp_path / "scaled", check=0).folder)
    for obs in env_observations(16):
        action = runtime.predict(obs)
        np.testing.assert_allclose(action, model.predict(obs, deterministic=True)[0], atol=1e-5)
        assert np.all(action >= LOW) and np.all(action <= HIGH)


def graph_operators(path: Path) -> int:
    """Operators of an exported graph, as MoDeC's test counts them: its nodes other than ``Identity``."""
    return sum(node.op_type != "Identity" for node in onnx.load(str(path), load_external_data=False).graph.node)


def test_budgeted_kernels_are_the_graphs_operators(budgeted, tmp_path):
    """
    What the simulated devices model is what the runtime runs: for every configuration, ``num_kernels`` with the
    gate is the operators of ``gate.onnx`` and of the configuration's graph, with a fixed (or the full)
    configuration those of its graph alone; with bounds other than [-1, 1] as well (the action head's rescaling).
    """
    model, folder = budgeted
    scaled = type(model)("MultiInputPolicy", scaled_env(), policy_kwargs=SMALL_POLICY, seed=0)
    scaled_folder = export_baseline(scaled.policy, tmp_path, check=0).folder
    for policy, exported in ((model.policy, folder), (scaled.policy, scaled_folder)):
        gate = graph_operators(exported / GATE_FILE)
        for index in range(policy.num_configurations):
            actor = graph_operators(exported / configuration_file(index))
            assert policy.pass_cost(index, "gate").num_kernels == gate + actor, index
            assert policy.pass_cost(index, "fixed").num_kernels == actor, index
        assert policy.pass_cost(policy.num_configurations - 1, "full").num_kernels == actor


def env_states(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The (states, task one-hots) of :func:`env_observations`, as an export collects configurations on them."""
    observations = env_observations(n)
    return tuple(
        np.stack([np.asarray(obs[key], np.float32).reshape(-1) for obs in observations]) for key in ("observation", "task")
    )


@pytest.fixture(scope="module")
def d2nn(tmp_path_factory):
    """An untrained D2NN (target 8) whose control nodes keep about half of the modules, and its export."""
    model = D2NN("MultiInputPolicy", make_modec_env(ENV_ID), target_budget=8, policy_kwargs=D2NN_POLICY, seed=0)
    folder = tmp_path_factory.mktemp("export") / "d2nn"
    # templates for the listed masks' patterns only (the 624 of 4 x 4 take the export most of its time)
    report = export_baseline(model.policy, folder, states=env_states(64), max_templates=0, check=16)
    assert report.method == "d2nn" and report.max_error < 1e-5
    return model, folder


def test_d2nn_runtime_matches_predict_and_the_control_nodes(d2nn):
    model, folder = d2nn
    runtime = load_runtime(folder)
    assert isinstance(runtime, D2NNRuntime) and runtime.target_budget == 8
    errors, masks = [], set()
    for obs in env_observations(64):
        mask = runtime.choose(obs["observation"], obs["task"])
        np.testing.assert_array_equal(mask, model.policy.configuration(obs).numpy() > 0.5)
        masks.add(mask.tobytes())
        errors.append(np.abs(runtime.predict(obs) - model.predict(obs, deterministic=True)[0]).max())
    assert max(errors) < 1e-5
    assert len(masks) > 1 and runtime.misses == 0  # the masks differ by state; the export saw these states
    with pytest.raises(ValueError, match=r"K must be in 1\.\.16"):
        runtime.act(obs["observation"], obs["task"], 0)


def test_d2nn_runtime_keeps_one_module_when_the_nodes_keep_none(d2nn, tmp_path):
    """Every logit <= 0: the runtime keeps the largest, as the policy does."""
    model, _ = d2nn
    last = model.policy.control_nodes.net[-1]
    saved = last.bias.detach().clone()
    try:
        with th.no_grad():
            last.bias.fill_(-100.0)
        report = export_baseline(model.policy, tmp_path / "none", states=env_states(8), max_templates=0, check=0)
        runtime = load_runtime(report.folder)
        for obs in env_observations(8):
            assert runtime.choose(obs["observation"], obs["task"]).sum() == 1
            np.testing.assert_allclose(runtime.predict(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    finally:
        with th.no_grad():
            last.bias.copy_(saved)


def test_d2nn_kernels_are_the_graphs_operators(d2nn, tmp_path):
    """
    For every mask the export lists for a session: ``num_kernels`` is the operators of ``control_nodes.onnx`` and
    of the mask's template, plus 1, the threshold of the logits that the runtime runs in numpy between the two; with
    bounds other than [-1, 1] as well.
    """
    model, folder = d2nn
    scaled = D2NN("MultiInputPolicy", scaled_env(), target_budget=8, policy_kwargs=D2NN_POLICY, seed=0)
    scaled_folder = export_baseline(scaled.policy, tmp_path, states=env_states(16), max_templates=0, check=0).folder
    for policy, exported in ((model.policy, folder), (scaled.policy, scaled_folder)):
        manifest = json.loads((exported / "manifest.json").read_text())
        control_nodes = graph_operators(exported / CONTROL_NODES_FILE)
        for key in manifest["masks"]:
            mask = th.tensor([float(bit) for bit in key])
            counts = mask.view(policy.actor.num_layers, -1).sum(1).int().tolist()
            actor = graph_operators(exported / manifest["templates"]["".join(map(str, counts))])
            assert policy.pass_cost(mask).num_kernels == control_nodes + actor + 1, key


def test_cli_exports_baseline_zips(tmp_path, capsys):
    """``export`` takes a baseline's zip (a per-condition model's too: one zip, one folder) and checks it."""
    dsnet = DSNet("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=SMALL_POLICY, seed=0)
    drnet = DRNet("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=DRNET_POLICY, seed=0)
    for name, model in (("dsnet", dsnet), ("drnet", drnet)):  # D2NN's export: the fixture's
        model.save(tmp_path / f"{name}.zip")
        output = tmp_path / f"{name}_runtime"
        main(["export", "--model", str(tmp_path / f"{name}.zip"), "--output", str(output), "--env", ENV_ID, "--states", "8"])
        printed = capsys.readouterr().out
        assert f"Exported the {name} model" in printed and float(printed.split("and K: ")[-1].split()[0]) < 1e-5
        runtime = load_runtime(output)
        obs = env_observations(1)[0]
        np.testing.assert_allclose(runtime.predict(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "mine.txt").write_text("mine")
    with pytest.raises(SystemExit):
        main(["export", "--model", str(tmp_path / "drnet.zip"), "--output", str(tmp_path / "notes"), "--check", "0"])
    assert "refusing to overwrite" in capsys.readouterr().err


@pytest.fixture(scope="module")
def drnet(tmp_path_factory):
    """An untrained DRNet (target 16) and its export on env states."""
    model = DRNet("MultiInputPolicy", make_modec_env(ENV_ID), target_budget=16, policy_kwargs=DRNET_POLICY, seed=0)
    folder = tmp_path_factory.mktemp("export") / "drnet"
    report = export_baseline(model.policy, folder, states=env_states(64), check=16)
    assert report.method == "drnet" and report.max_error < 1e-5
    return model, folder


def test_drnet_runtime_matches_predict_and_the_gates(drnet):
    model, folder = drnet
    runtime = load_runtime(folder)
    assert isinstance(runtime, DRNetRuntime) and runtime.target_budget == 16
    errors, paths = [], set()
    for obs in env_observations(64):
        gates = runtime.choose(obs["observation"], obs["task"])
        np.testing.assert_array_equal(gates, model.policy.configuration(obs).numpy() > 0.5)
        paths.add(gates.tobytes())
        errors.append(np.abs(runtime.predict(obs) - model.predict(obs, deterministic=True)[0]).max())
    assert max(errors) < 1e-5
    assert len(paths) > 1 and runtime.misses == 0  # the paths differ by state; the export saw these states
    generic = DRNetRuntime(folder, sessions=[])  # every cell on its generic (dense) graph: the same actions
    with pytest.warns(UserWarning, match="runs the generic cell"):
        for obs in env_observations(8):
            np.testing.assert_allclose(generic.predict(obs), model.predict(obs, deterministic=True)[0], atol=1e-5)
    assert generic.misses == 8 * runtime.num_cells
    assert generic.prepare_missed() == len(generic.missed) > 0  # between episodes: a session per missed cell pattern
    for obs in env_observations(8):  # the same states: every cell pass on its session now
        generic.predict(obs)
    assert generic.misses == 8 * runtime.num_cells
    with pytest.raises(ValueError, match=r"K must be in 1\.\.16"):
        runtime.act(obs["observation"], obs["task"], 17)


def assert_drnet_kernels(policy, folder: Path) -> None:
    """
    On env states, ``num_kernels`` of the gates the runtime computes is the operators of ``stem.onnx`` and of the
    cell templates it ran (no generic cell), plus C: the threshold of each cell's logits, run in numpy between them.
    """
    manifest, runtime, net = json.loads((folder / "manifest.json").read_text()), load_runtime(folder), policy.actor.net
    for obs in env_observations(16):
        gates = runtime.choose(obs["observation"], obs["task"])
        operators = graph_operators(folder / STEM_FILE) + net.num_cells
        for cell, cell_gates in enumerate(gates):
            pattern = pattern_key(used_edges(cell_gates, net.edge_sources, net.edge_targets))
            tail = "head" if cell == net.num_cells - 1 else "gate"
            operators += graph_operators(folder / manifest["templates"][pattern][tail])
        assert policy.pass_cost(th.as_tensor(gates)).num_kernels == operators, gates.astype(int)
    assert runtime.misses == 0


def test_drnet_kernels_are_the_graphs_operators(drnet, tmp_path):
    """
    As :func:`assert_drnet_kernels` on the fixture's export, and on exports whose gates are set by their biases: every
    edge off (each cell the identity), every edge on, and random edges per cell; with bounds other than [-1, 1] too.
    """
    assert_drnet_kernels(drnet[0].policy, drnet[1])
    model = DRNet("MultiInputPolicy", scaled_env(), target_budget=16, policy_kwargs=DRNET_POLICY, seed=0)
    rng = np.random.default_rng(0)
    net = model.policy.actor.net
    settings = [np.full((net.num_cells, net.num_edges), sign) for sign in (-1.0, 1.0)]
    settings += [rng.choice([-1.0, 1.0], (net.num_cells, net.num_edges)) for _ in range(6)]
    for index, signs in enumerate(settings):
        with th.no_grad():
            for cell, gate in enumerate(net.gates):
                gate[-1].bias.copy_(th.as_tensor(100 * signs[cell]))
        report = export_baseline(model.policy, tmp_path / str(index), states=env_states(8), check=0)
        assert_drnet_kernels(model.policy, report.folder)


def assert_runs_on_a_board(model, folder, tmp_path) -> None:
    """On a board (numpy and onnxruntime only), the export runs as ``predict`` does."""
    observations = env_observations(8)
    actions, loaded = run_on_board(folder, observations, tmp_path)
    assert loaded == []
    expected = np.stack([model.predict(obs, deterministic=True)[0] for obs in observations])
    np.testing.assert_allclose(actions, expected, atol=1e-5)


def test_budgeted_runtime_runs_without_torch_gymnasium_or_sb3(budgeted, tmp_path):
    assert_runs_on_a_board(*budgeted, tmp_path)


def test_per_condition_runtimes_run_without_torch_gymnasium_or_sb3(d2nn, drnet, tmp_path):
    assert_runs_on_a_board(*d2nn, tmp_path / "d2nn")
    assert_runs_on_a_board(*drnet, tmp_path / "drnet")

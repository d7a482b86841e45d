"""The baselines in the constrained evaluation: loading, calibration, per-cell model choice, FLOPs, bad input."""

import json
import zipfile

import numpy as np
import pytest
import torch as th
from helpers import count_lookups
from stable_baselines3 import SAC

from sb3_modec import make_modec_env
from sb3_modec.baselines import D2NN, RLAA, DRNet, DSNet
from sb3_modec.cli import main
from sb3_modec.devices import Device, PassCost, load_device
from sb3_modec.evaluation import evaluate_constrained, run_cell
from sb3_modec.evaluation.baseline_methods import BaselineMethod, PerConditionMethod, calibrate_conditions, choose_model
from sb3_modec.evaluation.budget_derivation import derive_budgets
from sb3_modec.evaluation.methods import calibrate_method
from sb3_modec.evaluation.models import load_methods, load_model, model_algorithm
from sb3_modec.evaluation.report import markdown_table

ENV_ID = "sb3_modec/ToyReach-v0"
BUDGETED_POLICY = dict(actor_arch=[128, 128], net_arch=[32, 32], gate_arch=[16])
D2NN_POLICY = dict(module_width=32, routing_width=16, net_arch=[32, 32])
DRNET_POLICY = dict(node_width=32, gate_width=16, net_arch=[32, 32])
SMALL = dict(samples_per_k=2, num_states=4)


def env():
    return make_modec_env(ENV_ID)


class FlopsDevice(Device):
    """Deterministic latency: 1 us per 100 multiply-adds plus 0.1 ms (no jitter: targets are reproducible)."""

    def __init__(self) -> None:
        super().__init__(name="flops", simulated=True)

    @property
    def description(self) -> str:
        return "SIMULATED 0.1 ms + 10 ns per multiply-add"

    def latency_ms(self, cost: PassCost, run_pass) -> float:
        run_pass()
        return 0.1 + 1e-5 * cost.flops


def prefer_costly(model):
    """Bias an untrained gate towards its costliest feasible configuration, so the choice depends on K only."""
    last = model.policy.gate.net[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.arange(last.out_features, dtype=th.float32))
    return model


@pytest.fixture(scope="module")
def one_model_baselines():
    """Untrained DS-Net and RL-AA whose gates pick the costliest configuration K allows (the protocol is under test)."""
    return {
        "DS-Net": prefer_costly(DSNet("MultiInputPolicy", env(), policy_kwargs=BUDGETED_POLICY, seed=0)),
        "RL-AA": prefer_costly(RLAA("MultiInputPolicy", env(), policy_kwargs=BUDGETED_POLICY, seed=0)),
    }


@pytest.fixture(scope="module")
def d2nn_dir(tmp_path_factory):
    """
    A directory of untrained D2NN models for target_budget 8 and 16, whose control nodes keep the last 8 of the 16
    modules (target 8) or all of them (target 16): two conditions with different pass costs.
    """
    folder = tmp_path_factory.mktemp("d2nn")
    for target in (8, 16):
        model = D2NN("MultiInputPolicy", env(), target_budget=target, policy_kwargs=D2NN_POLICY, seed=0)
        last = model.policy.control_nodes.net[-1]
        with th.no_grad():
            last.weight.zero_()
            last.bias.fill_(1.0)
            if target == 8:
                last.bias[:8] = -1.0
        model.save(folder / f"t{target}.zip")
    return folder


@pytest.mark.parametrize("name", ["DS-Net", "RL-AA"])
def test_one_model_baseline_evaluates_on_simulated_and_host(one_model_baselines, name):
    method = BaselineMethod(name, one_model_baselines[name].policy)
    results = evaluate_constrained(
        [method], ["orin", "host"], ENV_ID, n_episodes=1, num_budgets=2, calibration_seconds=0, **SMALL
    )
    assert {cell.device for cell in results.cells} == {"orin (simulated)", "host"}
    for cell in results.cells:
        assert cell.episodes is not None and cell.steps > 0 and cell.mean_flops > 0
    # each calibration timed every K (labelled by the budget given), as MoDeC's does
    assert all(sorted({k for k, _ in c.samples}) == list(range(1, 17)) for c in results.calibrations)
    assert one_model_baselines[name].policy.selector == "gate"  # restored after the cells


@pytest.mark.parametrize("name", ["DS-Net", "RL-AA"])
def test_one_model_baseline_flops_fall_with_the_budget(one_model_baselines, name):
    """On the same start states, the adapter's K for the lowest time budget gives cheaper passes than for a loose one."""
    policy = one_model_baselines[name].policy
    method, device = BaselineMethod(name, policy), load_device("orin")
    calibration = calibrate_method(method, device, env(), samples_per_k=2)
    adapter = calibration.adapter
    low, high = adapter.min_budget_ms, adapter.latency_range_ms[1] * 2
    cells = [run_cell(method, device, env(), budget, 2, adapter=adapter) for budget in (high, low)]
    assert cells[1].mean_flops < cells[0].mean_flops and cells[1].mean_k < cells[0].mean_k


def test_per_condition_directory_picks_the_largest_fitting_model_and_reports_no_model(d2nn_dir, one_model_baselines):
    (method,) = load_methods("D2NN", str(d2nn_dir))
    assert isinstance(method, PerConditionMethod) and list(method.models) == [8, 16]
    device = FlopsDevice()
    targets = {c.target_budget: c.latency_target_ms for c in calibrate_conditions(method, device, env(), **SMALL)}
    assert targets[8] < targets[16]  # the larger condition's passes cost more
    below, between, above = targets[8] * 0.9, (targets[8] + targets[16]) / 2, targets[16] * 1.1
    ds_net = BaselineMethod("DS-Net", one_model_baselines["DS-Net"].policy)  # a method that meets every budget
    results = evaluate_constrained(
        [method, ds_net], [device], ENV_ID, budgets=[below, between, above], n_episodes=1, seed=0, **SMALL
    )
    cells = {cell.budget_ms: cell for cell in results.cells if cell.method == "D2NN"}
    assert cells[below].episodes is None and cells[below].note == "no model"
    assert cells[between].model == "target_budget=8" and cells[above].model == "target_budget=16"
    assert cells[between].mean_flops < cells[above].mean_flops  # the cheaper condition's model ran
    assert "| no model | no model | no model |" in markdown_table(results)
    assert choose_model([c for c in results.calibrations if c.method == "D2NN"], below) is None


def test_cli_evaluates_baselines_and_a_per_condition_directory(d2nn_dir, one_model_baselines, tmp_path, capsys):
    rlaa_path, drnet_path = tmp_path / "rlaa.zip", tmp_path / "drnet.zip"
    one_model_baselines["RL-AA"].save(rlaa_path)
    DRNet("MultiInputPolicy", env(), target_budget=16, policy_kwargs=DRNET_POLICY, seed=0).save(drnet_path)
    output = tmp_path / "eval"
    evaluate = ["evaluate", "--model", f"RL-AA={rlaa_path}", "--model", f"D2NN={d2nn_dir}", "--model", f"DRNet={drnet_path}"]
    arguments = ["--devices", "xavier_nx", "--episodes", "1", "--num-budgets", "2", "--samples-per-k", "2"]
    arguments += ["--num-states", "4", "--output", str(output), "--no-progress", "--reference", "RL-AA"]
    main(evaluate + arguments)
    printed = capsys.readouterr().out
    assert "RL-AA: FLOPs" in printed and "D2NN: Violation" in printed and "DRNet: Success rate" in printed
    data = json.loads((output / "results.json").read_text())
    assert {c["method"] for c in data["cells"]} == {"RL-AA", "D2NN", "DRNet"}
    assert {c["target_budget"] for c in data["calibrations"] if c["method"] == "D2NN"} == {8, 16}


def test_model_algorithm_is_read_from_the_zip(one_model_baselines, d2nn_dir, tmp_path):
    one_model_baselines["DS-Net"].save(tmp_path / "dsnet.zip")
    assert model_algorithm(str(tmp_path / "dsnet.zip")) == "dsnet"
    assert model_algorithm(str(d2nn_dir / "t8")) == "d2nn"  # the suffix may be left out
    assert isinstance(load_model(str(tmp_path / "dsnet.zip")), DSNet)


def test_bad_models_raise_value_errors(one_model_baselines, d2nn_dir, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"holds no \.zip models"):
        load_methods("D2NN", str(empty))
    foreign = tmp_path / "sac.zip"
    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100).save(foreign)
    with pytest.raises(ValueError, match="algorithm the evaluation does not know"):
        load_model(str(foreign))
    corrupt = tmp_path / "corrupt.zip"
    with zipfile.ZipFile(corrupt, "w") as archive:
        archive.writestr("data", "{not json")
    with pytest.raises(ValueError, match="is not a saved SB3 model"):
        load_model(str(corrupt))
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    one_model_baselines["DS-Net"].save(mixed / "dsnet.zip")
    with pytest.raises(ValueError, match="per-condition models"):
        load_methods("D2NN", str(mixed))
    with pytest.raises(ValueError, match="takes \\['modec'\\]"):
        load_model(str(mixed / "dsnet.zip"), algorithms=["modec"])
    twin = tmp_path / "twin"
    twin.mkdir()
    for name in ("a", "b"):
        D2NN("MultiInputPolicy", env(), target_budget=8, policy_kwargs=D2NN_POLICY, seed=0).save(twin / f"{name}.zip")
    with pytest.raises(ValueError, match="share a target_budget"):
        load_methods("D2NN", str(twin))
    with pytest.raises(ValueError, match="takes no device adapter"):
        with load_methods("D2NN", str(d2nn_dir))[0].using(adapter=object()):  # type: ignore[arg-type]
            pass


def test_baseline_pass_runs_the_adapters_k(one_model_baselines):
    """The timed pass converts the time budget with the adapter, and the gate honours that K."""
    policy = one_model_baselines["DS-Net"].policy
    method, device = BaselineMethod("DS-Net", policy), load_device("orin")
    adapter = calibrate_method(method, device, env(), samples_per_k=2).adapter
    observation = env().reset(seed=0)[0]
    observation["budget"] = np.array([16.0, adapter.min_budget_ms], dtype=np.float32)
    with method.using(adapter, on_infeasible="min_k"):
        step = method.step_pass(observation, device)
    assert step.k == adapter.predict_k(adapter.min_budget_ms, on_infeasible="min_k")
    step()
    assert step.action is not None and step.action.shape == (1, 2)
    assert step.cost.k <= step.k


def test_budgets_derived_over_every_adaptive_method(one_model_baselines):
    device = FlopsDevice()
    adapters = [
        calibrate_method(BaselineMethod(n, m.policy), device, env(), samples_per_k=2).adapter
        for n, m in one_model_baselines.items()
    ]
    budgets = derive_budgets(adapters, 3)
    assert budgets[0] == pytest.approx(min(a.min_budget_ms for a in adapters), abs=1e-3)
    assert budgets[-1] == pytest.approx(max(a.latency_range_ms[1] for a in adapters), abs=1e-3)
    with pytest.raises(ValueError, match="is not one of the adaptive methods"):
        evaluate_constrained(
            [BaselineMethod("DS-Net", one_model_baselines["DS-Net"].policy)],
            [device],
            ENV_ID,
            reference="MoDeC",
            n_episodes=1,
            **SMALL,
        )


def runtime_device(spec: str) -> Device:
    """host:onnx or host:jit, skipped where its extras are not installed."""
    pytest.importorskip("onnxruntime", reason="needs the [export] extra")
    pytest.importorskip("onnx", reason="needs the [export] extra")
    if spec == "host:jit":
        pytest.importorskip("numba", reason="needs the [jit] extra")
        pytest.importorskip("scipy", reason="needs the [jit] extra")
    return load_device(spec)


@pytest.mark.parametrize("spec", ["host:onnx", "host:jit"])
@pytest.mark.parametrize("name", ["DS-Net", "RL-AA"])
def test_one_model_baseline_evaluates_on_the_deployment_runtime(one_model_baselines, name, spec):
    """host:onnx and host:jit time the baseline's runtime pass (gate and chosen configuration) on their backend, with
    the eager pass's choice, cost and action; its calibration and cells run as on any device (no time is asserted:
    the machine is shared)."""
    device = runtime_device(spec)
    from sb3_modec.evaluation.runtime_pass import BaselineRuntimePass

    policy = one_model_baselines[name].policy
    method = BaselineMethod(name, policy)
    observation = env().reset(seed=0)[0]
    with method.using():
        for k in (1, 8, 16):
            budgeted = {**observation, "budget": np.array([k, 0.0], dtype=np.float32)}
            step, eager = method.step_pass(budgeted, device), method.step_pass(budgeted)
            assert isinstance(step, BaselineRuntimePass) and step.configuration == eager.configuration
            assert type(step.runtime).__name__.startswith("Compiled") == (spec == "host:jit")  # the device's backend
            assert step.cost == eager.cost and device.latency_ms(step.cost, step) > 0
            eager()
            np.testing.assert_allclose(step.action.numpy(), eager.action.numpy(), atol=1e-5)
    results = evaluate_constrained([method], [device], ENV_ID, n_episodes=1, num_budgets=2, calibration_seconds=0, **SMALL)
    assert {cell.device for cell in results.cells} == {device.name}
    assert all(cell.steps > 0 and cell.mean_flops > 0 for cell in results.cells)
    assert all(sorted({k for k, _ in c.samples}) == list(range(1, 17)) for c in results.calibrations)


def test_baseline_runtime_step_chooses_its_k_before_the_timed_call(one_model_baselines):
    """The adapter's K is chosen when the step is built, not inside the timed call (as MoDeC's steps do), on the
    runtime and on the eager pass: the calibration times passes without an adapter, and a lookup inside the call made
    every evaluation step slower than the calibrated passes (docs/results/comparison_toy.md, host rows)."""
    pytest.importorskip("onnxruntime", reason="needs the [export] extra")
    pytest.importorskip("onnx", reason="needs the [export] extra")
    method, device = BaselineMethod("RL-AA", one_model_baselines["RL-AA"].policy), load_device("host:onnx")
    adapter = calibrate_method(method, device, env(), samples_per_k=2, min_seconds=0).adapter
    budget = float(adapter.latency_range_ms[1])
    expected = adapter.predict_k(np.float32(budget), on_infeasible="min_k")
    lookups = count_lookups(adapter)
    observation = {**env().reset(seed=0)[0], "budget": np.array([16, budget], dtype=np.float32)}
    with method.using(adapter, on_infeasible="min_k"):
        step, eager = method.step_pass(observation, device), method.step_pass(observation)
        assert len(lookups) == 2 and step.k == eager.k == expected
        step(), step(), eager(), eager()
    assert len(lookups) == 2 and step.action is not None and eager.action is not None


@pytest.fixture(scope="module")
def drnet_dir(tmp_path_factory):
    """A directory of untrained DRNet models for target_budget 8 and 16."""
    folder = tmp_path_factory.mktemp("drnet")
    for target in (8, 16):
        DRNet("MultiInputPolicy", env(), target_budget=target, policy_kwargs=DRNET_POLICY, seed=0).save(folder / f"t{target}")
    return folder


@pytest.mark.parametrize("spec", ["host:onnx", "host:jit"])
@pytest.mark.parametrize("name", ["D2NN", "DRNet"])
def test_per_condition_directory_evaluates_on_the_deployment_runtime(name, spec, d2nn_dir, drnet_dir, one_model_baselines):
    """A per-condition method's models on host:onnx and host:jit: each calibrated on its runtime's passes (with the
    eager pass's choice, cost and action), each cell run or reported as no model (no time is asserted: the machine is
    shared)."""
    device = runtime_device(spec)
    from sb3_modec.evaluation.runtime_pass import BaselineRuntimePass

    (method,) = load_methods(name, str(d2nn_dir if name == "D2NN" else drnet_dir))
    observation = env().reset(seed=0)[0]
    for target in method.models:
        with method.condition(target):
            step, eager = method.step_pass(observation, device), method.step_pass(observation)
            assert isinstance(step, BaselineRuntimePass) and th.equal(step.configuration, eager.configuration)
            assert type(step.runtime).__name__.startswith("Compiled") == (spec == "host:jit")  # the device's backend
            assert step.cost == eager.cost
            step(), eager()
            np.testing.assert_allclose(step.action.numpy(), eager.action.numpy(), atol=1e-5)
    calibrations = calibrate_conditions(method, device, env(), **SMALL)
    assert [c.target_budget for c in calibrations] == [8, 16] and all(c.latency_target_ms > 0 for c in calibrations)
    ds_net = BaselineMethod("DS-Net", one_model_baselines["DS-Net"].policy)  # gives the cells' budgets
    results = evaluate_constrained(
        [method, ds_net], [device], ENV_ID, n_episodes=1, num_budgets=2, calibration_seconds=0, **SMALL
    )
    cells = [cell for cell in results.cells if cell.method == name]
    assert len(cells) == 2 and all(cell.note == "no model" or cell.steps > 0 for cell in cells)

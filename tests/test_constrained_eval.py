import json
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import count_lookups

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.cli import main
from sb3_modec.devices import Device, PassCost, load_device
from sb3_modec.devices.calibration import fit_device_adapter
from sb3_modec.envs import ToyReachEnv
from sb3_modec.evaluation import Method, evaluate_constrained, modec_methods, run_cell
from sb3_modec.evaluation.budget_derivation import derive_budgets, derive_shared_budgets, warn_if_within_noise
from sb3_modec.evaluation.episodes import random_policy_episodes
from sb3_modec.evaluation.methods import EVAL_PENALTY, EVAL_SAMPLES_PER_K, PolicyPass, calibrate_method
from sb3_modec.evaluation.report import markdown_table, random_policy_line, write_report

ENV_ID = "sb3_modec/ToyReach-v0"


class ScriptedDevice(Device):
    """Latencies from a repeating script (one per step), whatever the pass; runs the pass like every device."""

    def __init__(self, script: list[float]) -> None:
        super().__init__(name="scripted", simulated=True)
        self.script = script
        self.calls = 0

    @property
    def description(self) -> str:
        return f"SIMULATED scripted latencies {self.script}"

    def latency_ms(self, cost: PassCost, run_pass) -> float:
        run_pass()
        latency = self.script[self.calls % len(self.script)]
        self.calls += 1
        return latency


class LinearDevice(Device):
    """Latency (1 + 0.02 K) ms times a seeded lognormal jitter (sigma 0.05), like the toy model on a simulated board."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__(name="linear", simulated=True)
        self.rng = np.random.default_rng(seed)

    @property
    def description(self) -> str:
        return "SIMULATED linear latency model"

    def latency_ms(self, cost: PassCost, run_pass) -> float:
        run_pass()
        return (1.0 + 0.02 * cost.k) * math.exp(0.05 * self.rng.standard_normal())


class KernelDevice(Device):
    """Deterministic latency: 10 us per operator launch of the pass."""

    def __init__(self) -> None:
        super().__init__(name="kernels", simulated=True)

    @property
    def description(self) -> str:
        return "SIMULATED 10 us per kernel"

    def latency_ms(self, cost: PassCost, run_pass) -> float:
        run_pass()
        return 0.01 * cost.num_kernels


class ActionRecorder(gym.Wrapper):
    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []
        self.first_steps: list[int] = []

    def reset(self, **kwargs):
        self.first_steps.append(len(self.actions))
        return self.env.reset(**kwargs)

    def step(self, action):
        self.actions.append(np.array(action))
        return self.env.step(action)


@pytest.fixture(scope="module")
def model(tiny_model) -> MoDeC:
    """An untrained tiny model: the protocol, not learning, is under test."""
    return tiny_model


def no_op() -> None:
    return None


def test_violations_and_previous_action_reuse_counted_exactly(model):
    recorder = ActionRecorder(ToyReachEnv(max_episode_steps=7))
    env = make_modec_env(recorder, num_modules=16)
    script = [3.0, 1.0, 1.0, 3.0, 3.0, 1.0, 1.5]  # budget 2 ms: steps 0, 3 and 4 of each cycle overrun
    device = ScriptedDevice(script)
    outputs = []
    original_call = PolicyPass.__call__

    def recording_call(self):
        action = original_call(self)
        outputs.append(np.clip(self.policy.unscale_action(action.numpy()), -1, 1)[0])
        return action

    PolicyPass.__call__ = recording_call
    try:
        cell = run_cell(Method("full", model.policy, "full"), device, env, budget_ms=2.0, n_episodes=3, seed=0)
    finally:
        PolicyPass.__call__ = original_call
    steps = len(recorder.actions)
    violated = [script[i % len(script)] > 2.0 for i in range(steps)]
    assert cell.steps == steps == device.calls == len(outputs)
    assert cell.violations == sum(violated) and cell.violation_rate == pytest.approx(sum(violated) / steps)
    first_steps = set(recorder.first_steps[:3])
    for i, action in enumerate(recorder.actions):
        if not violated[i]:
            expected = outputs[i]
        elif i in first_steps:
            expected = np.zeros(2)  # no previous action at an episode's first step
        else:
            expected = recorder.actions[i - 1]
        np.testing.assert_array_equal(action, expected)
    assert any(violated[i] and i in first_steps for i in range(steps))  # the zero-action case is exercised
    assert cell.mean_k == 16 and cell.mean_flops == model.policy.pass_cost(th.ones(16), "full").flops
    assert cell.mean_latency_ms == pytest.approx(np.mean([script[i % len(script)] for i in range(steps)]))


class SlowLinearDevice(LinearDevice):
    """:class:`LinearDevice` at half its speed (a model timed while the machine was slower)."""

    def latency_ms(self, cost: PassCost, run_pass) -> float:
        return 2 * super().latency_ms(cost, run_pass)


def test_shared_budgets_afford_k1_on_every_groups_calibration():
    """Budgets shared by several calibrations (a comparison's seeds) start where the slowest one affords K = 1, unlike
    the union's range (budget_range: all), whose lowest budget only the fastest one meets."""
    factory = lambda k: (PassCost(k=k, flops=1000 * k, num_kernels=10, param_bytes=100), no_op)  # noqa: E731
    fast, _ = fit_device_adapter(LinearDevice(0), factory, 16, EVAL_SAMPLES_PER_K, penalty=EVAL_PENALTY)
    slow, _ = fit_device_adapter(SlowLinearDevice(1), factory, 16, EVAL_SAMPLES_PER_K, penalty=EVAL_PENALTY)
    assert slow.min_budget_ms > fast.latency_range_ms[1]  # the slow calibration's K = 1 is above every fast budget
    shared = derive_shared_budgets([[fast], [slow]], 3)
    assert not fast.below_minimum(shared).any() and not slow.below_minimum(shared).any()
    assert shared[0] == pytest.approx(slow.min_budget_ms, abs=1e-3) and shared[-1] == derive_budgets(slow, 3)[-1]
    assert derive_shared_budgets([[fast]], 3) == derive_budgets(fast, 3)
    union = derive_budgets([fast, slow], 3)
    assert union[0] == derive_budgets(fast, 3)[0] and slow.below_minimum(union[0])
    with pytest.raises(ValueError, match="number of budgets"):
        derive_shared_budgets([[fast]], 0)


def test_adapter_violation_rate_on_held_out_samples():
    """With the evaluation's calibration (99th percentile, measured margin), held-out steps overrun at most 1%."""
    factory = lambda k: (PassCost(k=k, flops=1000 * k, num_kernels=10, param_bytes=100), no_op)  # noqa: E731
    for seed in range(3):
        adapter, samples = fit_device_adapter(LinearDevice(seed), factory, 16, EVAL_SAMPLES_PER_K, penalty=EVAL_PENALTY)
        assert len(samples) == 16 * EVAL_SAMPLES_PER_K
        held_out = LinearDevice(100 + seed)
        budgets = derive_budgets(adapter)
        ks = [adapter.predict_k(budget) for budget in budgets]
        rates = []
        for budget, k in zip(budgets, ks, strict=True):
            latencies = [held_out.latency_ms(factory(k)[0], no_op) for _ in range(1000)]
            rates.append(np.mean(np.array(latencies) > budget))
        assert np.mean(rates) <= 0.01 and max(rates) <= 0.02, (seed, rates)
        assert ks == sorted(ks) and ks[-1] > ks[0]  # more budget, more modules
        # without the margin (targets at the median) the adapter reaches for more modules and overruns more often
        plain, _ = fit_device_adapter(
            LinearDevice(seed), factory, 16, EVAL_SAMPLES_PER_K, penalty=EVAL_PENALTY, safety_margin=0.0
        )
        assert plain.predict_k(budgets[-1]) >= ks[-1] and plain.min_budget_ms < adapter.min_budget_ms
        plain_rates = []
        for budget in budgets:
            k = plain.predict_k(budget)
            plain_rates.append(np.mean([held_out.latency_ms(factory(k)[0], no_op) > budget for _ in range(1000)]))
        assert np.mean(plain_rates) > 5 * max(np.mean(rates), 0.002), (plain_rates, rates)


def test_policy_takes_k_from_time_budget(model):
    policy = model.policy
    factory = lambda k: (PassCost(k=k, flops=1000 * k, num_kernels=10, param_bytes=100), no_op)  # noqa: E731
    adapter, _ = fit_device_adapter(LinearDevice(0), factory, 16, EVAL_SAMPLES_PER_K, penalty=EVAL_PENALTY)
    env = make_modec_env(ENV_ID, module_budget=16)
    policy.set_selector("random")
    try:
        policy.set_device_adapter(adapter)
        for budget in np.linspace(adapter.min_budget_ms, adapter.latency_range_ms[1], 4):
            env.set_budget(module_budget=16, time_budget_ms=float(budget))
            obs, _ = env.reset(seed=0)
            mask = policy.select_mask(policy.obs_to_tensor(obs)[0])
            assert int(mask.sum()) == adapter.predict_k(obs["budget"][1])
            model.predict(obs, deterministic=True)  # predict takes the budget from the observation
        env.set_budget(module_budget=5, time_budget_ms=None)  # no time budget: K from the observation
        assert int(policy.select_mask(policy.obs_to_tensor(env.reset(seed=0)[0])[0]).sum()) == 5
        env.set_budget(module_budget=16, time_budget_ms=adapter.min_budget_ms / 2)
        obs, _ = env.reset(seed=0)
        with pytest.raises(ValueError, match=r"below the .* ms that K=1 needs"):
            model.predict(obs)
        policy.set_device_adapter(adapter, on_infeasible="min_k")
        assert int(policy.select_mask(policy.obs_to_tensor(obs)[0]).sum()) == 1
    finally:
        policy.set_device_adapter(None)
        policy.set_selector("ms")
    small = MoDeC("MultiInputPolicy", make_modec_env(ENV_ID, num_modules=8), policy_kwargs=dict(num_modules=2, module_width=8))
    with pytest.raises(ValueError, match="fitted for N=16 modules, the policy has N=8"):
        small.policy.set_device_adapter(adapter)


def test_eager_pass_chooses_its_k_before_the_timed_call(model):
    """The eager pass, like the runtime's, takes the adapter's K when it is built: its timed call sees ``[K, 0]`` and
    looks nothing up (the calibration's passes, which fit the adapter, run without one)."""
    policy = model.policy
    factory = lambda k: (PassCost(k=k, flops=1000 * k, num_kernels=10, param_bytes=100), no_op)  # noqa: E731
    adapter, _ = fit_device_adapter(LinearDevice(0), factory, 16, EVAL_SAMPLES_PER_K, penalty=EVAL_PENALTY)
    budget = float(np.mean(adapter.latency_range_ms))
    expected = adapter.predict_k(np.float32(budget))
    lookups = count_lookups(adapter)
    env = make_modec_env(ENV_ID, module_budget=16)
    env.set_budget(module_budget=16, time_budget_ms=budget)
    obs = policy.obs_to_tensor(env.reset(seed=0)[0])[0]
    try:
        policy.set_device_adapter(adapter)
        step = PolicyPass(policy, obs)
        assert len(lookups) == 1 and int(step.mask.sum()) == expected
        step(), step()
        assert len(lookups) == 1 and step.obs["budget"][0, 1] == 0
    finally:
        policy.set_device_adapter(None)


def test_budget_below_minimum(model):
    methods = modec_methods(model.policy, selectors=["ms", "full"])
    kwargs = dict(env_id=ENV_ID, n_episodes=1, samples_per_k=2, env_kwargs=dict(max_episode_steps=5))
    with pytest.raises(ValueError, match="no K can meet it, K=1 needs at least"):
        evaluate_constrained(methods, ["orin"], budgets=[0.1, 5.0], **kwargs)
    # budgets fixed from another model's calibration (the comparison's later seeds): reported, not refused
    unchecked = evaluate_constrained(methods, ["orin"], budgets=[0.1, 5.0], check_feasible=False, **kwargs)
    assert not unchecked.cell("orin (simulated)", 0.1, "MoDeC").feasible
    assert unchecked.cell("orin (simulated)", 5.0, "MoDeC").feasible
    for quantile in (0.0, 1.0):
        with pytest.raises(ValueError, match=r"quantile must be in \(0, 1\)"):
            evaluate_constrained(methods, ["orin"], budgets=[5.0], quantile=quantile, **kwargs)
    results = evaluate_constrained(methods, ["orin"], budgets=[0.1, 5.0], on_infeasible="min_k", **kwargs)
    low = results.cell("orin (simulated)", 0.1, "MoDeC")
    assert not low.feasible and low.violations == low.steps > 0 and low.mean_k == 1
    assert results.cell("orin (simulated)", 0.1, "MoDeC (full net)").violation_rate == 1.0  # over budget by latency
    assert results.cell("orin (simulated)", 5.0, "MoDeC").violations == 0
    # a budget only some methods can meet: the others get an empty ("-") cell
    methods = modec_methods(model.policy, selectors=["random", "ims"])
    results = evaluate_constrained(methods, [KernelDevice()], **kwargs)
    minima = {c.method: c.adapter.min_budget_ms for c in results.calibrations}
    cheap, dear = sorted(minima, key=minima.get)
    assert minima[cheap] < minima[dear]
    budget = round((minima[cheap] + minima[dear]) / 2, 4)
    results = evaluate_constrained(methods, [KernelDevice()], budgets=[budget], **kwargs)
    assert results.cell("kernels (simulated)", budget, cheap).episodes is not None
    skipped = results.cell("kernels (simulated)", budget, dear)
    assert skipped.episodes is None and not skipped.feasible and skipped.to_dict()["success_rate"] is None
    assert "| - | - | - |" in markdown_table(results)


def test_random_modules_cells_do_not_depend_on_what_drew_from_torchs_rng_before(model):
    """Calibrations and cells seed torch's draws (the random selector's masks come from its global RNG): the same
    seed gives the same numbers whatever drew from that RNG before, and the caller's RNG state is left as it was."""
    method = Method("random", model.policy, "random")
    env = make_modec_env(ENV_ID, max_episode_steps=20)
    obs = model.policy.obs_to_tensor(env.reset(seed=0)[0])[0]
    obs["budget"][0, 0] = 4
    masks = []
    with method.using():
        for torch_seed in (1, 2):
            th.manual_seed(torch_seed)
            masks.append(method.policy.select_mask(obs))
    assert not th.equal(*masks)  # unseeded, the masks follow the global RNG
    runs = []
    for torch_seed in (1, 2):
        th.manual_seed(torch_seed)
        state = th.get_rng_state()
        calibration = calibrate_method(method, LinearDevice(0), env, seed=0)
        budget = float(np.mean([calibration.adapter.min_budget_ms, calibration.adapter.latency_range_ms[1]]))
        cell = run_cell(method, LinearDevice(0), env, budget, 4, seed=0, adapter=calibration.adapter)
        assert th.equal(th.get_rng_state(), state)
        assert 1 < cell.mean_k < 16
        runs.append((calibration.samples, cell.episodes.returns.tolist(), cell.mean_latency_ms))
    assert runs[0] == runs[1]


def test_ci_half_width_shrinks_with_episodes(model):
    env = make_modec_env(ToyReachEnv(goal_radius=0.8, max_episode_steps=10), num_modules=16)
    method = Method("full", model.policy, "full")
    cells = [run_cell(method, ScriptedDevice([1.0]), env, 2.0, n, seed=0) for n in (4, 16, 64)]
    rates = [cell.episodes.success_rate for cell in cells]
    assert all(0 < rate < 1 for rate in rates), rates
    widths = [cell.episodes.success_ci95 for cell in cells]
    assert widths[0] > widths[1] > widths[2]


def test_table_json_csv_and_plots_cover_every_cell(model, tmp_path):
    methods = modec_methods(model.policy, selectors=["ms", "random", "full"])
    results = evaluate_constrained(
        methods,
        ["orin", KernelDevice()],
        ENV_ID,
        {"kernels": [1.0, 2.0]},
        n_episodes=2,
        num_budgets=3,
        samples_per_k=2,
        env_kwargs=dict(max_episode_steps=5),
    )
    assert results.budgets["orin (simulated)"] == derive_budgets(results.calibrations[0].adapter, 3)
    assert results.derived_budgets == {"orin (simulated)": True, "kernels (simulated)": False}
    paths = write_report(results, tmp_path / "report", command="python -m sb3_modec evaluate ...")
    data = json.loads(paths["json"].read_text())
    assert len(data["cells"]) == (3 + 2) * 3 == len(results.cells)
    assert {(c["device"], c["budget_ms"], c["method"]) for c in data["cells"]} == {
        (device, budget, method.name) for device, bs in results.budgets.items() for budget in bs for method in methods
    }
    assert len(data["calibrations"]) == 2 * 2 and all(len(c["samples"]) == 32 for c in data["calibrations"])
    assert len(paths["csv"].read_text().strip().splitlines()) == 1 + 15
    table = markdown_table(results)
    assert table.count("\n") == 1 + 5 and "| orin (simulated) |" in table and "| kernels (simulated) |" in table
    assert all(f"| {budget:.4g} ms |" in table for budgets in results.budgets.values() for budget in budgets)
    report = paths["report"].read_text()
    assert "python -m sb3_modec evaluate" in report and "SIMULATED" in report
    # the random-action floor: as many episodes as a cell, from the evaluation's seed, in the report and the JSON
    floor = random_policy_episodes(make_modec_env(ENV_ID, max_episode_steps=5), 2, seed=0)
    assert data["random_policy"]["successes"] == floor.successes.tolist() == results.random_policy.successes.tolist()
    assert data["random_policy"]["mean_return"] == pytest.approx(floor.mean_return)  # the same actions and states
    assert random_policy_line(floor) in report and "Uniform random actions, 2 episodes" in report
    for kind in ("success_plot", "latency_plot"):
        assert paths[kind].read_bytes()[:4] == b"\x89PNG" and paths[kind].stat().st_size < 200_000


def test_cli_evaluate_and_calibrate(model, tmp_path, capsys):
    path = tmp_path / "model.zip"
    model.save(path)
    output = tmp_path / "eval"
    main(
        [
            "evaluate",
            "--model",
            f"tiny={path}",
            "--devices",
            "orin,nano",
            "--budgets",
            "orin=2.5;nano=9",
            "--episodes",
            "1",
            "--methods",
            "ms,full",
            "--samples-per-k",
            "2",
            "--num-states",
            "4",
            "--online-adapter",
            "--moving-budgets",
            "walk:2.4-3",
            "--env-kwargs",
            "goal_radius:0.2",
            "--output",
            str(output),
            "--no-progress",
        ]
    )
    printed = capsys.readouterr().out
    assert "| orin (simulated) | 2.5 ms |" in printed and "tiny (full net): Violation" in printed
    assert "| walk 2.4-3 ms |" in printed
    text = (output / "results.json").read_text()
    data = json.loads(text)
    assert "\n" not in text  # compact: a host calibration holds hundreds of thousands of samples
    latencies = [latency for calibration in data["calibrations"] for _, latency in calibration["samples"]]
    assert latencies and all(latency == round(latency, 6) for latency in latencies)
    assert data["settings"]["online_adapter"] == {} and data["settings"]["num_states"] == 4
    assert data["settings"]["env_kwargs"] == {"goal_radius": 0.2}
    assert {c["online_adapter"] for c in data["cells"] if c["method"] == "tiny" and c["episodes"]} == {True}
    assert {p.name for p in output.iterdir()} >= {"report.md", "results.json", "results.csv", "success_vs_budget.png"}
    samples = tmp_path / "samples.json"
    main(
        [
            "calibrate",
            "--model",
            str(path),
            "--device",
            "xavier_nx",
            "--output",
            str(tmp_path / "adapter.json"),
            "--samples-per-k",
            "2",
            "--samples",
            str(samples),
        ]
    )
    replayed = load_device(f"profiled:{samples}")
    assert replayed.label == "xavier_nx (simulated)" and replayed.ks == list(range(1, 17))


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["--model", "missing.zip"], "model file not found: missing.zip"),
        (["--model", "{bad}"], "is not a saved SB3 model"),
        (["--model", "{model}", "--devices", "jetson"], "unknown device 'jetson'"),
        (["--model", "{model}", "--devices", ""], "no devices given"),
        (["--model", "{model}", "--budgets", "orin="], "empty list of budgets for orin"),
        (["--model", "{model}", "--budgets", "8,fast"], "must be numbers of ms"),
        (["--model", "{model}", "--devices", "orin", "--budgets", "0.2", "--samples-per-k", "1"], "no K can meet it"),
    ],
)
def test_cli_bad_input_names_the_problem(model, tmp_path, capsys, arguments, message):
    model_path, bad_path = tmp_path / "model.zip", tmp_path / "bad.zip"
    model.save(model_path)
    bad_path.write_bytes(b"not a zip file")
    arguments = [argument.format(model=model_path, bad=bad_path) for argument in arguments]
    with pytest.raises(SystemExit) as error:
        main(["evaluate", *arguments, "--output", str(tmp_path / "out"), "--episodes", "1", "--no-progress"])
    assert error.value.code == 2
    assert message in capsys.readouterr().err


def test_derived_budgets_within_the_calibration_noise_warn():
    """Budgets a microsecond apart (a method whose latency is flat in K) are one budget within noise: a warning says
    so; budgets that span more than a pass's latency varies at one K do not warn, even inside the tail's margin."""
    rng = np.random.default_rng(0)
    flat = [(k, 0.285 * float(rng.uniform(0.95, 1.05))) for k in range(1, 17) for _ in range(32)]  # IQR ~0.014 ms
    with pytest.warns(UserWarning, match="one budget within noise"):
        warn_if_within_noise([0.285, 0.286, 0.287], [flat], "host-onnx")
    tailed = [(k, latency * (3.0 if i % 50 == 0 else 1.0)) for i, (k, latency) in enumerate(flat)]  # a heavy tail
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_if_within_noise([0.285, 0.35, 0.45], [tailed], "host-onnx")
        warn_if_within_noise([0.285, 0.286], [[(1, 0.285), (2, 0.285)]], "orin (simulated)")  # noise-free
        warn_if_within_noise([0.285], [flat], "host-onnx")

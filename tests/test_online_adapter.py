import math

import numpy as np
import pytest

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.devices import Device, PassCost
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.calibration import (
    collect_latency_samples,
    fit_device_adapter,
    fit_percentile_adapter,
    latency_targets,
)
from sb3_modec.devices.online_adapter import OnlineDeviceAdapter
from sb3_modec.envs import ToyReachEnv
from sb3_modec.evaluation import Method, run_cell

N = 16
BUDGET = 1.2  # ms: about K = 8 before the slowdown (latency 0.2 + 0.1 K), K <= 3 after it


class SlowdownDevice(Device):
    """Latency (0.2 + 0.1 K) ms times a seeded lognormal jitter (sigma 0.05), times ``factor`` from call ``slow_from``."""

    def __init__(self, seed: int = 0, slow_from: float = math.inf, factor: float = 2.0) -> None:
        super().__init__(name="slowdown", simulated=True)
        self.rng = np.random.default_rng(seed)
        self.slow_from, self.factor, self.calls = slow_from, factor, 0
        self.log: list[tuple[int, float]] = []

    @property
    def description(self) -> str:
        return f"SIMULATED latency that gets {self.factor}x slower from call {self.slow_from}"

    def latency_ms(self, cost: PassCost, run_pass) -> float:
        run_pass()
        slow = self.factor if self.calls >= self.slow_from else 1.0
        latency = (0.2 + 0.1 * cost.k) * math.exp(0.05 * self.rng.standard_normal()) * slow
        self.calls += 1
        self.log.append((cost.k, latency))
        return latency


def factory(k: int):
    return PassCost(k=k, flops=1000 * k, num_kernels=10, param_bytes=100), lambda: None


@pytest.fixture(scope="module")
def calibrated() -> DeviceAdapter:
    adapter, _ = fit_device_adapter(SlowdownDevice(seed=0), factory, N, samples_per_k=32, warmup=0)
    return adapter


def run_steps(adapter: DeviceAdapter, device: SlowdownDevice, steps: int, budget: float = BUDGET) -> np.ndarray:
    """Deploy ``adapter`` for ``steps`` steps under ``budget``: per-step violations, the latency fed back if online."""
    violated = []
    for _ in range(steps):
        k = adapter.predict_k(budget, on_infeasible="min_k")
        latency = device.latency_ms(factory(k)[0], lambda: None)
        if isinstance(adapter, OnlineDeviceAdapter):
            adapter.observe(k, latency)
        violated.append(latency > budget)
    return np.array(violated)


def test_online_adapter_absorbs_a_slowdown(calibrated):
    """Latency doubles at step 300: after the adaptation window the online adapter violates <= 1%, the static one not."""
    slow_from, steps = 300, 1500
    online = OnlineDeviceAdapter(calibrated, window=100, refit_every=10)
    static_violations = run_steps(calibrated, SlowdownDevice(seed=1, slow_from=slow_from), steps)
    online_violations = run_steps(online, SlowdownDevice(seed=1, slow_from=slow_from), steps)
    after = slice(slow_from + online.window, steps)
    assert online_violations[after].mean() <= 0.01
    assert static_violations[after].mean() >= 0.5  # the static adapter keeps running a K that no longer fits
    assert online_violations[:slow_from].mean() <= 0.01 and static_violations[:slow_from].mean() <= 0.01
    assert online.scale == pytest.approx(2.0, rel=0.2)  # it learnt the slowdown
    assert online.predict_k(BUDGET) < calibrated.predict_k(BUDGET)  # and runs fewer modules for it


class NoisyRefit(OnlineDeviceAdapter):
    """A refit that follows its window's noise: the median ratio as the level, and (at a tiny evidence) any overrun
    as a grown tail, as every refit did before the evidence rule."""

    def _level(self, ratios: np.ndarray) -> float:
        return float(np.median(ratios))


def test_online_adapter_keeps_a_quiet_devices_targets(calibrated):
    """
    On the device as calibrated, refits keep the calibration's targets: a budget at K = 1's target stays feasible,
    where a refit that follows its window's noise makes it infeasible in a large share of the steps (same device,
    same seed).
    """
    budget = calibrated.min_budget_ms
    rates = {}
    for name, online in (
        ("evidence", OnlineDeviceAdapter(calibrated, window=100, refit_every=10)),
        ("noisy", NoisyRefit(calibrated, window=100, refit_every=10, evidence=1e-6)),
    ):
        device, infeasible = SlowdownDevice(seed=3), []
        for _ in range(2000):
            infeasible.append(bool(online.below_minimum(budget)))
            k = online.predict_k(budget, on_infeasible="min_k")
            online.observe(k, device.latency_ms(factory(k)[0], lambda: None))
        assert online.refits == 200
        rates[name] = np.mean(infeasible)
    assert rates["evidence"] <= 0.02 and rates["noisy"] >= 0.2, rates


def test_online_adapter_scales_the_k_it_has_not_seen(calibrated):
    """A window holding one K rescales the whole calibration curve, and the refit is eq. 13 on scaled targets."""
    online = OnlineDeviceAdapter(calibrated, window=50, refit_every=5)
    for _ in range(50):
        online.observe(4, 3.0 * calibrated.reference_ms[4])
    assert online.refits == 10
    scale = online.scale
    assert scale == pytest.approx(3.0, rel=0.01)
    budgets = np.linspace(calibrated.min_budget_ms, calibrated.latency_range_ms[1], 50)
    np.testing.assert_array_equal(online.predict_k(budgets * scale), calibrated.predict_k(budgets))
    samples = collect_latency_samples(SlowdownDevice(seed=0), factory, range(1, N + 1), 32, warmup=0)  # the fixture's
    scaled = [(k, scale * target) for k, target in latency_targets(samples).targets_ms.items()]
    refitted = DeviceAdapter(penalty=calibrated.penalty).fit(scaled, N)
    np.testing.assert_allclose(online.output(budgets * scale), refitted.output(budgets * scale), atol=1e-6)
    online.reset()
    assert online.scale == 1.0 and online.min_budget_ms == calibrated.min_budget_ms


def test_online_adapter_bad_input(calibrated):
    with pytest.raises(ValueError, match="needs a calibrated adapter with per-K reference"):
        OnlineDeviceAdapter(DeviceAdapter().fit([(1, 1.0), (2, 2.0)], 2))
    with pytest.raises(ValueError, match="window and refit_every must be >= 1"):
        OnlineDeviceAdapter(calibrated, window=0)
    with pytest.raises(ValueError, match=r"min_samples must be in 1\.\.window=10"):
        OnlineDeviceAdapter(calibrated, window=10, min_samples=11)
    online = OnlineDeviceAdapter(calibrated)
    with pytest.raises(ValueError, match="no calibration latency for K=17"):
        online.observe(17, 1.0)
    with pytest.raises(ValueError, match="latency must be a positive finite"):
        online.observe(2, float("nan"))


@pytest.fixture(scope="module")
def model(tiny_model) -> MoDeC:
    return tiny_model


def test_evaluation_feeds_the_online_adapter(model, calibrated):
    """run_cell with a device that doubles mid-run: per-step violations after the window, static vs online."""
    env = make_modec_env(ToyReachEnv(max_episode_steps=20), num_modules=N)
    method = Method("MoDeC", model.policy, "random")  # the protocol, not the selector, is under test
    rates = {}
    for kind, adapter in (("static", calibrated), ("online", OnlineDeviceAdapter(calibrated, window=60, refit_every=5))):
        device = SlowdownDevice(seed=2, slow_from=100)
        cell = run_cell(method, device, env, BUDGET, n_episodes=20, seed=0, adapter=adapter)
        violated = np.array([latency > np.float32(BUDGET) for _, latency in device.log])
        assert cell.violations == violated.sum() and cell.steps == len(violated) >= 300
        assert cell.online_adapter == (kind == "online")
        rates[kind] = violated[100 + 60 :].mean()
    assert rates["online"] <= 0.01 and rates["static"] >= 0.5, rates


def test_predict_records_its_own_latency(model, calibrated):
    policy = model.policy
    env = make_modec_env("sb3_modec/ToyReach-v0", module_budget=N, time_budget_ms=5.0)
    online = OnlineDeviceAdapter(calibrated, refit_every=1000)
    try:
        policy.set_device_adapter(online)
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            model.predict(obs, deterministic=True)
        assert online.steps == 3 and policy.last_k == calibrated.predict_k(float(obs["budget"][1]))
        batch = {key: np.stack([value, value]) for key, value in obs.items()}
        model.predict(batch, deterministic=True)  # a batch is not one deployed step
        assert online.steps == 3
        policy.set_device_adapter(online, record_latency=False)
        model.predict(obs, deterministic=True)
        assert online.steps == 3
        with pytest.raises(ValueError, match="record_latency=True needs an OnlineDeviceAdapter"):
            policy.set_device_adapter(calibrated, record_latency=True)
    finally:
        policy.set_device_adapter(None)


def test_online_adapter_under_the_additive_model():
    """A shared core: passes of 0.1 K ms plus 5 ms delays on 3% of steps. The refit scales the passes, not the delay."""
    rng = np.random.default_rng(0)

    def latency(k: int, slow: float = 1.0) -> float:
        return slow * 0.1 * k * (1 + 0.01 * rng.random()) + (5.0 if rng.random() < 0.03 else 0.0)

    samples = [(k, latency(k)) for _ in range(32) for k in range(1, N + 1)]
    adapter, targets = fit_percentile_adapter(samples, N)
    assert targets.model == adapter.noise_model == "additive"
    online = OnlineDeviceAdapter(adapter, window=100, refit_every=10)
    budget = targets.targets_ms[8]
    for _ in range(300):  # the device as calibrated: no false back-off
        k = online.predict_k(budget)
        online.observe(k, latency(k))
    assert online.scale == pytest.approx(1.0, abs=0.02) and online.predict_k(budget) >= adapter.predict_k(budget) - 1
    for _ in range(300):  # passes 1.5x slower, the same delays
        k = online.predict_k(budget, on_infeasible="min_k")
        online.observe(k, latency(k, slow=1.5))
    assert online.scale == pytest.approx(1.5, rel=0.05)
    mapped = 1.5 * targets.medians_ms[8] + adapter.excess_ms  # K = 8's new target, the delay unchanged
    assert online.predict_k(mapped * 1.01) >= 7 and online.predict_k(budget) < 8

"""Calibration: samples over many env states, the percentile targets and the measured safety margin."""

import math

import numpy as np
import pytest

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.devices import Device, PassCost
from sb3_modec.devices.adapter import DeviceAdapter
from sb3_modec.devices.calibration import (
    RoundRobinAdapter,
    bound_sample_count,
    fit_percentile_adapter,
    latency_targets,
    quantile_bound_rank,
    spread_factor,
)
from sb3_modec.evaluation import Method
from sb3_modec.evaluation.methods import (
    EVAL_QUANTILE,
    EVAL_SAMPLES_PER_K,
    MEASURED_QUANTILE,
    calibrate_method,
    default_quantile,
)
from sb3_modec.evaluation.states import rollout_states
from sb3_modec.evaluation.steps import env_action, episode_latency_samples

ENV_ID = "sb3_modec/ToyReach-v0"


class JitterDevice(Device):
    """Latency (1 + 0.05 K) ms times a seeded lognormal jitter; records the input, mask and action of every pass."""

    def __init__(self, sigma: float = 0.05, seed: int = 0) -> None:
        super().__init__(name=f"jitter{sigma}", simulated=True)
        self.sigma, self.rng = sigma, np.random.default_rng(seed)
        self.seen: list[tuple[int, bytes, bytes, object]] = []

    @property
    def description(self) -> str:
        return f"SIMULATED lognormal jitter sigma {self.sigma}"

    def latency_ms(self, cost: PassCost, run_pass) -> float:
        run_pass()
        if hasattr(run_pass, "obs"):
            obs = run_pass.obs["observation"].numpy().tobytes()
            self.seen.append((cost.k, obs, run_pass.mask.numpy().tobytes(), run_pass.action))
        return (1.0 + 0.05 * cost.k) * math.exp(self.sigma * self.rng.standard_normal())


def binomial_cdf(x: int, n: int, p: float) -> float:
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(x + 1))


@pytest.mark.parametrize("n, quantile, confidence", [(512, 0.99, 0.9), (300, 0.95, 0.5), (40, 0.9, 0.8)])
def test_quantile_bound_rank_is_the_smallest_covering_rank(n, quantile, confidence):
    rank = quantile_bound_rank(n, quantile, confidence)
    assert binomial_cdf(rank - 1, n, quantile) >= confidence > binomial_cdf(rank - 2, n, quantile)
    assert quantile_bound_rank(100, 0.99, 0.9) is None  # 100 samples cannot bound a 99th percentile at 90%


def test_spread_factor_bounds_the_true_quantile():
    """Pooled over K, the bound covers the true 99th percentile of the jitter in about 90% of calibrations."""
    sigma, true_q99 = 0.05, math.exp(0.05 * 2.3263)
    covered = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        samples = [(k, (1 + 0.05 * k) * math.exp(sigma * rng.standard_normal())) for _ in range(32) for k in range(1, 17)]
        covered.append(spread_factor(samples) >= true_q99)
    assert 0.75 <= np.mean(covered) < 1.0, np.mean(covered)
    few = [(k, 1.0 + 0.01 * i) for i in range(5) for k in (1, 2)]  # 10 samples: the largest ratio
    assert spread_factor(few) == pytest.approx(max(latency / np.median([1.0, 1.01, 1.02, 1.03, 1.04]) for _, latency in few))


def test_margin_follows_the_device_spread_and_targets_carry_it():
    margins = []
    for sigma in (0.01, 0.05, 0.2):
        device = JitterDevice(sigma)
        samples = [(k, device.latency_ms(PassCost(k, 1, 1, 1), lambda: None)) for _ in range(32) for k in range(1, 17)]
        margins.append(latency_targets(samples).safety_margin)
    assert margins[0] < margins[1] < margins[2] and margins[0] > 0
    adapter, targets = fit_percentile_adapter(samples, 16)
    assert targets.derived and adapter.spread == targets.spread and adapter.reference_ms == targets.medians_ms
    assert adapter.min_budget_ms == pytest.approx(targets.targets_ms[1])
    assert adapter.predict_k(targets.targets_ms[16]) >= 14  # the targets' curve, K = N at its budget (up to the fit)
    # additive delays (a shared core's time slices): large K keep the additive bound, not the inflated ratio
    rng = np.random.default_rng(0)
    delays = [
        (k, 0.1 * k + (5.0 if rng.random() < 0.03 else 0.0) + 0.01 * rng.random()) for _ in range(32) for k in range(1, 17)
    ]
    additive = latency_targets(delays)
    assert additive.spread > 10 and 4.9 < additive.excess_ms < 5.1
    assert additive.model == "additive" and latency_targets(samples).model == "multiplicative"
    assert additive.targets_ms[16] == pytest.approx(additive.medians_ms[16] + additive.excess_ms)
    assert additive.targets_ms[16] < 0.5 * additive.spread * additive.medians_ms[16]
    fixed = latency_targets(samples, safety_margin=0.25)
    assert fixed.spread == 1.25 and not fixed.derived
    with pytest.raises(ValueError, match="safety_margin must be >= 0"):
        latency_targets(samples, safety_margin=-0.1)


@pytest.fixture(scope="module")
def model() -> MoDeC:
    return MoDeC("MultiInputPolicy", make_modec_env(ENV_ID), policy_kwargs=dict(module_width=16, net_arch=[32]), seed=0)


def test_calibration_times_every_k_in_its_own_episodes(model):
    """Each calibration step times one K on the env's current state and applies that pass's action, as an episode."""
    env = make_modec_env(ENV_ID)
    device = JitterDevice()
    calibration = calibrate_method(Method("MoDeC", model.policy, "ms"), device, env, samples_per_k=32)
    assert len(calibration.samples) == 16 * 32
    assert calibration.margin_derived and 0 < calibration.safety_margin <= calibration.adapter.spread - 1
    timed = device.seen[2 * 16 :]  # after the warmup (2 rounds of K = 1..16, in the episodes as well)
    assert [k for k, *_ in timed] == [k for k, _ in calibration.samples] == list(range(1, 17)) * 32  # round-robin
    for k in range(1, 17):
        # 32 steps per K, of different episodes' stages (the toy env's start states repeat across its episodes)
        assert len({obs for k_, obs, *_ in timed if k_ == k}) >= 24
    assert calibration.num_states == len({obs for _, obs, *_ in timed}) > 32
    masks_per_k = [len({mask for k_, _, mask, _ in timed if k_ == k}) for k in range(2, 16)]
    assert max(masks_per_k) > 1  # pi_ms picks different masks on different states: those are what get timed
    # the states are the env's, stepped with each pass's action (K = 1, 2, ... in turn), warmup and resets included
    replay = make_modec_env(ENV_ID)
    obs, _ = replay.reset(seed=0)
    for _, timed_obs, _, action in device.seen:
        assert obs["observation"].tobytes() == timed_obs
        obs, _, terminated, truncated, _ = replay.step(env_action(model.policy, action))
        if terminated or truncated:
            obs, _ = replay.reset()


def test_rollout_states_are_distinct_and_reproducible(model):
    env = make_modec_env(ENV_ID)
    states = rollout_states(model.policy, env, 40, seed=1)
    again = rollout_states(model.policy, env, 40, seed=1)
    assert len({s["observation"].tobytes() for s in states}) == 40
    assert all(np.array_equal(a["observation"], b["observation"]) for a, b in zip(states, again, strict=True))
    assert len({int(np.argmax(s["task"])) for s in states}) == 4  # the episodes cover every task of the toy env


def test_per_k_targets_where_every_k_has_enough_samples():
    """With enough samples for each K's own 99th-percentile bound, each K gets its own target: a K whose masks vary
    (K = 2 half the time twice as slow, as when some states' masks run the routing) no longer widens the others'."""
    rng = np.random.default_rng(0)

    def samples(per_k: int) -> list[tuple[int, float]]:
        drawn = []
        for k in range(1, 17):
            base = (1.0 + 0.05 * k) * np.exp(0.02 * rng.standard_normal(per_k))
            if k == 2:
                base = base * np.where(np.arange(per_k) % 2 == 0, 1.0, 2.0)
            drawn += [(k, float(latency)) for latency in base]
        return drawn

    many, few = latency_targets(samples(300)), latency_targets(samples(32))
    assert many.model == "per-K" and few.model in ("multiplicative", "additive")
    by_k = {k: [latency for k_, latency in samples(300) if k_ == k] for k in (1, 2)}
    assert many.targets_ms[1] < 1.2 * many.medians_ms[1] < few.targets_ms[1]  # the pooled spread carries K = 2's modes
    assert many.targets_ms[2] >= 0.99 * np.quantile(by_k[2], 0.99)  # K = 2's own tail is covered


def test_bound_sample_count_is_the_fewest_samples_with_their_own_bound():
    """The evaluation's default samples per K are the fewest whose largest bounds the 99th percentile at 90%
    confidence, so every device's calibration (simulated ones too) gives each K its own target."""
    for quantile, confidence in ((0.99, 0.9), (0.99, 0.99), (0.95, 0.9), (0.5, 0.5)):
        n = bound_sample_count(quantile, confidence)
        assert quantile_bound_rank(n, quantile, confidence) is not None
        assert n == 1 or quantile_bound_rank(n - 1, quantile, confidence) is None
    assert bound_sample_count(0.99, 0.9) == 230 and bound_sample_count(0.99, 0.99) == 459
    assert EVAL_SAMPLES_PER_K == bound_sample_count(EVAL_QUANTILE)
    rng = np.random.default_rng(0)
    samples = [(k, float(latency)) for k in (1, 2) for latency in 1.0 + 0.01 * rng.random(EVAL_SAMPLES_PER_K)]
    assert latency_targets(samples, EVAL_QUANTILE).model == "per-K"
    with pytest.raises(ValueError, match="must be in"):
        bound_sample_count(1.0, 0.9)


def test_measured_devices_calibrate_for_a_least_time(model, monkeypatch):
    """A measured (not simulated) device samples whole rounds until DEFAULT_MEASURED_SECONDS have passed; a simulated
    one takes samples_per_k rounds."""
    from sb3_modec.evaluation import methods

    monkeypatch.setattr(methods, "DEFAULT_MEASURED_SECONDS", 0.5)
    measured, simulated = JitterDevice(), JitterDevice()
    measured.simulated = False
    method = Method("MoDeC", model.policy, "ms")
    slow = calibrate_method(method, measured, make_modec_env(ENV_ID), samples_per_k=2)
    quick = calibrate_method(method, simulated, make_modec_env(ENV_ID), samples_per_k=2)
    assert len(quick.samples) == 2 * 16 and len(slow.samples) > 4 * 16 and len(slow.samples) % 16 == 0
    assert [k for k, _ in slow.samples] == list(range(1, 17)) * (len(slow.samples) // 16)
    with pytest.raises(ValueError, match="min_seconds"):
        calibrate_method(method, measured, make_modec_env(ENV_ID), samples_per_k=2, min_seconds=-1.0)


def test_measured_devices_target_a_tighter_percentile_by_default(model):
    """A calibration targets EVAL_QUANTILE on a simulated device and MEASURED_QUANTILE (higher: headroom for drift) on
    a measured one, unless given a quantile; the targets follow it."""
    measured, simulated = JitterDevice(sigma=0.3), JitterDevice(sigma=0.3)
    measured.simulated = False
    method = Method("MoDeC", model.policy, "ms")
    assert MEASURED_QUANTILE > EVAL_QUANTILE
    assert default_quantile(simulated) == EVAL_QUANTILE and default_quantile(measured) == MEASURED_QUANTILE
    assert default_quantile(measured, 0.9) == default_quantile(simulated, 0.9) == 0.9
    kwargs = dict(samples_per_k=32, min_seconds=0)  # 512 samples: enough for a pooled bound of either percentile
    tight = calibrate_method(method, measured, make_modec_env(ENV_ID), **kwargs)
    usual = calibrate_method(method, measured, make_modec_env(ENV_ID), quantile=EVAL_QUANTILE, **kwargs)
    assert tight.quantile == MEASURED_QUANTILE and usual.quantile == EVAL_QUANTILE
    assert calibrate_method(method, simulated, make_modec_env(ENV_ID), samples_per_k=4).quantile == EVAL_QUANTILE
    assert tight.adapter.min_budget_ms > usual.adapter.min_budget_ms  # a higher percentile of the same jitter


class CountingAdapter(DeviceAdapter):
    """A fitted adapter that counts its lookups."""

    def __init__(self) -> None:
        super().__init__()
        self.fit([(k, 1.0 + 0.05 * k) for k in range(1, 17)], 16)
        self.predictions = self.checks = 0

    def predict_k(self, budget_ms, on_infeasible="raise"):
        self.predictions += 1
        return super().predict_k(budget_ms, on_infeasible)

    def below_minimum(self, budget_ms):
        self.checks += 1
        return super().below_minimum(budget_ms)


def test_calibration_steps_run_a_cells_lookup_before_each_pass(model):
    """The calibration's steps are a cell's: each timed pass comes after one lookup (and minimum check) of an adapter
    fitted for the device, then K = 1..N in turn; the env's budgets are restored afterwards."""
    lookup, seen = CountingAdapter(), []

    class LookupRecorder(JitterDevice):
        def latency_ms(self, cost, run_pass):
            seen.append((cost.k, lookup.predictions, lookup.checks))
            return super().latency_ms(cost, run_pass)

    env = make_modec_env(ENV_ID)
    env.set_budget(module_budget=3, time_budget_ms=(1.0, 2.0))
    method = Method("MoDeC", model.policy, "ms")
    samples, num_states = episode_latency_samples(method, LookupRecorder(), env, 3, warmup=1, lookup=lookup)
    assert [k for k, _ in samples] == list(range(1, 17)) * 3 and num_states > 1
    assert [k for k, *_ in seen] == list(range(1, 17)) * 4  # the warmup round, then the samples' rounds
    # before every timed pass: one lookup and two minimum checks (the cell's own and predict_k's), as in a cell
    assert [(p, c) for _, p, c in seen[16:]] == [(i, 2 * i) for i in range(1, 49)]
    assert env.module_budget == 3 and env.time_budget_bounds == (1.0, 2.0)
    assert model.policy.device_adapter is None  # the method's own adapter (none) is back
    # without one given, the lookup's adapter is fitted on the warmup rounds (which need >= 1)
    device = JitterDevice()
    samples, _ = episode_latency_samples(method, device, make_modec_env(ENV_ID), 2)
    assert len(device.seen) == 16 * 4 and len(samples) == 32
    with pytest.raises(ValueError, match="warmup must be >= 1 round"):
        episode_latency_samples(method, device, make_modec_env(ENV_ID), 2, warmup=0)


def test_round_robin_adapter_gives_each_k_in_turn():
    adapter = RoundRobinAdapter(4, [1, 3])
    assert [adapter.predict_k(0.5) for _ in range(3)] == [1, 3, 1] and adapter.last_k == 1
    assert adapter.predict_k(np.array([0.1, 9.0])).tolist() == [3, 3]
    assert not adapter.below_minimum(0.0) and adapter.below_minimum(np.zeros(2)).shape == (2,)
    with pytest.raises(RuntimeError, match="no K given yet"):
        _ = RoundRobinAdapter(4, [2]).last_k
    with pytest.raises(ValueError, match=r"the Ks to give must lie in 1..4"):
        RoundRobinAdapter(4, [0, 5])
    with pytest.raises(ValueError, match="fitted for N=16, not 4"):
        RoundRobinAdapter(4, [1], lookup=CountingAdapter())

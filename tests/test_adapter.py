import numpy as np
import pytest
import torch as th
from helpers import no_op, small_net_cost, small_net_factory

from sb3_modec.devices import load_device
from sb3_modec.devices.adapter import FLOOR_TOLERANCE, DeviceAdapter, device_adaptation_loss
from sb3_modec.devices.calibration import collect_latency_samples, fit_device_adapter

NUM_MODULES = 16


def calibration_samples(device_name="nano", seed=0, samples_per_k=5):
    device = load_device(device_name, seed=seed)
    return collect_latency_samples(device, small_net_factory, range(1, NUM_MODULES + 1), samples_per_k, warmup=0)


@pytest.fixture(scope="module")
def adapter():
    return DeviceAdapter(device_name="nano (simulated)").fit(calibration_samples(), NUM_MODULES)


def test_loss_penalises_over_prediction():
    k = th.tensor([3.0])
    assert device_adaptation_loss(th.tensor([4.0]), k, penalty=-3.0).item() == pytest.approx(4.0)  # |1| * (1 - p)
    assert device_adaptation_loss(th.tensor([2.0]), k, penalty=-3.0).item() == pytest.approx(1.0)  # |1| * 1
    assert device_adaptation_loss(th.tensor([4.0]), k, penalty=0.0).item() == pytest.approx(1.0)


def test_asymmetric_loss_violates_less_than_symmetric():
    """On held-out latencies, the eq. 13 adapter overruns the budget less often than a symmetric-loss one."""
    for device_name in ("orin", "nano"):
        samples = calibration_samples(device_name, seed=0, samples_per_k=10)
        asymmetric = DeviceAdapter(penalty=-3.0).fit(samples, NUM_MODULES)
        symmetric = DeviceAdapter(penalty=0.0).fit(samples, NUM_MODULES)
        budgets = np.linspace(
            max(asymmetric.min_budget_ms, symmetric.min_budget_ms), asymmetric.latency_range_ms[1], 100
        ).repeat(5)
        rates, mean_ks = [], []
        for adapter in (asymmetric, symmetric):
            held_out = load_device(device_name, seed=1)  # same held-out latency stream for both adapters
            ks = adapter.predict_k(budgets)
            latencies = np.array([held_out.latency_ms(small_net_cost(int(k)), no_op) for k in ks])
            rates.append(np.mean(latencies > budgets))
            mean_ks.append(ks.mean())
        assert rates[0] < rates[1], (device_name, rates)
        assert mean_ks[0] < mean_ks[1]  # it gets there by running fewer modules


def test_predict_k_monotone_and_in_range(adapter):
    budgets = np.linspace(adapter.min_budget_ms, 2 * adapter.latency_range_ms[1], 500)
    ks = adapter.predict_k(budgets)
    assert ks.shape == budgets.shape and ks.dtype == np.int64
    assert np.all(np.diff(ks) >= 0)
    assert ks.min() >= 1 and ks.max() == NUM_MODULES  # enough budget runs every module
    assert isinstance(adapter.predict_k(float(budgets[250])), int)
    assert adapter.predict_k(budgets.reshape(50, 10)).shape == (50, 10)


def test_budget_below_minimum(adapter):
    budget = 0.5 * adapter.min_budget_ms
    with pytest.raises(ValueError, match=rf"{budget:.4g} ms is below the {adapter.min_budget_ms:.4g} ms that K=1 needs"):
        adapter.predict_k(budget)
    with pytest.raises(ValueError, match="below"):
        adapter.predict_k([adapter.min_budget_ms, budget])
    assert adapter.predict_k(budget, on_infeasible="min_k") == 1
    assert adapter.predict_k(adapter.min_budget_ms) >= 1
    with pytest.raises(ValueError, match="on_infeasible"):
        adapter.predict_k(budget, on_infeasible="skip")


def test_save_load_identical(adapter, tmp_path):
    path = tmp_path / "adapter_nano.json"
    adapter.save(path)
    loaded = DeviceAdapter.load(path)
    budgets = np.linspace(0.5 * adapter.latency_range_ms[0], 1.5 * adapter.latency_range_ms[1], 1000)
    np.testing.assert_array_equal(loaded.output(budgets), adapter.output(budgets))
    np.testing.assert_array_equal(
        loaded.predict_k(budgets, on_infeasible="min_k"), adapter.predict_k(budgets, on_infeasible="min_k")
    )
    assert (loaded.min_budget_ms, loaded.device_name, loaded.penalty) == (
        adapter.min_budget_ms,
        adapter.device_name,
        adapter.penalty,
    )


def test_fit_is_deterministic():
    samples = calibration_samples("xavier_nx")
    first = DeviceAdapter().fit(samples, NUM_MODULES)
    second = DeviceAdapter().fit(samples, NUM_MODULES)
    budgets = np.linspace(*first.latency_range_ms, 50)
    np.testing.assert_array_equal(first.output(budgets), second.output(budgets))


def test_fit_device_adapter_few_shot():
    adapter, samples = fit_device_adapter(load_device("orin", seed=0), small_net_factory, NUM_MODULES)
    assert len(samples) == 5 * NUM_MODULES  # few-shot default: 5 samples per K
    assert adapter.device_name == "orin (simulated)"
    assert adapter.num_modules == NUM_MODULES and adapter.is_fitted


@pytest.mark.parametrize(
    "samples, num_modules, match",
    [
        ([], NUM_MODULES, "no latency samples"),
        ([(1, 1.0), (17, 2.0)], NUM_MODULES, r"K up to 17, outside 1..num_modules=16"),
        ([(0, 1.0), (2, 2.0)], NUM_MODULES, "K must be an integer >= 1"),
        ([(1, 1.0), (2, 0.0)], NUM_MODULES, "latency must be a positive"),
        ([(1, 1.0), (2, float("nan"))], NUM_MODULES, "latency must be a positive"),
        ([(2, 1.0), (3, 2.0)], NUM_MODULES, "must include K=1"),
        ([(1, 1.0), (2, 1.0)], NUM_MODULES, "all latency samples equal"),
        ([(1, 1.0), (2, 2.0)], 0, "num_modules must be >= 1"),
    ],
)
def test_fit_bad_inputs(samples, num_modules, match):
    with pytest.raises(ValueError, match=match):
        DeviceAdapter().fit(samples, num_modules)


def test_bad_construction_and_unfitted(tmp_path):
    with pytest.raises(ValueError, match="penalty p must be <= 0"):
        DeviceAdapter(penalty=0.5)
    with pytest.raises(RuntimeError, match="not fitted"):
        DeviceAdapter().predict_k(5.0)
    with pytest.raises(ValueError, match="finite"):
        DeviceAdapter().fit([(1, 1.0), (2, 2.0)], 2).predict_k(float("nan"))
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a device-adapter file"):
        DeviceAdapter.load(tmp_path / "bad.json")


def test_targets_cap_k_across_a_gap(tmp_path):
    """Calibrated targets with a gap (K = 1 runs no routing, K = 2 all of it): no budget gets a K whose target
    exceeds it, whatever the piecewise-linear fit does in the gap; the cap survives save / load."""
    from sb3_modec.devices.calibration import fit_percentile_adapter

    rng = np.random.default_rng(0)
    medians = {1: 0.37, **{k: 1.0 + 0.04 * k for k in range(2, 17)}}
    samples = [(k, medians[k] * rng.uniform(1.0, 1.1)) for k in medians for _ in range(32)]
    adapter, targets = fit_percentile_adapter(samples, 16)
    assert adapter.targets_ms == targets.targets_ms
    budgets = np.linspace(adapter.min_budget_ms, max(targets.targets_ms.values()) * 1.05, 200)
    for budget, k in zip(budgets, adapter.predict_k(budgets), strict=True):
        assert targets.targets_ms[int(k)] <= budget * (1 + 1e-6) or k == 1
    gap = (targets.targets_ms[1] + targets.targets_ms[2]) / 2
    assert adapter.predict_k(gap) == 1
    adapter.save(tmp_path / "adapter.json")
    loaded = DeviceAdapter.load(tmp_path / "adapter.json")
    np.testing.assert_array_equal(loaded.predict_k(budgets), adapter.predict_k(budgets))


def test_a_k_runs_only_under_a_budget_its_own_target_fits():
    """Targets not monotone in K (K = 2, 3 run routing that K = 4, 5 skip, as a toy model's pi_ms masks did): the
    monotone pi_da cannot tell them apart: no budget gets a K whose own target exceeds it, nor a K above pi_da's."""
    from sb3_modec.devices.calibration import fit_percentile_adapter

    rng = np.random.default_rng(0)
    medians = {1: 0.39, 2: 1.21, 3: 1.09, 4: 0.71, 5: 0.73, **{k: 1.3 + 0.03 * k for k in range(6, 17)}}
    samples = [(k, medians[k] * rng.uniform(1.0, 1.1)) for k in medians for _ in range(32)]
    adapter, targets = fit_percentile_adapter(samples, 16)
    budgets = np.linspace(adapter.min_budget_ms, max(targets.targets_ms.values()) * 1.05, 400)
    ks = adapter.predict_k(budgets)
    pi_da = np.clip(np.floor(adapter.output(budgets) + FLOOR_TOLERANCE), 1, 16)
    top = max(targets.targets_ms.values())
    for budget, k, fitted_k in zip(budgets, ks, pi_da, strict=True):
        assert targets.targets_ms[int(k)] <= budget * (1 + 1e-6) or k == 1
        assert k <= fitted_k or budget >= top  # a budget every target fits runs K = N
    # the case arises: pi_da capped by the largest K that fits would run a K over its own target
    largest = [max(k for k, need in targets.targets_ms.items() if need <= budget) for budget in budgets]
    assert any(targets.targets_ms[int(min(f, c))] > b for f, c, b in zip(pi_da, largest, budgets, strict=True))


def test_a_budget_every_target_fits_runs_every_module():
    """Targets not monotone in K (K = 12 slower than K = 16): pi_da's fit stays below N at the top of its range, but a
    budget that every calibrated target fits runs K = N, and one just below the largest target does not."""
    from sb3_modec.devices.calibration import fit_percentile_adapter

    rng = np.random.default_rng(0)
    medians = {k: 1.0 + 0.04 * k + (0.3 if k == 12 else 0.0) for k in range(1, 17)}
    samples = [(k, medians[k] * rng.uniform(1.0, 1.1)) for k in medians for _ in range(32)]
    adapter, targets = fit_percentile_adapter(samples, 16)
    top = max(targets.targets_ms.values())
    assert np.floor(adapter.output(top) + 1e-3) < 16  # the fit alone would not run every module there
    assert adapter.predict_k(top) == 16
    assert adapter.predict_k(np.nextafter(np.float32(top), np.float32(0))) < 16

import dataclasses
import json
import math
import time
from itertools import pairwise

import numpy as np
import pytest
import torch as th
from helpers import no_op, small_net_cost, small_net_factory

from sb3_modec.devices import (
    DeviceProfile,
    HostDevice,
    PassCost,
    ProfiledDevice,
    SimulatedDevice,
    available_profiles,
    load_device,
)
from sb3_modec.devices.calibration import collect_latency_samples, save_latency_samples

COST = PassCost(k=16, flops=10**6, num_kernels=40, param_bytes=4 * 10**6)


def test_pass_cost_validation():
    with pytest.raises(ValueError, match="k must be >= 1"):
        PassCost(k=0, flops=1, num_kernels=1, param_bytes=1)
    with pytest.raises(ValueError, match="flops"):
        PassCost(k=1, flops=-1, num_kernels=1, param_bytes=1)


def test_packaged_profiles():
    assert {"orin", "xavier_nx", "nano"} <= set(available_profiles())
    for name in ("orin", "xavier_nx", "nano"):
        device = load_device(name)
        assert isinstance(device, SimulatedDevice)
        assert device.name == name
        assert device.simulated
        assert "simulated" in device.label
        assert "SIMULATED" in device.description


def test_simulated_reproducible_under_seed():
    def draws(seed):
        device = load_device("orin", seed=seed)
        return [device.latency_ms(COST, no_op) for _ in range(20)]

    assert draws(3) == draws(3)
    assert draws(3) != draws(4)
    assert len(set(draws(3))) > 1  # jitter is on


def test_boards_with_one_seed_draw_independent_jitter():
    # every board of an evaluation gets the same seed: their jitter streams must still differ (a shared stream made
    # every board slow at the same steps), while each board stays reproducible
    orin, xavier = load_device("orin", seed=0), load_device("xavier_nx", seed=0)
    assert orin.profile.jitter_sigma > 0 and xavier.profile.jitter_sigma > 0

    def log_jitter(device):
        return [math.log(device.latency_ms(COST, no_op) / device.expected_latency_ms(COST)) for _ in range(200)]

    orin_jitter, xavier_jitter = log_jitter(orin), log_jitter(xavier)
    assert abs(np.corrcoef(orin_jitter, xavier_jitter)[0, 1]) < 0.3
    assert log_jitter(load_device("orin", seed=0)) == orin_jitter


def test_simulated_latency_increases_with_flops_and_kernels():
    for name in ("orin", "xavier_nx", "nano"):
        profile = load_device(name).profile
        device = SimulatedDevice(dataclasses.replace(profile, jitter_sigma=0.0))
        base = device.latency_ms(COST, no_op)
        assert base == device.expected_latency_ms(COST)
        assert device.latency_ms(dataclasses.replace(COST, flops=2 * COST.flops), no_op) > base
        assert device.latency_ms(dataclasses.replace(COST, num_kernels=COST.num_kernels + 10), no_op) > base
        assert device.latency_ms(dataclasses.replace(COST, param_bytes=2 * COST.param_bytes), no_op) > base
        # K enters only through the cost: the latency of the small net rises with K
        latencies = [device.expected_latency_ms(small_net_cost(k)) for k in range(1, 17)]
        assert np.all(np.diff(latencies) > 0)


def test_device_ordering():
    orin, xavier, nano = (load_device(name, seed=0) for name in ("orin", "xavier_nx", "nano"))
    for cost in (COST, small_net_cost(1), PassCost(k=1, flops=10**9, num_kernels=1, param_bytes=10**8)):
        assert orin.expected_latency_ms(cost) < xavier.expected_latency_ms(cost) < nano.expected_latency_ms(cost)
    medians = [np.median([device.latency_ms(COST, no_op) for _ in range(50)]) for device in (orin, xavier, nano)]
    assert medians[0] < medians[1] < medians[2]


def test_every_device_runs_the_pass(tmp_path):
    calls = []

    def run_pass():
        calls.append(1)
        return "action"

    profiled = ProfiledDevice("board", [(16, 1.0)])
    for device in (load_device("nano"), HostDevice(repeats=3), profiled):
        calls.clear()
        device.latency_ms(COST, run_pass)
        assert len(calls) == (3 if isinstance(device, HostDevice) else 1)


def test_host_device_measures_sleep():
    th.set_num_threads(1)
    device = load_device("host")
    assert isinstance(device, HostDevice)
    assert not device.simulated and device.label == "host"
    assert "torch threads: 1" in device.description
    latency = device.latency_ms(COST, lambda: time.sleep(0.02))
    assert 19.0 <= latency < 200.0
    assert device.latency_ms(COST, no_op) < latency


def test_host_device_median_of_repeats():
    durations = iter([0.001, 0.3, 0.001])
    device = HostDevice(repeats=3)
    latency = device.latency_ms(COST, lambda: time.sleep(next(durations)))
    assert 0.9 <= latency < 150.0  # the median ignores the 300 ms outlier (wide bound: a loaded machine oversleeps)
    with pytest.raises(ValueError, match="repeats"):
        HostDevice(repeats=0)
    with pytest.raises(ValueError, match="cpu"):
        HostDevice(torch_device="meta")


def test_profiled_device_round_trip(tmp_path):
    samples = [(1, 1.0), (1, 1.2), (2, 2.0), (2, 2.5)]
    device = ProfiledDevice("my_board", samples, simulated=False, metadata={"jetpack": "6.0"}, seed=1)
    path = tmp_path / "my_board.json"
    device.save(path)
    loaded = load_device(f"profiled:{path}", seed=1)
    assert isinstance(loaded, ProfiledDevice)
    assert (loaded.name, loaded.simulated, loaded.samples, loaded.metadata) == ("my_board", False, samples, {"jetpack": "6.0"})
    draws = [device.latency_ms(dataclasses.replace(COST, k=2), no_op) for _ in range(10)]
    assert draws == [loaded.latency_ms(dataclasses.replace(COST, k=2), no_op) for _ in range(10)]
    assert set(draws) <= {2.0, 2.5}
    with pytest.raises(ValueError, match=r"no latency samples for K=3.*\[1, 2\]"):
        loaded.latency_ms(dataclasses.replace(COST, k=3), no_op)
    (tmp_path / "other.json").write_text(json.dumps({"samples": []}))
    with pytest.raises(ValueError, match="not a latency-samples file"):
        ProfiledDevice.load(tmp_path / "other.json")


@pytest.mark.parametrize(
    "samples, match",
    [([], "no latency samples"), ([(0, 1.0)], "K must be an integer >= 1"), ([(1, -1.0)], "positive"), ([(1,)], "pair")],
)
def test_profiled_device_bad_samples(samples, match):
    with pytest.raises(ValueError, match=match):
        ProfiledDevice("board", samples)


def test_load_device_user_profile_and_errors(tmp_path):
    profile = dataclasses.asdict(load_device("orin").profile)
    profile.update(name="my_board", per_kernel_overhead_us=1.0)
    path = tmp_path / "my_board.yml"
    path.write_text(json.dumps(profile))  # JSON is YAML
    device = load_device(str(path), seed=0)
    assert device.name == "my_board" and device.simulated
    assert device.expected_latency_ms(COST) < load_device("orin").expected_latency_ms(COST)

    with pytest.raises(ValueError, match=r"unknown device 'mars'.*nano.*orin.*xavier_nx"):
        load_device("mars")
    with pytest.raises(ValueError, match="not found"):
        load_device(str(tmp_path / "missing.yml"))
    with pytest.raises(ValueError, match="not found"):
        load_device(f"profiled:{tmp_path / 'missing.json'}")
    del profile["jitter_sigma"]
    profile["typo"] = 1
    path.write_text(json.dumps(profile))
    with pytest.raises(ValueError, match=r"unknown keys \['typo'\], missing keys \['jitter_sigma'\]"):
        DeviceProfile.from_yaml(path)
    profile.update(jitter_sigma=0.1, compute_efficiency=2.0)
    del profile["typo"]
    path.write_text(json.dumps(profile))
    with pytest.raises(ValueError, match="compute_efficiency must be in"):
        load_device(str(path))


def test_collect_and_save_latency_samples(tmp_path):
    ks = [1, 4, 16]
    samples = collect_latency_samples(load_device("xavier_nx", seed=0), small_net_factory, ks, samples_per_k=3, warmup=2)
    assert [k for k, _ in samples] == ks * 3  # round-robin over K
    again = collect_latency_samples(load_device("xavier_nx", seed=0), small_net_factory, ks, samples_per_k=3, warmup=2)
    assert samples == again

    path = tmp_path / "xavier.json"
    source = load_device("xavier_nx")
    save_latency_samples(path, source, samples, metadata={"model": "test"})
    profiled = load_device(f"profiled:{path}")
    assert profiled.samples == samples
    assert profiled.simulated and "simulated" in profiled.label  # replayed simulated samples stay labelled
    assert profiled.metadata["model"] == "test"
    assert profiled.metadata["source_description"] == source.description
    assert "torch_num_threads" in profiled.metadata

    with pytest.raises(ValueError, match="samples_per_k"):
        collect_latency_samples(source, small_net_factory, ks, samples_per_k=0)
    with pytest.raises(ValueError, match="no numbers of modules"):
        collect_latency_samples(source, small_net_factory, [])
    with pytest.raises(ValueError, match=r"returned a PassCost with k=1"):
        collect_latency_samples(source, lambda k: (small_net_cost(1), no_op), [2])


@pytest.mark.parametrize("width", [64, 256])
def test_modelled_latency_follows_k_on_every_profile(width):
    """The profiles model the deployment runtime's pass: the mean modelled latency over masks of K modules rises
    with K within 5% (the graph of a full layer has no routing selection, so K = 16 may cost a little less than
    K = 15), it rises clearly from K = 1 to N, and MoDeC's pass at K = N/4 (pi_ms included) is below the full
    net's on every profile, GPU and CPU execution."""
    from sb3_modec import MoDeC, make_modec_env

    policy = MoDeC(
        "MultiInputPolicy", make_modec_env("sb3_modec/ToyReach-v0"), policy_kwargs=dict(module_width=width, net_arch=[32])
    ).policy
    profiles = available_profiles()
    assert {"orin_cpu", "xavier_nx_cpu", "nano_cpu"} <= set(profiles)
    generator = th.Generator().manual_seed(0)
    masks = {
        k: [th.zeros(16).index_fill_(0, th.randperm(16, generator=generator)[:k], 1.0) for _ in range(50)]
        for k in range(1, 17)
    }
    costs = {k: [policy.pass_cost(mask, "ms") for mask in masks[k]] for k in masks}
    for name in profiles:
        device = load_device(name)
        assert device.simulated and "(simulated)" in device.label
        means = [np.mean([device.expected_latency_ms(cost) for cost in costs[k]]) for k in range(1, 17)]
        assert all(earlier <= 1.05 * later for earlier, later in pairwise(means)), (name, means)
        assert means[-1] > 2 * means[0], (name, means)
        full = device.expected_latency_ms(policy.pass_cost(th.ones(16), "full"))
        assert means[3] < full, (name, means[3], full)
    assert load_device("orin_cpu").profile.execution == "cpu" and load_device("orin").profile.execution == "gpu"
    assert "CPU execution" in load_device("nano_cpu").description


def test_host_onnx_device_spec():
    device = load_device("host:onnx")
    assert device.runs_runtime and device.threads == 1 and not device.simulated and device.label == "host-onnx"
    assert "ONNX Runtime" in device.description
    assert load_device("host:onnx:2").threads == 2
    assert not load_device("host").runs_runtime
    with pytest.raises(ValueError, match="positive integer"):
        load_device("host:onnx:zero")

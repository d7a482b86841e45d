import numpy as np
import pytest
import torch as th
from helpers import random_policy_return, run_train_py, stack_observations, toy_observations
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.baselines import D2NN, D2NNPolicy

#: Small enough to train fast; narrow modules make the routing a large share of the cost: targets from 5 of 16 are feasible
SMALL_POLICY = dict(module_width=32, routing_width=16, net_arch=[64, 64])


def make_model(target_budget: int = 16, seed: int = 0, **kwargs) -> D2NN:
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2)
    params = dict(policy_kwargs=SMALL_POLICY, learning_starts=50, batch_size=32, seed=seed)
    params.update(kwargs)
    return D2NN("MultiInputPolicy", env, target_budget=target_budget, **params)


@pytest.fixture(scope="module")
def trained_model() -> D2NN:
    """A full-capacity model (target N) trained long enough to beat a random policy on the toy env."""
    th.set_num_threads(1)
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2, module_budget=16)
    model = D2NN(
        "MultiInputPolicy",
        env,
        target_budget=16,
        policy_kwargs=SMALL_POLICY,
        learning_starts=300,
        learning_rate=1e-3,
        batch_size=64,
        seed=0,
    )
    return model.learn(1500)


def test_learning_beats_random_policy(trained_model):
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2, module_budget=16)
    trained, _ = evaluate_policy(trained_model, env, n_eval_episodes=20, deterministic=True)

    random = random_policy_return(env, n_eval_episodes=20)
    assert trained > random + 10  # returns are minus the distance summed over the episode


def test_full_net_matches_modec():
    """Fairness: D2NN's full-capacity net is MoDeC's (same class and sizes); the control nodes add one small MLP."""
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=4)
    kwargs = dict(module_width=64, net_arch=[64, 64])
    d2nn = D2NN("MultiInputPolicy", env, policy_kwargs=kwargs).policy
    modec = MoDeC("MultiInputPolicy", env, policy_kwargs=kwargs).policy
    assert d2nn.full_flops == modec.pass_cost(th.ones(16), selector="full").flops
    full_pass = d2nn.flops(th.ones(16))
    assert d2nn.full_flops < full_pass < 1.05 * d2nn.full_flops


def test_cost_fractions_match_pass_costs():
    policy = make_model().policy
    masks = (th.rand(20, 16, generator=th.Generator().manual_seed(0)) < 0.4).float()
    masks[masks.sum(-1) == 0, 0] = 1
    fractions = policy.batch_cost_fractions(masks)
    expected = [policy.pass_cost(mask).flops / policy.full_flops for mask in masks]
    assert np.allclose(fractions.numpy(), expected)
    assert policy.pass_cost(th.ones(16)).k == 16
    assert policy.pass_cost(masks[0]).k == int(np.ceil(16 * expected[0]))


def test_configuration_is_what_predict_runs(trained_model):
    policy = trained_model.policy
    for obs in toy_observations(4):
        mask = policy.configuration(obs)
        assert mask.shape == (16,) and mask.sum() >= 1
        obs_tensor, _ = policy.obs_to_tensor(obs)
        with th.no_grad():
            expected = policy.actor(obs_tensor, deterministic=True, mask=mask).numpy()
        action, _ = trained_model.predict(obs, deterministic=True)
        assert np.allclose(action, expected[0], atol=1e-6)
        assert policy.pass_cost(mask).flops == policy.flops(mask)


def test_small_target_trains_cheaper_control_nodes():
    """From the same initial weights and states, the control nodes' updates for K_target = 6 pick cheaper passes
    than those for K_target = 16 (the cost hinge bites), measured on the same states."""
    obs_list = toy_observations(64)
    costs = {}
    for target in (6, 16):
        model = make_model(target_budget=target)
        policy = model.policy
        obs, _ = policy.obs_to_tensor(stack_observations(obs_list))
        before = np.mean([policy.pass_cost(policy.configuration(o)).flops for o in obs_list])
        for _ in range(60):
            with th.no_grad():
                masks = policy.select_masks(obs, deterministic=False)
                masked = policy.actor.deterministic_action(obs, masks)
                full = policy.actor.deterministic_action(obs)
            model._update_control_nodes(obs, masks, masked, full)
        costs[target] = np.mean([policy.pass_cost(policy.configuration(o)).flops for o in obs_list])
        fraction = policy.batch_cost_fractions(policy.select_masks(obs)).mean().item()
        if target == 6:
            assert costs[6] < before
            assert fraction < 6 / 16 + 0.05
    assert costs[6] < 0.6 * costs[16]


@pytest.mark.slow
def test_small_target_trains_cheaper_models():
    """The same claim through learn(): 300 env steps per condition, same seed, same states."""
    obs_list = toy_observations(32)
    costs = {}
    for target in (6, 16):
        policy = make_model(target_budget=target).learn(300).policy
        costs[target] = np.mean([policy.pass_cost(policy.configuration(o)).flops for o in obs_list])
    assert costs[6] < 0.6 * costs[16]


def test_save_load_identical_predictions(trained_model, tmp_path):
    obs = stack_observations(toy_observations())
    expected, _ = trained_model.predict(obs, deterministic=True)
    trained_model.save(tmp_path / "model.zip")
    loaded = D2NN.load(tmp_path / "model.zip")
    assert loaded.target_budget == 16 and loaded.policy.target_budget == 16
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    trained_model.policy.save(tmp_path / "policy.pth")
    policy = D2NNPolicy.load(tmp_path / "policy.pth")
    assert policy.target_budget == 16
    assert np.array_equal(policy.predict(obs, deterministic=True)[0], expected)


def test_budget_of_the_observation_is_checked_not_used(trained_model):
    policy = trained_model.policy
    obs = toy_observations(1)[0]
    mask = policy.configuration(obs)
    assert th.equal(policy.configuration({**obs, "budget": np.array([2.0, 0.0], dtype=np.float32)}), mask)
    with pytest.raises(ValueError, match=r"K must be in 1\.\.16"):
        trained_model.predict({**obs, "budget": np.array([0.0, 0.0], dtype=np.float32)})
    with pytest.raises(ValueError, match=r"K must be in 1\.\.16"):
        policy.configuration({**obs, "budget": np.array([17.0, 0.0], dtype=np.float32)})


def test_bad_inputs_raise(trained_model):
    obs = toy_observations(2)
    with pytest.raises(ValueError, match=r"missing the keys \[.budget.\]"):
        trained_model.predict({key: obs[0][key] for key in ("observation", "task")})
    with pytest.raises(ValueError, match="one observation"):
        trained_model.policy.configuration(stack_observations(obs))
    # the cheapest configuration (one module: no routing runs) costs more than 2/16 of the full pass
    with pytest.raises(ValueError, match="smallest feasible target_budget is 3"):
        make_model(target_budget=1)
    for target in (0, 17, 2.5):
        with pytest.raises(ValueError, match=r"target_budget must be an integer module budget in 1\.\.16"):
            make_model(target_budget=target)
    with pytest.raises(ValueError, match="not in policy_kwargs"):
        make_model(policy_kwargs={**SMALL_POLICY, "target_budget": 8})
    with pytest.raises(ValueError, match="cost_weight"):
        make_model(cost_weight=-1.0)
    with pytest.raises(ValueError, match="Dict observation space"):
        D2NN("MultiInputPolicy", "Pendulum-v1")


def test_train_py_leaves_a_loadable_model(tmp_path):
    result = run_train_py(
        "d2nn",
        tmp_path,
        *("-n", "300", "--seed", "0", "--eval-freq", "-1", "-params"),
        "target_budget:8",
        "learning_starts:100",
        "batch_size:32",
        "policy_kwargs:dict(module_width=32, routing_width=16, net_arch=[32, 32])",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    saved = list((tmp_path / "logs" / "d2nn").glob("sb3_modec-ToyReach-v0_*/sb3_modec-ToyReach-v0.zip"))
    assert len(saved) == 1
    model = D2NN.load(saved[0])
    assert model.num_timesteps == 300 and model.target_budget == 8
    obs, _ = make_modec_env("sb3_modec/ToyReach-v0").reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)

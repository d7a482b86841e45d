import pytest
import torch as th
from helpers import TINY_POLICY

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.baselines.d2nn import D2NN
from sb3_modec.baselines.dsnet import DSNet
from sb3_modec.common.optimizers import default_optimizer_kwargs, make_adam


def fused(optimizer: th.optim.Optimizer) -> bool:
    return all(group.get("fused") is True for group in optimizer.param_groups)


def test_default_optimizer_kwargs_add_fused_only_for_adam_without_a_user_choice():
    assert default_optimizer_kwargs(th.optim.Adam, None) == {"fused": True}
    assert default_optimizer_kwargs(th.optim.AdamW, {"eps": 1e-5}) == {"eps": 1e-5, "fused": True}
    assert default_optimizer_kwargs(th.optim.Adam, {"foreach": False}) == {"foreach": False}
    assert default_optimizer_kwargs(th.optim.Adam, {"fused": False}) == {"fused": False}
    assert default_optimizer_kwargs(th.optim.SGD, None) == {}
    user = {"eps": 1e-5}
    default_optimizer_kwargs(th.optim.Adam, user)
    assert user == {"eps": 1e-5}  # the user's dict is not changed


def test_fused_adam_takes_the_steps_of_the_default_adam():
    th.manual_seed(0)
    net = th.nn.Sequential(th.nn.Linear(5, 16), th.nn.ReLU(), th.nn.Linear(16, 3))
    copy = th.nn.Sequential(th.nn.Linear(5, 16), th.nn.ReLU(), th.nn.Linear(16, 3))
    copy.load_state_dict(net.state_dict())
    optimizers = [make_adam(net.parameters(), lr=1e-2), th.optim.Adam(copy.parameters(), lr=1e-2, foreach=False)]
    assert fused(optimizers[0]) and not fused(optimizers[1])
    data = th.randn(64, 5)
    for _ in range(20):
        for model, optimizer in zip((net, copy), optimizers, strict=True):
            loss = model(data).pow(2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    for a, b in zip(net.parameters(), copy.parameters(), strict=True):
        assert th.allclose(a, b, atol=1e-5)
    assert not th.allclose(net[0].weight, th.nn.Linear(5, 16).weight)  # the steps moved the weights


@pytest.mark.parametrize("algo", [MoDeC, DSNet, D2NN])
def test_every_optimizer_of_an_algorithm_is_fused_and_stays_so_after_load(algo, tmp_path):
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2)
    policy_kwargs = TINY_POLICY if algo is MoDeC else None
    model = algo("MultiInputPolicy", env, policy_kwargs=policy_kwargs, learning_starts=20, batch_size=16, seed=0)
    model.learn(30)
    names = [name for name in vars(model) if name.endswith("optimizer")]
    optimizers = [model.actor.optimizer, model.critic.optimizer] + [getattr(model, name) for name in names]
    assert len(optimizers) >= 3 and all(fused(optimizer) for optimizer in optimizers)
    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", env=env)
    assert fused(loaded.actor.optimizer) and fused(loaded.critic.optimizer)
    assert all(fused(getattr(loaded, name)) for name in names)
    loaded.learn(10)


def test_a_user_optimizer_choice_stands():
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2)
    policy_kwargs = dict(TINY_POLICY, optimizer_kwargs=dict(foreach=False))
    model = MoDeC("MultiInputPolicy", env, policy_kwargs=policy_kwargs, learning_starts=20, batch_size=16)
    assert not fused(model.actor.optimizer) and not fused(model.critic.optimizer)

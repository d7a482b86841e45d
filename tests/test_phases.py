import copy

import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.callbacks import MoDeCPhaseCallback
from sb3_modec.modec.ims_training import action_distances
from sb3_modec.nets.masks import random_mask

PRETRAIN, JOINT, DISTILL = 1500, 500, 200  # long enough that the full policy moves: Dist between masks is not noise
POLICY = dict(module_width=32, routing_width=16, net_arch=[32, 32], ims_arch=[64, 64], ms_arch=[64])


class PhaseRecorder(BaseCallback):
    """Records the rollout selector after every step, and the actor when pre-training ends."""

    def __init__(self) -> None:
        super().__init__()
        self.selectors: dict[int, str] = {}
        self.actor_at_switch: dict[str, th.Tensor] | None = None

    def _on_step(self) -> bool:
        self.selectors[self.num_timesteps] = self.model.policy.selector
        if self.num_timesteps == self.model.pretrain_steps:
            self.actor_at_switch = copy.deepcopy(self.model.actor.state_dict())
        return True


def make_model(pretrain=PRETRAIN, joint=JOINT, distill=DISTILL, seed=0) -> MoDeC:
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2)
    return MoDeC(
        "MultiInputPolicy",
        env,
        policy_kwargs=POLICY,
        learning_starts=200,
        batch_size=64,
        learning_rate=1e-3,
        ims_learning_rate=1e-3,
        pretrain_steps=pretrain,
        joint_steps=joint,
        distill_steps=distill,
        seed=seed,
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    th.set_num_threads(1)
    model = make_model()
    folder = tmp_path_factory.mktemp("logs")
    model.set_logger(configure(str(folder), ["csv"]))
    recorder = PhaseRecorder()
    model.learn(PRETRAIN + JOINT + DISTILL, callback=[MoDeCPhaseCallback(), recorder], log_interval=1)
    return model, recorder, pd.read_csv(folder / "progress.csv")


def states(model: MoDeC, count: int = 256) -> dict[str, th.Tensor]:
    th.manual_seed(123)
    return model.replay_buffer.sample(count).observations


def test_phases_switch_at_the_configured_steps(trained):
    model, recorder, _ = trained
    expected = {
        "full": (1, PRETRAIN - 1),
        "ims": (PRETRAIN, PRETRAIN + JOINT - 1),
        "ms": (PRETRAIN + JOINT, PRETRAIN + JOINT + DISTILL),
    }
    for selector, (first, last) in expected.items():
        steps = [step for step, name in recorder.selectors.items() if name == selector]
        assert (min(steps), max(steps)) == (first, last), selector
    assert model.phase_at(model.num_timesteps) == "done"
    assert model.policy.selector == "ms"  # the user's selector is restored after training
    for name, value in model.policy.pretrained_actor.state_dict().items():
        assert th.equal(value, recorder.actor_at_switch[name])  # frozen when pre-training ended


def test_each_phase_logs_under_its_prefix(trained):
    _, _, progress = trained
    for key in ("pretrain/actor_loss", "joint/dist_k", "joint/selector_reward", "joint/ims_loss", "joint/rg_loss"):
        assert key in progress.columns and progress[key].notna().any(), key
    for key in ("distill/kd_loss", "distill/rl_loss", "distill/mask_agreement"):
        assert key in progress.columns and progress[key].notna().any(), key
    phases = progress["train/phase"].dropna().tolist()
    assert phases == sorted(phases) and {0, 1, 2} <= set(phases), "train/phase follows the schedule"
    assert not any(column.endswith("/phase") and column != "train/phase" for column in progress.columns)


@pytest.mark.parametrize("k", [2, 4, 8])
def test_iterative_selector_beats_random_masks(trained, k):
    model, _, _ = trained
    policy, obs = model.policy, states(model)
    observation, task = obs["observation"], obs["task"]
    budget = th.full((observation.shape[0],), k)
    ims, _, _ = policy.ims_selector.select(observation, task, budget)
    random = random_mask(budget, policy.total_modules, th.Generator().manual_seed(k))

    def mean_dist(masks):
        return action_distances(policy.actor, policy.pretrained_actor, observation, task, masks.unsqueeze(1)).mean()

    assert th.all(ims.sum(-1) == k)
    assert mean_dist(ims) < mean_dist(random)


def test_one_step_selector_agrees_with_iterative_more_than_random(trained):
    model, _, _ = trained
    policy, obs = model.policy, states(model)
    observation, task = obs["observation"], obs["task"]
    budget = th.randint(1, policy.total_modules + 1, (observation.shape[0],), generator=th.Generator().manual_seed(0))
    ims, _, _ = policy.ims_selector.select(observation, task, budget)
    ms = policy.ms_selector.select(observation, task, budget)
    random = random_mask(budget, policy.total_modules, th.Generator().manual_seed(1))
    assert th.equal(ms.sum(-1), budget.float())
    assert (ms * ims).sum() > (random * ims).sum()


def test_distances_run_each_distinct_state_and_mask_once(trained):
    model, _, _ = trained
    policy, obs = model.policy, states(model, 8)
    observation, task = obs["observation"].repeat_interleave(3, dim=0), obs["task"].repeat_interleave(3, dim=0)
    masks = random_mask(th.full((24,), 4), policy.total_modules, th.Generator().manual_seed(2))
    masks[1::3] = masks[0::3]  # per state: two selections share their mask, the third differs
    batch_sizes = []
    hook = policy.actor.base_net.register_forward_pre_hook(lambda _, args: batch_sizes.append((len(args[0]), len(args[2]))))
    try:
        distances = action_distances(policy.actor, policy.pretrained_actor, observation, task, masks.unsqueeze(1))
    finally:
        hook.remove()
    assert batch_sizes == [(8, 16)]  # one pass: the routing of 8 states, 8 states x 2 distinct masks
    with th.no_grad():
        target = policy.pretrained_actor.deterministic_action({"observation": observation, "task": task})
        expected = th.stack(
            [
                (policy.actor.deterministic_action({"observation": observation[[i]], "task": task[[i]]}, masks[i]) - target[i])
                .norm(dim=-1)
                .squeeze(0)
                for i in range(24)
            ]
        )
    assert th.allclose(distances.squeeze(1), expected, atol=1e-6)


def test_save_load_keeps_selectors_and_phase(trained, tmp_path):
    model, _, _ = trained
    env = make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2)
    obs = [env.reset(seed=i)[0] for i in range(8)]
    batch = {key: np.stack([o[key] for o in obs]) for key in obs[0]}
    batch["budget"][:, 0] = np.arange(1, 9)
    expected = {}
    for selector in ("ms", "ims"):
        model.policy.set_selector(selector)
        expected[selector] = model.predict(batch, deterministic=True)[0]
    model.save(tmp_path / "model.zip")
    loaded = MoDeC.load(tmp_path / "model.zip")
    for selector in ("ms", "ims"):
        loaded.policy.set_selector(selector)
        assert np.array_equal(loaded.predict(batch, deterministic=True)[0], expected[selector])
    assert loaded.phase_at(loaded.num_timesteps) == model.phase_at(model.num_timesteps)
    assert loaded.pretrained_actor_frozen
    model.policy.set_selector("ms")


def test_resume_continues_the_schedule(tmp_path):
    model = make_model(pretrain=150, joint=150, distill=100, seed=1)
    model.learn(220)  # stops inside the joint phase
    model.save(tmp_path / "mid.zip")
    loaded = MoDeC.load(tmp_path / "mid.zip", env=make_modec_env("sb3_modec/ToyReach-v0", num_tasks=2))
    frozen = copy.deepcopy(loaded.policy.pretrained_actor.state_dict())
    recorder = PhaseRecorder()
    loaded.learn(180, reset_num_timesteps=False, callback=recorder)
    assert loaded.num_timesteps == 400
    assert recorder.selectors[221] == "ims" and recorder.selectors[299] == "ims" and recorder.selectors[300] == "ms"
    for name, value in loaded.policy.pretrained_actor.state_dict().items():
        assert th.equal(value, frozen[name])  # not frozen again on resume


def test_bad_schedule_arguments():
    env = make_modec_env("sb3_modec/ToyReach-v0")
    with pytest.raises(ValueError, match="Phase lengths"):
        MoDeC("MultiInputPolicy", env, pretrain_steps=-1)
    with pytest.raises(ValueError, match="reptile_epsilon"):
        MoDeC("MultiInputPolicy", env, reptile_epsilon=0.0)
    with pytest.raises(ValueError, match="ims_train_freq"):
        MoDeC("MultiInputPolicy", env, ims_train_freq=0)


@pytest.mark.parametrize("train_freq", [1, 3])
def test_ims_train_freq_selects_from_every_state_once_per_update(train_freq, monkeypatch):
    """pi_ims updates every train_freq env steps, from all the states acted on since its last update."""
    calls, budgets, added = [], [], {}
    original = MoDeCPhaseCallback._joint_step

    def recording_step(self):
        calls.append(self.model.num_timesteps)
        budgets.append(int(self.model._last_obs["budget"][0, 0]))  # K of the state just acted on
        before = self.model.selection_buffer.position
        original(self)
        if self.model.selection_buffer.position != before:
            added[self.model.num_timesteps] = self.model.selection_buffer.position - before

    monkeypatch.setattr(MoDeCPhaseCallback, "_joint_step", recording_step)
    model = make_model(pretrain=200, joint=12, distill=0)
    model.ims_train_freq, model.ims_replay_states, model.ims_samples_per_state = train_freq, 0, 2
    model.learn(212)
    assert len(calls) >= 12 and list(added) == calls[train_freq - 1 :: train_freq]
    for update, step in enumerate(added):  # 2 selections of K picks from each state since the last update
        assert added[step] == 2 * sum(budgets[update * train_freq : (update + 1) * train_freq])

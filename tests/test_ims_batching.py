"""The joint phase's batched selection and selection rewards against a per-state loop (the reference).

The package selects for every (state, selection) row at once, one pi_ims call per pick step, and runs the
selection rewards (eq. 6) as one masked pass over all (state, prefix) pairs. Here the same work is done state by
state, with K sequential batch-1 selector calls per selection and one batch-1 masked pass per prefix, and the two
must agree on fixed seeds: same picks, masks and log-probabilities, same rewards.
"""

import pytest
import torch as th
from helpers import TINY_POLICY

from sb3_modec import MoDeC, make_modec_env
from sb3_modec.modec.ims_training import masked_action_distances, reference_actions, selection_rewards
from sb3_modec.nets.masks import random_mask
from sb3_modec.nets.selectors import IterativeModuleSelector

STATES, SELECTIONS = 6, 4


def per_state_selection(
    selector: IterativeModuleSelector, observation: th.Tensor, task: th.Tensor, k: th.Tensor, uniforms: th.Tensor
) -> tuple[list[list[int]], list[list[float]], list[th.Tensor]]:
    """
    Reference: each row selects alone, one batch-1 pi_ims call per pick, Gumbel-max on the given uniforms.

    :param uniforms: (max K, rows, N) the uniform draws of each pick step (the batched call's draws, in its order)
    :return: picks, log pi_ims of each pick, (k[b], N) prefix masks m_{0:i} of each row
    """
    picks, log_probs, prefixes = [], [], []
    for row in range(k.shape[0]):
        chosen = th.zeros(1, selector.num_modules)
        row_picks, row_log_probs, row_prefixes = [], [], []
        for step in range(int(k[row])):
            logits = selector.masked_logits(observation[row : row + 1], task[row : row + 1], k[row : row + 1], chosen)
            noisy = logits - th.log(-th.log(uniforms[step, row : row + 1].clamp_min(1e-9)))  # Gumbel-max
            pick = int(noisy.argmax(-1))
            row_log_probs.append(float(th.log_softmax(logits, dim=-1)[0, pick]))
            chosen = chosen.clone()
            chosen[0, pick] = 1.0
            row_picks.append(pick)
            row_prefixes.append(chosen[0])
        picks.append(row_picks)
        log_probs.append(row_log_probs)
        prefixes.append(th.stack(row_prefixes))
    return picks, log_probs, prefixes


def joint_rows(policy, seed: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """R selections' rows for each of some states, as the joint phase builds them (states repeated R times)."""
    generator = th.Generator().manual_seed(seed)
    observation_dim, num_tasks = policy.ims_selector.observation_dim, policy.ims_selector.num_tasks
    observation = th.randn(STATES, observation_dim, generator=generator)
    task = th.eye(num_tasks)[th.randint(0, num_tasks, (STATES,), generator=generator)]
    k = th.randint(1, policy.total_modules + 1, (STATES,), generator=generator)
    k[0] = policy.total_modules  # one row with every module picked
    return (
        observation.repeat_interleave(SELECTIONS, dim=0),
        task.repeat_interleave(SELECTIONS, dim=0),
        k.repeat_interleave(SELECTIONS, dim=0),
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_selection_equals_the_per_state_loop(tiny_model, seed):
    selector = tiny_model.policy.ims_selector
    observation, task, k = joint_rows(tiny_model.policy, seed)
    steps, rows = int(k.max()), k.shape[0]
    th.manual_seed(seed)
    with th.no_grad():
        masks, picks, prefixes = selector.select(observation, task, k, deterministic=False)
    th.manual_seed(seed)  # the same draws: select() takes one (max K, rows, N) uniform tensor
    uniforms = th.rand(steps, rows, selector.num_modules)
    with th.no_grad():
        reference = per_state_selection(selector, observation, task, k, uniforms)
        reference_picks, reference_log_probs, reference_prefixes = reference
        chosen_before = th.cat([th.zeros_like(prefixes[:, :1]), prefixes[:, :-1]], dim=1)
        valid = picks >= 0
        per_pick = [tensor.unsqueeze(1).expand(-1, steps, *tensor.shape[1:])[valid] for tensor in (observation, task, k)]
        log_probs = selector.log_prob(*per_pick, chosen_before[valid], picks[valid])
    assert th.equal(valid.sum(1), k)
    offset = 0
    for row in range(rows):
        count = int(k[row])
        assert picks[row, :count].tolist() == reference_picks[row]
        assert th.equal(prefixes[row, :count], reference_prefixes[row])
        assert th.equal(masks[row], reference_prefixes[row][-1])
        assert th.allclose(log_probs[offset : offset + count], th.tensor(reference_log_probs[row]), atol=1e-5)
        offset += count
    # the R selections from one state are different draws (the leave-one-out baseline needs that)
    assert not all(th.equal(prefixes[0], prefixes[s]) for s in range(1, SELECTIONS))


@pytest.mark.parametrize("seed", [0, 1])
def test_batched_selection_rewards_equal_the_per_prefix_passes(tiny_model, seed):
    policy = tiny_model.policy
    observation, task, k = joint_rows(policy, seed)
    th.manual_seed(seed)
    with th.no_grad():
        _, _, prefixes = policy.ims_selector.select(observation, task, k, deterministic=False)
    target = reference_actions(policy.pretrained_actor, observation, task)
    rewards, final_distance = selection_rewards(policy.actor, target, observation, task, prefixes, k)
    for row in range(k.shape[0]):
        obs = {"observation": observation[row : row + 1], "task": task[row : row + 1]}
        previous = float(target[row].norm())  # Dist(0): the zero action
        count = int(k[row])
        for step in range(count):
            with th.no_grad():  # batch 1, one (N,) mask: the sparse pass computes only the selected modules
                action = policy.actor.deterministic_action(obs, prefixes[row, step])
            distance = float((target[row] - action[0]).norm())
            assert rewards[row, step].item() == pytest.approx(previous - distance, abs=1e-5)  # eq. 6
            previous = distance
        assert final_distance[row].item() == pytest.approx(previous, abs=1e-5)
        assert th.all(rewards[row, count:] == 0)


@pytest.mark.parametrize("layers,modules", [(4, 4), (8, 8)])  # 8 x 8: 64 mask bits, too many for one int64 key
def test_deduplicated_distances_equal_one_pass_per_pair(layers, modules):
    """Duplicate (state, mask) pairs are run once and the routing once per state; the distances are unchanged."""
    policy_kwargs = dict(TINY_POLICY, num_layers=layers, num_modules=modules)
    model = MoDeC("MultiInputPolicy", make_modec_env("sb3_modec/ToyReach-v0", num_modules=layers * modules), seed=0,
                  policy_kwargs=policy_kwargs)  # fmt: skip
    actor, total = model.policy.actor, layers * modules
    observation, task, k = joint_rows(model.policy, 0)
    generator = th.Generator().manual_seed(0)
    masks = random_mask(th.randint(1, total + 1, (k.shape[0] * 3,), generator=generator), total, generator)
    masks = masks.view(k.shape[0], 3, total)
    masks[1::2, 1] = masks[1::2, 0]  # duplicates within a row, and across the R rows of one state
    target = th.randn(k.shape[0], actor.action_space.shape[0], generator=generator)
    distances = masked_action_distances(actor, target, observation, task, masks)
    for row in range(k.shape[0]):
        obs = {"observation": observation[row : row + 1], "task": task[row : row + 1]}
        for column in range(3):
            with th.no_grad():
                action = actor.deterministic_action(obs, masks[row, column])
            assert distances[row, column].item() == pytest.approx(float((target[row] - action[0]).norm()), abs=1e-5)

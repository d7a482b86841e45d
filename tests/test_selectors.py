import copy

import pytest
import torch as th

from sb3_modec.modec.ims_training import (
    SelectionBuffer,
    discounted_returns,
    leave_one_out_advantages,
    reinforce_loss,
    reptile_step,
)
from sb3_modec.nets.selectors import IterativeModuleSelector, OneStepModuleSelector

OBS_DIM, NUM_TASKS, N, BATCH = 5, 3, 16, 7


def inputs(batch: int = BATCH) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    generator = th.Generator().manual_seed(0)
    observation = th.randn(batch, OBS_DIM, generator=generator)
    task = th.eye(NUM_TASKS)[th.randint(0, NUM_TASKS, (batch,), generator=generator)]
    k = th.randint(1, N + 1, (batch,), generator=generator)
    return observation, task, k


@pytest.mark.parametrize("deterministic", [True, False])
def test_iterative_selection_has_exactly_k_distinct_picks(deterministic):
    th.manual_seed(0)
    selector = IterativeModuleSelector(OBS_DIM, NUM_TASKS, N)
    observation, task, k = inputs()
    masks, picks, prefixes = selector.select(observation, task, k, deterministic=deterministic)
    assert th.equal(masks.sum(-1).long(), k)
    for row in range(BATCH):
        chosen = picks[row, : k[row]].tolist()
        assert len(set(chosen)) == k[row] and all(p == -1 for p in picks[row, k[row] :].tolist())
        assert th.equal(prefixes[row, : k[row]].sum(-1).long(), th.arange(1, k[row] + 1))
    assert th.equal(prefixes[th.arange(BATCH), k - 1], masks)


def test_log_prob_is_a_distribution_over_unchosen_modules_that_sampling_follows():
    th.manual_seed(0)
    selector = IterativeModuleSelector(OBS_DIM, NUM_TASKS, N, hidden=[16])
    observation, task, k = inputs(1)
    chosen = th.zeros(1, N)
    chosen[0, [2, 5]] = 1
    with th.no_grad():
        probs = th.cat([selector.log_prob(observation, task, k, chosen, th.tensor([j])).exp() for j in range(N)])
    assert th.allclose(probs.sum(), th.tensor(1.0)) and th.all(probs[[2, 5]] == 0)
    # the first pick of select() (from no module chosen) is a draw from log_prob's categorical
    none_chosen = th.zeros(1, N)
    with th.no_grad():
        first = th.cat([selector.log_prob(observation, task, k, none_chosen, th.tensor([j])).exp() for j in range(N)])
        draws = 20_000
        one = th.ones(draws, dtype=th.long)
        _, picks, _ = selector.select(observation.expand(draws, -1), task.expand(draws, -1), one, deterministic=False)
    frequencies = th.bincount(picks[:, 0], minlength=N).float() / picks.shape[0]
    assert th.allclose(frequencies, first, atol=0.015)


def test_one_step_selection_has_exactly_k_ones_and_straight_through_gradient():
    th.manual_seed(0)
    selector = OneStepModuleSelector(OBS_DIM, NUM_TASKS, N)
    observation, task, k = inputs()
    assert th.equal(selector.select(observation, task, k).sum(-1).long(), k)
    assert th.equal(selector.select(observation, task, k, noise=1.0).sum(-1).long(), k)
    scores = selector.scores(observation, task, k)
    masks = selector.straight_through(scores, k)
    assert th.all((masks == 0) | (masks == 1)) and th.equal(masks.sum(-1).long(), k)
    (masks * th.randn_like(masks)).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in selector.parameters())


def test_selector_costs():
    ims = IterativeModuleSelector(OBS_DIM, NUM_TASKS, N, hidden=[8])
    ms = OneStepModuleSelector(OBS_DIM, NUM_TASKS, N, hidden=[8])
    assert ims.flops(4) == 4 * ((OBS_DIM + NUM_TASKS + 1 + N) * 8 + 8 * N)
    assert ms.flops(4) == ms.flops(16) == (OBS_DIM + NUM_TASKS + 1) * 8 + 8 * N


def test_discounted_returns_and_leave_one_out():
    rewards = th.tensor([[1.0, 2.0, 3.0]])
    assert th.allclose(discounted_returns(rewards, 0.5), th.tensor([[2.75, 3.5, 3.0]]))
    assert th.allclose(discounted_returns(rewards, 1.0), th.tensor([[6.0, 5.0, 3.0]]))
    returns = th.tensor([[[1.0], [3.0], [5.0]]])  # one state, three selections
    assert th.allclose(leave_one_out_advantages(returns), th.tensor([[[-3.0], [0.0], [3.0]]]))
    with pytest.raises(ValueError, match="at least 2"):
        leave_one_out_advantages(returns[:, :1])


def test_selection_buffer_is_a_fifo():
    buffer = SelectionBuffer(4, OBS_DIM, NUM_TASKS, N, 2, th.device("cpu"))
    for start in (0, 3):
        picks = th.arange(start, start + 3)
        buffer.add(
            observation=th.zeros(3, OBS_DIM),
            task=th.zeros(3, NUM_TASKS),
            k=th.ones(3, dtype=th.long),
            chosen=th.zeros(3, N),
            pick=picks,
            advantages=th.zeros(3),
            prefix=th.zeros(3, N),
            target=th.zeros(3, 2),
        )
    assert len(buffer) == 4
    assert sorted(buffer.pick.tolist()) == [2, 3, 4, 5]  # the oldest two were overwritten


def reinforce_batches(count: int) -> list[dict[str, th.Tensor]]:
    generator = th.Generator().manual_seed(1)
    observation, task, k = inputs(32)
    return [
        dict(
            observation=observation,
            task=task,
            k=k,
            chosen=th.zeros(32, N),
            pick=th.randint(0, N, (32,), generator=generator),
            advantages=th.randn(32, generator=generator),
        )
        for _ in range(count)
    ]


@pytest.mark.parametrize("epsilon", [0.25, 0.5])
def test_reptile_moves_the_weights_by_epsilon_of_the_inner_update(epsilon):
    th.manual_seed(0)
    selector = IterativeModuleSelector(OBS_DIM, NUM_TASKS, N, hidden=[16])
    inner = copy.deepcopy(selector)
    batches = reinforce_batches(3)
    reptile_step(inner, th.optim.SGD(inner.parameters(), lr=0.1), batches, epsilon=1.0)  # plain k inner updates
    outer = copy.deepcopy(selector)
    losses = reptile_step(outer, th.optim.SGD(outer.parameters(), lr=0.1), batches, epsilon=epsilon)
    assert len(losses) == 3
    for start, full_update, stepped in zip(selector.parameters(), inner.parameters(), outer.parameters(), strict=True):
        assert th.allclose(stepped - start, epsilon * (full_update - start), atol=1e-6)
        assert not th.allclose(full_update, start)


def test_reinforce_raises_the_probability_of_advantaged_picks():
    th.manual_seed(0)
    selector = IterativeModuleSelector(OBS_DIM, NUM_TASKS, N, hidden=[16])
    observation, task, k = inputs(32)
    batch = dict(
        observation=observation,
        task=task,
        k=k,
        chosen=th.zeros(32, N),
        pick=th.full((32,), 3),
        advantages=th.ones(32),
    )
    before = selector.log_prob(observation, task, k, th.zeros(32, N), th.full((32,), 3)).exp().mean()
    optimizer = th.optim.SGD(selector.parameters(), lr=0.5)
    optimizer.zero_grad()
    reinforce_loss(selector, batch).backward()
    optimizer.step()
    after = selector.log_prob(observation, task, k, th.zeros(32, N), th.full((32,), 3)).exp().mean()
    assert after > before

"""Training of the iterative module selector pi_ims: selection rewards (eq. 6), REINFORCE (eq. 10), Reptile (eq. 11).

Choices where the paper is vague:

* Dist is measured against the full-mask action of the frozen pre-trained actor bar-pi_base, the target of
  L_RG (eq. 9), rather than of the current pi_base. Algorithm 1 resets pi_base to bar-pi_base at every episode
  start, so there the two coincide up to one episode's updates; we keep the fine-tuned base across episodes
  and use the frozen reference so pi_ims and L_RG pull towards the same action. Measured against the drifting
  full pi_base instead, L_RG made every masked action close to bar-pi_base and the selection rewards lost their
  signal (pi_ims no better than random masks on the toy env).

* ``Dist(0)`` (no module chosen yet) is measured against the zero action. It is the same for every selection
  from a state, so it shifts all returns G_i of that state equally and leaves the policy gradient unbiased.
* G_i is the discounted sum of the rewards from pick i on (``gamma=1`` by default: the rewards telescope to
  ``Dist(i - 1) - Dist(K)``, the distance pick i and the later ones remove). REINFORCE minimises
  ``-log pi_ims(pick) * A_i`` (eq. 10 writes the loss without the sign, which would descend the wrong way), with
  a leave-one-out baseline: pi_ims makes R selections from each state and A_i is G_i minus the mean G_i of the
  other R - 1 selections at the same pick index. Without a per-state baseline the returns mostly measure the
  state (how far the full action is from zero), not the pick, and pi_ims learned no better than random masks.
* D_ims is a FIFO of the most recent picks (REINFORCE is on-policy: a small buffer keeps the samples close to
  the current pi_ims) and is not saved with the model.
"""

from __future__ import annotations

import torch as th

from sb3_modec.modec.policies import MoDeCActor
from sb3_modec.nets.selectors import IterativeModuleSelector


def reference_actions(reference: MoDeCActor, observation: th.Tensor, task: th.Tensor) -> th.Tensor:
    """
    Full-mask deterministic actions of the reference actor (no gradient): the target of Dist and of L_RG.

    :param reference: The frozen pre-trained actor bar-pi_base
    :param observation: (B, obs) states
    :param task: (B, tasks) task one-hots
    :return: (B, action_dim) actions
    """
    with th.no_grad():
        return reference.deterministic_action({"observation": observation, "task": task})


def masked_action_distances(
    actor: MoDeCActor,
    target: th.Tensor,
    observation: th.Tensor,
    task: th.Tensor,
    masks: th.Tensor,
    valid: th.Tensor | None = None,
) -> th.Tensor:
    """
    Dist(m) = || target - pi_base(s, task, m) || for a stack of masks per state (no gradient).

    Identical (state, task, mask) inputs are run once: the R selections from one state often share their first
    picks (all of them, once pi_ims is confident), so the masked passes are deduplicated before the actor runs (on
    integer keys: the state's index among the distinct states and the mask's bits), and the routing, which the mask
    does not change, runs once per distinct state.

    :param actor: The base actor pi_base, run with the masks
    :param target: (B, action_dim) target actions (see :func:`reference_actions`)
    :param observation: (B, obs) flat states
    :param task: (B, tasks) task one-hots
    :param masks: (B, S, N) masks, S per state
    :param valid: Optional (B, S) bool: only these (state, mask) pairs are run, the others get distance 0
    :return: (B, S) distances
    """
    batch_size, steps, num_modules = masks.shape
    if valid is None:
        valid = th.ones(batch_size, steps, dtype=th.bool, device=masks.device)
    rows, columns = valid.nonzero(as_tuple=True)
    distances = th.zeros(batch_size, steps, device=masks.device)
    if rows.numel() == 0:
        return distances
    states, state_of_row = th.unique(th.cat([observation, task], dim=1), dim=0, return_inverse=True)
    pair_states, pair_masks = state_of_row[rows], masks[rows, columns]
    if num_modules + states.shape[0].bit_length() <= 62:  # (state, mask) as one int64 key
        bits = 1 << th.arange(num_modules, device=masks.device)
        keys = pair_states * (1 << num_modules) + (pair_masks.long() * bits).sum(dim=1)
        _, inverse = th.unique(keys, return_inverse=True)
    else:
        _, inverse = th.unique(th.cat([pair_states.unsqueeze(1).float(), pair_masks], dim=1), dim=0, return_inverse=True)
    first = th.empty(int(inverse.max()) + 1, dtype=th.long, device=masks.device)
    first.scatter_(0, inverse, th.arange(inverse.shape[0], device=masks.device))  # one pair per distinct input
    obs_dim = observation.shape[1]
    with th.no_grad():
        obs = {"observation": states[:, :obs_dim], "task": states[:, obs_dim:]}
        masked = actor.deterministic_action(obs, pair_masks[first], state_index=pair_states[first])[inverse]
    distances[rows, columns] = (masked - target[rows]).norm(dim=-1)
    return distances


def action_distances(
    actor: MoDeCActor, reference: MoDeCActor, observation: th.Tensor, task: th.Tensor, masks: th.Tensor
) -> th.Tensor:
    """
    Dist(m) = || reference(s, task, m_full) - pi_base(s, task, m) || for a stack of masks per state (no gradient).

    :param actor: The base actor pi_base, run with the masks
    :param reference: The actor whose full-mask action is the target (see the module docstring)
    :param observation: (B, obs) states
    :param task: (B, tasks) task one-hots
    :param masks: (B, S, N) masks, S per state
    :return: (B, S) distances
    """
    return masked_action_distances(actor, reference_actions(reference, observation, task), observation, task, masks)


def selection_rewards(
    actor: MoDeCActor, target: th.Tensor, observation: th.Tensor, task: th.Tensor, prefixes: th.Tensor, k: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """
    Rewards of each pick, eq. 6: r_i = Dist(i - 1) - Dist(i).

    Only the K prefixes of each state are run through the base actor (rows past ``k[b]`` are padding).

    :param actor: The base actor pi_base
    :param target: (B, action_dim) actions Dist is measured against (see :func:`reference_actions`)
    :param observation: (B, obs) states
    :param task: (B, tasks) task one-hots
    :param prefixes: (B, S, N) masks m_{0:i} after each pick (rows past k[b] are not used)
    :param k: (B,) module budgets
    :return: rewards (B, S) (zero past k[b]); Dist(K) of the final masks (B,)
    """
    valid = th.arange(prefixes.shape[1], device=k.device).unsqueeze(0) < k.unsqueeze(1)
    distances = masked_action_distances(actor, target, observation, task, prefixes, valid)
    start = target.norm(dim=-1, keepdim=True)  # Dist(0)
    previous = th.cat([start, distances[:, :-1]], dim=1)
    rewards = (previous - distances) * valid  # eq. 6
    return rewards, distances.gather(1, (k - 1).unsqueeze(1)).squeeze(1)


def leave_one_out_advantages(returns: th.Tensor) -> th.Tensor:
    """
    A = G - mean of G over the other selections from the same state (same pick index).

    :param returns: (B, R, S) returns of R >= 2 selections from each of B states
    """
    count = returns.shape[1]
    if count < 2:
        raise ValueError(f"A leave-one-out baseline needs at least 2 selections per state, got {count}")
    return returns - (returns.sum(dim=1, keepdim=True) - returns) / (count - 1)


def discounted_returns(rewards: th.Tensor, gamma: float) -> th.Tensor:
    """
    G_i = sum_{j >= i} gamma^(j - i) r_j along the picks (dim 1).

    :param rewards: (B, S) rewards, zero past each row's last pick
    :param gamma: Discount
    """
    returns = th.zeros_like(rewards)
    running = th.zeros_like(rewards[:, 0])
    for step in reversed(range(rewards.shape[1])):
        running = rewards[:, step] + gamma * running
        returns[:, step] = running
    return returns


class SelectionBuffer:
    """
    D_ims: a FIFO of selection picks ((s, task, K, m_{0:i-1}), pick, advantage of G_i), the mask after the pick
    and the frozen bar-pi_base's full-mask action in s (the L_RG target, eq. 9: bar-pi_base does not change in
    the joint phase, so the action computed for the selection rewards is stored instead of recomputed at every
    gradient step).

    :param capacity: Number of picks kept
    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param num_modules: Total number of modules N
    :param action_dim: Size of the action
    :param device: Torch device
    """

    fields = ("observation", "task", "k", "chosen", "pick", "advantages", "prefix", "target")

    def __init__(
        self, capacity: int, observation_dim: int, num_tasks: int, num_modules: int, action_dim: int, device: th.device
    ) -> None:
        if capacity < 1:
            raise ValueError(f"The selection buffer capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.observation = th.zeros(capacity, observation_dim, device=device)
        self.task = th.zeros(capacity, num_tasks, device=device)
        self.k = th.zeros(capacity, dtype=th.long, device=device)
        self.chosen = th.zeros(capacity, num_modules, device=device)
        self.pick = th.zeros(capacity, dtype=th.long, device=device)
        self.advantages = th.zeros(capacity, device=device)
        self.prefix = th.zeros(capacity, num_modules, device=device)
        self.target = th.zeros(capacity, action_dim, device=device)
        self.position = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **fields: th.Tensor) -> None:
        """Append picks; every field is a tensor with the same first dimension (observation, task, k, ...)."""
        missing = set(self.fields) - set(fields)
        if missing:
            raise ValueError(f"Selection buffer fields missing: {sorted(missing)}")
        count = fields["pick"].shape[0]
        index = (self.position + th.arange(count)) % self.capacity
        for name, value in fields.items():
            getattr(self, name)[index] = value
        self.position = (self.position + count) % self.capacity
        self.size = min(self.size + count, self.capacity)

    def sample(self, batch_size: int) -> dict[str, th.Tensor]:
        """Uniform minibatch of stored picks."""
        if self.size == 0:
            raise ValueError("The selection buffer is empty")
        index = th.randint(0, self.size, (batch_size,))
        return {name: getattr(self, name)[index] for name in self.fields}


def reinforce_loss(selector: IterativeModuleSelector, batch: dict[str, th.Tensor]) -> th.Tensor:
    """REINFORCE loss of eq. 10 on stored picks and their advantages."""
    log_prob = selector.log_prob(batch["observation"], batch["task"], batch["k"], batch["chosen"], batch["pick"])
    return -(log_prob * batch["advantages"]).mean()


def reptile_step(
    selector: IterativeModuleSelector, optimizer: th.optim.Optimizer, batches: list[dict[str, th.Tensor]], epsilon: float
) -> list[float]:
    """
    k inner updates from the current weights, then the Reptile outer step of eq. 11:
    ``pi_ims <- pi_ims + epsilon * (pi_ims^k - pi_ims)``.

    :param selector: pi_ims
    :param optimizer: Its optimizer (used for the inner updates)
    :param batches: One minibatch per inner update (k = len(batches))
    :param epsilon: Outer step size in (0, 1]
    :return: The inner losses
    """
    initial = [parameter.detach().clone() for parameter in selector.parameters()]
    losses = []
    for batch in batches:
        loss = reinforce_loss(selector, batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    with th.no_grad():
        for parameter, start in zip(selector.parameters(), initial, strict=True):
            parameter.copy_(start + epsilon * (parameter - start))  # eq. 11
    return losses

"""RL-AA (Chang et al. 2021, RL via an asymmetric architecture) as a multi-task SAC baseline.

What the original does: a hierarchical policy for deployment-time savings. The low level is a small and a large
policy; a high-level policy decides at every step which of them acts, and is trained by RL on the environment's
reward minus a cost for running the large policy.

What the MoDeC paper changes: a wider range of low-level policies, each with its own inference time, to adapt to
several time constraints.

What this adaptation does, and why:

* **Low level**: a family of SAC actors of increasing size with no shared weights (``budget_fractions``: 5 actors
  costing 1/16 .. 1 of the full pass by default, see :mod:`sb3_modec.baselines.rlaa.policies`). All learn with the
  multi-task SAC loss (eq. 3) against one shared critic: the largest is :class:`MultiTaskSAC`'s actor (its
  ``action_log_prob``, which also sets the per-task temperatures and the critic's soft target), each smaller one
  adds its own eq. 3 term with the same temperatures through :meth:`RLAA._extra_actor_losses`. One critic keeps
  the comparison on MoDeC's footing (one value function per model) and makes the high-level rewards of the actors
  comparable; it is the soft Q of the largest actor, which the smaller ones improve on as in policy iteration.
* **High level** (the policy's ``gate``, :class:`sb3_modec.nets.budget_gate.BudgetGate`): a categorical over the
  actors conditioned on (state, task, K / N), the actors over the budget masked out with sb3-contrib's
  ``MaskableCategoricalDistribution``, so an infeasible actor is never picked. It is trained by policy gradient on
  a one-step surrogate of the original's switching MDP: the reward of picking actor i in state s is
  ``Q(s, a_i(s)) - cost_weight * cost_i`` (a_i the actor's deterministic action, cost_i its pass's fraction of the
  full pass, Q the shared critic: the return of acting with a_i now and the full policy after). As every actor's
  reward can be computed on a replay batch, the gradient is the exact expectation over the feasible actors
  (REINFORCE with every action enumerated, no sampling variance), plus an entropy bonus ``gate_ent_coef``. The
  original's sequential credit assignment over switches is not modelled: a careful one-step choice that needs no
  high-level transitions in the replay buffer. ``cost_weight`` is in the critic's units (return per full-cost
  pass); the budget itself is enforced by the mask, so the default is small (0.01, a few percent of one step's
  reward on the toy env): the cost term makes the cheaper actors win where the larger ones are not worth more, and
  otherwise leaves the choice to the budget. A larger weight trades success for FLOPs below the budget, the
  original's trade-off.
* **Rollouts** act with the actor the high-level policy samples for the episode's K, so the replay buffer holds the
  states every actor visits.

Paper: https://arxiv.org/abs/2105.14471 (Chang, Chen, Kuo, Lee: "Reducing the Deployment-Time Inference Control
Costs of Deep Reinforcement Learning Agents via an Asymmetric Architecture", ICRA 2021)
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import DictReplayBufferSamples

from sb3_modec.baselines.budgeted import BudgetGatedSAC
from sb3_modec.baselines.rlaa.policies import RLAAPolicy


class RLAA(BudgetGatedSAC):
    """
    RL-AA: a family of multi-task SAC actors of increasing size and a high-level policy that picks one per step.

    :param policy: ``"MultiInputPolicy"`` (:class:`RLAAPolicy`) or a subclass
    :param env: Env with the package's Dict observation (see :func:`sb3_modec.common.wrappers.make_modec_env`)
    :param cost_weight: Weight of an actor's cost fraction in the high-level reward, in the critic's (return) units
    :param gate_ent_coef: Entropy bonus of the high-level policy, in the same units
    :param gate_learning_rate: Learning rate of the high-level policy
    :param kwargs: :class:`stable_baselines3.SAC` arguments. ``ent_coef="auto"`` learns one temperature per task.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[misc]
        "MultiInputPolicy": RLAAPolicy,
        "RLAAPolicy": RLAAPolicy,
    }
    policy: RLAAPolicy

    def __init__(
        self,
        policy: str | type[RLAAPolicy],
        env: Any,
        cost_weight: float = 0.01,
        gate_ent_coef: float = 0.01,
        gate_learning_rate: float = 1e-3,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if cost_weight < 0 or gate_ent_coef < 0:
            raise ValueError(f"cost_weight and gate_ent_coef must be >= 0, got {cost_weight}, {gate_ent_coef}")
        self.cost_weight = cost_weight
        self.gate_ent_coef = gate_ent_coef
        super().__init__(policy, env, gate_learning_rate=gate_learning_rate, _init_setup_model=_init_setup_model, **kwargs)

    def _extra_actor_losses(
        self, replay_data: DictReplayBufferSamples, ent_coef: th.Tensor, weights: th.Tensor
    ) -> list[tuple[str, float, th.Tensor]]:
        """Eq. 3 for every smaller actor, against the shared critic, with the largest actor's temperatures."""
        obs = replay_data.observations
        count = self.policy.num_configurations - 1
        if count == 0:
            return []
        actions, log_probs = zip(*(self.actor.action_log_prob(obs, index) for index in range(count)), strict=True)
        q_values = self._min_q(obs, list(actions))  # (B, count)
        losses = []
        for index in range(count):
            loss = (weights * (ent_coef * log_probs[index].reshape(-1, 1) - q_values[:, index : index + 1])).mean()  # eq. 3
            losses.append((f"train/actor_loss_{index}", 1.0, loss))
        return losses

    def _min_q(self, obs: dict[str, th.Tensor], actions: list[th.Tensor]) -> th.Tensor:
        """(B, len(actions)) the critics' minimum Q of each action batch, in one critic call over the stacked batches."""
        stacked = {key: value.repeat(len(actions), *([1] * (value.dim() - 1))) for key, value in obs.items()}
        q_values = th.cat(self.critic(stacked, th.cat(actions, dim=0)), dim=1).min(dim=1)[0]
        return q_values.view(len(actions), -1).T

    def high_level_rewards(self, replay_data: DictReplayBufferSamples) -> th.Tensor:
        """(B, C) reward of each actor per state: ``Q(s, a_i(s)) - cost_weight * cost_i``."""
        obs = replay_data.observations
        gate = self.policy.gate
        costs = th.tensor([flops / gate.full_flops for flops in gate.pass_flops], device=self.device)
        with th.no_grad():
            actions = [self.actor.deterministic_action(obs, index) for index in range(self.policy.num_configurations)]
            return self._min_q(obs, actions) - self.cost_weight * costs

    def _gate_loss(self, replay_data: DictReplayBufferSamples, k: th.Tensor) -> tuple[th.Tensor, dict[str, float]]:
        """Policy gradient of the high-level policy: minus the expected reward over the feasible actors, minus entropy."""
        obs = replay_data.observations
        rewards = self.high_level_rewards(replay_data)
        distribution = self.policy.gate.distribution(obs["observation"].flatten(1).float(), obs["task"].float(), k)
        probs = distribution.distribution.probs  # zero on the masked (infeasible) actors
        feasible = self.policy.gate.feasible_mask(k)
        expected = (probs * rewards.masked_fill(~feasible, 0.0)).sum(1)
        entropy = distribution.entropy()
        assert entropy is not None
        loss = -(expected + self.gate_ent_coef * entropy).mean()
        mode = distribution.mode()
        best = rewards.masked_fill(~feasible, float("-inf")).argmax(1)
        return loss, {
            "gate_mean_actor": mode.float().mean().item(),
            "gate_best_agreement": (mode == best).float().mean().item(),
        }

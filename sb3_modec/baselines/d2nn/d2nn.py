"""D2NN (Liu and Deng, AAAI 2018, "Dynamic Deep Neural Networks"): a per-condition module-selection baseline.

**The original.** A feed-forward DAG of regular modules augmented with *control nodes*: sub-networks whose
discrete outputs decide which downstream modules execute for the current input. Regular modules and control
nodes are trained jointly end to end, backpropagation for the regular modules and reinforcement learning for the
control decisions, with a reward of task performance minus a weighted computation cost of the modules that ran.
One trade-off weight gives one model.

**What the MoDeC paper changed.** It "shares a common base network structure" with MoDeC (the soft-modular
net), and uses "individual networks specifically learned for each constraint condition": one model per
(device, budget) condition.

**This adaptation** (choices where neither paper fixes the continuous-control RL details):

* Base net: MoDeC's soft-modular actor, the same class and sizes (:class:`sb3_modec.modec.policies.MoDeCActor`),
  so the full-capacity nets have the same multiply-adds; the control nodes add one small MLP pass (see
  :mod:`sb3_modec.baselines.d2nn.policies`).
* Condition: the hyperparameter ``target_budget`` K_target in 1..N, a pass cost of at most K_target / N of the
  full net's multiply-adds (the budget interface of :mod:`sb3_modec.baselines.budgets`), so a (device, budget)
  cell uses the model of the largest target its calibration says fits. A target no configuration can meet (the
  cheapest, one module, costs more) is a ``ValueError``. Each condition trains from scratch (no shared
  pre-trained checkpoint): one zoo run of ``n_timesteps`` env steps per condition.
* Control nodes: one MLP over (state, task) with an independent Bernoulli keep decision per module (SB3's
  ``BernoulliDistribution``); the budget K of the observation is not an input (one model, one condition). At
  inference a module runs when its keep probability exceeds 1/2. A decision that keeps no module keeps the most
  likely one (the base net needs one); in training that row's log-probability is then slightly off, which is
  rare once the nodes have learned and only adds noise to REINFORCE.
* Control-node reward (the original's "performance minus cost"): ``r(m) = -|| a(s, m) - a(s, m_full) || -
  cost_weight * max(0, cost(m) / cost(m_full) - K_target / N)`` with ``a`` the actor's deterministic action and
  ``cost`` the pass's multiply-adds (control nodes included; no cost term for K_target = N, which admits every
  configuration: see :attr:`~sb3_modec.baselines.per_condition.PerConditionSAC.target_fraction`). Performance is
  the distance to the full net's action rather than the critic's Q: it is the quantity MoDeC's selector
  optimises (eq. 6), so the two methods differ in the selection procedure and the per-condition training, not in
  what a good selection means, and it has the same scale on every env (Q values do not). The hinge charges only
  cost above the condition, the soft cost of a per-condition method: a model is trained towards its target, not
  forced under it, and the evaluation measures the cost of what it actually runs. With ``cost_weight=10``, one
  module over the target (about 1/20 of the full pass of a 4 x 4 net) costs about 0.5 of reward, the order of the
  action distances (actions lie in [-1, 1]).
* Control-node learning: REINFORCE on the replay batch of every gradient step, one Bernoulli draw per state, a
  learned state-value baseline (``value_net``, trained by MSE on the rewards, not part of the inference pass),
  and an entropy bonus ``selector_ent_coef`` against an early collapse of the decisions. The control nodes have
  their own Adam optimizer (``selector_learning_rate``).
* Regular modules: MultiTaskSAC's loss at full capacity (eq. 3, the shared objective of every method), plus the
  same SAC actor loss on the masks the control nodes drew (weight ``mask_loss_weight``): the original trains the
  regular modules on the sub-networks that executed, so the sub-networks the control nodes pick are good.
* Rollouts act with the control nodes' stochastic decisions (the deployed policy, exploring).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from torch.nn import functional as F

from sb3_modec.baselines.d2nn.policies import D2NNPolicy
from sb3_modec.baselines.per_condition import PerConditionSAC
from sb3_modec.common.optimizers import make_adam


class D2NN(PerConditionSAC):
    """
    D2NN: multi-task SAC whose soft-modular actor runs the modules its control nodes choose, for one condition.

    :param policy: ``"MultiInputPolicy"`` (:class:`D2NNPolicy`) or a subclass
    :param env: Env with the package's Dict observation (see :func:`sb3_modec.common.wrappers.make_modec_env`)
    :param target_budget: The condition K_target in 1..N (N: the budget observation's largest K); default N
    :param cost_weight: Weight of the cost hinge in the control nodes' reward
    :param selector_learning_rate: Learning rate of the control nodes and their value baseline
    :param selector_ent_coef: Entropy bonus of the control nodes' REINFORCE loss
    :param mask_loss_weight: Weight of the SAC actor loss on the control nodes' masks
    :param kwargs: :class:`stable_baselines3.SAC` arguments
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[misc]
        "MultiInputPolicy": D2NNPolicy,
        "D2NNPolicy": D2NNPolicy,
    }
    policy: D2NNPolicy

    def __init__(
        self,
        policy: str | type[D2NNPolicy],
        env: Any,
        target_budget: int | None = None,
        cost_weight: float = 10.0,
        selector_learning_rate: float = 1e-3,
        selector_ent_coef: float = 0.01,
        mask_loss_weight: float = 1.0,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if cost_weight < 0 or selector_ent_coef < 0 or mask_loss_weight < 0:
            raise ValueError(
                f"cost_weight, selector_ent_coef and mask_loss_weight must be >= 0, got {cost_weight}, "
                f"{selector_ent_coef}, {mask_loss_weight}"
            )
        if selector_learning_rate <= 0:
            raise ValueError(f"selector_learning_rate must be > 0, got {selector_learning_rate}")
        self.cost_weight = cost_weight
        self.selector_learning_rate = selector_learning_rate
        self.selector_ent_coef = selector_ent_coef
        self.mask_loss_weight = mask_loss_weight
        super().__init__(policy, env, target_budget=target_budget, _init_setup_model=_init_setup_model, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.selector_optimizer = make_adam(self.policy.control_nodes.parameters(), lr=self.selector_learning_rate)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "selector_optimizer"], variables

    def _extra_actor_losses(
        self, replay_data: Any, ent_coef: th.Tensor, weights: th.Tensor
    ) -> list[tuple[str, float, th.Tensor]]:
        """The SAC actor loss on the control nodes' masks; the control nodes take their REINFORCE step here too."""
        obs = replay_data.observations
        policy, actor = self.policy, self.actor
        with th.no_grad():
            masks = policy.control_nodes.masks_from_logits(policy.control_nodes.logits(obs), deterministic=False)
            full_actions = actor.deterministic_action(obs)
        mean_actions, log_std = actor.get_action_dist_params(obs, masks)
        actions, log_prob = actor.action_dist.log_prob_from_params(mean_actions, log_std)
        q_values = th.cat(self.critic(obs, actions), dim=1).min(dim=1, keepdim=True)[0]
        masked_loss = (weights * (ent_coef * log_prob.reshape(-1, 1) - q_values)).mean()  # eq. 3 on the drawn masks
        stats = self._update_control_nodes(obs, masks, th.tanh(mean_actions.detach()), full_actions)
        # The control nodes' statistics ride along with weight 0 (detached), so train() logs their means
        return [("train/masked_actor_loss", self.mask_loss_weight, masked_loss)] + [
            (f"train/{key}", 0.0, value) for key, value in stats.items()
        ]

    def selection_rewards(
        self, masks: th.Tensor, masked_actions: th.Tensor, full_actions: th.Tensor, cost_fractions: th.Tensor | None = None
    ) -> th.Tensor:
        """
        The control nodes' reward: -||a(m) - a(m_full)|| - cost_weight * max(0, cost(m) / cost(m_full) - K_target / N).

        :param masks: (B, N) drawn masks
        :param masked_actions: (B, action_dim) deterministic actions with those masks
        :param full_actions: (B, action_dim) deterministic actions with every module
        :param cost_fractions: (B,) the masks' :meth:`D2NNPolicy.batch_cost_fractions`, if computed already
        :return: (B,) rewards
        """
        if cost_fractions is None:
            cost_fractions = self.policy.batch_cost_fractions(masks)
        excess = F.relu(cost_fractions - self.target_fraction)
        return -(masked_actions - full_actions).norm(dim=-1) - self.cost_weight * excess

    def _update_control_nodes(
        self, obs: dict[str, th.Tensor], masks: th.Tensor, masked_actions: th.Tensor, full_actions: th.Tensor
    ) -> dict[str, th.Tensor]:
        """
        One REINFORCE step of the control nodes with a learned value baseline and an entropy bonus.

        :param obs: The batch's observations
        :param masks: (B, N) masks drawn from the control nodes
        :param masked_actions: (B, action_dim) deterministic actions with those masks
        :param full_actions: (B, action_dim) deterministic actions with every module
        :return: Detached statistics of the step (losses, mean reward and cost fraction)
        """
        nodes = self.policy.control_nodes
        cost_fractions = self.policy.batch_cost_fractions(masks)
        rewards = self.selection_rewards(masks, masked_actions, full_actions, cost_fractions)
        dist = nodes.dist(obs)
        values = nodes.value(obs)
        advantages = rewards - values.detach()
        policy_loss = -(advantages * dist.log_prob(masks)).mean()
        entropy = dist.entropy().mean()
        value_loss = F.mse_loss(values, rewards)
        loss = policy_loss - self.selector_ent_coef * entropy + value_loss
        self.selector_optimizer.zero_grad()
        loss.backward()
        self.selector_optimizer.step()
        return {
            "selector_loss": policy_loss.detach(),
            "selector_value_loss": value_loss.detach(),
            "selector_reward": rewards.mean(),
            "selector_cost_fraction": cost_fractions.mean(),
        }

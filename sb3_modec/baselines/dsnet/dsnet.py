"""DS-Net (Li et al. 2021, Dynamic Slimmable Network) as a multi-task SAC baseline.

What the original does (changlin31/DS-Net, vision only): a slimmable CNN whose layers run at one of a few width
ratios, trained in two stages. The supernet is trained with the *sandwich rule* (each step the largest, two
random and the smallest widths) and *in-place distillation* (the smaller widths learn from the largest width's
output, not from the labels: ``train_slim.py``). A gate then picks the width per input; it is trained with
*sandwich gate sparsification* (``train_slim_gate.py``: the gate's target is the smallest width if the smallest
width classifies the input correctly, else the largest) plus a MAdds loss.

What the MoDeC paper changes: the gate also takes the budget ratio as input, so one model serves every budget,
instance-wise.

What this adaptation does, and why:

* **Actor**: a slimmable MLP over (state, task) (:class:`sb3_modec.nets.slimmable.SlimmableMLP`); width ratio i
  slices the first ``round(ratio_i * H)`` units of every hidden layer. The default ratios are eighths
  (:data:`~sb3_modec.baselines.dsnet.policies.DEFAULT_WIDTH_RATIOS`): a width costs about ratio^2 of the full pass,
  so eighths cover the budget fractions K / N = 1/16 .. 1 (the cheapest width fits K = 1) where the suggested
  quarters would leave K = 1 with no width at all.
* **Sandwich rule and in-place distillation**: each gradient step the largest width gets :class:`MultiTaskSAC`'s
  actor loss (eq. 3: it is ``actor.action_log_prob``); the smallest width and ``sandwich_random_widths`` widths
  drawn uniformly from the others regress to the largest width's distribution, detached: squared error of the
  squashed mean action plus squared error of the log std (the continuous-action counterpart of the original's
  soft-label cross entropy; the log std term keeps stochastic predictions at a narrow width sane). They get no RL
  loss, as in the original. The teacher is the live largest width (the original's default without EMA).
* **Gate** (:class:`sb3_modec.nets.budget_gate.BudgetGate`): an MLP on (state, task one-hot, K / N), trained as a
  classifier after each round of SAC updates, as SGS trains it, but with targets over every width and a budget:
  among the widths whose pass (gate included) fits ``K / N`` of the full pass, the smallest whose deterministic
  action is within ``gate_tolerance`` (root mean square over action dimensions) of the largest width's, else the
  largest feasible width (the budget's counterpart of SGS's "hard input -> largest"). SGS's binary smallest /
  largest target would waste every budget in between. The over-budget widths are masked out of the gate's
  categorical, so the gate never picks one; the MAdds loss is not needed since the budget is enforced by the mask
  and the tolerance already prefers narrow widths. The gate's budgets are drawn uniformly from 1..N per sample.
* **Rollouts** act with the width the gate picks for the episode's K (sampled from the gate's categorical), so the
  replay buffer holds the states every width visits, not only the full width's.

Paper: https://openaccess.thecvf.com/content/CVPR2021/html/Li_Dynamic_Slimmable_Network_CVPR_2021_paper.html
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, PyTorchObs

from sb3_modec.baselines.budgeted import BudgetGatedSAC
from sb3_modec.baselines.dsnet.policies import DSNetPolicy


class DSNet(BudgetGatedSAC):
    """
    DS-Net: one slimmable multi-task SAC actor for every budget, with a width gate on (state, task, K / N).

    :param policy: ``"MultiInputPolicy"`` (:class:`DSNetPolicy`) or a subclass
    :param env: Env with the package's Dict observation (see :func:`sb3_modec.common.wrappers.make_modec_env`)
    :param sandwich_random_widths: Widths drawn (uniformly, with replacement) from the middle ones at each step of
        the sandwich rule, besides the largest and the smallest
    :param distill_weight: Weight of each narrower width's in-place distillation loss in the actor loss
    :param gate_tolerance: Largest root-mean-square distance to the largest width's action at which a narrower
        width counts as good enough for a state (the gate's target). DS-Net spends less than the budget where a
        narrow width suffices: on the toy env the default sends the gate to the narrowest width at almost every K
        (docs/results/budgeted_choices_toy.md). 0 makes every target the widest feasible width, so that the cost
        follows the budget.
    :param gate_learning_rate: Learning rate of the gate
    :param kwargs: :class:`stable_baselines3.SAC` arguments. ``ent_coef="auto"`` learns one temperature per task.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[misc]
        "MultiInputPolicy": DSNetPolicy,
        "DSNetPolicy": DSNetPolicy,
    }
    policy: DSNetPolicy

    def __init__(
        self,
        policy: str | type[DSNetPolicy],
        env: Any,
        sandwich_random_widths: int = 2,
        distill_weight: float = 1.0,
        gate_tolerance: float = 0.05,
        gate_learning_rate: float = 1e-3,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if sandwich_random_widths < 0:
            raise ValueError(f"sandwich_random_widths must be >= 0, got {sandwich_random_widths}")
        if distill_weight < 0 or gate_tolerance < 0:
            raise ValueError(f"distill_weight and gate_tolerance must be >= 0, got {distill_weight}, {gate_tolerance}")
        self.sandwich_random_widths = sandwich_random_widths
        self.distill_weight = distill_weight
        self.gate_tolerance = gate_tolerance
        super().__init__(policy, env, gate_learning_rate=gate_learning_rate, _init_setup_model=_init_setup_model, **kwargs)

    def sandwich_widths(self) -> list[int]:
        """The narrower widths of one step of the sandwich rule: the smallest, then the random ones."""
        count = self.policy.num_configurations
        if count == 1:
            return []
        widths = [0]
        if count > 2 and self.sandwich_random_widths > 0:
            widths += th.randint(1, count - 1, (self.sandwich_random_widths,)).tolist()
        return widths

    def _distill_loss(self, obs: PyTorchObs, width: int, target_action: th.Tensor, target_log_std: th.Tensor) -> th.Tensor:
        """In-place distillation of one width towards the largest width's (detached) action and log std."""
        mean, log_std = self.actor.get_action_dist_params(obs, width)
        action_error = (th.tanh(mean) - target_action).pow(2).sum(-1)
        log_std_error = (log_std - target_log_std).pow(2).sum(-1)
        return (action_error + log_std_error).mean()

    def _extra_actor_losses(
        self, replay_data: DictReplayBufferSamples, ent_coef: th.Tensor, weights: th.Tensor
    ) -> list[tuple[str, float, th.Tensor]]:
        """The sandwich rule's narrower widths, each distilled in place from the largest width."""
        widths = self.sandwich_widths()
        if not widths:
            return []
        obs = replay_data.observations
        with th.no_grad():
            mean, target_log_std = self.actor.get_action_dist_params(obs)
            target_action = th.tanh(mean)
        keys = ["train/distill_smallest"] + ["train/distill_random"] * (len(widths) - 1)
        return [
            (key, self.distill_weight, self._distill_loss(obs, width, target_action, target_log_std))
            for key, width in zip(keys, widths, strict=True)
        ]

    def gate_targets(self, obs: PyTorchObs, k: th.Tensor) -> th.Tensor:
        """
        (B,) the gate's target width per state: the smallest feasible width within ``gate_tolerance`` of the largest
        width's action, else the largest feasible width.

        :param obs: Dict observation batch
        :param k: (B,) module budgets
        """
        with th.no_grad():
            actions = th.stack(
                [self.actor.deterministic_action(obs, index) for index in range(self.policy.num_configurations)], dim=1
            )  # (B, C, action_dim)
            distance = (actions - actions[:, -1:]).pow(2).mean(-1).sqrt()  # RMS distance to the largest width's action
            feasible = self.policy.gate.feasible_mask(k)
            good = feasible & (distance <= self.gate_tolerance)
            largest_feasible = feasible.long().cumsum(1).argmax(1)  # cumsum peaks first at the last feasible index
            return th.where(good.any(1), good.long().argmax(1), largest_feasible)

    def _gate_loss(self, replay_data: DictReplayBufferSamples, k: th.Tensor) -> tuple[th.Tensor, dict[str, float]]:
        """Cross entropy of the gate's masked categorical against :meth:`gate_targets`."""
        obs = replay_data.observations
        targets = self.gate_targets(obs, k)
        distribution = self.policy.gate.distribution(obs["observation"].flatten(1).float(), obs["task"].float(), k)
        loss = -distribution.log_prob(targets).mean()
        accuracy = (distribution.mode() == targets).float().mean().item()
        return loss, {"gate_accuracy": accuracy, "gate_target_width": targets.float().mean().item()}

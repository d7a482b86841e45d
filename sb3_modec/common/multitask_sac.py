"""Multi-task SAC with one temperature per task: the RL objective every algorithm of the package shares.

The paper's L_MTRL (eq. 3): one learned temperature alpha_tau per task and per-task loss weights
``w_tau = softmax(-alpha_tau)`` (eq. 4). MoDeC and the baselines all train their actors with it, so that a
comparison between them differs in the architecture and its selection, not in the RL algorithm.

Paper: https://openaccess.thecvf.com/content/CVPR2024/html/Song_Model_Adaptation_for_Time_Constrained_Embodied_Control_CVPR_2024_paper.html
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac import SAC
from torch.nn import functional as F

from sb3_modec.common.observations import check_observation_space
from sb3_modec.common.optimizers import make_adam


class MultiTaskSAC(SAC):
    """
    SAC on the package's Dict observation with the multi-task loss of eq. 3-4.

    The task of each sample is the argmax of its ``"task"`` one-hot; with one task this is plain SAC.

    Choices where the paper is vague: the weights ``w_tau`` scale both the actor loss (eq. 3) and the critic
    loss, as in the official soft-modularization code, and are multiplied by the number of tasks so that their
    mean is one and the learning rates keep their single-task meaning. Each task's temperature is learned with
    SAC's usual entropy-target loss on that task's samples, from the log-probabilities of the actor's
    full-capacity pass (``self.actor.action_log_prob(obs)``).

    Subclasses add their own terms through two hooks: :meth:`_trains_actor` (whether the actor and the
    temperatures learn at the current step) and :meth:`_extra_actor_losses` (terms added to the actor loss), and
    choose the logger prefix of the losses with :meth:`_loss_prefix`.

    :param policy: The policy (class or registered alias)
    :param env: Env with the package's Dict observation (see :func:`sb3_modec.common.wrappers.make_modec_env`)
    :param kwargs: :class:`stable_baselines3.SAC` arguments. ``ent_coef="auto"`` (or ``"auto_<init>"``) learns
        one temperature per task; a float fixes the same temperature for all tasks.
    """

    def __init__(self, policy: Any, env: Any, _init_setup_model: bool = True, **kwargs: Any) -> None:
        super().__init__(policy, env, _init_setup_model=False, **kwargs)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        check_observation_space(self.observation_space)
        super()._setup_model()
        self.num_tasks = get_flattened_obs_dim(self.observation_space["task"])  # type: ignore[index]
        if self.log_ent_coef is not None:
            # One temperature per task (eq. 3), all starting from SAC's initial value
            self.log_ent_coef = self.log_ent_coef.detach().repeat(self.num_tasks).requires_grad_(True)
            self.ent_coef_optimizer = make_adam([self.log_ent_coef], lr=self.lr_schedule(1))

    def task_temperatures(self) -> th.Tensor:
        """The current per-task temperatures alpha_tau, shape (num_tasks,)."""
        if self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        return self.ent_coef_tensor.expand(self.num_tasks)

    def task_weights(self) -> th.Tensor:
        """Per-task loss weights w_tau of eq. 4, scaled by the number of tasks (mean one)."""
        return th.softmax(-self.task_temperatures(), dim=0) * self.num_tasks  # eq. 4

    def _trains_actor(self) -> bool:
        """Whether the actor (and the temperatures) learn at the current step; the critic always does."""
        return True

    def _loss_prefix(self) -> str:
        """Logger prefix of the critic and actor losses."""
        return "train"

    def _extra_actor_losses(
        self, replay_data: DictReplayBufferSamples, ent_coef: th.Tensor, weights: th.Tensor
    ) -> list[tuple[str, float, th.Tensor]]:
        """
        Terms added to the actor loss of one gradient step: ``(logger key, weight, loss)``, each logged unweighted.

        :param replay_data: The gradient step's batch
        :param ent_coef: (B, 1) temperature alpha_tau of each sample's task
        :param weights: (B, 1) loss weight w_tau of each sample's task (eq. 4)
        """
        return []

    def _update_temperatures(self, task_index: th.Tensor, log_prob: th.Tensor) -> float:
        """One step of each task's entropy temperature on its samples (SAC's entropy-target loss per task)."""
        assert self.log_ent_coef is not None and self.ent_coef_optimizer is not None
        assert isinstance(self.target_entropy, float)
        loss = -(self.log_ent_coef[task_index] * (log_prob.squeeze(1) + self.target_entropy).detach()).mean()
        self.ent_coef_optimizer.zero_grad()
        loss.backward()
        self.ent_coef_optimizer.step()
        return loss.item()

    def _update_critic(self, replay_data: Any, ent_coef: th.Tensor, weights: th.Tensor) -> float:
        """One critic step on the soft TD target, each sample weighted by its task's w_tau."""
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
            next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
            next_q_values = next_q_values.min(dim=1, keepdim=True)[0] - ent_coef * next_log_prob.reshape(-1, 1)
            target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
        current_q_values = self.critic(replay_data.observations, replay_data.actions)
        critic_loss = 0.5 * sum(
            (weights * F.mse_loss(current_q, target_q_values, reduction="none")).mean() for current_q in current_q_values
        )
        assert isinstance(critic_loss, th.Tensor)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()
        return critic_loss.item()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        prefix, train_actor = self._loss_prefix(), self._trains_actor()
        ent_coef_losses, actor_losses, critic_losses = [], [], []
        extra_losses: dict[str, list[float]] = {}
        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            task_index = replay_data.observations["task"].argmax(dim=1)  # type: ignore[index]
            if train_actor:
                actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
                log_prob = log_prob.reshape(-1, 1)
                if self.ent_coef_optimizer is not None:
                    ent_coef_losses.append(self._update_temperatures(task_index, log_prob))
            ent_coef = self.task_temperatures()[task_index].unsqueeze(1)  # alpha_tau of each sample
            weights = self.task_weights()[task_index].unsqueeze(1)  # w_tau of each sample (eq. 4)
            critic_losses.append(self._update_critic(replay_data, ent_coef, weights))
            if train_actor:
                q_values_pi = th.cat(self.critic(replay_data.observations, actions_pi), dim=1)
                actor_loss = (weights * (ent_coef * log_prob - q_values_pi.min(dim=1, keepdim=True)[0])).mean()  # eq. 3
                actor_losses.append(actor_loss.item())
                for key, weight, loss in self._extra_actor_losses(replay_data, ent_coef, weights):  # type: ignore[arg-type]
                    extra_losses.setdefault(key, []).append(loss.item())
                    actor_loss = actor_loss + weight * loss
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        temperatures = self.task_temperatures().cpu().numpy()
        self.logger.record("train/ent_coef", float(np.mean(temperatures)))
        for task, temperature in enumerate(temperatures):
            self.logger.record(f"train/ent_coef_task_{task}", float(temperature))
        self.logger.record(f"{prefix}/critic_loss", np.mean(critic_losses))
        if actor_losses:
            self.logger.record(f"{prefix}/actor_loss", np.mean(actor_losses))
        for key, values in extra_losses.items():
            self.logger.record(key, np.mean(values))
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))

"""The phase schedule of MoDeC: pretrain -> joint -> distill (Algorithms 1 and 2).

:class:`MoDeCPhaseCallback` (public as ``sb3_modec.callbacks.MoDeCPhaseCallback``) is added by
:meth:`sb3_modec.MoDeC.learn` unless the callbacks given already hold one; users who compose their own training
can pass it explicitly. It lives inside ``modec/`` because ``MoDeC.learn`` builds it: the algorithm and its
schedule import each other's pieces, so they are one part of the package. The phase is a function of the model's
``num_timesteps`` and its ``pretrain_steps`` / ``joint_steps`` / ``distill_steps``, so a saved model resumes
the schedule where it stopped.

* ``pretrain``: SAC with the full mask (eq. 3); rollouts use every module.
* ``joint`` (Algorithm 1): rollouts use masks sampled from pi_ims for the episode's K; after each env step
  (every ``ims_train_freq`` env steps), pi_ims makes ``ims_samples_per_state`` selections from the states acted
  on since its last update and from ``ims_replay_states`` states of the replay buffer (with their episodes' K),
  its picks are rewarded by eq. 6 and stored in D_ims, and pi_ims takes a Reptile step (eqs. 10-11); the base
  actor's loss adds L_RG (eq. 9, in ``MoDeC.train``). Algorithm 1 selects on the current state only; the
  replayed states are our addition: with one state per env step pi_ims learned too slowly for the step budgets
  of this machine.
* ``distill`` (Algorithm 2): rollouts use pi_ms's masks; after each env step pi_ms takes a gradient step on
  ``kd_weight * L_KD + ms_rl_weight * L_RL`` (see :mod:`sb3_modec.modec.distillation`), which is L_KD (eq. 12)
  alone with the default ``ms_rl_weight=0``; the base actor is frozen.
* ``done``: after the schedule, rollouts use pi_ms and only the critic keeps learning.

``train/phase`` logs the phase of the step a log line ends at, as its index in :data:`PHASES` (0 pretrain,
1 joint, 2 distill, 3 done), so a plot of any other key can be split at the phase changes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_modec.modec.distillation import one_step_selector_losses
from sb3_modec.modec.ims_training import (
    discounted_returns,
    leave_one_out_advantages,
    reference_actions,
    reptile_step,
    selection_rewards,
)
from sb3_modec.nets.masks import module_budget

if TYPE_CHECKING:
    from sb3_modec.modec.modec import MoDeC

PHASES = ("pretrain", "joint", "distill", "done")
ROLLOUT_SELECTORS = {"pretrain": "full", "joint": "ims", "distill": "ms", "done": "ms"}


class MoDeCPhaseCallback(BaseCallback):
    """
    Run MoDeC's phases: switch the rollout selector, train pi_ims (joint) and pi_ms (distill).

    :param verbose: 1 prints each phase change
    """

    model: MoDeC

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.phase: str | None = None
        self.user_selector = "ms"
        self.pending_states: list[dict[str, th.Tensor]] = []  # states acted on since pi_ims's last update

    def _on_training_start(self) -> None:
        self.user_selector = self.model.policy.selector
        self.phase = None
        self.pending_states = []
        self._enter(self.model.phase_at(self.model.num_timesteps))

    def _on_training_end(self) -> None:
        self.model.policy.set_selector(
            self.user_selector, self.model.policy.fixed_mask if self.user_selector == "fixed" else None
        )

    def _enter(self, phase: str) -> None:
        if phase == self.phase:
            return
        if phase != "pretrain" and not self.model.pretrained_actor_frozen:
            self.model.policy.freeze_pretrained_actor()
            self.model.pretrained_actor_frozen = True
        self.model.policy.set_selector(ROLLOUT_SELECTORS[phase])
        if self.verbose > 0:
            print(f"MoDeC: {phase} phase from step {self.model.num_timesteps}")
        self.phase = phase

    def _on_step(self) -> bool:
        phase = self.model.phase_at(self.num_timesteps)
        self._enter(phase)
        if phase == "joint":
            self._joint_step()
        elif phase == "distill":
            self._distill_step()
        self.logger.record("train/phase", PHASES.index(phase))
        return True

    def _joint_step(self) -> None:
        """Algorithm 1's inner loop for pi_ims on the states acted on since its last update."""
        model, policy = self.model, self.model.policy
        current, _ = policy.obs_to_tensor(model._last_obs)
        assert isinstance(current, dict)
        self.pending_states.append({key: value.float().clone() for key, value in current.items()})
        if len(self.pending_states) < model.ims_train_freq:
            return
        obs = {key: th.cat([states[key] for states in self.pending_states]) for key in current}
        self.pending_states = []
        if model.ims_replay_states > 0 and model.replay_buffer is not None and model.replay_buffer.size() > 0:
            replayed = model.replay_buffer.sample(model.ims_replay_states, env=model._vec_normalize_env).observations
            assert isinstance(replayed, dict)
            obs = {key: th.cat([obs[key], replayed[key].float()]) for key in obs}
        samples = model.ims_samples_per_state
        # bar-pi_base's action once per state, then R selections per state (leave-one-out baseline) for all states at
        # once: each pick step is one pi_ims call on every row, the rewards one masked pass (tests/test_ims_batching.py)
        target = reference_actions(policy.pretrained_actor, obs["observation"].flatten(1), obs["task"])
        target = target.repeat_interleave(samples, dim=0)
        observation = obs["observation"].flatten(1).repeat_interleave(samples, dim=0)
        task = obs["task"].repeat_interleave(samples, dim=0)
        k = module_budget(obs["budget"], policy.total_modules).repeat_interleave(samples, dim=0)
        with th.no_grad():
            _, picks, prefixes = policy.ims_selector.select(observation, task, k, deterministic=False)
        rewards, final_distance = selection_rewards(policy.actor, target, observation, task, prefixes, k)
        returns = discounted_returns(rewards, model.ims_gamma).view(-1, samples, rewards.shape[1])
        advantages = leave_one_out_advantages(returns).flatten(0, 1)
        valid = picks >= 0
        chosen_before = th.cat([th.zeros_like(prefixes[:, :1]), prefixes[:, :-1]], dim=1)
        rows = valid.nonzero(as_tuple=True)
        model.selection_buffer.add(
            observation=observation[rows[0]],
            task=task[rows[0]],
            k=k[rows[0]],
            chosen=chosen_before[rows],
            pick=picks[rows],
            advantages=advantages[rows],
            prefix=prefixes[rows],
            target=target[rows[0]],
        )
        self.logger.record_mean("joint/dist_k", final_distance.mean().item())
        self.logger.record_mean("joint/selector_reward", rewards.sum(dim=1).mean().item())
        if len(model.selection_buffer) >= model.ims_batch_size:
            batches = [model.selection_buffer.sample(model.ims_batch_size) for _ in range(model.reptile_inner_steps)]
            losses = reptile_step(policy.ims_selector, model.ims_optimizer, batches, model.reptile_epsilon)  # eq. 11
            self.logger.record_mean("joint/ims_loss", sum(losses) / len(losses))

    def _distill_step(self) -> None:
        """One gradient step of pi_ms on a replay batch (Algorithm 2)."""
        model = self.model
        if model.replay_buffer is None or model.replay_buffer.size() == 0:
            return
        replay_data = model.replay_buffer.sample(model.batch_size, env=model._vec_normalize_env)
        observations = replay_data.observations
        assert isinstance(observations, dict)
        temperatures = model.task_temperatures()[observations["task"].argmax(dim=1)].unsqueeze(1)
        kd_loss, rl_loss, agreement = one_step_selector_losses(model.policy, observations, temperatures)
        loss = model.kd_weight * kd_loss + (model.ms_rl_weight * rl_loss if model.ms_rl_weight > 0 else 0.0)
        model.ms_optimizer.zero_grad()
        loss.backward()
        model.ms_optimizer.step()
        self.logger.record_mean("distill/kd_loss", kd_loss.item())
        self.logger.record_mean("distill/rl_loss", rl_loss.item())
        self.logger.record_mean("distill/mask_agreement", agreement.item())

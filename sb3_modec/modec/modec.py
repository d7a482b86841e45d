"""MoDeC: multi-task SAC with a masked soft-modular actor (the paper's sections 3-6)."""

from __future__ import annotations

import io
import pathlib
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback

from sb3_modec.common.multitask_sac import MultiTaskSAC
from sb3_modec.common.optimizers import make_adam
from sb3_modec.modec.ims_training import SelectionBuffer
from sb3_modec.modec.policies import MoDeCPolicy

SelfMoDeC = TypeVar("SelfMoDeC", bound="MoDeC")


class MoDeC(MultiTaskSAC):
    """
    MoDeC: Model Adaptation for Time Constrained Embodied Control (Song, Yoo and Woo, CVPR 2024).

    Paper: https://openaccess.thecvf.com/content/CVPR2024/html/Song_Model_Adaptation_for_Time_Constrained_Embodied_Control_CVPR_2024_paper.html
    (equation numbers in this package are the paper's)

    Multi-task SAC (:class:`sb3_modec.common.multitask_sac.MultiTaskSAC`: L_MTRL of eq. 3 with per-task
    temperatures and the weights of eq. 4) whose actor is a soft-modular network with switchable modules. The
    actor loss always uses the full mask m_full (eq. 3), so the full network stays the best policy the masked
    ones are compared against; the joint phase adds L_RG (eq. 9).

    Training runs the phase schedule of :mod:`sb3_modec.modec.phases` (pretrain -> joint -> distill) by itself.

    :param policy: ``"MultiInputPolicy"`` (:class:`MoDeCPolicy`) or a subclass
    :param env: Env with MoDeC's Dict observation (see :func:`sb3_modec.common.wrappers.make_modec_env`)
    :param pretrain_steps: Env steps of pre-training with the full mask
    :param joint_steps: Env steps of joint learning (Algorithm 1)
    :param distill_steps: Env steps of distillation into pi_ms (Algorithm 2)
    :param ims_learning_rate: Learning rate of pi_ims's inner updates
    :param ms_learning_rate: Learning rate of pi_ms
    :param reptile_epsilon: Reptile outer step size epsilon (eq. 11), in (0, 1]
    :param reptile_inner_steps: Inner updates k per Reptile step (eq. 11)
    :param ims_gamma: Discount of the selection returns G_i (eq. 10)
    :param ims_samples_per_state: Selections pi_ims makes from each visited state (R of the leave-one-out
        baseline of :mod:`sb3_modec.modec.ims_training`)
    :param ims_replay_states: Replay-buffer states pi_ims also selects from at each of its updates
    :param ims_train_freq: Env steps per pi_ims update: pi_ims selects from every state acted on since its last
        update (and ``ims_replay_states`` replayed ones), then takes one Reptile step. 1 (default) is Algorithm 1,
        an update after every env step. Larger values speed up the joint phase but give pi_ims fewer updates for
        the same env steps (measured in docs/results/throughput.md and docs/results/selector_quality_ims_train_freq4.md)
    :param ims_buffer_size: Picks kept in D_ims
    :param ims_batch_size: Minibatch size of pi_ims's updates and of L_RG
    :param rg_batch_size: Minibatch size of L_RG (eq. 9) alone, if not ``ims_batch_size`` (``None``, default). The
        paper gives neither; L_RG's forward and backward pass through the per-sample-mask actor is most of what the
        joint phase adds to a SAC step, and a smaller batch only samples its expectation more coarsely (measured in
        docs/results/throughput.md and docs/results/selector_quality.md before any zoo entry uses it)
    :param rg_weight: Weight of L_RG (eq. 9) in the joint phase's actor loss
    :param kd_weight: Weight of L_KD (eq. 12) in pi_ms's loss (0, with ``ms_rl_weight > 0``, gives the paper's
        MoDeC-O ablation)
    :param ms_rl_weight: Weight of the RL term in pi_ms's loss (0 by default, L_KD alone: the straight-through
        gradient of Q is noisy, and with the RL term the distilled masks agreed less with pi_ims and did worse, see
        docs/results/selector_quality.md; MoDeC-O is ``kd_weight=0, ms_rl_weight=1``)
    :param kwargs: :class:`stable_baselines3.SAC` arguments. ``ent_coef="auto"`` (or ``"auto_<init>"``) learns
        one temperature per task; a float fixes the same temperature for all tasks.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[misc]
        "MultiInputPolicy": MoDeCPolicy,
        "MoDeCPolicy": MoDeCPolicy,
    }
    policy: MoDeCPolicy

    def __init__(
        self,
        policy: str | type[MoDeCPolicy],
        env: Any,
        pretrain_steps: int = 10_000,
        joint_steps: int = 10_000,
        distill_steps: int = 5_000,
        ims_learning_rate: float = 3e-4,
        ms_learning_rate: float = 1e-3,
        reptile_epsilon: float = 0.5,
        reptile_inner_steps: int = 2,
        ims_gamma: float = 1.0,
        ims_samples_per_state: int = 4,
        ims_replay_states: int = 7,
        ims_train_freq: int = 1,
        ims_buffer_size: int = 16_384,
        ims_batch_size: int = 128,
        rg_batch_size: int | None = None,
        rg_weight: float = 1.0,
        kd_weight: float = 1.0,
        ms_rl_weight: float = 0.0,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if min(pretrain_steps, joint_steps, distill_steps) < 0:
            raise ValueError(f"Phase lengths must be >= 0, got {pretrain_steps}, {joint_steps}, {distill_steps}")
        if not 0 < reptile_epsilon <= 1:
            raise ValueError(f"reptile_epsilon must be in (0, 1], got {reptile_epsilon}")
        if min(reptile_inner_steps, ims_batch_size, ims_train_freq) < 1:
            raise ValueError(
                f"reptile_inner_steps, ims_batch_size and ims_train_freq must be >= 1, got {reptile_inner_steps}, "
                f"{ims_batch_size}, {ims_train_freq}"
            )
        if kd_weight < 0 or ms_rl_weight < 0 or kd_weight + ms_rl_weight == 0:
            raise ValueError(f"kd_weight and ms_rl_weight must be >= 0 and not both 0, got {kd_weight}, {ms_rl_weight}")
        if rg_batch_size is not None and rg_batch_size < 1:
            raise ValueError(f"rg_batch_size must be >= 1 or None (ims_batch_size), got {rg_batch_size}")
        if ims_samples_per_state < 2:
            raise ValueError(f"ims_samples_per_state must be >= 2 (leave-one-out baseline), got {ims_samples_per_state}")
        self.pretrain_steps = pretrain_steps
        self.joint_steps = joint_steps
        self.distill_steps = distill_steps
        self.ims_learning_rate = ims_learning_rate
        self.ms_learning_rate = ms_learning_rate
        self.reptile_epsilon = reptile_epsilon
        self.reptile_inner_steps = reptile_inner_steps
        self.ims_gamma = ims_gamma
        self.ims_samples_per_state = ims_samples_per_state
        self.ims_replay_states = ims_replay_states
        self.ims_train_freq = ims_train_freq
        self.ims_buffer_size = ims_buffer_size
        self.ims_batch_size = ims_batch_size
        self.rg_batch_size = rg_batch_size
        self.rg_weight = rg_weight
        self.kd_weight = kd_weight
        self.ms_rl_weight = ms_rl_weight
        self.pretrained_actor_frozen = False
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _setup_model(self) -> None:
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, MoDeCPolicy)):
            name = getattr(self.policy_class, "__qualname__", repr(self.policy_class))
            raise ValueError(
                f"MoDeC needs a MoDeCPolicy ('MultiInputPolicy' or a subclass of sb3_modec.MoDeCPolicy), got "
                f"{getattr(self.policy_class, '__module__', '')}.{name}; a model saved by another algorithm "
                "(e.g. SB3's SAC) cannot be loaded with MoDeC.load"
            )
        super()._setup_model()
        policy = self.policy
        self.ims_optimizer = make_adam(policy.ims_selector.parameters(), lr=self.ims_learning_rate)
        self.ms_optimizer = make_adam(policy.ms_selector.parameters(), lr=self.ms_learning_rate)
        ims = policy.ims_selector
        action_dim = int(np.prod(self.action_space.shape))
        self.selection_buffer = SelectionBuffer(
            self.ims_buffer_size, ims.observation_dim, ims.num_tasks, ims.num_modules, action_dim, self.device
        )

    def phase_at(self, timestep: int) -> str:
        """
        The phase of the schedule at an env step: ``"pretrain"``, ``"joint"``, ``"distill"`` or ``"done"``.

        :param timestep: Env steps done (``num_timesteps``)
        """
        if timestep < self.pretrain_steps:
            return "pretrain"
        if timestep < self.pretrain_steps + self.joint_steps:
            return "joint"
        if timestep < self.pretrain_steps + self.joint_steps + self.distill_steps:
            return "distill"
        return "done"

    def learn(
        self: SelfMoDeC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MoDeC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMoDeC:
        return super().learn(
            total_timesteps, self._with_phase_callback(callback), log_interval, tb_log_name, reset_num_timesteps, progress_bar
        )

    def _with_phase_callback(self, callback: MaybeCallback) -> BaseCallback:
        """
        The callbacks of ``learn`` with the phase schedule's callback first, unless they hold one already.

        ``callback`` may be anything SB3's ``MaybeCallback`` allows (None, a callback, a list, a plain function
        ``f(locals, globals) -> bool``); a :class:`MoDeCPhaseCallback` is found at any depth of nested
        ``CallbackList`` s, so that no second one runs each joint and distillation step again.
        """
        from sb3_modec.modec.phases import MoDeCPhaseCallback  # the schedule's module imports this one

        if isinstance(callback, list):
            callback = CallbackList(callback)
        if callback is not None and not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)  # what SB3's _init_callback does with a function

        def holds_phase_callback(item: BaseCallback) -> bool:
            if isinstance(item, MoDeCPhaseCallback):
                return True
            return isinstance(item, CallbackList) and any(holds_phase_callback(child) for child in item.callbacks)

        if callback is None:
            return MoDeCPhaseCallback(verbose=self.verbose)
        if holds_phase_callback(callback):
            return callback
        return CallbackList([MoDeCPhaseCallback(verbose=self.verbose), callback])

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMoDeC],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMoDeC:
        """
        SB3's ``load``, with a ValueError naming the problem for a file that is not a whole saved model.

        SB3 reports a truncated archive either as "wasn't a zip-file" or, when the zip's directory survived, as a
        bare ``AssertionError: No data found in the saved file``; a model of another algorithm fails in
        :meth:`_setup_model` with its own ValueError.
        """
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except AssertionError as error:
            if not str(error).startswith(("No data found", "No params found")):
                raise
            raise ValueError(
                f"{path} is not a complete saved model ({error}): the file is truncated or was not written by "
                "MoDeC.save / SB3's save"
            ) from error

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "selection_buffer"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "ims_optimizer", "ms_optimizer"], variables

    def _trains_actor(self) -> bool:
        """Algorithm 2 trains pi_ms only: the actor learns in pre-training and joint learning."""
        return self.phase_at(self.num_timesteps) in ("pretrain", "joint")

    def _loss_prefix(self) -> str:
        """Each phase logs its losses under its own prefix."""
        return self.phase_at(self.num_timesteps)

    def _extra_actor_losses(
        self, replay_data: Any, ent_coef: th.Tensor, weights: th.Tensor
    ) -> list[tuple[str, float, th.Tensor]]:
        """L_RG (eq. 9) in the joint phase, once D_ims holds picks; the actor loss is always on m_full (eq. 3)."""
        if self.phase_at(self.num_timesteps) != "joint" or len(self.selection_buffer) == 0:
            return []
        return [("joint/rg_loss", self.rg_weight, self.regularization_loss())]

    def regularization_loss(self) -> th.Tensor:
        """
        L_RG of eq. 9 on a batch of D_ims: || bar-pi_base(s, task, m_full) - pi_base(s, task, m_{0:t_i}) ||.

        bar-pi_base's action is the one stored with each pick (see :class:`SelectionBuffer`).
        """
        batch = self.selection_buffer.sample(self.ims_batch_size if self.rg_batch_size is None else self.rg_batch_size)
        obs = {"observation": batch["observation"], "task": batch["task"]}
        return (batch["target"] - self.actor.deterministic_action(obs, batch["prefix"])).norm(dim=-1).mean()  # eq. 9

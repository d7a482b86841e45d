"""DRNet policy: a SAC actor of gated cells (:mod:`sb3_modec.baselines.drnet.cells`) for one condition.

Full-capacity multiply-adds, with W the node width, P nodes and E = P (P + 1) / 2 edges per cell, C cells, A actions:
``(obs + tasks) W + C (E W + P (W^2 + W)) + 2 W A``. With C = P = 4 (16 nodes, as MoDeC's 4 x 4 modules) it is
within 5% of MoDeC's full net for W = 256 and MoDeC's module width 256 (the default), and for W = 70 and MoDeC's
width 64 (the toy zoo entry: the soft-modular routing is a larger share of a narrow net, so DRNet's nodes are
widened to match); a test checks both. The gates add ``C (W g + g E)`` (g the gate width) to any gated pass.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import nn

from sb3_modec.baselines.drnet.cells import DRNetNet
from sb3_modec.baselines.per_condition import PerConditionPolicy
from sb3_modec.common.observations import check_observation_space


class DRNetActor(BasePolicy):
    """
    Squashed-Gaussian SAC actor on DRNet's gated cells; :meth:`action_log_prob` is the full-capacity pass.

    :param observation_space: Dict observation space
    :param action_space: Box action space
    :param num_cells: Number of cells C
    :param num_nodes: Nodes per cell P
    :param node_width: Width W of the nodes
    :param gate_width: Hidden width of each cell's gate MLP
    :param gate_temperature: Temperature of the Gumbel-sigmoid gate draws in training
    :param normalize_images: Unused (state observations), kept for SB3's interface
    """

    action_space: spaces.Box

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        num_cells: int = 4,
        num_nodes: int = 4,
        node_width: int = 256,
        gate_width: int = 32,
        gate_temperature: float = 1.0,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, normalize_images=normalize_images, squash_output=True)
        check_observation_space(observation_space)
        self.cell_kwargs = dict(
            num_cells=num_cells,
            num_nodes=num_nodes,
            node_width=node_width,
            gate_width=gate_width,
            gate_temperature=gate_temperature,
        )
        input_dim = get_flattened_obs_dim(observation_space["observation"]) + get_flattened_obs_dim(observation_space["task"])
        self.net = DRNetNet(input_dim, **self.cell_kwargs)  # type: ignore[arg-type]
        action_dim = int(action_space.shape[0])
        self.mu = nn.Linear(node_width, action_dim)
        self.log_std = nn.Linear(node_width, action_dim)
        self.action_dist = SquashedDiagGaussianDistribution(action_dim)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self.cell_kwargs)
        return data

    def gated_params(self, obs: PyTorchObs, mode: str = "full") -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        Mean and log std of the action distribution, the gates and the per-sample cost of a pass.

        :param obs: Dict observation batch
        :param mode: Gate mode, ``"full"``, ``"deterministic"`` or ``"sample"`` (see :class:`DRNetNet`)
        :return: mean (B, A), log std (B, A), gates (B, C, E), cost (B,) in multiply-adds of the cells and stem
        """
        assert isinstance(obs, dict)
        inputs = th.cat([obs["observation"].flatten(1).float(), obs["task"].float()], dim=-1)
        latent, gates, cost = self.net(inputs, mode)
        log_std = th.clamp(self.log_std(latent), LOG_STD_MIN, LOG_STD_MAX)
        return self.mu(latent), log_std, gates, cost

    def get_action_dist_params(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        mean_actions, log_std, _, _ = self.gated_params(obs, "full")
        return mean_actions, log_std, {}

    def forward(self, obs: PyTorchObs, deterministic: bool = False, mode: str = "full") -> th.Tensor:
        mean_actions, log_std, _, _ = self.gated_params(obs, mode)
        return self.action_dist.actions_from_params(mean_actions, log_std, deterministic=deterministic)

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        mean_actions, log_std, _, _ = self.gated_params(obs, "full")
        return self.action_dist.log_prob_from_params(mean_actions, log_std)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation, deterministic)


class DRNetPolicy(PerConditionPolicy):
    """
    SAC policy for DRNet: the gated-cell actor, its paths chosen per state by the cells' gates.

    The policy serves one condition, ``target_budget`` (see :mod:`sb3_modec.baselines.per_condition`: the K of an
    observation is checked, never used). A configuration is the (C, E) 0/1 tensor of the edge gates the pass used.
    Acting (``predict``) runs the gated pass: deterministic gates (logit > 0) with ``deterministic=True``, sampled
    ones otherwise (exploration in the rollouts).

    :param observation_space: Dict observation space with keys "observation", "task", "budget"
    :param action_space: Box action space
    :param lr_schedule: Learning rate schedule
    :param target_budget: The condition K_target in 1..N (set by :class:`~sb3_modec.baselines.drnet.DRNet`)
    :param num_cells: Number of cells C
    :param num_nodes: Nodes per cell P
    :param node_width: Width W of the nodes
    :param gate_width: Hidden width of each cell's gate MLP
    :param gate_temperature: Temperature of the Gumbel-sigmoid gate draws in training
    :param kwargs: Other :class:`~sb3_modec.baselines.per_condition.PerConditionPolicy` arguments (``net_arch``: the
        critic's hidden layers)
    """

    method_name = "DRNet"
    actor: DRNetActor

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Any,
        target_budget: int | None = None,
        num_cells: int = 4,
        num_nodes: int = 4,
        node_width: int = 256,
        gate_width: int = 32,
        gate_temperature: float = 1.0,
        **kwargs: Any,
    ) -> None:
        self.cell_kwargs = dict(
            num_cells=num_cells,
            num_nodes=num_nodes,
            node_width=node_width,
            gate_width=gate_width,
            gate_temperature=gate_temperature,
        )
        super().__init__(observation_space, action_space, lr_schedule, target_budget=target_budget, **kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self.cell_kwargs)
        return data

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> DRNetActor:
        return DRNetActor(
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,  # type: ignore[arg-type]
            normalize_images=self.normalize_images,
            **self.cell_kwargs,  # type: ignore[arg-type]
        ).to(self.device)

    @property
    def full_flops(self) -> int:
        """Multiply-adds of the full-capacity pass (every node, no gate computed): the reference of K / N."""
        return self.actor.net.full_flops() + self.head_flops

    def cheapest_flops(self) -> int:
        """Multiply-adds of the cheapest gated pass: every gate off (each cell the identity)."""
        return self.actor.net.min_flops() + self.head_flops

    def flops(self, configuration: th.Tensor) -> int:
        """
        Multiply-adds of the batch-1 gated pass with this configuration: stem, gates, active nodes, heads.

        :param configuration: (C, E) edge gates
        """
        return self.actor.net.flops(configuration) + self.head_flops

    def kernel_count(self, configuration: th.Tensor) -> int:
        """
        Operators of the batch-1 gated pass as the deployment runtime runs it: the stem and the cells'
        (:meth:`~sb3_modec.baselines.drnet.cells.DRNetNet.kernel_count`, a numpy threshold per cell included) and the
        action head's (:attr:`head_kernels`).

        :param configuration: (C, E) edge gates
        """
        return self.actor.net.kernel_count(configuration) + self.head_kernels

    def param_bytes(self, configuration: th.Tensor) -> int:
        """Bytes of weights the batch-1 gated pass reads."""
        heads = sum(p.numel() * p.element_size() for head in (self.actor.mu, self.actor.log_std) for p in head.parameters())
        return self.actor.net.param_bytes(configuration) + heads

    def configuration(self, observation: Any) -> th.Tensor:
        """
        The (C, E) edge gates of the deterministic gated pass on one observation (the pass is run to find them: the
        gates of a cell depend on its input).

        :param observation: A Dict observation (arrays, batched with batch size 1 or not)
        """
        obs = self.single_observation(observation)
        with th.no_grad():
            return self.actor.gated_params(obs, "deterministic")[2][0]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        self.check_budget(observation)
        return self.actor(observation, deterministic, mode="deterministic" if deterministic else "sample")


MultiInputPolicy = DRNetPolicy

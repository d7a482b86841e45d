"""The base of the package's SAC policies (MoDeC's and the four baselines')."""

from __future__ import annotations

from typing import Any

import torch as th
from stable_baselines3.sac.policies import SACPolicy

from sb3_modec.common.optimizers import default_optimizer_kwargs

#: SB3 SACPolicy's gSDE arguments, which these policies do not take
GSDE_PARAMETERS = ("use_sde", "log_std_init", "use_expln", "clip_mean")


class MultiTaskSACPolicy(SACPolicy):
    """
    A SAC policy without gSDE: every method of the package picks a configuration of its actor per state and acts
    with the actor's own Gaussian, so SB3's gSDE is rejected (``use_sde=True`` is a ``ValueError``) and its arguments
    are left out of the saved constructor parameters. Subclasses check their Dict observation space first and pass
    the rest of SACPolicy's arguments on.

    The actor and critic optimizers are Adam's fused kernel unless ``optimizer_kwargs`` chooses an implementation
    (:func:`sb3_modec.common.optimizers.default_optimizer_kwargs`); the arguments used are saved with the model.
    """

    def __init__(
        self,
        *args: Any,
        use_sde: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        if use_sde:
            raise ValueError(f"{type(self).__name__} does not support gSDE (use_sde=True)")
        super().__init__(
            *args,
            use_sde=False,
            optimizer_class=optimizer_class,
            optimizer_kwargs=default_optimizer_kwargs(optimizer_class, optimizer_kwargs),
            **kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for key in GSDE_PARAMETERS:
            data.pop(key)
        return data

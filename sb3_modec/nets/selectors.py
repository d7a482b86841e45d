"""Module selection networks: the iterative selector pi_ims (eq. 5) and the one-step selector pi_ms (eq. 12).

Both read the state, the task one-hot and the module budget K (as K / N). pi_ims picks one module per call among
those not chosen yet, so K calls build a mask with exactly K ones (eq. 5); pi_ms scores every module in one pass
and keeps the K best.
"""

from __future__ import annotations

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_modec.nets.masks import top_k_mask


def selector_mlp(input_dim: int, hidden: list[int], output_dim: int) -> nn.Sequential:
    """MLP with ReLU between the layers."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(input_dim, width), nn.ReLU()]
        input_dim = width
    layers.append(nn.Linear(input_dim, output_dim))
    return nn.Sequential(*layers)


def mlp_flops(net: nn.Sequential) -> int:
    """Multiply-adds of one batch-1 pass through an MLP."""
    return sum(layer.in_features * layer.out_features for layer in net if isinstance(layer, nn.Linear))


class ModuleSelector(nn.Module):
    """
    Shared parts of the selectors: the input layout (state, task, K / N) and the size bookkeeping.

    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param num_modules: Total number of modules N of the base net
    :param extra_inputs: Inputs beyond (state, task, K / N)
    :param hidden: Hidden layer widths
    """

    def __init__(self, observation_dim: int, num_tasks: int, num_modules: int, extra_inputs: int, hidden: list[int]) -> None:
        super().__init__()
        self.observation_dim = observation_dim
        self.num_tasks = num_tasks
        self.num_modules = num_modules
        self.hidden = list(hidden)
        self.net = selector_mlp(observation_dim + num_tasks + 1 + extra_inputs, self.hidden, num_modules)

    def inputs(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor) -> th.Tensor:
        """(B, obs + tasks + 1) input of the selector."""
        return th.cat([observation.flatten(1), task, (k.float() / self.num_modules).unsqueeze(-1)], dim=-1)

    def flops_per_call(self) -> int:
        """Multiply-adds of one batch-1 call."""
        return mlp_flops(self.net)

    def kernels_per_call(self) -> int:
        """Operator launches of one batch-1 call (each linear and activation, plus input and selection ops)."""
        return len(self.net) + 2

    def param_bytes(self) -> int:
        """Bytes of weights one call reads."""
        return sum(p.numel() * p.element_size() for p in self.parameters())


class IterativeModuleSelector(ModuleSelector):
    """
    The paper's pi_ims: (s, task, K, m_{0:i-1}) -> categorical distribution over the modules not chosen yet.

    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param num_modules: Total number of modules N of the base net
    :param hidden: Hidden layer widths
    """

    def __init__(self, observation_dim: int, num_tasks: int, num_modules: int, hidden: list[int] | None = None) -> None:
        super().__init__(observation_dim, num_tasks, num_modules, num_modules, [128, 128] if hidden is None else hidden)

    def masked_logits(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor, chosen: th.Tensor) -> th.Tensor:
        """
        Logits of the next pick, ``-inf`` on the modules chosen so far.

        :param observation: (B, obs) states
        :param task: (B, tasks) task one-hots
        :param k: (B,) module budgets
        :param chosen: (B, N) 0/1 mask of the modules chosen so far, m_{0:i-1}
        """
        return self._masked_logits(self.inputs(observation, task, k), chosen)

    def _masked_logits(self, inputs: th.Tensor, chosen: th.Tensor) -> th.Tensor:
        """:meth:`masked_logits` from the (state, task, K / N) input of :meth:`inputs`, which a selection reuses."""
        logits = self.net(th.cat([inputs, chosen], dim=-1))
        return logits.masked_fill(chosen > 0.5, float("-inf"))

    def log_prob(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor, chosen: th.Tensor, pick: th.Tensor) -> th.Tensor:
        """
        Log-probability of a pick under the categorical over the modules not chosen yet (for the loss).

        :param observation: (B, obs) states
        :param task: (B, tasks) task one-hots
        :param k: (B,) module budgets
        :param chosen: (B, N) 0/1 mask of the modules chosen so far, m_{0:i-1}
        :param pick: (B,) indices of the picked modules (never one of ``chosen``)
        :return: (B,) log pi_ims(pick | s, task, K, m_{0:i-1})
        """
        log_probs = th.log_softmax(self.masked_logits(observation, task, k, chosen), dim=-1)
        return log_probs.gather(1, pick.unsqueeze(1)).squeeze(1)

    def select(
        self, observation: th.Tensor, task: th.Tensor, k: th.Tensor, deterministic: bool = True
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Build masks with exactly k[b] ones by max(k) sequential picks (eq. 5).

        Sampling uses the Gumbel-max trick on :meth:`masked_logits`: an exact draw from the categorical of
        :meth:`log_prob`, without building a distribution object at every pick; the Gumbel noise of all max(k)
        picks is drawn at once, as one (max K, B, N) uniform tensor. The whole batch picks together: each pick step
        is one call of the selector net for every row (rows past their k keep their mask).

        :param observation: (B, obs) states
        :param task: (B, tasks) task one-hots
        :param k: (B,) module budgets in 1..N
        :param deterministic: Pick the most likely module (else sample)
        :return: final masks (B, N); picks (B, max K) module indices (-1 after row b's K picks);
            prefix masks (B, max K, N) m_{0:i} after each pick i
        """
        batch_size, steps = k.shape[0], int(k.max())
        inputs = self.inputs(observation, task, k)
        chosen = th.zeros(batch_size, self.num_modules, device=k.device)
        picks = th.full((batch_size, steps), -1, dtype=th.long, device=k.device)
        prefixes = th.zeros(batch_size, steps, self.num_modules, device=k.device)
        if not deterministic:
            gumbel = -th.log(-th.log(th.rand(steps, batch_size, self.num_modules, device=k.device).clamp_min(1e-9)))
        for step in range(steps):
            logits = self._masked_logits(inputs, chosen)
            if not deterministic:
                logits = logits + gumbel[step]
            pick = logits.argmax(-1)
            active = step < k
            chosen = chosen + F.one_hot(pick, self.num_modules).float() * active.unsqueeze(-1)
            picks[:, step] = th.where(active, pick, -1)
            prefixes[:, step] = chosen
        return chosen, picks, prefixes

    def flops(self, k: int) -> int:
        """Multiply-adds of a batch-1 selection of k modules (k calls)."""
        return k * self.flops_per_call()


class OneStepModuleSelector(ModuleSelector):
    """
    The paper's pi_ms: (s, task, K) -> a score per module; the K best make the mask (one pass).

    :param observation_dim: Size of the flat state
    :param num_tasks: Size of the task one-hot
    :param num_modules: Total number of modules N of the base net
    :param hidden: Hidden layer widths
    """

    def __init__(self, observation_dim: int, num_tasks: int, num_modules: int, hidden: list[int] | None = None) -> None:
        super().__init__(observation_dim, num_tasks, num_modules, 0, [64] if hidden is None else hidden)

    def scores(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor) -> th.Tensor:
        """(B, N) module scores (logits)."""
        return self.net(self.inputs(observation, task, k))

    def select(self, observation: th.Tensor, task: th.Tensor, k: th.Tensor, noise: float = 0.0) -> th.Tensor:
        """
        (B, N) masks of the k[b] best-scoring modules.

        :param observation: (B, obs) states
        :param task: (B, tasks) task one-hots
        :param k: (B,) module budgets
        :param noise: Scale of Gumbel noise added to the scores (exploration); 0 is greedy
        """
        scores = self.scores(observation, task, k)
        if noise > 0:
            scores = scores - noise * th.log(-th.log(th.rand_like(scores).clamp_min(1e-9)))
        return top_k_mask(scores, k)

    @staticmethod
    def straight_through(scores: th.Tensor, k: th.Tensor) -> th.Tensor:
        """
        Top-k masks of ``scores`` whose gradient flows to the scores (straight-through estimator).

        The forward value is the hard 0/1 top-k mask; the backward pass uses the gradient of
        ``sigmoid(scores)``, so an RL loss on the masked base net's action trains the scores.

        :param scores: (B, N) module scores
        :param k: (B,) module budgets
        """
        soft = th.sigmoid(scores)
        return top_k_mask(scores.detach(), k) + (soft - soft.detach())  # exactly 0/1 forward

    def flops(self, k: int) -> int:
        """Multiply-adds of a batch-1 selection (one call, whatever k)."""
        return self.flops_per_call()

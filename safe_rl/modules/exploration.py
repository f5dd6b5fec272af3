"""Exploration with a per-lane schedule: Gaussian noise (CACLA, eq. 8) and ε-greedy (SARSA).

Both are ``TensorDictModuleBase`` modules that read the exploration level of each lane from the
tensordict (so every lane follows its own trial-indexed schedule) and draw from an explicit
``torch.Generator`` (so a run, and a resumed run, is reproducible).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey


class GaussianNoise(TensorDictModuleBase):
    """``action = loc + σ·ξ``, ``ξ ~ N(0, 1)``, with ``σ`` per lane from ``sigma_key``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noise = GaussianNoise(generator=torch.Generator().manual_seed(0))
        >>> td = TensorDict(param_mean=torch.zeros(3, 1), exploration_sigma=torch.zeros(3, 1), batch_size=[3])
        >>> noise(td)["action"].squeeze(-1).tolist()
        [0.0, 0.0, 0.0]
    """

    def __init__(self, loc_key: NestedKey = "param_mean", sigma_key: NestedKey = "exploration_sigma",
                 action_key: NestedKey = "action", generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.in_keys = [loc_key, sigma_key]
        self.out_keys = [action_key]
        self.loc_key, self.sigma_key, self.action_key = loc_key, sigma_key, action_key
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.action_key, self.sample(tensordict.get(self.loc_key),
                                                           tensordict.get(self.sigma_key)))

    def sample(self, loc: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """``loc + σ·ξ`` on plain tensors (what :meth:`forward` writes; same draws)."""
        xi = torch.randn(loc.shape, generator=self.generator, dtype=loc.dtype, device=loc.device)
        return loc + sigma * xi


class EpsilonGreedy(TensorDictModuleBase):
    """Greedy index of ``action_value``, a uniformly random one with prob. ``ε`` per lane.

    Ties between maximal values are broken at random (``tie_break="random"``, default) or
    toward the lowest index (``"first"``, numpy's ``argmax``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> pick = EpsilonGreedy(generator=torch.Generator().manual_seed(0))
        >>> td = TensorDict(action_value=torch.tensor([[0.0, 1.0], [2.0, 0.0]]),
        ...                 exploration_epsilon=torch.zeros(2, 1), batch_size=[2])
        >>> pick(td)["action"].tolist()
        [1, 0]
    """

    def __init__(self, value_key: NestedKey = "action_value", epsilon_key: NestedKey = "exploration_epsilon",
                 action_key: NestedKey = "action", generator: torch.Generator | None = None,
                 tie_break: str = "random") -> None:
        if tie_break not in ("random", "first"):
            raise ValueError(f"tie_break must be 'random' or 'first', got {tie_break!r}")
        super().__init__()
        self.tie_break = tie_break
        self.in_keys = [value_key, epsilon_key]
        self.out_keys = [action_key]
        self.value_key, self.epsilon_key, self.action_key = value_key, epsilon_key, action_key
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.action_key, self.select(tensordict.get(self.value_key),
                                                           tensordict.get(self.epsilon_key)))

    def select(self, q: torch.Tensor, epsilon: torch.Tensor) -> torch.Tensor:
        """The chosen index per lane from values ``q`` ``(N, K)`` and ``ε`` ``(N, 1)`` (same draws
        as :meth:`forward`)."""
        eps = epsilon.reshape(q.shape[:-1])
        u = torch.rand(q.shape, generator=self.generator, dtype=q.dtype, device=q.device)
        ties = q == q.max(-1, keepdim=True).values
        if self.tie_break == "random":
            greedy = torch.where(ties, u, -1.0).argmax(-1)  # a uniformly random maximiser
        else:
            greedy = ties.to(torch.int8).argmax(-1)  # the first maximiser
        explore = torch.rand(eps.shape, generator=self.generator, dtype=q.dtype, device=q.device) < eps
        random_index = (u[..., 0] * q.shape[-1]).long().clamp_max(q.shape[-1] - 1)
        return torch.where(explore, random_index, greedy)

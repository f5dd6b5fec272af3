"""Exploration with a per-lane schedule: Gaussian noise (CACLA, eq. 8) and ε-greedy (SARSA).

Both are ``TensorDictModuleBase`` modules that read the exploration level of each lane from the
tensordict (so every lane follows its own trial-indexed schedule) and draw from an explicit
``torch.Generator`` (so a run, and a resumed run, is reproducible), or from
:class:`LaneGenerators` (one stream per block of lanes).
"""

from __future__ import annotations

import contextlib
import itertools

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey


class LaneGenerators:
    """One random stream per block of consecutive lanes (several experiments as lanes of one env).

    A draw of shape ``(N, ...)`` is made block by block, each block from its own generator
    with its own lane count, so every block receives exactly the numbers it would receive if
    it ran alone with that generator.

    Examples:
        >>> import torch
        >>> gens = LaneGenerators([torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)], [2, 3])
        >>> both = gens.rand((5, 4), dtype=torch.float64, device="cpu")
        >>> alone = torch.rand((3, 4), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
        >>> torch.equal(both[2:], alone)
        True
    """

    def __init__(self, generators: list[torch.Generator], sizes: list[int]) -> None:
        if len(generators) != len(sizes) or not generators or any(n < 1 for n in sizes):
            raise ValueError("one generator per block, each block with at least one lane")
        self.generators, self.sizes = list(generators), [int(n) for n in sizes]
        self._active: list[bool] | None = None

    @contextlib.contextmanager
    def only_blocks_with(self, lanes: torch.Tensor):
        """Within the block, only blocks with a ``True`` lane draw (the others get zeros and
        their generators do not move): what a block alone draws after a partial reset, where
        it draws only if one of its own lanes was reset."""
        flags = lanes.reshape(-1).to("cpu")
        starts = [0, *itertools.accumulate(self.sizes)]
        previous, self._active = self._active, [bool(flags[a:b].any()) for a, b in zip(starts, starts[1:])]
        try:
            yield
        finally:
            self._active = previous

    def _draw(self, fn, shape, dtype, device) -> torch.Tensor:
        shape = tuple(shape)
        if not shape or shape[0] != sum(self.sizes):
            raise ValueError(f"the leading dimension must be the {sum(self.sizes)} lanes, got shape {shape}")
        active = self._active or [True] * len(self.sizes)
        return torch.cat([fn((n, *shape[1:]), generator=g, dtype=dtype, device=device) if on
                          else torch.zeros((n, *shape[1:]), dtype=dtype, device=device)
                          for g, n, on in zip(self.generators, self.sizes, active)])

    def rand(self, shape, *, dtype, device) -> torch.Tensor:
        """Uniform ``[0, 1)`` draws, block by block."""
        return self._draw(torch.rand, shape, dtype, device)

    def randn(self, shape, *, dtype, device) -> torch.Tensor:
        """Standard normal draws, block by block."""
        return self._draw(torch.randn, shape, dtype, device)

    def get_state(self) -> list[torch.Tensor]:
        """Every block's generator state (for checkpoints)."""
        return [g.get_state() for g in self.generators]

    def set_state(self, states: list[torch.Tensor]) -> None:
        """Inverse of :meth:`get_state`."""
        if len(states) != len(self.generators):
            raise ValueError(f"expected {len(self.generators)} generator states, got {len(states)}")
        for g, state in zip(self.generators, states):
            g.set_state(state)


Generator = torch.Generator | LaneGenerators


def _draw(fn, generator: Generator | None, shape, like: torch.Tensor) -> torch.Tensor:
    """``fn`` (``torch.rand`` or ``torch.randn``) from a generator or block by block."""
    if isinstance(generator, LaneGenerators):
        return generator._draw(fn, shape, like.dtype, like.device)
    return fn(shape, generator=generator, dtype=like.dtype, device=like.device)


class GaussianNoise(TensorDictModuleBase):
    """``action = loc + σ·ξ``, ``ξ ~ N(0, 1)``, with ``σ`` per lane from ``sigma_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noise = GaussianNoise(generator=torch.Generator().manual_seed(0))
        >>> td = TensorDict(param_mean=torch.zeros(3, 1), exploration_sigma=torch.zeros(3, 1), batch_size=[3])
        >>> noise(td)["action"].squeeze(-1).tolist()
        [0.0, 0.0, 0.0]
    """

    def __init__(self, loc_key: NestedKey = "param_mean", sigma_key: NestedKey = "exploration_sigma",
                 action_key: NestedKey = "action", generator: Generator | None = None) -> None:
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
        return self.perturb(loc, sigma, self.draw(loc))

    def draw(self, loc: torch.Tensor) -> torch.Tensor:
        """The standard normal ``ξ`` of one action per lane, shaped like ``loc``."""
        return _draw(torch.randn, self.generator, loc.shape, loc)

    @staticmethod
    def perturb(loc: torch.Tensor, sigma: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        """``loc + σ·ξ`` for given draws (no randomness: a compiled training step can run it)."""
        return loc + sigma * xi


class EpsilonGreedy(TensorDictModuleBase):
    """Greedy index of ``action_value``, a uniformly random one with prob. ``ε`` per lane.

    Ties between maximal values are broken at random (``tie_break="random"``, default) or
    toward the lowest index (``"first"``, numpy's ``argmax``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> pick = EpsilonGreedy(generator=torch.Generator().manual_seed(0))
        >>> td = TensorDict(action_value=torch.tensor([[0.0, 1.0], [2.0, 0.0]]),
        ...                 exploration_epsilon=torch.zeros(2, 1), batch_size=[2])
        >>> pick(td)["action"].tolist()
        [1, 0]
    """

    def __init__(self, value_key: NestedKey = "action_value", epsilon_key: NestedKey = "exploration_epsilon",
                 action_key: NestedKey = "action", generator: Generator | None = None,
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
        return self.choose(q, epsilon, *self.draw(q))

    def draw(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The uniform draws of one choice per lane: ``(u (N, K), explore (N,))``, in that order."""
        u = _draw(torch.rand, self.generator, q.shape, q)
        return u, _draw(torch.rand, self.generator, q.shape[:-1], q)

    def choose(self, q: torch.Tensor, epsilon: torch.Tensor, u: torch.Tensor, explore: torch.Tensor) -> torch.Tensor:
        """The ε-greedy index for given draws (no randomness: a compiled training step can run it).

        ``u`` breaks ties (``tie_break="random"``) and, scaled by ``K``, is the random index;
        a lane explores where ``explore < ε``.
        """
        eps = epsilon.reshape(q.shape[:-1])
        ties = q == q.max(-1, keepdim=True).values
        if self.tie_break == "random":
            greedy = torch.where(ties, u, -1.0).argmax(-1)  # a uniformly random maximiser
        else:
            greedy = ties.to(torch.int8).argmax(-1)  # the first maximiser
        random_index = (u[..., 0] * q.shape[-1]).long().clamp_max(q.shape[-1] - 1)
        return torch.where(explore < eps, random_index, greedy)

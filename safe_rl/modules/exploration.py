"""Exploration with a per-lane schedule: Gaussian noise (CACLA, eq. 8) and ε-greedy (SARSA).

Both are ``TensorDictModuleBase`` modules that read the exploration level of each lane from the
tensordict (so every lane follows its own trial-indexed schedule) and draw from an explicit
``torch.Generator`` (so a run, and a resumed run, is reproducible), or from
:class:`LaneGenerators` (one stream per block of lanes).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey


class RandomStream:
    """One experiment's random numbers: a ``torch.Generator`` whose uniform numbers are drawn ahead.

    A step can look at the uniform ``[0, 1)`` numbers it may need (:meth:`uniform`, drawn ahead
    :attr:`AHEAD` at a time) and use up only those it needed (:meth:`use`), without a generator
    call each time; :meth:`rand` takes pending numbers first. A float64 ``torch.rand`` on the
    CPU draws its numbers one after the other, so there the numbers taken from the block are
    exactly those that drawing each request directly would give, in the same order (tested; a
    CUDA generator's numbers depend on the sizes of the requests, so there the stream is its
    own, the same in every run). The state (:meth:`get_state`) holds the numbers drawn ahead
    and not yet used, so a resumed run continues the same stream. Normal draws (:meth:`randn`)
    go to the generator directly; they are refused while uniform numbers are pending (the
    order would change).

    Examples:
        >>> import torch
        >>> stream = RandomStream(torch.Generator().manual_seed(0))
        >>> ahead = stream.uniform(5, dtype=torch.float64)  # looked at, not used up
        >>> stream.use(2)
        >>> direct = torch.rand(5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> torch.equal(stream.rand((3,), dtype=torch.float64), direct[2:])
        True
    """

    #: how many uniform numbers are drawn ahead at a time
    AHEAD = 4096

    def __init__(self, generator: torch.Generator) -> None:
        self.generator = generator
        self._block: torch.Tensor | None = None  # numbers drawn ahead (1-D) ...
        self._used = 0  # ... of which the first _used are used up

    def _direct(self, fn, shape, dtype: torch.dtype) -> torch.Tensor:
        """``fn`` (``torch.rand`` or ``torch.randn``) from the generator itself."""
        return fn(shape, generator=self.generator, dtype=dtype, device=self.generator.device)

    @property
    def pending(self) -> int:
        """How many uniform numbers are drawn ahead and not yet used."""
        return 0 if self._block is None else self._block.numel() - self._used

    def uniform(self, count: int, *, dtype: torch.dtype) -> torch.Tensor:
        """The next ``count`` uniform numbers (a 1-D view; not used up until :meth:`use`)."""
        if count <= 0:
            return torch.empty(0, dtype=dtype, device=self.generator.device)
        have = self.pending
        if self._block is not None and self._block.dtype != dtype:
            if have:
                raise RuntimeError(f"{have} uniform numbers of dtype {self._block.dtype} are pending; "
                                   f"a {dtype} draw would change their order")
            self._block = None
        if have < count:
            more = self._direct(torch.rand, max(self.AHEAD, count - have), dtype)
            self._block = more if not have else torch.cat((self._block[self._used:], more))
            self._used = 0
        return self._block[self._used:self._used + count]

    def use(self, count: int) -> None:
        """Use up the next ``count`` uniform numbers (those :meth:`uniform` returned first)."""
        if count > self.pending:
            raise ValueError(f"cannot use {count} uniform numbers: {self.pending} are drawn ahead")
        self._used += count

    def rand(self, shape, *, dtype: torch.dtype) -> torch.Tensor:
        """Uniform draws of ``shape``, used up (on the CPU what ``torch.rand(shape, generator=...)``
        gives): the pending numbers first, the rest from the generator directly."""
        count, have = math.prod(shape), self.pending
        if not have:
            return self._direct(torch.rand, shape, dtype)
        head = self.uniform(min(count, have), dtype=dtype)
        self.use(head.numel())
        if count > have:
            head = torch.cat((head, self._direct(torch.rand, count - have, dtype)))
        return head.reshape(shape)

    def randn(self, shape, *, dtype: torch.dtype) -> torch.Tensor:
        """Standard normal draws of ``shape``, from the generator directly."""
        if self.pending:
            raise RuntimeError(f"{self.pending} uniform numbers are pending; a normal draw now "
                               "would change the order of the stream")
        return self._direct(torch.randn, shape, dtype)

    def get_state(self) -> dict[str, torch.Tensor]:
        """``{"generator": state, "pending": numbers drawn ahead and not used}`` (for checkpoints)."""
        pending = torch.empty(0, dtype=torch.float64) if not self.pending else self._block[self._used:]
        return {"generator": self.generator.get_state(), "pending": pending.detach().cpu().clone()}

    def check_state(self, state) -> None:
        """Raise ``ValueError`` naming the part of ``state`` that :meth:`get_state` cannot have written.

        The generator's state must be a 1-D ``uint8`` tensor of this generator's own size that a
        generator of its device accepts; the pending numbers a 1-D float tensor of finite numbers
        in ``[0, 1)`` (what ``torch.rand`` draws). Nothing is changed.

        Examples:
            >>> import torch
            >>> stream = RandomStream(torch.Generator().manual_seed(0))
            >>> state = stream.get_state()
            >>> state["pending"] = torch.tensor([0.5, 1.5], dtype=torch.float64)
            >>> stream.check_state(state)
            Traceback (most recent call last):
            ...
            ValueError: a random stream's state: pending holds a number outside [0, 1) (1.5)
        """
        if not (isinstance(state, dict) and set(state) == {"generator", "pending"}
                and all(isinstance(v, torch.Tensor) for v in state.values())):
            raise ValueError("a random stream's state is {'generator': tensor, 'pending': 1-D float tensor}")
        gen, pending = state["generator"], state["pending"]
        size = self.generator.get_state().numel()
        if gen.dtype != torch.uint8 or gen.ndim != 1 or gen.numel() != size:
            raise ValueError(f"a random stream's state: generator is {gen.dtype} of shape {tuple(gen.shape)}, "
                             f"expected torch.uint8 of shape ({size},)")
        try:  # (on a probe: a refused state leaves this generator as it was)
            torch.Generator(device=self.generator.device).set_state(gen.cpu())
        except (RuntimeError, TypeError, ValueError) as err:
            raise ValueError(f"a random stream's state: generator is refused by torch "
                             f"({str(err).splitlines()[0]})") from None
        if pending.ndim != 1 or not pending.is_floating_point():
            raise ValueError(f"a random stream's state: pending is {pending.dtype} of shape {tuple(pending.shape)}, "
                             "expected a 1-D float tensor")
        bad = ~(torch.isfinite(pending) & (pending >= 0) & (pending < 1))
        if bool(bad.any()):
            raise ValueError(f"a random stream's state: pending holds a number outside [0, 1) "
                             f"({pending[bad][0].item()!r})")

    def set_state(self, state: dict[str, torch.Tensor]) -> None:
        """Inverse of :meth:`get_state` (``ValueError`` for a state it cannot have written: :meth:`check_state`)."""
        self.check_state(state)
        self.generator.set_state(state["generator"])
        pending = state["pending"].to(self.generator.device)
        self._block, self._used = (pending if pending.numel() else None), 0


class LaneGenerators:
    """One random stream per block of consecutive lanes (one experiment's runs per block).

    A draw of shape ``(N, ...)`` is made block by block, each block from its own stream
    (:class:`RandomStream`) with its own lane count, so every block receives exactly the
    numbers it would receive if it ran alone with that generator. A single experiment is a
    block of one.

    Examples:
        >>> import torch
        >>> gens = LaneGenerators([torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)], [2, 3])
        >>> both = gens.rand((5, 4), dtype=torch.float64, device="cpu")
        >>> alone = torch.rand((3, 4), generator=torch.Generator().manual_seed(2), dtype=torch.float64)
        >>> torch.equal(both[2:], alone)
        True
    """

    def __init__(self, streams: list[RandomStream | torch.Generator], sizes: list[int]) -> None:
        if len(streams) != len(sizes) or not streams or any(n < 1 for n in sizes):
            raise ValueError("one generator per block, each block with at least one lane")
        self.streams = [s if isinstance(s, RandomStream) else RandomStream(s) for s in streams]
        self.sizes = [int(n) for n in sizes]

    def _check(self, shape, device) -> tuple[int, ...]:
        shape = tuple(shape)
        if not shape or shape[0] != sum(self.sizes):
            raise ValueError(f"the leading dimension must be the {sum(self.sizes)} lanes, got shape {shape}")
        if device is not None and not all(_same_device(torch.device(device), s.generator.device)
                                          for s in self.streams):
            raise ValueError(f"the streams draw on {self.streams[0].generator.device}, not on {device}")
        return shape

    def rand(self, shape, *, dtype, device=None) -> torch.Tensor:
        """Uniform ``[0, 1)`` draws, block by block (``device``, if given, must be the generators')."""
        shape = self._check(shape, device)
        parts = [s.rand((n, *shape[1:]), dtype=dtype) for s, n in zip(self.streams, self.sizes)]
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def randn(self, shape, *, dtype, device=None) -> torch.Tensor:
        """Standard normal draws, block by block (``device``, if given, must be the generators')."""
        shape = self._check(shape, device)
        parts = [s.randn((n, *shape[1:]), dtype=dtype) for s, n in zip(self.streams, self.sizes)]
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def uniform_ahead(self, per_lane: int, *, dtype) -> torch.Tensor:
        """The next ``per_lane`` uniform numbers of each lane's block, not used up: the blocks'
        ``n_b·per_lane`` numbers one block after the other, as one new 1-D tensor."""
        return torch.cat([s.uniform(n * per_lane, dtype=dtype) for s, n in zip(self.streams, self.sizes)])

    def use(self, per_lane: list[int]) -> None:
        """Use up ``per_lane[b]`` numbers per lane of block ``b`` (in the order of :meth:`uniform_ahead`)."""
        for s, n, k in zip(self.streams, self.sizes, per_lane):
            s.use(n * k)

    def get_state(self) -> list[dict[str, torch.Tensor]]:
        """Every block's stream state (for checkpoints)."""
        return [s.get_state() for s in self.streams]

    def check_state(self, states) -> None:
        """Raise ``ValueError`` naming the stream whose state :meth:`get_state` cannot have written
        (see :meth:`RandomStream.check_state`); nothing is changed."""
        if not isinstance(states, list) or len(states) != len(self.streams):
            raise ValueError(f"expected a list of {len(self.streams)} random-stream states, got "
                             f"{len(states) if isinstance(states, list) else type(states).__name__}")
        for i, (s, state) in enumerate(zip(self.streams, states)):
            try:
                s.check_state(state)
            except ValueError as err:
                raise ValueError(f"stream {i}: {err}") from None

    def set_state(self, states: list[dict[str, torch.Tensor]]) -> None:
        """Inverse of :meth:`get_state` (every state checked first: :meth:`check_state`)."""
        self.check_state(states)
        for s, state in zip(self.streams, states):
            s.set_state(state)


def _same_device(a: torch.device, b: torch.device) -> bool:
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


Generator = torch.Generator | LaneGenerators


def _draw(fn, generator: Generator | None, shape, like: torch.Tensor) -> torch.Tensor:
    """``fn`` (``torch.rand`` or ``torch.randn``) from a generator or block by block."""
    if isinstance(generator, LaneGenerators):
        return (generator.rand if fn is torch.rand else generator.randn)(shape, dtype=like.dtype, device=like.device)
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

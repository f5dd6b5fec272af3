"""Shared pieces of the TD(0) losses: key handling and the closed-form step for linear nets.

For a network that is linear in its weights (an :class:`~safe_rl.modules.RBFNetwork`), one SGD
step on ``½·δ²`` (target detached) is ``W ← W + α·δ·φ(s)``: computing it directly skips
autograd and the optimizer, and the tests check that it equals the plain path exactly.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import LossModule

from safe_rl.modules.rbf import RBFNetwork


def check_discount(gamma: float) -> None:
    """The one check of a discount factor: ``γ ∈ [0, 1]`` (``ValueError`` naming it otherwise).

    Examples:
        >>> check_discount(1.5)
        Traceback (most recent call last):
        ...
        ValueError: gamma must lie in [0, 1], got 1.5
    """
    if not 0 <= gamma <= 1:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}")


class TD0Loss(LossModule):
    """What CACLA and SARSA share: a checked discount, a reduction, no value estimator,
    ``in_keys`` from the current keys, and ``functional = False`` (as for TorchRL's
    ``A2CLoss(functional=False)``: the networks stay stateful submodules; the subclasses'
    docstrings say why)."""

    def __init__(self, *, gamma: float, reduction: str) -> None:
        check_discount(gamma)
        reduce(torch.zeros(1), reduction)  # validates the name
        super().__init__()
        self.gamma = float(gamma)
        self.reduction = reduction

    @property
    def functional(self) -> bool:
        """``False``: the networks hold their parameters (no ``<name>_params``, no target copies)."""
        return False

    def named_parameters(self, prefix: str = "", recurse: bool = True,
                         remove_duplicate: bool = True) -> Iterator[tuple[str, torch.nn.Parameter]]:
        """The networks' parameters, as ``nn.Module`` lists them (there are no target copies to
        leave out); takes ``remove_duplicate``, which ``torch.func.functional_call`` passes and
        ``LossModule.named_parameters`` does not accept."""
        return torch.nn.Module.named_parameters(self, prefix, recurse, remove_duplicate)

    @property
    def in_keys(self) -> list[NestedKey]:
        """Every entry :meth:`forward` reads, from the current ``tensor_keys`` and the networks'
        ``in_keys`` (so ``set_keys`` updates it); ``learn`` is optional (all ones if absent)."""
        return list(dict.fromkeys(unravel_key(key) for key in self._read_keys()))

    @abstractmethod
    def _read_keys(self) -> list[NestedKey]:
        """The keys :meth:`forward` reads, in reading order (duplicates allowed)."""

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: TD(0) targets are computed by the loss itself."""


def next_keys(keys) -> list[NestedKey]:
    """``("next", key)`` for each of ``keys``."""
    return [("next", key) for key in keys]


def rbf_of(module) -> RBFNetwork | None:
    """The ``RBFNetwork`` inside a ``TensorDictModule`` (or itself), else ``None``."""
    inner = module.module if isinstance(module, TensorDictModule) else module
    return inner if isinstance(inner, RBFNetwork) else None


def reduce(loss: torch.Tensor, reduction: str) -> torch.Tensor:
    """``sum`` (each lane gets exactly its own update), ``mean`` or ``none``."""
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    if reduction == "none":
        return loss
    raise ValueError(f"reduction must be 'sum', 'mean' or 'none', got {reduction!r}")


def td_delta(reward: torch.Tensor, terminated: torch.Tensor, next_value: torch.Tensor, value: torch.Tensor,
             gamma: float) -> torch.Tensor:
    """The TD(0) error ``δ = r + γ·v'·(1 − terminated) − v``, the one definition both losses use."""
    not_terminal = (~terminated).to(value.dtype)
    return reward + gamma * not_terminal * next_value - value


def learn_mask(tensordict: TensorDictBase, key, like: torch.Tensor) -> torch.Tensor:
    """Per-transition 0/1 weight from ``key`` (all ones if the entry is absent)."""
    mask = tensordict.get(key, None)
    if mask is None:
        return torch.ones_like(like)
    return mask.reshape(like.shape).to(like.dtype)


def add_outer(weight: torch.Tensor, scale: torch.Tensor, phi: torch.Tensor, lanes: bool,
              output_index: torch.Tensor | None = None) -> None:
    """In place: ``weight[.., o, :] += scale · φ`` for output ``o`` (all outputs if one)."""
    # scale: (N, 1) ; phi: (N, U)
    if lanes:
        if output_index is None:
            weight.add_(scale.unsqueeze(-1) * phi.unsqueeze(1))  # (L, 1, U) broadcast over outputs
        else:
            lanes = torch.arange(weight.shape[0], device=weight.device)  # only the chosen row changes
            weight.index_put_((lanes, output_index), scale * phi, accumulate=True)
    else:
        if output_index is None:
            weight.add_((scale * phi).sum(0).unsqueeze(0))
        else:
            onehot = torch.nn.functional.one_hot(output_index, weight.shape[0]).to(weight.dtype)
            weight.add_((onehot * scale).transpose(0, 1) @ phi)

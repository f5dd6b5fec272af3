"""How the package's transforms find their env and copy themselves.

TorchRL's ``parent`` rebuilds the stack in front of a transform (and fails for the first transform
of a nested ``Compose``), and its ``clone``/``deepcopy`` carry over what a transform learnt about
the env it sat in. The transforms here read their env through their container
(:func:`base_env_of`) and copy themselves from their constructor arguments (:class:`FreshCopies`).
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from typing import Any

from torchrl.envs.transforms import Compose, Transform


def transforms_of(env) -> list[Transform]:
    """The transforms of a ``TransformedEnv``'s stack, first to last (one ``Compose`` level
    unpacked); ``[]`` for an env without transforms."""
    transform = getattr(env, "transform", None)
    if transform is None:
        return []
    return list(transform) if isinstance(transform, Compose) else [transform]


def base_env_of(transform: Transform):
    """The base env under the env ``transform`` sits in (``None`` outside an env).

    Read through the transform's container, not TorchRL's ``parent`` (which rebuilds the stack in
    front of it, and fails for the first transform of a nested ``Compose``).
    """
    try:
        env = transform.container
    except ValueError:  # TorchRL's answer for a Compose that is in no env, or in a replay buffer
        return None
    return getattr(env, "base_env", None)


class FreshCopies(ABC):
    """``clone()`` and ``copy.deepcopy`` of a transform give a fresh one: the same arguments, no env,
    its own state.

    TorchRL's ``Transform.clone`` copies the instance's attributes (its buffers shared, whatever
    it learnt about the env it sat in kept), and a ``deepcopy`` of an attached transform copies
    the env it holds a reference to. A subclass names its constructor arguments in
    :meth:`_init_args`; a copy is built from them, so it holds nothing of the original's env and
    shares no tensor with it (``load_state_dict(original.state_dict())`` carries state over).
    """

    @abstractmethod
    def _init_args(self) -> tuple[tuple, dict[str, Any]]:
        """``(args, kwargs)`` that rebuild this transform as it is now."""

    def _copy_from(self, args: tuple, kwargs: dict[str, Any]):
        new = type(self)(*args, **kwargs)
        new.set_missing_tolerance(self.missing_tolerance)
        return new.train(self.training)

    def clone(self):
        """A fresh transform with this one's arguments (not attached, its own state)."""
        return self._copy_from(*self._init_args())

    def __deepcopy__(self, memo: dict):
        args, kwargs = copy.deepcopy(self._init_args(), memo)
        new = memo[id(self)] = self._copy_from(args, kwargs)
        return new

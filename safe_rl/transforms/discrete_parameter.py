"""Map a discrete action index to a controller parameter from a list (the SARSA experiments)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from safe_rl.transforms.attachment import FreshCopies


class DiscreteParameter(FreshCopies, Transform):
    """Turn an index ``k ∈ {0, …, K−1}`` into ``w = values[k]``; composes in front of
    :class:`~safe_rl.transforms.LyapunovConstraint`.

    ``values`` is a list of ``K`` floats shared by all lanes, or a ``(num_envs, K)`` table with
    one list per lane (so several SARSA experiments can run as lanes of one env). An index
    outside ``[0, K)`` becomes NaN, which ``LyapunovConstraint`` then maps to its fallback and
    counts as a correction: nothing invalid reaches the system.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from safe_rl.envs import CLFEnv
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.transforms import DiscreteParameter, LyapunovConstraint
        >>> p = Pendulum()
        >>> env = TransformedEnv(CLFEnv(p, num_envs=2),
        ...     Compose(LyapunovConstraint(p), DiscreteParameter([0.1 * 0.225, 0.225])))
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([0, 1])
        >>> [round(w, 6) for w in env.step(td)["next", "applied_param"].squeeze(-1).tolist()]
        [0.0225, 0.225]
    """

    def __init__(self, values: Sequence[float] | torch.Tensor, *, action_key: NestedKey = "action") -> None:
        table = torch.as_tensor(values, dtype=torch.float64)
        if table.ndim not in (1, 2) or table.shape[-1] < 1:
            raise ValueError(f"values must have shape (K,) or (num_envs, K) with K >= 1, got {tuple(table.shape)}")
        if not torch.isfinite(table).all():
            raise ValueError("values must be finite")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key = action_key
        self.register_buffer("values", table)
        # [nan, v_0, …, v_{K-1}, nan]: index k reads column k + 1 after a clamp to [-1, K], so
        # every out-of-range index lands on a NaN without a separate validity pass
        self.register_buffer("_padded", self._pad(table), persistent=False)

    @staticmethod
    def _pad(table: torch.Tensor) -> torch.Tensor:
        nan = torch.full((*table.shape[:-1], 1), float("nan"), dtype=table.dtype, device=table.device)
        return torch.cat((nan, table, nan), -1)

    def _load_from_state_dict(self, *args, **kwargs) -> None:  # keep the padded copy in step with `values`
        super()._load_from_state_dict(*args, **kwargs)
        self._padded = self._pad(self.values)

    def _init_args(self) -> tuple[tuple, dict[str, Any]]:
        return (self.values.detach().clone(),), {"action_key": self.action_key}

    @property
    def num_actions(self) -> int:
        """``K``, the number of discrete actions."""
        return self.values.shape[-1]

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.lookup(tensordict.get(self.action_key), tensordict.batch_size))
        return tensordict

    def lookup(self, index: torch.Tensor, batch_size: torch.Size) -> torch.Tensor:
        """``w`` of shape ``(*batch_size, 1)`` for the indices (NaN where out of range)."""
        if index.dtype.is_floating_point:
            index = torch.where(torch.isfinite(index), index, -1).long()
        column = index.reshape(*batch_size).clamp(-1, self.num_actions) + 1
        table = self._padded.to(device=column.device)
        if table.ndim == 1:
            return table[column].unsqueeze(-1)
        return table.gather(-1, column.unsqueeze(-1))

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        action_spec = action_spec.clone()
        spec = action_spec[self.action_key]
        batch = spec.shape[:-1]
        if self.values.ndim == 2 and self.values.shape[0] != batch.numel():
            raise ValueError(f"values has {self.values.shape[0]} rows but the env has {batch.numel()} lanes")
        action_spec[self.action_key] = Categorical(self.num_actions, batch, dtype=torch.int64, device=spec.device)
        return action_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Outside an env the transform maps stored indices to parameters."""
        return self._inv_call(tensordict)

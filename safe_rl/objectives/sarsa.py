"""SARSA (paper eq. 3) as a TorchRL loss module, with the next action actually taken."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from safe_rl.objectives.linear import TD0Loss, add_outer, learn_mask, next_keys, rbf_of, reduce, td_delta


class SARSALoss(TD0Loss):
    """``δ = r + γ·Q(s', a')·(1 − terminated) − Q(s, a)`` and ``loss_qvalue = ½·δ²``.

    ``a`` is ``tensordict["action"]`` and ``a'`` is ``tensordict["next", "action"]``: the action
    the ε-greedy policy actually chose at ``s'`` (on-policy). An SGD step of size ``α`` on the
    loss is eq. 3 for a linear ``Q``: ``w_a ← w_a + α·δ·φ(s)``; :meth:`sgd_step` does it in
    closed form for an :class:`~safe_rl.modules.RBFNetwork` with one output per action.

    As a TorchRL module: :attr:`in_keys` lists what :meth:`forward` reads (the Q network's
    ``in_keys`` at the root and under ``"next"``; ``action`` at both; ``("next", reward)``,
    ``("next", terminated)``; the optional ``learn``), recomputed from ``set_keys``;
    ``out_keys`` are ``loss_qvalue`` and ``td_error``, and ``select_out_keys`` keeps some of
    them.

    ``functional`` is ``False``: eq. 3 updates one online ``Q`` in place (:meth:`update`), with
    no target network and no ensemble to ``vmap`` over, and the training loop and its
    checkpoints hold that same network; functional copies of its weights would be a second
    handle on them with nothing to use it. So ``loss.parameters()`` are the network's weights,
    ``get_stateful_net`` returns the network itself, and ``SoftUpdate`` refuses the loss.

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from safe_rl.modules import RBFNetwork
        >>> from safe_rl.objectives import SARSALoss
        >>> q = RBFNetwork([-math.pi, -3], [math.pi, 3], [34, 31], [2 * math.pi, None], num_outputs=2)
        >>> loss = SARSALoss(TensorDictModule(q, ["observation"], ["action_value"]), gamma=0.5)
        >>> td = TensorDict({"observation": torch.zeros(1, 2, dtype=torch.float64), "action": torch.tensor([1]),
        ...     "next": {"observation": torch.zeros(1, 2, dtype=torch.float64), "action": torch.tensor([0]),
        ...              "reward": -torch.ones(1, 1, dtype=torch.float64),
        ...              "terminated": torch.zeros(1, 1, dtype=torch.bool)}}, batch_size=[1])
        >>> float(loss(td)["loss_qvalue"])
        0.5
        >>> loss.in_keys
        ['observation', 'action', ('next', 'observation'), ('next', 'action'), ('next', 'reward'), ('next', 'terminated'), 'learn']
        >>> sorted(loss.select_out_keys("td_error")(td).keys())
        ['td_error']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        action_value: NestedKey = "action_value"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        learn: NestedKey = "learn"

    default_keys = _AcceptedKeys
    out_keys = ["loss_qvalue", "td_error"]

    def __init__(self, qvalue_network: TensorDictModule, *, gamma: float, reduction: str = "sum") -> None:
        super().__init__(gamma=gamma, reduction=reduction)
        self.qvalue_network = qvalue_network

    def _read_keys(self) -> list[NestedKey]:
        k, q_in = self.tensor_keys, self.qvalue_network.in_keys
        return [*q_in, k.action, *next_keys([*q_in, k.action, k.reward, k.terminated]), k.learn]

    def _q(self, td: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        q = self.qvalue_network(td.select(*self.qvalue_network.in_keys).clone(False))[self.tensor_keys.action_value]
        return q.gather(-1, action.long().reshape(*q.shape[:-1], 1))

    def td_error(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``δ`` per transition, ``(N, 1)``."""
        k = self.tensor_keys
        nxt = tensordict["next"]
        with torch.no_grad():
            q_next = self._q(nxt, nxt[k.action])
        return td_delta(nxt[k.reward], nxt[k.terminated], q_next, self._q(tensordict, tensordict[k.action]),
                        self.gamma)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        delta = self.td_error(tensordict)
        mask = learn_mask(tensordict, self.tensor_keys.learn, delta)
        return TensorDict({"loss_qvalue": reduce(0.5 * mask * delta.pow(2), self.reduction),
                           "td_error": delta.detach()}, batch_size=[])

    @torch.no_grad()
    def sgd_step(self, tensordict: TensorDictBase, lr: float) -> torch.Tensor:
        """The SGD step of :meth:`forward` (``reduction="sum"``) in closed form; returns ``δ``.

        Requires an :class:`~safe_rl.modules.RBFNetwork` Q; the arithmetic is :meth:`update`'s.
        """
        net = self._rbf_network()
        k = self.tensor_keys
        nxt = tensordict["next"]
        phi = net.features(tensordict[k.observation])
        next_values = net.readout(net.features(nxt[k.observation]))
        return self.update(phi, next_values, tensordict[k.action], nxt[k.action], nxt[k.reward],
                           nxt[k.terminated], learn_mask(tensordict, k.learn, phi[..., :1]), lr)

    @torch.no_grad()
    def update(self, phi: torch.Tensor, next_values: torch.Tensor, action: torch.Tensor, next_action: torch.Tensor,
               reward: torch.Tensor, terminated: torch.Tensor, learn: torch.Tensor, lr) -> torch.Tensor:
        """Eq. 3 on the RBF weights, in place: ``w_a ← w_a + α·δ·φ(s)``; returns ``δ`` ``(N, 1)``.

        ``phi``: ``φ(s)``; ``next_values``: ``Q(s', ·)`` under the current weights, ``(N, K)``
        (the values ``a'`` was chosen from); ``learn``: a 0/1 weight per transition. Tensors
        only, no randomness: what :meth:`sgd_step` and the compiled training step both run.
        """
        net = self._rbf_network()
        a = action.long().reshape(-1)
        q_sa = net.readout(phi).gather(-1, a.unsqueeze(-1))
        q_next = next_values.gather(-1, next_action.long().reshape(-1, 1))
        delta = td_delta(reward, terminated, q_next, q_sa, self.gamma)
        add_outer(net.weight, lr * learn * delta, phi, net.num_lanes is not None, output_index=a)
        return delta

    def _rbf_network(self):
        net = rbf_of(self.qvalue_network)
        if net is None or self.reduction != "sum":
            raise TypeError("sgd_step needs an RBFNetwork Q and reduction='sum'; use forward() otherwise")
        return net

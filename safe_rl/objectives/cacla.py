"""CACLA (van Hasselt & Wiering) as a TorchRL loss module: paper eq. 4–9."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from safe_rl.objectives.linear import TD0Loss, add_outer, learn_mask, next_keys, rbf_of, reduce, td_delta


class CACLALoss(TD0Loss):
    """Critic TD(0) and the CACLA actor rule.

    * ``δ = r + γ·V(s')·(1 − terminated) − V(s)`` (eq. 4);
    * ``loss_value = ½·δ²`` with the target detached, so an SGD step of size ``α_V`` is
      ``θ ← θ + α_V·δ·∇V(s)`` (eq. 6);
    * ``loss_actor = ½·[δ > 0]·(a − A(s))²`` with ``a`` and ``δ`` detached, so an SGD step of
      size ``α_π`` is eq. 9: the actor moves toward the taken action only when ``δ > 0``.

    With ``reduction="sum"`` (default) and networks holding one weight set per lane, each lane
    receives exactly its own update. :meth:`sgd_step` performs that update in closed form for
    linear (RBF) networks.

    As a TorchRL module: :attr:`in_keys` lists what :meth:`forward` reads (the networks'
    ``in_keys`` at the root and, for the critic, under ``"next"``; ``action``; ``("next",
    reward)``, ``("next", terminated)``; the optional ``learn``), recomputed from ``set_keys``;
    ``out_keys`` are ``loss_value``, ``loss_actor`` and ``td_error``, and ``select_out_keys``
    keeps some of them. What the actor learns toward is the ``action`` key alone: the raw
    sample (``"action"``, default) or the ``w`` applied after the safety mapping
    (``set_keys(action=("next", "applied_param"))``).

    ``functional`` is ``False``: the rules update one online actor and one online critic in
    place (:meth:`update`), with no target network and no ensemble to ``vmap`` over, and the
    training loop and its checkpoints hold those same networks; functional copies of the weights
    would be a second handle on them with nothing to use it. So ``loss.parameters()`` are the
    two networks' weights, ``get_stateful_net`` returns the network itself, and ``SoftUpdate``
    refuses the loss (no target parameters).

    Args:
        actor_network: ``observation -> param_mean`` (keys configurable with ``set_keys``).
        value_network: ``observation -> state_value``.
        gamma: discount factor ``γ``.
        reduction: ``"sum"``, ``"mean"`` or ``"none"``.

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from safe_rl.modules import RBFNetwork
        >>> from safe_rl.objectives import CACLALoss
        >>> net = lambda: RBFNetwork([-math.pi, -3], [math.pi, 3], [34, 31], [2 * math.pi, None])
        >>> loss = CACLALoss(TensorDictModule(net(), ["observation"], ["param_mean"]),
        ...                  TensorDictModule(net(), ["observation"], ["state_value"]), gamma=0.5)
        >>> td = TensorDict({"observation": torch.zeros(2, 2, dtype=torch.float64),
        ...     "action": torch.ones(2, 1, dtype=torch.float64),
        ...     "next": {"observation": torch.ones(2, 2, dtype=torch.float64),
        ...              "reward": -torch.ones(2, 1, dtype=torch.float64),
        ...              "terminated": torch.zeros(2, 1, dtype=torch.bool)}}, batch_size=[2])
        >>> sorted(loss(td).keys())
        ['loss_actor', 'loss_value', 'td_error']
        >>> loss.set_keys(action=("next", "applied_param"))  # learn toward the applied w
        >>> loss.in_keys
        ['observation', ('next', 'observation'), ('next', 'applied_param'), ('next', 'reward'), ('next', 'terminated'), 'learn']
        >>> td["next", "applied_param"] = td["action"]
        >>> sorted(loss.select_out_keys("loss_actor")(td).keys())
        ['loss_actor']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads and writes."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        param_mean: NestedKey = "param_mean"
        state_value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        learn: NestedKey = "learn"

    default_keys = _AcceptedKeys
    out_keys = ["loss_value", "loss_actor", "td_error"]

    def __init__(self, actor_network: TensorDictModule, value_network: TensorDictModule, *,
                 gamma: float, reduction: str = "sum") -> None:
        super().__init__(gamma=gamma, reduction=reduction)
        self.actor_network = actor_network
        self.value_network = value_network
        critic, actor = rbf_of(value_network), rbf_of(actor_network)
        # actor and critic on the same grid share φ(s) in sgd_step (decided once, not per step)
        self._shared_features = critic is not None and actor is not None and _same_grid(actor, critic)

    @property
    def shares_features(self) -> bool:
        """Whether actor and critic are RBF networks on the same grid (one ``φ(s)`` serves both)."""
        return self._shared_features

    def _read_keys(self) -> list[NestedKey]:
        k, value_in = self.tensor_keys, self.value_network.in_keys
        return [*value_in, *next_keys(value_in), *self.actor_network.in_keys, k.action,
                *next_keys([k.reward, k.terminated]), k.learn]

    def _value(self, td: TensorDictBase) -> torch.Tensor:
        return self.value_network(td.select(*self.value_network.in_keys).clone(False))[self.tensor_keys.state_value]

    def td_error(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``δ`` per transition, ``(N, 1)``, with gradients flowing into ``V(s)`` only."""
        k = self.tensor_keys
        nxt = tensordict["next"]
        with torch.no_grad():
            v_next = self._value(nxt)
        return td_delta(nxt[k.reward], nxt[k.terminated], v_next, self._value(tensordict), self.gamma)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        delta = self.td_error(tensordict)
        mask = learn_mask(tensordict, k.learn, delta)
        loss_value = 0.5 * mask * delta.pow(2)
        mean = self.actor_network(tensordict.select(*self.actor_network.in_keys).clone(False))[k.param_mean]
        action = tensordict[k.action].detach().to(mean.dtype)
        positive = (delta.detach() > 0).to(mean.dtype) * mask
        loss_actor = 0.5 * positive * (action - mean).pow(2)
        return TensorDict({"loss_value": reduce(loss_value, self.reduction),
                           "loss_actor": reduce(loss_actor, self.reduction),
                           "td_error": delta.detach()}, batch_size=[])

    @torch.no_grad()
    def sgd_step(self, tensordict: TensorDictBase, lr_value: float, lr_actor: float) -> torch.Tensor:
        """The SGD step of :meth:`forward` (``reduction="sum"``) in closed form; returns ``δ``.

        Requires both networks to be :class:`~safe_rl.modules.RBFNetwork` (linear in weights);
        the arithmetic is :meth:`update`'s.
        """
        critic, actor = self._rbf_networks()
        k = self.tensor_keys
        nxt = tensordict["next"]
        obs = tensordict[k.observation]
        phi = critic.features(obs)
        phi_actor = phi if self._shared_features else actor.features(obs)
        return self.update(phi, phi_actor, critic.features(nxt[k.observation]), nxt[k.reward],
                           nxt[k.terminated], tensordict[k.action], learn_mask(tensordict, k.learn, phi[..., :1]),
                           lr_value, lr_actor)

    @torch.no_grad()
    def update(self, phi: torch.Tensor, phi_actor: torch.Tensor, phi_next: torch.Tensor, reward: torch.Tensor,
               terminated: torch.Tensor, action: torch.Tensor, learn: torch.Tensor, lr_value, lr_actor) -> torch.Tensor:
        """Eq. 6 and 9 on the RBF weights, in place, from the activations; returns ``δ`` ``(N, 1)``.

        ``phi``/``phi_next``: the critic's ``φ(s)``, ``φ(s')``; ``phi_actor``: the actor's
        ``φ(s)`` (the same tensor when they share a grid); ``learn``: a 0/1 weight per
        transition. Tensors only, no randomness: what :meth:`sgd_step` and the compiled
        training step both run.
        """
        critic, actor = self._rbf_networks()
        delta = td_delta(reward, terminated, critic.readout(phi_next), critic.readout(phi), self.gamma)
        mean = actor.readout(phi_actor)
        positive = (delta > 0).to(mean.dtype) * learn
        add_outer(critic.weight, lr_value * learn * delta, phi, critic.num_lanes is not None)
        add_outer(actor.weight, lr_actor * positive * (action.to(mean.dtype) - mean), phi_actor,
                  actor.num_lanes is not None)
        return delta

    def _rbf_networks(self):
        critic, actor = rbf_of(self.value_network), rbf_of(self.actor_network)
        if critic is None or actor is None or self.reduction != "sum":
            raise TypeError("sgd_step needs RBFNetwork actor and critic and reduction='sum'; "
                            "use forward() with an optimizer otherwise")
        return critic, actor


def _same_grid(a, b) -> bool:
    """Whether two RBF networks share centres and widths (then ``φ`` is computed once)."""
    if a.num_centers != b.num_centers or a.periods != b.periods or a.normalize != b.normalize:
        return False
    return all(torch.equal(getattr(a, n), getattr(b, n)) for n, _ in a.named_buffers())

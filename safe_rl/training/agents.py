"""The learner of an experiment: its networks, exploration module and TorchRL loss module.

One class per algorithm (:class:`CaclaAgent`, :class:`SarsaAgent`). Each owns what the training
step (:mod:`safe_rl.training.step`) asks of a learner, on plain tensors: the features ``φ`` of
a state, the random numbers one step may use (taken eagerly from the experiment's random
streams), the action from given draws, and one online update through the loss module's
:meth:`~safe_rl.objectives.CACLALoss.update` (the arithmetic of its ``sgd_step``). Nothing here
is random except :meth:`~Agent.draws`, so the step that calls the rest can be compiled as one graph.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

from safe_rl.modules import EpsilonGreedy, GaussianNoise, LaneGenerators, RBFNetwork
from safe_rl.objectives import CACLALoss, SARSALoss
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.training.config import ExperimentConfig


def schedule(start: float, end: float, trial: torch.Tensor, trials: int) -> torch.Tensor:
    """Linear from ``start`` at trial 0 to ``end`` at trial ``trials − 1`` (clamped beyond)."""
    frac = (trial.to(torch.float64) / (trials - 1)).clamp(0.0, 1.0)
    return start + (end - start) * frac


def make_rbf(system: ControlAffineSystem, cfg: ExperimentConfig, *, outputs: int, lanes: int,
             init: float, device) -> RBFNetwork:
    """The paper's grid over ``system.feature_box`` with ``cfg.rbf`` centres and widths."""
    low = [lo for lo, _ in system.feature_box]
    high = [hi for _, hi in system.feature_box]
    if len(cfg.rbf.centers) != len(low):
        raise ValueError(f"rbf.centers has {len(cfg.rbf.centers)} entries but {cfg.system} has {len(low)} "
                         "state dimensions")
    return RBFNetwork(low, high, cfg.rbf.centers, system.periods, width_scale=cfg.rbf.width_scale,
                      num_outputs=outputs, num_lanes=lanes, normalize=cfg.rbf.normalize, init=init,
                      periodic_offset=cfg.rbf.periodic_offset, device=device)


def _flat_start(net: RBFNetwork, system: ControlAffineSystem, value: float, device) -> None:
    """Equal weights, scaled so that every output's mean over the feature box is ``value``."""
    with torch.no_grad():
        mean_activation = net.features(_grid_states(system, device)).sum(-1).mean()
        net.weight.fill_(float(value / mean_activation))


class Agent(ABC):
    """Networks (one weight set per lane), exploration module, policy and loss of one experiment.

    Attributes:
        networks: the RBF networks by role (their weights are what a checkpoint holds).
        loss: the TorchRL loss module whose ``update`` trains them.
        exploration: the exploration module (its generator is the experiment's).
        policy: ``observation -> action`` as a ``TensorDictSequential`` (network, then
            exploration), for use outside the training loop.
    """

    networks: dict[str, RBFNetwork]
    loss: CACLALoss | SARSALoss
    exploration: GaussianNoise | EpsilonGreedy
    policy: TensorDictSequential

    def __init__(self, cfg: ExperimentConfig, generator) -> None:
        self.cfg = cfg
        #: the random streams, one per block of lanes (a single experiment is a block of one)
        self.streams = generator if isinstance(generator, LaneGenerators) else LaneGenerators([generator], [cfg.runs])
        #: lanes per block
        self.block_sizes = list(self.streams.sizes)

    @property
    @abstractmethod
    def feature_network(self) -> RBFNetwork:
        """The network whose ``φ`` the step carries from one state to the next."""

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """``φ(obs)`` of :attr:`feature_network`, ``(N, U)``."""
        return self.feature_network.features(obs)

    def level(self, trial: torch.Tensor) -> torch.Tensor:
        """Each lane's exploration level (σ or ε) for its own trial index, ``(N, 1)``."""
        start, end = self._level_range
        return schedule(start, end, trial, self.cfg.trials).unsqueeze(-1)

    @property
    @abstractmethod
    def _level_range(self) -> tuple[float, float]: ...

    @abstractmethod
    def draws(self, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The random numbers one step may use (``like``: any ``(N, …)`` float tensor)."""

    def action_draws(self, draws: tuple[torch.Tensor, ...], *, reset: bool = False) -> tuple[torch.Tensor, ...]:
        """The part of ``draws`` that chooses the step's next action (``reset``: a reset lane's
        action at its start state, where the algorithm chooses it apart)."""
        return draws

    def used_draws(self, block_resets: list[bool]) -> None:
        """After a step: use up what it drew (``block_resets``: per block of lanes, whether a lane
        of it was reset)."""

    def block_flags(self, lanes: torch.Tensor) -> torch.Tensor:
        """Per block of lanes (one experiment each), whether any of its ``lanes`` is set, ``(B,)``."""
        starts = [0, *itertools.accumulate(self.block_sizes)]
        return torch.stack([lanes[a:b].any() for a, b in zip(starts, starts[1:])])

    @abstractmethod
    def act(self, obs: torch.Tensor, phi: torch.Tensor, level: torch.Tensor,
            draws: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """The exploratory action per lane at ``obs`` (``phi = features(obs)``) from ``draws``."""

    @torch.no_grad()
    def take_lanes(self, other: Agent, lanes: torch.Tensor) -> None:
        """Continue ``other``'s runs ``lanes`` (their weights) in this agent."""
        for name, net in self.networks.items():
            net.weight.copy_(other.networks[name].weight[lanes])


#: the loss's ``action`` key of ``cacla.actor_target: applied``: the ``w`` the safety transform applied
APPLIED_TARGET = ("next", "applied_param")


class CaclaAgent(Agent):
    """CACLA (paper eq. 4–9): Gaussian exploration around the actor; critic and actor updated
    after every step, the next action drawn afterwards (with the updated actor)."""

    chooses_next_action_first = False

    def __init__(self, cfg: ExperimentConfig, system: ControlAffineSystem, generator, device) -> None:
        super().__init__(cfg, generator)
        lanes = cfg.runs
        actor = make_rbf(system, cfg, outputs=1, lanes=lanes, init=0.0, device=device)
        _flat_start(actor, system, cfg.cacla.actor_init * system.param_unit, device)
        critic = make_rbf(system, cfg, outputs=1, lanes=lanes, init=0.0, device=device)
        actor_m = TensorDictModule(actor, ["observation"], ["param_mean"])
        critic_m = TensorDictModule(critic, ["observation"], ["state_value"])
        self.loss = CACLALoss(actor_m, critic_m, gamma=cfg.gamma)
        if cfg.cacla.actor_target == "applied":
            self.loss.set_keys(action=APPLIED_TARGET)
        self.exploration = GaussianNoise(generator=self.streams)
        self.policy = TensorDictSequential(actor_m, self.exploration)
        self.networks = {"actor": actor, "critic": critic}

    @property
    def target_is_applied(self) -> bool:
        """Whether the actor moves toward the applied ``w`` (after the safety mapping) rather than
        the raw action: read from the loss's ``action`` key, the one place the choice is kept, so
        :meth:`learn` and the loss's ``forward``/``sgd_step`` always agree."""
        return self.loss.tensor_keys.action == APPLIED_TARGET

    @property
    def feature_network(self) -> RBFNetwork:
        return self.networks["critic"]

    @property
    def _level_range(self) -> tuple[float, float]:
        return self.cfg.cacla.sigma_start, self.cfg.cacla.sigma_end

    def _actor_features(self, obs: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        return phi if self.loss.shares_features else self.networks["actor"].features(obs)

    def draws(self, like: torch.Tensor) -> tuple[torch.Tensor]:
        return (self.exploration.draw(like[..., :1]),)

    def act(self, obs, phi, level, draws):
        mean = self.networks["actor"].readout(self._actor_features(obs, phi))
        return self.exploration.perturb(mean, level, draws[0])

    def learn(self, obs, phi, obs_next, phi_next, reward, terminated, action, applied, learn) -> torch.Tensor:
        """One CACLA update from the transition; returns ``δ``."""
        c = self.cfg.cacla
        target = applied if self.target_is_applied else action
        return self.loss.update(phi, self._actor_features(obs, phi), phi_next, reward, terminated, target, learn,
                                c.alpha_critic, c.alpha_actor)


class SarsaAgent(Agent):
    """SARSA (paper eq. 3) over a list of parameter values: ε-greedy on ``Q``; the next action
    ``a'`` is chosen at ``s'`` before the update (it is the on-policy target) and then taken."""

    chooses_next_action_first = True

    def __init__(self, cfg: ExperimentConfig, system: ControlAffineSystem, generator, device) -> None:
        super().__init__(cfg, generator)
        q = make_rbf(system, cfg, outputs=len(cfg.sarsa.values), lanes=cfg.runs, init=0.0, device=device)
        if cfg.sarsa.q_init != 0.0:
            _flat_start(q, system, cfg.sarsa.q_init, device)
        q_m = TensorDictModule(q, ["observation"], ["action_value"])
        self.loss = SARSALoss(q_m, gamma=cfg.gamma)
        self.exploration = EpsilonGreedy(generator=self.streams, tie_break=cfg.sarsa.tie_break)
        self.policy = TensorDictSequential(q_m, self.exploration)
        self.networks = {"qvalue": q}

    @property
    def feature_network(self) -> RBFNetwork:
        return self.networks["qvalue"]

    @property
    def _level_range(self) -> tuple[float, float]:
        return self.cfg.sarsa.epsilon_start, self.cfg.sarsa.epsilon_end

    def draws(self, like: torch.Tensor) -> tuple[torch.Tensor]:
        """The uniform numbers of two ε-greedy choices per lane, looked at ahead and used up
        after the step (:meth:`used_draws`): the choice of ``a'`` at ``s'`` and, where a lane is
        reset, its choice at the start state. Per block of lanes, each choice is what
        :meth:`EpsilonGreedy.draw` would draw from the block's stream: ``u`` ``(n, K)``, then
        ``explore`` ``(n,)``; the second is used up only by blocks with a reset lane, as the
        block alone would draw it."""
        return (self.streams.uniform_ahead(2 * (self._num_values + 1), dtype=like.dtype),)

    @property
    def _num_values(self) -> int:
        return len(self.cfg.sarsa.values)

    def action_draws(self, draws, *, reset=False):
        """``(u (N, K), explore (N,))`` of this step's choice, or of a reset lane's (``reset``)."""
        k, (flat,) = self._num_values, draws
        u, explore, start = [], [], 0
        for n in self.block_sizes:
            choice = flat[start + (n * (k + 1) if reset else 0):][: n * (k + 1)]
            u.append(choice[: n * k].reshape(n, k))
            explore.append(choice[n * k:])
            start += 2 * n * (k + 1)
        return (u[0], explore[0]) if len(u) == 1 else (torch.cat(u), torch.cat(explore))

    def used_draws(self, block_resets):
        self.streams.use([(self._num_values + 1) * (1 + bool(r)) for r in block_resets])

    def values(self, phi: torch.Tensor) -> torch.Tensor:
        """``Q(s, ·)`` from ``φ(s)``, ``(N, K)``."""
        return self.networks["qvalue"].readout(phi)

    def act(self, obs, phi, level, draws):
        return self.exploration.choose(self.values(phi), level, *draws)

    def learn(self, phi, next_values, action, next_action, reward, terminated, learn) -> torch.Tensor:
        """One SARSA update toward ``Q(s', a')`` (``next_values``: ``Q(s', ·)`` before it); returns ``δ``."""
        return self.loss.update(phi, next_values, action, next_action, reward, terminated, learn, self.cfg.sarsa.alpha)


def build_agent(cfg: ExperimentConfig, system: ControlAffineSystem, generator, device) -> Agent:
    """The agent of ``cfg.algorithm`` with one weight set per run (lane)."""
    return (CaclaAgent if cfg.algorithm == "cacla" else SarsaAgent)(cfg, system, generator, device)


def _grid_states(system: ControlAffineSystem, device, points: int = 4096) -> torch.Tensor:
    """About ``points`` states on a regular grid over the feature box (for a flat initial actor)."""
    per_dim = max(2, round(points ** (1 / len(system.feature_box))))  # 64 per axis in 2-D, 8 in 4-D
    axes = [torch.linspace(lo, hi, per_dim, dtype=torch.float64, device=device) for lo, hi in system.feature_box]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))

"""Build the networks, policy and loss of an experiment, and apply one online update."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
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


@dataclass
class Agent:
    """Policy (network + exploration), loss module and the per-lane exploration schedule.

    The loop drives it with three calls per step: :meth:`start` once (the first action),
    :meth:`learn` after every ``env.step`` (SARSA first picks ``a'`` at ``s'``, its on-policy
    target; then one SGD step through the loss module) and :meth:`proceed` on the next root
    (the action there, after a partial reset of the lanes that finished a trial).

    With ``fast=True`` (default) the agent computes ``φ(s')`` once per step and hands it to
    the exploration module's tensor method and to the loss's ``sgd_step(features=...)``,
    keeping it as the next step's ``φ(s)``; with ``fast=False`` every action goes through the
    ``TensorDictSequential`` policy and the loss recomputes its own features. Both give
    bitwise the same actions and weights (``tests/test_training.py``); the fast one costs a
    third of the feature work and none of the tensordict plumbing.
    """

    cfg: ExperimentConfig
    policy: TensorDictSequential
    loss: CACLALoss | SARSALoss
    networks: dict[str, RBFNetwork]
    exploration: GaussianNoise | EpsilonGreedy
    fast: bool = True
    _phi: torch.Tensor | None = field(default=None, init=False, repr=False)  # φ at the current root (fast path)
    _level_key: torch.Tensor | None = field(default=None, init=False, repr=False)  # trial tensor of the cache
    _level_value: torch.Tensor | None = field(default=None, init=False, repr=False)
    _q_next: torch.Tensor | None = field(default=None, init=False, repr=False)  # SARSA's Q(s', ·) this step

    @property
    def chooses_next_action_first(self) -> bool:
        """SARSA picks ``a'`` at ``s'`` before its update (on-policy target); CACLA after."""
        return self.cfg.algorithm == "sarsa"

    def _level(self, trial: torch.Tensor) -> torch.Tensor:
        """Each lane's σ (CACLA) or ε (SARSA) for its own trial index, ``(N, 1)``.

        The loop replaces ``trial`` by a new tensor whenever a lane finishes a trial, so the
        levels are recomputed only then (the same numbers, without six ops on every step).
        """
        if trial is self._level_key:
            return self._level_value
        c, n = self.cfg, self.cfg.trials
        if c.algorithm == "cacla":
            level = schedule(c.cacla.sigma_start, c.cacla.sigma_end, trial, n).unsqueeze(-1)
        else:
            level = schedule(c.sarsa.epsilon_start, c.sarsa.epsilon_end, trial, n).unsqueeze(-1)
        self._level_key, self._level_value = trial, level
        return level

    def set_exploration(self, td: TensorDictBase, trial: torch.Tensor) -> None:
        """Write each lane's σ (CACLA) or ε (SARSA) for its own trial index."""
        key = "exploration_sigma" if self.cfg.algorithm == "cacla" else "exploration_epsilon"
        td.set(key, self._level(trial))

    def act(self, td: TensorDictBase, trial: torch.Tensor) -> TensorDictBase:
        """Exploratory action for every lane (``td["action"]``) through the policy module."""
        self.set_exploration(td, trial)
        with torch.no_grad():
            return self.policy(td)

    # ---- what the training loop calls ------------------------------------------------------
    def _features(self, obs: torch.Tensor) -> torch.Tensor:
        net = self.networks["qvalue"] if self.chooses_next_action_first else self.networks["critic"]
        return net.features(obs)

    @torch.no_grad()
    def _action_from(self, obs: torch.Tensor, phi: torch.Tensor, trial: torch.Tensor,
                     keep_values: bool = False) -> torch.Tensor:
        if self.chooses_next_action_first:
            q = self.networks["qvalue"].readout(phi)
            if keep_values:  # Q(s', ·) before the update: SARSA's target reuses it
                self._q_next = q
            return self.exploration.select(q, self._level(trial))
        actor = self.networks["actor"]
        phi_a = phi if self.loss.shares_features else actor.features(obs)
        return self.exploration.sample(actor.readout(phi_a), self._level(trial))

    def start(self, root: TensorDictBase, trial: torch.Tensor) -> TensorDictBase:
        """The first action of every lane at a freshly reset ``root``."""
        if not self.fast:
            return self.act(root, trial)
        obs = root.get("observation")
        self._phi = self._features(obs)
        return root.set("action", self._action_from(obs, self._phi, trial))

    def learn(self, td: TensorDictBase, trial: torch.Tensor) -> torch.Tensor:
        """After ``env.step``: SARSA's ``a'`` at ``s'`` (into ``td["next"]``), then one SGD step.

        Returns ``δ``.
        """
        nxt = td.get("next")
        if not self.fast:
            if self.chooses_next_action_first:
                self.act(nxt, trial)
            return self.update(td)
        obs = nxt.get("observation")
        phi_next = self._features(obs)
        if self.chooses_next_action_first:
            nxt.set("action", self._action_from(obs, phi_next, trial, keep_values=True))
        features = (self._phi, phi_next)
        self._phi = phi_next
        next_values, self._q_next = self._q_next, None
        return self.update(td, features=features, next_values=next_values)

    def proceed(self, root: TensorDictBase, trial: torch.Tensor, done: torch.Tensor | None) -> TensorDictBase:
        """The action at the next ``root``; ``done`` marks lanes just reset (``None``: none).

        SARSA keeps the ``a'`` it chose at ``s'`` for lanes that go on; CACLA acts anew.
        """
        if done is None and self.chooses_next_action_first:
            return root
        # SARSA draws here only because some lane was reset; in a shared env (LaneGenerators)
        # only the blocks with a reset lane draw, as each would alone
        gen = self.exploration.generator
        draws = (gen.only_blocks_with(done) if isinstance(gen, LaneGenerators) and done is not None
                 and self.chooses_next_action_first else contextlib.nullcontext())
        if not self.fast:
            kept = root.get("action", None)
            with draws:
                fresh = self.act(root, trial).get("action")
            if done is not None and self.chooses_next_action_first and kept is not None:
                root.set("action", torch.where(_lanes_mask(done, fresh), fresh, kept))
            return root
        obs = root.get("observation")
        if done is not None:
            self._phi = self._features(obs)
        with draws:
            fresh = self._action_from(obs, self._phi, trial)
        if done is not None and self.chooses_next_action_first:
            fresh = torch.where(_lanes_mask(done, fresh), fresh, root.get("action"))
        return root.set("action", fresh)

    @torch.no_grad()
    def take_lanes(self, other: Agent, lanes: torch.Tensor) -> None:
        """Continue ``other``'s runs ``lanes`` (its weights and cached ``φ``) in this agent."""
        for name, net in self.networks.items():
            net.weight.copy_(other.networks[name].weight[lanes])
        self._phi = None if other._phi is None else other._phi[lanes]

    def resume(self, root: TensorDictBase) -> None:
        """Rebuild the cached ``φ`` after loading a checkpoint (bitwise what it was)."""
        if self.fast:
            self._phi = self._features(root.get("observation"))

    def update(self, td: TensorDictBase, features: tuple[torch.Tensor, torch.Tensor] | None = None,
               next_values: torch.Tensor | None = None) -> torch.Tensor:
        """One online SGD step through the loss module's closed form; returns ``δ``."""
        if self.cfg.algorithm == "cacla":
            return self.loss.sgd_step(td, self.cfg.cacla.alpha_critic, self.cfg.cacla.alpha_actor, features=features)
        return self.loss.sgd_step(td, self.cfg.sarsa.alpha, features=features, next_values=next_values)


def _lanes_mask(done: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return done.reshape(done.shape + (1,) * (like.ndim - done.ndim))


def build_agent(cfg: ExperimentConfig, system: ControlAffineSystem, generator: torch.Generator,
                device, *, fast: bool = True) -> Agent:
    """Networks with one weight set per run (lane), the exploration policy and the loss."""
    lanes = cfg.runs
    if cfg.algorithm == "cacla":
        actor = make_rbf(system, cfg, outputs=1, lanes=lanes, init=0.0, device=device)
        _flat_start(actor, system, cfg.cacla.actor_init * system.param_unit, device)
        critic = make_rbf(system, cfg, outputs=1, lanes=lanes, init=0.0, device=device)
        actor_m = TensorDictModule(actor, ["observation"], ["param_mean"])
        critic_m = TensorDictModule(critic, ["observation"], ["state_value"])
        loss = CACLALoss(actor_m, critic_m, gamma=cfg.gamma)
        if cfg.cacla.actor_target == "applied":
            loss.set_keys(action=("next", "applied_param"))
        noise = GaussianNoise(generator=generator)
        policy = TensorDictSequential(actor_m, noise)
        return Agent(cfg, policy, loss, {"actor": actor, "critic": critic}, noise, fast=fast)
    k = len(cfg.sarsa.values)
    q = make_rbf(system, cfg, outputs=k, lanes=lanes, init=0.0, device=device)
    if cfg.sarsa.q_init != 0.0:
        _flat_start(q, system, cfg.sarsa.q_init, device)
    q_m = TensorDictModule(q, ["observation"], ["action_value"])
    loss = SARSALoss(q_m, gamma=cfg.gamma)
    greedy = EpsilonGreedy(generator=generator, tie_break=cfg.sarsa.tie_break)
    policy = TensorDictSequential(q_m, greedy)
    return Agent(cfg, policy, loss, {"qvalue": q}, greedy, fast=fast)


def _grid_states(system: ControlAffineSystem, device, points: int = 4096) -> torch.Tensor:
    """About ``points`` states on a regular grid over the feature box (for a flat initial actor)."""
    per_dim = max(2, round(points ** (1 / len(system.feature_box))))  # 64 per axis in 2-D, 8 in 4-D
    axes = [torch.linspace(lo, hi, per_dim, dtype=torch.float64, device=device) for lo, hi in system.feature_box]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))

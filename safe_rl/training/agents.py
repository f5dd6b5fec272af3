"""Build the networks, policy and loss of an experiment, and apply one online update."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential

from safe_rl.modules import EpsilonGreedy, GaussianNoise, RBFNetwork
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
                      device=device)


@dataclass
class Agent:
    """Policy (network + exploration), loss module and the per-lane exploration schedule."""

    cfg: ExperimentConfig
    policy: TensorDictSequential
    loss: CACLALoss | SARSALoss
    networks: dict[str, RBFNetwork]

    @property
    def chooses_next_action_first(self) -> bool:
        """SARSA picks ``a'`` at ``s'`` before its update (on-policy target); CACLA after."""
        return self.cfg.algorithm == "sarsa"

    def set_exploration(self, td: TensorDictBase, trial: torch.Tensor) -> None:
        """Write each lane's σ (CACLA) or ε (SARSA) for its own trial index."""
        c, n = self.cfg, self.cfg.trials
        if c.algorithm == "cacla":
            td.set("exploration_sigma", schedule(c.cacla.sigma_start, c.cacla.sigma_end, trial, n).unsqueeze(-1))
        else:
            td.set("exploration_epsilon",
                   schedule(c.sarsa.epsilon_start, c.sarsa.epsilon_end, trial, n).unsqueeze(-1))

    def act(self, td: TensorDictBase, trial: torch.Tensor) -> TensorDictBase:
        """Exploratory action for every lane (``td["action"]``)."""
        self.set_exploration(td, trial)
        with torch.no_grad():
            return self.policy(td)

    def update(self, td: TensorDictBase) -> torch.Tensor:
        """One online SGD step through the loss module's closed form; returns ``δ``."""
        if self.cfg.algorithm == "cacla":
            return self.loss.sgd_step(td, self.cfg.cacla.alpha_critic, self.cfg.cacla.alpha_actor)
        return self.loss.sgd_step(td, self.cfg.sarsa.alpha)


def build_agent(cfg: ExperimentConfig, system: ControlAffineSystem, generator: torch.Generator,
                device) -> Agent:
    """Networks with one weight set per run (lane), the exploration policy and the loss."""
    lanes = cfg.runs
    if cfg.algorithm == "cacla":
        actor = make_rbf(system, cfg, outputs=1, lanes=lanes, init=0.0, device=device)
        with torch.no_grad():  # equal weights, scaled so the mean output over the box is actor_init
            target = cfg.cacla.actor_init * system.param_unit
            mean_activation = actor.features(_grid_states(system, device)).sum(-1).mean()
            actor.weight.fill_(float(target / mean_activation))
        critic = make_rbf(system, cfg, outputs=1, lanes=lanes, init=0.0, device=device)
        actor_m = TensorDictModule(actor, ["observation"], ["param_mean"])
        critic_m = TensorDictModule(critic, ["observation"], ["state_value"])
        loss = CACLALoss(actor_m, critic_m, gamma=cfg.gamma)
        if cfg.cacla.actor_target == "applied":
            loss.set_keys(action=("next", "applied_param"))
        policy = TensorDictSequential(actor_m, GaussianNoise(generator=generator))
        return Agent(cfg, policy, loss, {"actor": actor, "critic": critic})
    k = len(cfg.sarsa.values)
    q = make_rbf(system, cfg, outputs=k, lanes=lanes, init=0.0, device=device)
    q_m = TensorDictModule(q, ["observation"], ["action_value"])
    loss = SARSALoss(q_m, gamma=cfg.gamma)
    policy = TensorDictSequential(q_m, EpsilonGreedy(generator=generator, tie_break=cfg.sarsa.tie_break))
    return Agent(cfg, policy, loss, {"qvalue": q})


def _grid_states(system: ControlAffineSystem, device, points: int = 4096) -> torch.Tensor:
    """About ``points`` states on a regular grid over the feature box (for a flat initial actor)."""
    per_dim = max(2, round(points ** (1 / len(system.feature_box))))  # 64 per axis in 2-D, 8 in 4-D
    axes = [torch.linspace(lo, hi, per_dim, dtype=torch.float64, device=device) for lo, hi in system.feature_box]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))

"""TorchRL's own DDPG on the pendulum's raw torque, with and without the CLF safety filter.

The same agent, built only from TorchRL pieces, is trained twice on the torque-limited pendulum
with the torque itself as the action (``safe_rl.make_env(..., action="torque")``):

* **unfiltered**: the torque (exploration noise included) goes to the pendulum as it is, only
  clipped to ``|u| ≤ u_max``; ``LyapunovConstraint`` audits every step and counts each rise of
  the CLF ``L`` as a violation;
* **filtered**: ``safety_filter=0.0`` adds :class:`safe_rl.transforms.CLFSafetyFilter`, which
  applies, at every integrator stage, the torque closest to the agent's with ``L̇ ≤ 0``; it
  logs each intervention and its size.

Pieces: ``DDPGLoss`` (deterministic actor, Q-network, target networks updated by
``SoftUpdate``), ``AdditiveGaussianModule`` exploration, a ``ReplayBuffer`` on
``LazyTensorStorage``, and ``torchrl.collectors.Collector`` (partial resets of finished lanes).
The reward is dense, ``−|L(s')|·Δt`` per decision (the energy still missing to the upright
position; the env's own ``−1`` per decision gives DDPG nothing to follow at this budget, as no
episode reaches the top by chance). An episode ends at the goal or after ``--max-steps``.

    python examples/ddpg_safety_filter.py --out docs/ddpg_safety_filter.png   # ~ a few minutes
    python examples/ddpg_safety_filter.py --frames 800 --envs 4 --max-steps 40 --warmup 200   # a smoke run

The printed counts of violations and interventions cover every step of the run, finished
episodes or not.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import MLP, AdditiveGaussianModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

import safe_rl


class PendulumFeatures(nn.Module):
    """``(θ, θ̇) → (cos θ, sin θ, θ̇)``: continuous across the wrap at ±π."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.cat((obs[..., :1].cos(), obs[..., :1].sin(), obs[..., 1:]), -1)


class Actor(nn.Module):
    """``u = u_max·tanh(MLP(features))``."""

    def __init__(self, u_max: float, cells: int = 64) -> None:
        super().__init__()
        self.u_max = u_max
        self.net = nn.Sequential(PendulumFeatures(), MLP(in_features=3, out_features=1, num_cells=[cells, cells]))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.u_max * torch.tanh(self.net(obs))


class Critic(nn.Module):
    """``Q(s, u) = MLP(features(s), u / u_max)``."""

    def __init__(self, u_max: float, cells: int = 64) -> None:
        super().__init__()
        self.u_max = u_max
        self.features = PendulumFeatures()
        self.net = MLP(in_features=4, out_features=1, num_cells=[cells, cells])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((self.features(obs), action / self.u_max), -1))


def build(filtered: bool, num_envs: int, *, max_steps: int = 200, sigma: float = 0.5, anneal_frames: int = 10_000,
          gamma: float = 0.99, device: str = "cpu"):
    """The env, the exploring policy, the DDPG loss and its target updater."""
    env = safe_rl.make_env("pendulum", num_envs=num_envs, device=device, max_steps=max_steps, action="torque",
                           safety_filter=0.0 if filtered else None)
    u_max = env.base_env.system.param_high
    actor = TensorDictModule(Actor(u_max).double().to(device), in_keys=["observation"], out_keys=["action"])
    critic = ValueOperator(Critic(u_max).double().to(device), in_keys=["observation", "action"])
    policy = TensorDictSequential(actor, AdditiveGaussianModule(
        spec=env.action_spec, sigma_init=sigma * u_max, sigma_end=0.1 * u_max, annealing_num_steps=anneal_frames,
        safe=False))  # no projection: keeping the system safe is the filter's job, not the policy's
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True, loss_function="l2")
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return env, policy, loss, SoftUpdate(loss, eps=0.995)


@dataclass
class Episodes:
    """Per finished episode: return, decisions, CLF violations, filter interventions, reached the goal;
    and the totals over every step of the run (unfinished episodes included)."""

    total_steps: int = 0
    total_violations: int = 0
    total_interventions: int = 0
    returns: list[float] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    violations: list[int] = field(default_factory=list)
    interventions: list[int] = field(default_factory=list)
    reached: list[bool] = field(default_factory=list)


def train(filtered: bool, *, frames: int, num_envs: int, seed: int = 0, warmup: int = 500, batch_size: int = 128,
          max_steps: int = 200, device: str = "cpu") -> Episodes:
    """Train one DDPG agent online (one gradient step per collector batch) and record its episodes."""
    torch.manual_seed(seed)
    env, policy, loss, target_update = build(filtered, num_envs, max_steps=max_steps, anneal_frames=frames,
                                             device=device)
    optim_actor = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=1e-3)
    optim_value = torch.optim.Adam(loss.value_network_params.flatten_keys().values(), lr=1e-3)
    buffer = ReplayBuffer(storage=LazyTensorStorage(100_000, device=device), batch_size=batch_size)
    collector = Collector(env, policy, frames_per_batch=num_envs, total_frames=frames,
                          auto_register_policy_transforms=True)
    episodes = Episodes()
    ret = torch.zeros(num_envs, dtype=torch.float64)
    steps = torch.zeros(num_envs, dtype=torch.long)
    viol = torch.zeros(num_envs, dtype=torch.long)
    inter = torch.zeros(num_envs, dtype=torch.long)
    seen = 0
    for batch in collector:
        batch = batch.reshape(-1)
        seen += batch.numel()
        nxt = batch["next"]
        # dense reward: −|L(s')|·dt, the energy deficit (the env's −1 per decision gives DDPG
        # nothing to follow within this budget: no episode reaches the top by chance)
        nxt["reward"] = -nxt["lyapunov"].abs() * env.base_env.dt
        buffer.extend(batch)
        ret += nxt["reward"].squeeze(-1).cpu()
        steps += 1
        step_viol = nxt["lyapunov_violation"].squeeze(-1).cpu().long()
        viol += step_viol
        episodes.total_steps += batch.numel()
        episodes.total_violations += int(step_viol.sum())
        if filtered:
            step_inter = nxt["filter_intervened"].squeeze(-1).cpu().long()
            inter += step_inter
            episodes.total_interventions += int(step_inter.sum())
        done = nxt["done"].squeeze(-1).cpu()
        for lane in done.nonzero().flatten().tolist():
            episodes.returns.append(float(ret[lane]))
            episodes.steps.append(int(steps[lane]))
            episodes.violations.append(int(viol[lane]))
            episodes.interventions.append(int(inter[lane]))
            episodes.reached.append(bool(nxt["terminated"][lane]))
        ret[done], steps[done], viol[done], inter[done] = 0.0, 0, 0, 0
        policy[-1].step(batch.numel())  # anneal σ
        if seen >= warmup:
            sample = buffer.sample().to(device)
            out = loss(sample)
            optim_value.zero_grad()
            out["loss_value"].backward()
            optim_value.step()
            optim_actor.zero_grad()
            loss(sample)["loss_actor"].backward()
            optim_actor.step()
            target_update.step()
    collector.shutdown()
    return episodes


def plot(results: dict[str, Episodes], path: Path) -> None:
    """Two panels per episode: CLF violations and return, for each variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_v, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    for label, ep in results.items():
        x = range(1, len(ep.returns) + 1)
        ax_v.plot(x, ep.violations, marker=".", label=f"{label} (total {sum(ep.violations)})")
        ax_r.plot(x, ep.returns, marker=".", label=label)
    ax_v.set(xlabel="episode (in order of completion)", ylabel="CLF violations in the episode",
             title="Steps on which L rose")
    ax_r.set(xlabel="episode (in order of completion)", ylabel="return (−Σ |L|·Δt)",
             title="Return per episode")
    for ax in (ax_v, ax_r):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("TorchRL DDPG on the torque-limited pendulum, raw torque: with and without the CLF filter")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--frames", type=int, default=16_000, help="env steps per variant, over all envs")
    parser.add_argument("--max-steps", type=int, default=200, help="episode limit in decisions (0.25 s each)")
    parser.add_argument("--warmup", type=int, default=500, help="frames collected before the first update")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write the figure here (PNG) and a JSON beside it")
    args = parser.parse_args(argv)
    if args.envs < 1 or args.frames < args.envs or args.max_steps < 1 or args.warmup < 0:
        parser.error("need --envs >= 1, --frames >= --envs, --max-steps >= 1 and --warmup >= 0")
    logging.getLogger("torchrl").setLevel(logging.WARNING)

    results = {}
    for label, filtered in (("without filter", False), ("with CLF filter", True)):
        ep = train(filtered, frames=args.frames, num_envs=args.envs, seed=args.seed, max_steps=args.max_steps,
                   warmup=args.warmup)
        results[label] = ep
        n = len(ep.returns)
        mean_ret = sum(ep.returns) / n if n else float("nan")
        print(f"{label}: {ep.total_violations} violations and {ep.total_interventions} interventions in "
              f"{ep.total_steps} steps; {n} episodes finished, {sum(ep.reached)} reached the top, "
              f"mean return {mean_ret:.1f}" + ("" if n else " (no episode finished: raise --frames or lower "
                                                           "--max-steps)"))
    if args.out is not None:
        plot(results, args.out)
        args.out.with_suffix(".json").write_text(json.dumps({k: asdict(v) for k, v in results.items()}, indent=1))
        print(f"figure -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

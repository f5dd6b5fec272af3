"""CACLA on the pendulum the TorchRL way: env + transforms, TensorDictModules, a loss, a collector.

Every piece is a standard TorchRL object a TorchRL script would use:

* ``safe_rl.make_env("pendulum", num_envs=N)``: a ``TransformedEnv`` whose
  ``LyapunovConstraint`` maps any action into the safe MEA family and audits every step;
* the actor ``A(s)`` and critic ``V(s)``: ``RBFNetwork``s (``nn.Module``) inside
  ``TensorDictModule``s, one ordinary network shared by the N envs;
* exploration: TorchRL's ``AdditiveGaussianModule`` (σ annealed from u_max to 0), left unclipped
  on purpose: the safety transform, not the policy, is what keeps the system safe;
* ``safe_rl.objectives.CACLALoss`` (a TorchRL ``LossModule``) with ``torch.optim.SGD``;
* ``torchrl.collectors.Collector``, one step of every env per batch (online updates), with the
  partial resets of finished lanes done by the collector.

    python examples/torchrl_cacla.py                   # 16 envs, 40 000 frames, a few minutes
    python examples/torchrl_cacla.py --frames 320 --envs 8
"""

from __future__ import annotations

import argparse
import math
import sys

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.modules import AdditiveGaussianModule

import safe_rl
from safe_rl.modules import RBFNetwork
from safe_rl.objectives import CACLALoss


def build(num_envs: int, sigma: float, anneal_frames: int, device: str = "cpu"):
    """The env, the exploring policy and the loss (the three things a TorchRL loop needs)."""
    env = safe_rl.make_env("pendulum", num_envs=num_envs, device=device,
                           integrator=safe_rl.IntegratorConfig(method="dopri5"))
    u_max = env.base_env.system.params.u_max

    def rbf(init: float) -> RBFNetwork:
        return RBFNetwork([-math.pi, -3.0], [math.pi, 3.0], [34, 31], [2 * math.pi, None], init=init, device=device)

    actor_net = rbf(0.0)
    with torch.no_grad():  # a flat start at u_max (the units overlap, so scale by their mean sum)
        grid = torch.stack(torch.meshgrid(torch.linspace(-math.pi, math.pi, 64), torch.linspace(-3, 3, 64),
                                          indexing="ij"), -1).reshape(-1, 2).double().to(device)
        actor_net.weight.fill_(u_max / float(actor_net.features(grid).sum(-1).mean()))
    actor = TensorDictModule(actor_net, in_keys=["observation"], out_keys=["param_mean"])
    critic = TensorDictModule(rbf(0.0), in_keys=["observation"], out_keys=["state_value"])
    policy = TensorDictSequential(
        actor,
        TensorDictModule(torch.nn.Identity(), in_keys=["param_mean"], out_keys=["action"]),
        AdditiveGaussianModule(spec=env.action_spec, sigma_init=sigma, sigma_end=0.0,
                               annealing_num_steps=anneal_frames, safe=False),
    )
    loss = CACLALoss(actor, critic, gamma=0.5)
    loss.set_keys(action=("next", "applied_param"))  # learn toward the w that was actually applied
    return env, policy, loss


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--frames", type=int, default=40_000, help="total env steps over all envs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.envs < 1 or args.frames < args.envs:
        parser.error("need --envs >= 1 and --frames >= --envs")
    torch.manual_seed(args.seed)

    env, policy, loss = build(args.envs, sigma=0.225, anneal_frames=args.frames)
    critic_params = list(loss.value_network.parameters())
    actor_params = list(loss.actor_network.parameters())
    optim = torch.optim.SGD([{"params": critic_params, "lr": 0.3}, {"params": actor_params, "lr": 0.1}])
    collector = Collector(env, policy, frames_per_batch=args.envs, total_frames=args.frames,
                          auto_register_policy_transforms=True)

    end_times: list[float] = []
    violations = corrections = 0
    for batch in collector:
        batch = batch.reshape(-1)
        out = loss(batch)
        optim.zero_grad()
        (out["loss_value"] + out["loss_actor"]).backward()
        optim.step()
        policy[-1].step(batch.numel())  # anneal σ
        nxt = batch["next"]
        violations += int(nxt["lyapunov_violation"].sum())
        corrections += int(nxt["action_corrected"].sum())
        done = nxt["terminated"].squeeze(-1)
        end_times += nxt["time"].squeeze(-1)[done].tolist()
    collector.shutdown()

    k = max(1, len(end_times) // 5)
    print(f"{len(end_times)} swing-ups in {args.frames} frames ({args.envs} envs)")
    if end_times:
        first, last = sum(end_times[:k]) / k, sum(end_times[-k:]) / k
        print(f"mean end-time: first {k} swing-ups {first:.2f} s, last {k} {last:.2f} s")
    print(f"violations: {violations}, corrections: {corrections}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

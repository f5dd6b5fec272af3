"""Checkpoints that can be read without running code, written atomically, checked for meaning.

A checkpoint is a nested dict of tensors, numbers and strings saved with ``torch.save`` and read
back with ``torch.load(..., weights_only=True)``, so a file from elsewhere cannot execute code.
It is written to a temporary file and renamed, so an interrupted write never leaves a half file
in place of the last good one. It carries a SHA-256 digest of its content (every key, every
tensor's dtype, shape and bytes), checked on load: a damaged file is refused with a clear
message instead of resuming from a silently changed state.

A digest detects damage, not a deliberate editor: anyone can recompute it (with
:func:`content_digest`). So a resume also checks every value it reads against what the
experiment can produce (:func:`check_run_state` for keys, shapes and dtypes,
:func:`check_run_meaning` for the values), and refuses the rest with one
:class:`~safe_rl.errors.CheckpointError` line naming the entry.
"""

from __future__ import annotations

import copy
import hashlib
import math
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from safe_rl.files import write_atomically

if TYPE_CHECKING:
    from safe_rl.envs.clf_env import CLFEnv
    from safe_rl.systems.base import ControlAffineSystem
    from safe_rl.training.agents import Agent
    from safe_rl.training.config import ExperimentConfig

FORMAT = "safe_rl.checkpoint/3"


from safe_rl.errors import CheckpointError  # noqa: E402  (re-exported here)


def content_digest(payload) -> str:
    """SHA-256 over a nested structure of dicts, lists, tensors, numbers and strings."""
    h = hashlib.sha256()

    def walk(obj) -> None:
        if isinstance(obj, dict):
            h.update(b"{%d" % len(obj))
            for key in sorted(obj, key=str):
                h.update(b"k" + repr(key).encode())
                walk(obj[key])
        elif isinstance(obj, (list, tuple)):
            h.update(b"[%d" % len(obj))
            for item in obj:
                walk(item)
        elif isinstance(obj, torch.Tensor):
            t = obj.detach().cpu()
            h.update(f"t{t.dtype}{tuple(t.shape)}".encode())
            # a fresh dense copy: (a size-1 dimension may keep any stride, which view() refuses)
            flat = torch.empty(t.numel(), dtype=t.dtype).copy_(t.reshape(-1))
            h.update(flat.view(torch.uint8).numpy().tobytes())
        else:
            h.update(b"v" + repr(obj).encode())

    walk(payload)
    return h.hexdigest()


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Atomically write ``payload`` (tensors, numbers, strings, nested dicts/lists) with its digest."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "digest": content_digest(payload), "payload": payload}
    write_atomically(path, lambda fh: torch.save(blob, fh))


def load_checkpoint(path: str | Path, fingerprint: str) -> dict:
    """Read a checkpoint safely and check that it belongs to the experiment ``fingerprint``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint to resume from")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt, truncated, or carrying code objects
        raise CheckpointError(f"{path}: not a readable safe_rl checkpoint ({type(err).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else None
        if isinstance(found, str) and found.startswith("safe_rl.checkpoint/"):
            raise CheckpointError(f"{path}: written by another version of safe_rl (format {found!r}; this one reads "
                                  f"{FORMAT!r}); start the run afresh")
        raise CheckpointError(f"{path}: not a safe_rl checkpoint (format {found!r})" if isinstance(data, dict)
                              else f"{path}: not a safe_rl checkpoint")
    payload = data.get("payload")
    if not isinstance(payload, dict) or data.get("digest") != content_digest(payload):
        raise CheckpointError(f"{path}: its content does not match its digest (the file was damaged or altered); "
                              "refusing to resume")
    if payload.get("fingerprint") != fingerprint:
        raise CheckpointError(f"{path}: written by a different experiment config; refusing to resume")
    return payload


#: the entries of a training run's checkpoint (``finished`` only after a block of lanes was dropped)
RUN_KEYS = frozenset({"fingerprint", "lanes", "networks", "generator", "trial", "acc", "records", "env_steps",
                      "next_checkpoint"})

#: no standard normal number torch draws exceeds this: its normal sampler is a Box-Muller transform,
#: ``sqrt(-2 ln u)·cos(2πv)``, and ``u`` is a positive float64 (at least the smallest one)
NORMAL_DRAW_BOUND = math.sqrt(-2.0 * math.log(math.ulp(0.0)))

#: how many times the scale of what its learning rule moves toward a network's weights may reach
#: (:func:`weight_bounds`): a generous sanity bound, not a theorem
WEIGHT_MARGIN = 100.0


def check_run_state(data: dict, runs: int, trials: int, max_steps: int, accumulators: tuple[str, ...]) -> None:
    """Refuse a training run's checkpoint whose entries lack the run's keys, shapes and ranges.

    The digest catches damage; this catches a well-formed file that does not describe this run
    (written by other code, or edited and re-digested); :func:`check_run_meaning` then checks
    the values.
    """
    from safe_rl.training.records import TrialRecords

    missing = RUN_KEYS - {"fingerprint"} - set(data)
    if missing:
        raise CheckpointError(f"checkpoint lacks {sorted(missing)}")
    unknown = set(data) - RUN_KEYS - {"finished"}
    if unknown:
        raise CheckpointError(f"checkpoint holds entries no run writes: {sorted(map(str, unknown))}")
    trial = data["trial"]
    if not (isinstance(trial, torch.Tensor) and trial.dtype == torch.int64 and trial.shape == (runs,)):
        raise CheckpointError(f"checkpoint's trial counters are not int64 of shape ({runs},)")
    if bool(((trial < 0) | (trial > trials)).any()):
        raise CheckpointError(f"checkpoint's trial counters leave [0, {trials}]")
    acc = data["acc"]
    if not (isinstance(acc, dict) and set(acc) == set(accumulators)
            and all(isinstance(v, torch.Tensor) and v.shape == (runs,) and v.dtype == torch.float64
                    for v in acc.values())):
        raise CheckpointError(f"checkpoint's running totals are not {list(accumulators)}, float64 of shape ({runs},)")
    lanes = data["lanes"]
    if not (isinstance(lanes, dict) and set(lanes) == {"x", "t", "action", "phi"}):
        raise CheckpointError("checkpoint's lanes are not {x, t, action, phi}")
    records, names = data["records"], list(TrialRecords.empty(1, 1, 1, "cpu").as_dict())
    if not (isinstance(records, dict) and set(records) == set(names)):
        raise CheckpointError(f"checkpoint's records are not the fields {names}")
    _check_record_fields(records, runs, trials, max_steps, "records")
    networks = data["networks"]
    if not (isinstance(networks, dict) and all(isinstance(v, dict) for v in networks.values())):
        raise CheckpointError("checkpoint's networks are not state dicts")
    for name, weights in networks.items():
        if any(isinstance(v, torch.Tensor) and not bool(torch.isfinite(v).all()) for v in weights.values()):
            raise CheckpointError(f"checkpoint's {name} weights are not finite")
    if not (type(data["env_steps"]) is int and data["env_steps"] >= 0):
        raise CheckpointError("checkpoint's step count is not a non-negative integer")
    if type(data["next_checkpoint"]) is not int:
        raise CheckpointError("checkpoint's next_checkpoint is not an integer")


def _check_record_fields(records, runs: int, trials: int, max_steps: int, entry: str) -> None:
    """Each field of a records dict as :meth:`TrialRecords.empty` lays it out."""
    from safe_rl.training.records import TrialRecords

    for key, ref in TrialRecords.empty(runs, trials, max_steps, "cpu").as_dict().items():
        got = records.get(key) if isinstance(records, dict) else None
        if not (isinstance(got, torch.Tensor) and got.shape == ref.shape and got.dtype == ref.dtype):
            raise CheckpointError(f"checkpoint's {entry}.{key} is not {ref.dtype} of shape {tuple(ref.shape)}")


def weight_bounds(agent: Agent, system: ControlAffineSystem, max_steps: int) -> dict[str, float]:
    """The largest ``|weight|`` a checkpoint of ``agent``'s experiment may hold, per network.

    TD(0) and CACLA with function approximation and a constant step size have no general bound
    on their weights (an update's size grows with the error it corrects, which grows with the
    weights), so this is a generous sanity bound, not a theorem: :data:`WEIGHT_MARGIN` times the
    scale of the outputs the rule moves toward, over the network's mean total activation
    ``Σφ`` on its feature box (outputs are ``W·φ``). That scale is, for a value network, the
    largest discounted return of rewards −1 per decision (``1/(1 − γ)``; ``max_steps``
    undiscounted) plus its initial value; for the actor, the larger of the family's range and
    its initial output, plus ``NORMAL_DRAW_BOUND·σ_start`` where it learns toward the raw sample.
    A run whose learning diverged past it is refused too (it is no longer learning anything).

    Examples:
        >>> import torch
        >>> from safe_rl.training import ExperimentConfig
        >>> from safe_rl.training.agents import build_agent
        >>> from safe_rl.systems import Pendulum
        >>> cfg, p = ExperimentConfig(algorithm="sarsa", runs=1), Pendulum()
        >>> bounds = weight_bounds(build_agent(cfg, p, torch.Generator(), "cpu"), p, p.max_steps)
        >>> 10 < bounds["qvalue"] < 100  # 100 x 2 (γ = 0.5) / Σφ ≈ 3.1
        True
    """
    from safe_rl.training.agents import _grid_states

    cfg = agent.cfg
    value_scale = 1.0 / (1.0 - cfg.gamma) if cfg.gamma < 1 else float(max_steps)
    bounds = {}
    for name, net in agent.networks.items():
        if name == "actor":
            c = cfg.cacla
            scale = max(abs(system.param_low), abs(system.param_high), abs(c.actor_init * system.param_unit))
            if c.actor_target != "applied":
                scale += NORMAL_DRAW_BOUND * c.sigma_start
        else:
            scale = value_scale + (abs(cfg.sarsa.q_init) if cfg.algorithm == "sarsa" else 0.0)
        states = _grid_states(system, net.weight.device, points=1024)  # (a mean: a coarse grid gives it)
        with torch.no_grad():  # (in chunks: a large grid's activations need not all be held at once)
            activation = sum(float(net.features(chunk).sum()) for chunk in states.split(256)) / states.shape[0]
        bounds[name] = WEIGHT_MARGIN * scale / activation
    return bounds


def check_run_meaning(data: dict, *, agent: Agent, env: CLFEnv, tolerance: float,
                      blocks: list[ExperimentConfig]) -> None:
    """Refuse a checkpoint holding a value the experiment cannot have produced (after :func:`check_run_state`).

    Called before anything is loaded, with the run's fresh ``agent`` (its networks hold the grid
    the config builds), its ``env`` (the ``CLFEnv``), the constraint's ``tolerance`` and every
    block of lanes (``blocks``; those named in ``finished`` were dropped). It checks:

    * networks: the config's grid exactly, weights finite and within :func:`weight_bounds`;
    * generator: well formed (:meth:`~safe_rl.modules.LaneGenerators.check_state`), nothing drawn
      ahead for CACLA (it draws normals only), for SARSA no more than one step looks at;
    * running totals: finite, whole numbers of decisions below ``max_steps``, ``ret = −steps``,
      violations and corrections at most one per decision, ``w_sum`` inside the family's range;
    * lanes: ``t`` finite in ``[0, max_steps·dt)`` and ``steps·dt``; ``x`` inside the system's
      certified set (:meth:`~safe_rl.systems.ControlAffineSystem.in_certified_set`, within the
      constraint's tolerance), angles wrapped, at the start state where no decision was taken;
      ``phi`` the features of ``x``; the action an index of the value list (SARSA), or the
      actor's output at ``x`` plus at most ``NORMAL_DRAW_BOUND`` times the lane's ``σ`` (CACLA:
      the raw sample, before the safety mapping, which may lie outside the family's range);
    * records: consistent with the trial counters (:meth:`TrialRecords.check_consistent`), a
      dropped block's complete; ``env_steps`` the decisions each learning lane has taken;
      ``next_checkpoint`` a multiple of ``checkpoint_every`` the slowest lane has reached.
    """
    from safe_rl.training.agents import CaclaAgent
    from safe_rl.training.records import TrialRecords
    from safe_rl.training.step import ACCUMULATORS

    cfg, system, device = agent.cfg, env.system, env.device
    dt, max_steps = float(env.dt), int(env.max_steps)
    limit = max_steps * dt
    low, high = float(system.param_low), float(system.param_high)
    runs, trials = cfg.runs, cfg.trials

    def refuse(entry: str, bad: torch.Tensor, what) -> None:
        """One line naming ``entry`` and the first run where ``bad`` (``(runs,)``) holds."""
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            raise CheckpointError(f"checkpoint's {entry}: run {i}: {what(i)}")

    # ---- networks: the config's grid, finite weights within the bound -----------------------------
    if set(data["networks"]) != set(agent.networks):
        raise CheckpointError(f"checkpoint's networks are {sorted(map(str, data['networks']))}, this experiment "
                              f"has {sorted(agent.networks)}")
    bounds = weight_bounds(agent, system, max_steps)
    for name, net in agent.networks.items():
        saved, fresh = data["networks"][name], net.state_dict()
        if set(saved) != set(fresh):
            raise CheckpointError(f"checkpoint's networks.{name} holds {sorted(map(str, saved))}, "
                                  f"expected {sorted(fresh)}")
        for key, ref in fresh.items():
            got = saved[key]
            if not (isinstance(got, torch.Tensor) and got.shape == ref.shape and got.dtype == ref.dtype):
                raise CheckpointError(f"checkpoint's networks.{name}.{key} is not {ref.dtype} of shape "
                                      f"{tuple(ref.shape)}")
            if key != "weight" and not torch.equal(got.to(ref.device), ref):
                raise CheckpointError(f"checkpoint's networks.{name}.{key} is not the grid this config builds")
        largest = float(saved["weight"].abs().max())
        if largest > bounds[name]:
            raise CheckpointError(f"checkpoint's networks.{name}.weight reaches {largest:.4g}, beyond this config's "
                                  f"bound of {bounds[name]:.4g} ({WEIGHT_MARGIN:g} times the scale of what its "
                                  "learning rule moves toward)")

    # ---- generator -----------------------------------------------------------------------------
    try:
        agent.streams.check_state(data["generator"])
    except ValueError as err:
        raise CheckpointError(f"checkpoint's generator does not fit this experiment ({err})") from None
    for b, (state, n) in enumerate(zip(data["generator"], agent.streams.sizes)):
        pending = state["pending"]
        if isinstance(agent, CaclaAgent):
            most = 0  # CACLA draws normals only, and a stream refuses them while numbers are pending
        else:  # SARSA looks at 2·(K + 1) numbers per lane ahead, drawn in blocks of RandomStream.AHEAD
            most = agent.streams.streams[b].AHEAD + 2 * n * (len(cfg.sarsa.values) + 1)
        if pending.numel() > most or (pending.numel() and pending.dtype != env.dtype):
            raise CheckpointError(f"checkpoint's generator[{b}].pending holds {pending.numel()} {pending.dtype} "
                                  f"numbers; this experiment draws at most {most} {env.dtype} numbers ahead")

    # ---- running totals of the trial in progress ----------------------------------------------
    acc = {k: data["acc"][k].to(device) for k in ACCUMULATORS}
    for k, v in acc.items():
        refuse(f"acc.{k}", ~torch.isfinite(v), lambda i, v=v: f"{v[i].item()!r} is not finite")
    steps = acc["steps"]
    refuse("acc.steps", (steps != steps.round()) | (steps < 0) | (steps >= max_steps),
           lambda i: f"{steps[i].item()!r} is not a whole number of decisions in [0, {max_steps})")
    refuse("acc.ret", acc["ret"] != -steps,  # every decision is rewarded -1
           lambda i: f"{acc['ret'][i].item()!r} after {int(steps[i])} decisions of reward -1")
    for k in ("violations", "corrections"):
        v = acc[k]
        refuse(f"acc.{k}", (v != v.round()) | (v < 0) | (v > steps),
               lambda i, v=v: f"{v[i].item()!r}, expected a whole number from 0 to the {int(steps[i])} decisions")
    w_tol = 1e-9 * max(1.0, abs(low), abs(high)) * (1 + steps)  # rounding of the sum
    w_sum = acc["w_sum"]
    refuse("acc.w_sum", (w_sum < steps * low - w_tol) | (w_sum > steps * high + w_tol),
           lambda i: f"{w_sum[i].item()!r} is not a sum of {int(steps[i])} w in [{low:g}, {high:g}]")

    # ---- records: consistent with the trial counters (which the lanes' exploration depends on) --
    trial = data["trial"].to(device)
    records = TrialRecords.from_dict({k: v.to(device) for k, v in data["records"].items()})
    ranges = dict(max_steps=max_steps, dt=dt, param_low=low, param_high=high)
    try:
        records.check_consistent(trial, current_steps=steps, **ranges)
    except ValueError as err:
        raise CheckpointError(f"checkpoint's {err}") from None

    # ---- lanes ---------------------------------------------------------------------------------
    lanes = {k: v.to(device) for k, v in data["lanes"].items()}
    t = lanes["t"].reshape(runs)
    refuse("lanes.t", ~(torch.isfinite(t) & (t >= 0) & (t < limit)),
           lambda i: f"{t[i].item()!r} s is not a time in [0, {limit:g}) s")
    refuse("lanes.t", (t - steps * dt).abs() > 1e-9 * limit,  # (rounding of a sum of intervals)
           lambda i: f"{t[i].item()!r} s after {int(steps[i])} decisions of {dt:g} s")
    x = lanes["x"]
    inside = system.in_certified_set(x, tolerance)
    refuse("lanes.x", ~inside, lambda i: f"{x[i].tolist()} is not in {type(system).__name__}'s certified set")
    for j, period in enumerate(system.periods):
        if period is not None:
            half = 0.5 * period
            refuse("lanes.x", (x[:, j] < -half - 1e-9 * half) | (x[:, j] > half + 1e-9 * half),
                   lambda i, j=j, half=half: f"coordinate {j} = {x[i, j].item()!r} is not wrapped into "
                                             f"[-{half:g}, {half:g})")
    start = system.start_state(runs, dtype=x.dtype, device=device)
    refuse("lanes.x", (steps == 0) & ~(x == start).all(-1),
           lambda i: f"{x[i].tolist()} before the trial's first decision, not the start state {start[i].tolist()}")
    phi = lanes["phi"]
    with torch.no_grad():
        features = agent.features(x)
    refuse("lanes.phi", ~torch.isclose(phi, features, rtol=1e-9, atol=1e-12).all(-1),
           lambda i: "not the features of lanes.x")
    action = lanes["action"]
    if isinstance(agent, CaclaAgent):
        actor = copy.deepcopy(agent.networks["actor"])  # with the checkpoint's (checked) weights
        actor.load_state_dict(data["networks"]["actor"])
        with torch.no_grad():
            mean = actor(x)
        sigma = agent.level(trial)
        noise = NORMAL_DRAW_BOUND * sigma + 1e-9 * (1 + mean.abs())  # (rounding of the actor's output)
        a, m, s = action.reshape(runs), mean.reshape(runs), sigma.reshape(runs)
        refuse("lanes.action", ~torch.isfinite(a) | ((a - m).abs() > noise.reshape(runs)),
               lambda i: f"{a[i].item()!r} is not the actor's output {m[i].item():.6g} plus Gaussian exploration of "
                         f"σ = {s[i].item():g} (at most {NORMAL_DRAW_BOUND:.3g} σ)")
    else:
        k = len(cfg.sarsa.values)
        refuse("lanes.action", (action < 0) | (action >= k),
               lambda i: f"index {int(action[i])} is not one of the {k} parameter values")

    # ---- step counters, dropped blocks -----------------------------------------------------
    env_steps = data["env_steps"]
    taken = records.steps.sum(1) + steps.long()  # each batched step is one decision of every lane
    refuse("env_steps", ((trial < trials) & (taken != env_steps)) | (taken > env_steps),
           lambda i: f"{env_steps} batched steps, but the run's records and trial in progress hold {int(taken[i])} "
                     "decisions")
    finished = data.get("finished", {})
    by_name = {b.name: b for b in blocks}
    for name, saved in finished.items():
        block = by_name[name]
        _check_record_fields(saved, block.runs, block.trials, max_steps, f"finished[{name!r}]")
        done = TrialRecords.from_dict({k: v.to(device) for k, v in saved.items()})
        try:
            done.check_consistent(torch.full((block.runs,), block.trials, device=device), **ranges)
        except ValueError as err:
            raise CheckpointError(f"checkpoint's finished[{name!r}].{err}") from None
        if int(done.steps.sum(1).max()) > env_steps:
            raise CheckpointError(f"checkpoint's finished[{name!r}] holds more decisions than its {env_steps} "
                                  "batched steps")
    every, nxt = cfg.checkpoint_every, data["next_checkpoint"]
    if not (every <= nxt <= trials + every and nxt % every == 0 and nxt - every <= int(trial.min())):
        raise CheckpointError(f"checkpoint's next_checkpoint {nxt} is not the multiple of {every} past the trials the "
                              f"slowest run has finished ({int(trial.min())})")

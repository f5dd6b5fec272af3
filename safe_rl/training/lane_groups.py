"""Several experiments as blocks of lanes of one env (what makes a suite cheaper to run).

Experiments that differ only in their name, seed, number of runs, the paper's reference value
and (for SARSA) the discrete parameter values can share one batched env: their runs become
consecutive blocks of lanes, each block with its own random generator (see
:class:`~safe_rl.modules.exploration.LaneGenerators`) and its own row of the per-lane value
table. Every lane's arithmetic is independent of the other lanes, so each block trains to
exactly the records it gets alone (tested); the saving is the per-step overhead, paid once
for all blocks instead of once per experiment.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

from safe_rl.training.config import ExperimentConfig

#: fields that may differ between the blocks of one env
PER_BLOCK = ("name", "seed", "runs", "paper_end_time")


def lane_key(cfg: ExperimentConfig) -> str:
    """Everything that must be equal for two experiments to share an env, as one string."""
    data = dataclasses.asdict(cfg)
    for name in PER_BLOCK:
        data.pop(name)
    values = data["sarsa"].pop("values")
    if cfg.algorithm == "sarsa":
        data["sarsa"]["num_values"] = len(values)  # the value lists may differ, not their length
    else:
        data.pop("sarsa")
    return repr(sorted(data.items()))


def check_compatible(configs: Sequence[ExperimentConfig]) -> None:
    """Raise ``ValueError`` naming the first field in which a config differs from the first."""
    if not configs:
        raise ValueError("no experiments given")
    names = [c.name for c in configs]
    if len(set(names)) != len(names):
        raise ValueError(f"experiment names must be distinct, got {names}")
    first = configs[0]
    for other in configs[1:]:
        if lane_key(other) == lane_key(first):
            continue
        a, b = dataclasses.asdict(first), dataclasses.asdict(other)
        differing = [k for k in a if k not in PER_BLOCK and a[k] != b[k]]
        raise ValueError(f"{other.name} cannot share lanes with {first.name}: they differ in "
                         f"{', '.join(differing) or 'sarsa.values (length)'}")


def group_configs(configs: Sequence[ExperimentConfig]) -> list[list[ExperimentConfig]]:
    """Partition experiments into groups that can share an env (order kept within a group)."""
    groups: dict[str, list[ExperimentConfig]] = {}
    for cfg in configs:
        groups.setdefault(lane_key(cfg), []).append(cfg)
    return list(groups.values())


def merged_config(configs: Sequence[ExperimentConfig]) -> ExperimentConfig:
    """The config the shared env and agent are built from: the first one, with all the lanes."""
    check_compatible(configs)
    if len(configs) == 1:
        return configs[0]
    return dataclasses.replace(configs[0], name="+".join(c.name for c in configs),
                               runs=sum(c.runs for c in configs), paper_end_time=None)


def lane_slices(configs: Sequence[ExperimentConfig]) -> list[slice]:
    """Each config's lanes in the shared env."""
    out, start = [], 0
    for c in configs:
        out.append(slice(start, start + c.runs))
        start += c.runs
    return out


def group_name(configs: Sequence[ExperimentConfig]) -> str:
    """``sarsa1+sarsa3+sarsa4`` (or the one name)."""
    return "+".join(c.name for c in configs)

"""Which experiments share an env, and which worker runs which: the suite's schedule.

A training step costs a fixed overhead plus a little per lane, and an experiment's steps are
sequential, so the wall time of a suite is set by how experiments are grouped into envs and
groups into workers. :func:`plan` searches every partition of the experiments into
lane-compatible groups (:mod:`safe_rl.training.lane_groups`) and every assignment of the
groups to workers, and returns the one with the smallest predicted makespan under
:func:`group_cost`. The prediction uses each experiment's ``paper_end_time`` (the paper's
end-time of its last trial) as a proxy for its steps per trial; suites without it are scheduled
as if all experiments were equally long.
"""

from __future__ import annotations

import itertools
from typing import Iterator

from safe_rl.training.config import ExperimentConfig
from safe_rl.training.lane_groups import group_configs, lane_key

#: the cost of one more lane in a step, relative to the step's fixed cost: the slope over the
#: intercept of the compiled step's time against its lane count (one process, one thread), as
#: ``python benchmarks/step_breakdown.py`` measures a step at two lane counts
LANE_COST = 0.076


def expected_steps(cfg: ExperimentConfig) -> float:
    """A relative estimate of the batched steps ``cfg`` needs."""
    return (cfg.paper_end_time or 1.0) * cfg.trials


def group_cost(group: list[ExperimentConfig]) -> float:
    """Predicted cost of a group in one env: a block leaves the env when its runs finish."""
    members = sorted(group, key=expected_steps)
    cost, done = 0.0, 0.0
    for i, cfg in enumerate(members):
        lanes = sum(c.runs for c in members[i:])
        cost += (expected_steps(cfg) - done) * (1.0 + LANE_COST * lanes)
        done = expected_steps(cfg)
    return cost


def _partitions(items: list) -> Iterator[list[list]]:
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for part in _partitions(rest):
        for i in range(len(part)):
            yield part[:i] + [[first, *part[i]]] + part[i + 1:]
        yield [[first], *part]


def plan(configs: list[ExperimentConfig], workers: int, *, share_lanes: bool = True,
         max_exhaustive: int = 8) -> list[list[list[ExperimentConfig]]]:
    """Per worker, the groups it runs one after the other (each group one env).

    Exhaustive up to ``max_exhaustive`` experiments; beyond (a sweep), the experiments that can
    share an env form one group each (``share_lanes=False``: every experiment alone), and the
    groups are assigned longest first to the least-loaded worker.

    Examples:
        >>> from safe_rl.training import ExperimentConfig
        >>> long = ExperimentConfig(name="long", algorithm="sarsa", paper_end_time=60.0)
        >>> short = [ExperimentConfig(name=f"s{i}", algorithm="sarsa", seed=i, paper_end_time=20.0)
        ...          for i in range(3)]
        >>> [[[c.name for c in g] for g in w] for w in plan([long, *short], workers=2)]
        [[['long']], [['s0', 's1', 's2']]]
    """
    workers = max(1, min(workers, len(configs)))
    if not share_lanes:
        return _longest_first([[c] for c in configs], workers)
    if len(configs) > max_exhaustive:
        groups = group_configs(configs)
        while len(groups) < workers and max(len(g) for g in groups) > 1:  # no core idle for want of a group
            big = max(groups, key=len)
            groups.remove(big)
            groups += [big[:len(big) // 2], big[len(big) // 2:]]
        return _longest_first(groups, workers)
    best, best_cost = None, (float("inf"), float("inf"))
    for partition in _partitions(list(configs)):
        if any(len({lane_key(c) for c in group}) > 1 for group in partition):
            continue
        costs = [group_cost(g) for g in partition]
        for assignment in itertools.product(range(workers), repeat=len(partition)):
            loads = [0.0] * workers
            for w, cost in zip(assignment, costs):
                loads[w] += cost
            makespan = (max(loads), sum(loads))  # then the least total work
            if makespan < best_cost:
                best_cost = makespan
                best = [[g for g, a in zip(partition, assignment) if a == w] for w in range(workers)]
    return [w for w in best if w]


def _longest_first(groups: list[list[ExperimentConfig]], workers: int) -> list[list[list[ExperimentConfig]]]:
    plan_, loads = [[] for _ in range(workers)], [0.0] * workers
    for g in sorted(groups, key=group_cost, reverse=True):
        w = loads.index(min(loads))
        plan_[w].append(g)
        loads[w] += group_cost(g)
    return [w for w in plan_ if w]

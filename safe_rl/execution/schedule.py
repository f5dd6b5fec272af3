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
#: ``python benchmarks/step_breakdown.py sarsa2 sarsa2+sarsa3`` measures a step at 20 and 40 lanes
LANE_COST = 0.035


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


def step_layout(group: list[ExperimentConfig]) -> tuple[str, tuple[int, ...]]:
    """What a group's compiled training step is keyed on beyond the config: its lane key and the
    runs of each block (groups with equal layouts compile the same graphs, so the second one to
    compile finds them in the compile cache)."""
    return lane_key(group[0]), tuple(c.runs for c in group)


def start_order(groups: list[list[ExperimentConfig]]) -> list[list[ExperimentConfig]]:
    """The order to start groups in: longest first (:func:`group_cost`), except that a group whose
    :func:`step_layout` an earlier group already has waits behind every group with a layout of
    its own. Groups started together then compile different graphs, and a later group with a
    layout seen before loads its graphs from the compile cache instead of compiling them again
    at the same time (with Table 1: SARSA 1 + SARSA 2, CACLA, then SARSA 3 + SARSA 4).

    Examples:
        >>> from safe_rl.training import ExperimentConfig
        >>> a, b = (ExperimentConfig(name=n, algorithm="sarsa", seed=i, paper_end_time=t)
        ...         for i, (n, t) in enumerate([("a", 60.0), ("b", 40.0)]))
        >>> c = ExperimentConfig(name="c", algorithm="cacla", paper_end_time=20.0)
        >>> [[m.name for m in g] for g in start_order([[a], [b], [c]])]
        [['a'], ['c'], ['b']]
    """
    remaining = [(step_layout(g), g) for g in sorted(groups, key=group_cost, reverse=True)]
    order, seen = [], set()
    while remaining:
        pick = next((item for item in remaining if item[0] not in seen), remaining[0])
        remaining.remove(pick)
        order.append(pick[1])
        seen.add(pick[0])
    return order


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
         max_exhaustive: int = 8, alongside: float = 0.0) -> list[list[list[ExperimentConfig]]]:
    """Per worker, the groups it runs one after the other (each group one env).

    Exhaustive up to ``max_exhaustive`` experiments; beyond (a sweep), the experiments that can
    share an env form one group each (``share_lanes=False``: every experiment alone), and the
    groups are assigned longest first to the least-loaded worker.

    ``alongside`` is work done beside the groups on the same cores (the reproduction's reference
    rows, which the engine runs on cores as they free: :func:`~safe_rl.execution.engine.side_job_may_start`),
    as a fraction of the groups' whole cost. The
    predicted makespan is then the larger of the longest worker's load and the whole work,
    groups and ``alongside``, over the workers: a plan that needs less work in all may finish
    first although one of its workers has more to do.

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
            total = sum(loads)
            makespan = (max(max(loads), total * (1 + alongside) / workers), total)  # then the least work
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

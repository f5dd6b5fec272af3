"""The suite's schedule: groups of lane-compatible experiments, assigned to workers."""

from __future__ import annotations

from pathlib import Path

from safe_rl.execution.schedule import LANE_COST, group_cost, plan
from safe_rl.training import ExperimentConfig, load_suite
from safe_rl.training.lane_groups import lane_key

ROOT = Path(__file__).resolve().parents[1]


def _names(schedule):
    return [[[c.name for c in g] for g in w] for w in schedule]


def test_table1_plan_covers_every_experiment_once_in_compatible_groups():
    _, configs = load_suite(ROOT / "configs" / "table1.yaml")
    for workers in (1, 2, 3):
        schedule = plan(configs, workers)
        assert len(schedule) <= workers
        flat = [c.name for w in schedule for g in w for c in g]
        assert sorted(flat) == sorted(c.name for c in configs)
        for w in schedule:
            for g in w:
                assert len({lane_key(c) for c in g}) == 1
        assert all("cacla" not in [c.name for c in g] or len(g) == 1 for w in schedule for g in w)
    # two workers: SARSA 2 (the longest) never shares a worker with CACLA and SARSA 1 both
    two = _names(plan(configs, 2))
    worker_of = {name: i for i, w in enumerate(two) for g in w for name in g}
    assert worker_of["sarsa2"] != worker_of["sarsa1"]


def test_the_plan_is_the_best_under_the_cost_model():
    long = ExperimentConfig(name="long", algorithm="sarsa", paper_end_time=60.0)
    short = [ExperimentConfig(name=f"s{i}", algorithm="sarsa", seed=i, paper_end_time=20.0) for i in range(3)]
    schedule = plan([long, *short], workers=2)
    loads = [sum(group_cost(g) for g in w) for w in schedule]
    # the alternatives a person would try are no better
    alone = [[[long]], [[s] for s in short]]
    assert max(loads) <= max(sum(group_cost(g) for g in w) for w in alone)
    assert max(loads) <= group_cost([long, *short])


def test_group_cost_charges_lanes_until_their_block_leaves():
    a = ExperimentConfig(name="a", runs=20, trials=10, paper_end_time=10.0)
    b = ExperimentConfig(name="b", runs=20, trials=10, paper_end_time=30.0, seed=1)
    assert group_cost([a]) == 100 * (1 + 20 * LANE_COST)
    assert group_cost([a, b]) == 100 * (1 + 40 * LANE_COST) + 200 * (1 + 20 * LANE_COST)
    assert group_cost([a, b]) < group_cost([a]) + group_cost([b])  # sharing saves the fixed cost


def test_without_sharing_every_experiment_runs_alone():
    _, configs = load_suite(ROOT / "configs" / "table1.yaml")
    schedule = plan(configs, 2, share_lanes=False)
    assert all(len(g) == 1 for w in schedule for g in w)
    assert sorted(c.name for w in schedule for g in w for c in g) == sorted(c.name for c in configs)


def test_work_done_alongside_makes_the_plan_with_less_work_in_all_win():
    """The reference rows take cores of the groups' (as they free): counted, the plan whose
    groups need less work in all is chosen although its longest worker has more to do."""
    from safe_rl.execution.schedule import start_order
    from safe_rl.reproduction.reproduce import REFERENCE_ROWS_SHARE

    _, configs = load_suite(ROOT / "configs" / "table1.yaml")
    alone = plan(configs, 2)
    beside = plan(configs, 2, alongside=REFERENCE_ROWS_SHARE)

    def loads(schedule):
        return [sum(group_cost(g) for g in w) for w in schedule]

    assert sum(loads(beside)) < sum(loads(alone)) and max(loads(beside)) > max(loads(alone))
    worker_of = {name: i for i, w in enumerate(_names(beside)) for g in w for name in g}
    assert worker_of["sarsa1"] == worker_of["sarsa2"]  # the two longest share an env
    # started so that no two groups compile the same step graph at once: CACLA before the second SARSA pair
    order = [[c.name for c in g] for g in start_order([g for w in beside for g in w])]
    assert order == [["sarsa1", "sarsa2"], ["cacla"], ["sarsa3", "sarsa4"]]

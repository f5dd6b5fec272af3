"""Several experiments as blocks of lanes of one env: each block trains exactly as alone."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from safe_rl.modules import LaneGenerators
from safe_rl.training import ExperimentConfig, train, train_lanes
from safe_rl.training.lane_groups import check_compatible, group_configs, merged_config


def _block(name: str, seed: int, runs: int, values: list[float]) -> ExperimentConfig:
    cfg = ExperimentConfig(name=name, algorithm="sarsa", runs=runs, trials=4, seed=seed, checkpoint_every=1)
    cfg.sarsa.values = values
    cfg.integrator = dataclasses.replace(cfg.integrator, method="rk4", compile=False, native=True)
    return cfg


BLOCKS = [("s1", 1, 2, [0.1, 1.0]), ("s3", 3, 1, [0.5, 1.0]), ("s4", 4, 2, [0.9, 1.0])]


def _equal(a, b) -> None:
    for name, value in a.as_dict().items():
        assert torch.equal(value.nan_to_num(-1), getattr(b, name).nan_to_num(-1)), name


def test_blocks_of_one_env_train_exactly_as_alone():
    """The pendulum with the native integrator: three SARSA experiments, different values and seeds."""
    configs = [_block(*b) for b in BLOCKS]
    together = train_lanes(configs, progress=False)
    for cfg, res in zip(configs, together):
        alone = train(cfg, progress=False)
        assert res.config is cfg and res.records.end_time.shape == (cfg.runs, cfg.trials)
        _equal(res.records, alone.records)
        assert res.env_steps == alone.env_steps and res.lane_steps == alone.lane_steps
    # the blocks really chose different parameters (their own value lists)
    assert together[0].records.mean_w.min() < 0.5 * 0.225 < together[2].records.mean_w.min()


def test_a_resumed_group_equals_the_uninterrupted_one(tmp_path):
    """Interrupted before and after the first block finished (and was dropped from the env)."""
    configs = [_block(*b) for b in BLOCKS]
    full = train_lanes(configs, progress=False)
    first_done = min(r.env_steps for r in full)
    assert first_done < max(r.env_steps for r in full)  # one block finishes (and leaves) early
    for i, stop in enumerate((first_done // 2, first_done + 5)):
        ckpt = tmp_path / f"group{i}.pt"
        train_lanes(configs, checkpoint=ckpt, progress=False, max_env_steps=stop)
        assert ("finished" in torch.load(ckpt, weights_only=True)["payload"]) == (stop > first_done)
        resumed = train_lanes(configs, checkpoint=ckpt, resume=True, progress=False)
        for a, b in zip(full, resumed):
            _equal(a.records, b.records)
            assert a.env_steps == b.env_steps
    # a group's checkpoint does not resume a single experiment
    with pytest.raises(Exception, match="different experiment|fingerprint|does not belong|belongs to"):
        train(configs[0], checkpoint=ckpt, resume=True, progress=False)


def test_grouping_and_incompatibility_errors():
    a, b = _block("a", 1, 2, [0.1, 1.0]), _block("b", 2, 3, [0.5, 1.0])
    c = dataclasses.replace(_block("c", 3, 2, [0.5, 1.0]), gamma=0.9)
    d = _block("d", 4, 2, [0.1, 0.5, 1.0])
    cacla = ExperimentConfig(name="e", algorithm="cacla")
    groups = group_configs([a, cacla, b, c, d])
    assert [[g.name for g in grp] for grp in groups] == [["a", "b"], ["e"], ["c"], ["d"]]
    merged = merged_config([a, b])
    assert merged.runs == 5 and merged.name == "a+b"
    with pytest.raises(ValueError, match="differ in gamma"):
        check_compatible([a, c])
    with pytest.raises(ValueError, match="c cannot share lanes with a"):
        train_lanes([a, c], progress=False)
    with pytest.raises(ValueError, match="distinct"):
        check_compatible([a, a])


def test_lane_generators_draw_each_block_as_alone():
    gens = LaneGenerators([torch.Generator().manual_seed(s) for s in (7, 8)], [3, 2])
    u = gens.rand((5, 2), dtype=torch.float64, device="cpu")
    n = gens.randn((5,), dtype=torch.float64, device="cpu")
    g7, g8 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(8)
    assert torch.equal(u[:3], torch.rand((3, 2), generator=g7, dtype=torch.float64))
    assert torch.equal(u[3:], torch.rand((2, 2), generator=g8, dtype=torch.float64))
    assert torch.equal(n[:3], torch.randn((3,), generator=g7, dtype=torch.float64))
    state = gens.get_state()
    first = gens.rand((5,), dtype=torch.float64, device="cpu")
    gens.set_state(state)
    assert torch.equal(first, gens.rand((5,), dtype=torch.float64, device="cpu"))
    with pytest.raises(ValueError, match="leading dimension"):
        gens.rand((4,), dtype=torch.float64, device="cpu")

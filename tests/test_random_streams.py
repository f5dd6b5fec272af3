"""RandomStream / LaneGenerators: numbers looked at ahead are exactly the generator's own stream."""

import random

import pytest
import torch

from safe_rl.modules import LaneGenerators, RandomStream


def test_looking_ahead_and_using_up_gives_the_direct_stream():
    """Any mix of looks ahead, partial uses and plain draws reproduces ``torch.rand`` drawn directly."""
    rng = random.Random(0)
    for seed in range(40):
        stream = RandomStream(torch.Generator().manual_seed(seed))
        direct = torch.Generator().manual_seed(seed)
        for _ in range(30):
            if rng.random() < 0.5:  # look at some, use part of them (crossing the 4096 block edge too)
                ahead = stream.uniform(rng.choice([1, 6, 40, 120, 5000]), dtype=torch.float64).clone()
                used = rng.randint(0, ahead.numel())
                stream.use(used)
                assert torch.equal(ahead[:used], torch.rand(used, generator=direct, dtype=torch.float64))
            else:
                shape = rng.choice([(3,), (20, 2), (7, 3), (5000,)])
                assert torch.equal(stream.rand(shape, dtype=torch.float64),
                                   torch.rand(shape, generator=direct, dtype=torch.float64))
        # what is left pending is the direct stream's continuation
        rest = stream.uniform(stream.pending, dtype=torch.float64)
        assert torch.equal(rest, torch.rand(rest.numel(), generator=direct, dtype=torch.float64))


def test_state_holds_the_numbers_drawn_ahead():
    """A stream restored from its state continues exactly where the original goes on."""
    stream = RandomStream(torch.Generator().manual_seed(3))
    stream.uniform(50, dtype=torch.float64)
    stream.use(17)
    state = stream.get_state()
    assert state["pending"].numel() == stream.pending > 0
    expected = stream.rand((6000,), dtype=torch.float64)
    restored = RandomStream(torch.Generator().manual_seed(999))
    restored.set_state(state)
    assert torch.equal(restored.rand((6000,), dtype=torch.float64), expected)
    with pytest.raises(ValueError, match="random stream's state"):
        restored.set_state({"generator": state["generator"]})
    with pytest.raises(ValueError, match="random stream's state"):
        restored.set_state(torch.zeros(3, dtype=torch.uint8))


def test_a_draw_that_would_reorder_the_stream_is_refused():
    stream = RandomStream(torch.Generator().manual_seed(0))
    stream.uniform(4, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="pending"):
        stream.randn((2,), dtype=torch.float64)
    with pytest.raises(RuntimeError, match="pending"):
        stream.uniform(2, dtype=torch.float32)
    with pytest.raises(ValueError, match="cannot use"):
        stream.use(stream.pending + 1)
    assert stream.uniform(0, dtype=torch.float64).numel() == 0 == RandomStream(torch.Generator()).uniform(
        0, dtype=torch.float64).numel()
    stream.use(stream.pending)  # nothing pending: normals and other dtypes are fine again
    g = torch.Generator().manual_seed(0)
    torch.rand(4096, generator=g, dtype=torch.float64)
    assert torch.equal(stream.randn((2,), dtype=torch.float64), torch.randn((2,), generator=g, dtype=torch.float64))


def test_lane_generators_look_ahead_block_by_block():
    """``uniform_ahead`` lays the blocks' numbers one after the other; ``use`` advances each block alone."""
    gens = LaneGenerators([torch.Generator().manual_seed(s) for s in (7, 8)], [3, 2])
    ahead = gens.uniform_ahead(4, dtype=torch.float64)
    g7, g8 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(8)
    assert torch.equal(ahead[:12], torch.rand(12, generator=g7, dtype=torch.float64))
    assert torch.equal(ahead[12:], torch.rand(8, generator=g8, dtype=torch.float64))
    gens.use([4, 0])  # block 0 used its 4 per lane, block 1 none
    again = gens.uniform_ahead(4, dtype=torch.float64)
    assert torch.equal(again[:12], torch.rand(12, generator=g7, dtype=torch.float64))
    assert torch.equal(again[12:], ahead[12:])

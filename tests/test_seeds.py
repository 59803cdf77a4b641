"""The learner's one seeding scheme: a stream per consumer, each a function of the seed."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from learner.grpo.pool import PoolEntry, PoolSampler
from learner.grpo.runstate import restore_torch_rng, torch_rng_state
from learner.grpo.seeds import CONSUMERS, generator, seed_streams, torch_seed
from learner.grpo.trainer import GRPOTrainer
from rl_service.config import load_config
from tests.fleet import tiny_policy


def _first(rng: np.random.Generator) -> list[int]:
    return rng.integers(0, 2**62, size=4).tolist()


def test_each_consumer_is_a_numbered_child_of_one_seed_sequence():
    # the scheme by hand: SeedSequence(seed).spawn(n)[i] is the child with spawn_key (i,)
    for i, name in enumerate(CONSUMERS):
        child = np.random.SeedSequence(11, spawn_key=(i,))
        assert _first(generator(11, name)) == _first(np.random.default_rng(child))
        assert seed_streams(11)[name].spawn_key == (i,)


def test_the_consumers_streams_differ_and_are_reproducible_from_the_seed():
    draws = {c: _first(generator(3, c)) for c in CONSUMERS}
    for a, b in itertools.combinations(CONSUMERS, 2):
        assert draws[a] != draws[b], (a, b)
    assert all(draws[c] != _first(np.random.default_rng(3)) for c in CONSUMERS)  # not seed 3
    assert {c: _first(generator(3, c)) for c in CONSUMERS} == draws  # the same seed: the same
    assert all(_first(generator(4, c)) != draws[c] for c in CONSUMERS)  # another: others
    assert torch_seed(3) == torch_seed(3) != torch_seed(4)
    assert torch_seed(3) != torch_seed(3, "rollouts") and 0 <= torch_seed(3) < 2**63


def test_the_sampler_and_the_trainer_draw_from_different_streams_of_one_seed():
    pool = [PoolEntry("vln", f"s{i}", f"h{i}", i, 1, 2) for i in range(8)]
    sampler = PoolSampler(pool, {"mixed": 1.0}, 5)
    cfg = load_config(None, ["policy.preset=tiny"])
    trainer = GRPOTrainer(tiny_policy(cfg), None, cfg.learner.grpo, 5)
    streams = {
        "sampler": sampler._rng.bit_generator.state,
        "subsets": trainer.rng.bit_generator.state,
        "placebo": trainer.placebo_rng.bit_generator.state,
    }
    for a, b in itertools.combinations(streams, 2):
        assert streams[a] != streams[b], (a, b)
    for name, state in streams.items():  # each is its consumer's stream of seed 5
        assert state == generator(5, name).bit_generator.state
    again = PoolSampler(pool, {"mixed": 1.0}, 5)
    assert [e.key for e in again.draw(4)] == [e.key for e in sampler.draw(4)]


def test_the_placebo_permutations_leave_the_subsets_stream_alone():
    """A GRPO run and its placebo of one seed keep the same decision-subset stream."""
    cfg = load_config(None, ["policy.preset=tiny"])
    grpo = GRPOTrainer(tiny_policy(cfg), None, cfg.learner.grpo, 2)
    placebo_cfg = dataclasses.replace(cfg.learner.grpo, placebo=True)
    placebo = GRPOTrainer(tiny_policy(cfg), None, placebo_cfg, 2)

    class R:  # a group member: only its reward is read
        def __init__(self, reward):
            self.reward = reward

    groups = [[R(0.0), R(1.0), R(0.5), R(0.2)]] * 3
    plain, permuted = grpo.advantages(groups), placebo.advantages(groups)
    assert any(not np.array_equal(a, b) for a, b in zip(plain, permuted, strict=True))
    for a, b in zip(plain, permuted, strict=True):  # a permutation of the same values
        assert sorted(a.tolist()) == pytest.approx(sorted(b.tolist()))
    assert grpo.rng.bit_generator.state == placebo.rng.bit_generator.state
    saved = placebo.rng_states()
    fresh = GRPOTrainer(tiny_policy(cfg), None, placebo_cfg, 9)
    fresh.set_rng_states(saved)
    assert fresh.rng_states() == saved
    with pytest.raises(ValueError, match="placebo"):
        fresh.set_rng_states({"subsets": saved["subsets"]})


def test_torch_generator_state_round_trip_and_a_bad_state_is_refused():
    torch.manual_seed(torch_seed(1))
    saved = torch_rng_state()
    want = torch.rand(3)
    torch.rand(5)
    restore_torch_rng(saved)
    assert torch.equal(torch.rand(3), want)
    with pytest.raises(ValueError, match="torch rng state"):
        restore_torch_rng("not base64!")


@pytest.mark.parametrize("bad", [-1, 1.5, "3", True])
def test_a_bad_seed_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="learner seed"):
        seed_streams(bad)
    with pytest.raises(ValueError, match="consumer"):
        generator(0, "optimizer")

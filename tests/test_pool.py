"""The difficulty-binned pool: binning, unsampleable seeds, the sampling mix, the file, and
the sampler that draws without replacement across iterations and restarts."""

import json
import random

import numpy as np
import pytest

from learner.grpo.pool import (
    PoolEntry,
    PoolSampler,
    bin_counts,
    build_pool,
    load_pool,
    sample_seeds,
    save_pool,
)
from rl_service.interfaces import EpisodeSamplingError


def test_build_pool_bins_by_successes_and_skips_unsampleable_seeds():
    wins = {0: [1, 1, 1], 1: [0, 0, 0], 2: [0, 1, 0]}  # seed -> success per rollout

    def run_episode(task, seed, r):
        if seed == 3:
            raise EpisodeSamplingError("scene-3: could not make a VLN episode")
        return f"scene-{seed}", f"h{seed}", bool(wins[seed][r])

    pool = build_pool(run_episode, [("vln", s) for s in range(4)], k=3, progress=False)
    assert [(e.seed, e.successes, e.bin) for e in pool] == [
        (0, 3, "always"),
        (1, 0, "never"),
        (2, 1, "mixed"),
    ]
    assert bin_counts(pool) == {"always": 1, "mixed": 1, "never": 1}


def _pool(n_scenes: int) -> list[PoolEntry]:
    out = []
    for i in range(n_scenes):  # per scene one entry of each bin
        for b, wins in (("always", 4), ("mixed", 2), ("never", 0)):
            out.append(PoolEntry("vln", f"s{i}", f"h{i}", 100 * i + len(b), wins, 4))
    return out


def test_sample_seeds_keeps_scenes_distinct_and_follows_the_mix():
    pool, rng = _pool(40), np.random.default_rng(0)
    shares = {"mixed": 0.8, "always": 0.1, "never": 0.1}
    picks = []
    for _ in range(300):
        batch = sample_seeds(pool, 8, shares, rng)
        assert len({e.scene_id for e in batch}) == 8
        picks += [e.bin for e in batch]
    share = {b: picks.count(b) / len(picks) for b in shares}
    assert share["mixed"] == pytest.approx(0.8, abs=0.03)  # 2400 draws: sd ~0.008
    assert share["always"] == pytest.approx(0.1, abs=0.03)
    with pytest.raises(ValueError, match="3 distinct scenes, need 8"):
        sample_seeds(_pool(3), 8, shares, rng)


def test_sample_seeds_falls_back_when_the_shared_bins_are_empty():
    only_never = [e for e in _pool(10) if e.bin == "never"]
    batch = sample_seeds(only_never, 4, {"mixed": 1.0}, np.random.default_rng(1))
    assert {e.bin for e in batch} == {"never"} and len({e.scene_id for e in batch}) == 4


def test_pool_file_round_trip_and_errors(tmp_path):
    pool = _pool(2)
    save_pool(pool, tmp_path / "pool.json")
    assert load_pool(tmp_path / "pool.json") == pool
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pool.json"]  # no temporary left
    (tmp_path / "bad.json").write_text(json.dumps({"format": "other", "entries": []}))
    with pytest.raises(ValueError, match="bad.json: not a navrl pool"):
        load_pool(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_pool(tmp_path / "missing.json")


def test_per_family_processes_get_their_share_of_the_cores(monkeypatch):
    from rl_service.runtime import parallel

    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 8)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    env = parallel.worker_env(3)
    assert env["OMP_NUM_THREADS"] == env["MKL_NUM_THREADS"] == "2"  # 8 // 3
    assert parallel.worker_env(16)["OMP_NUM_THREADS"] == "1"  # never 0
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    assert parallel.worker_env(3)["OMP_NUM_THREADS"] == "5"  # the user's choice is kept


SHARES = {"mixed": 0.8, "always": 0.1, "never": 0.1}


def _own_scenes(n_mixed: int, n_always: int, n_never: int) -> list[PoolEntry]:
    """Entries each in a scene of its own (so scene clashes never force an early repeat)."""
    out = []
    for b, n, wins in (("mixed", n_mixed, 2), ("always", n_always, 4), ("never", n_never, 0)):
        out += [PoolEntry("vln", f"{b}{i}", f"h{b}{i}", i, wins, 4) for i in range(n)]
    return out


def test_sampler_repeats_no_entry_before_its_bin_is_used_up():
    pool = _own_scenes(13, 5, 4)
    size = {"mixed": 13, "always": 5, "never": 4}
    sampler, seen = PoolSampler(pool, SHARES, seed=0), {b: [] for b in size}
    batches = [sampler.draw(6) for _ in range(40)]
    for batch in batches:
        assert len({e.scene_id for e in batch}) == 6
        for e in batch:
            seen[e.bin].append(e.key)
    for b, keys in seen.items():  # pass p is draws [p * N, (p + 1) * N) of the bin: no repeats
        n = size[b]
        for p in range(0, len(keys), n):
            assert len(set(keys[p : p + n])) == len(keys[p : p + n]), (b, p)
    drawn = [e.key for batch in batches for e in batch]
    assert sampler.draws == 240 and sampler.revisits == 240 - len(set(drawn))
    assert len(set(drawn)) == 22  # every entry came up
    share = {b: len(k) / 240 for b, k in seen.items()}
    assert share["mixed"] > 0.6  # the mix still leans on the shares


def test_sampler_counts_revisits_exactly_on_a_hand_computed_pool():
    # One bin, three entries: a1, a2 in scene A, b1 in scene B; every draw takes 2 (one per
    # scene), whatever the random orders:
    # draw 1: pass 1, one A entry and b1: new, new                    revisits 0
    # draw 2: the last A entry of pass 1 (new); then pass 2 begins: b1 again    -> 1
    # draw 3: an A entry of pass 2 (repeat); pass 2's only B entry, b1, was drawn in it and
    #         the other A entry's scene is taken, so b1 repeats early (repeat, repeat) -> 3
    # draw 4: the last A entry of pass 2 (repeat); pass 3 begins: b1 (repeat)        -> 5
    pool = [PoolEntry("vln", s, f"h{s}", seed, 2, 4) for s, seed in (("A", 1), ("A", 2), ("B", 3))]
    sampler = PoolSampler(pool, {"mixed": 1.0}, seed=7)
    revisits = []
    for _ in range(4):
        batch = sampler.draw(2)
        assert sorted(e.scene_id for e in batch) == ["A", "B"]
        revisits.append(sampler.revisits)
    assert revisits == [0, 1, 3, 5]
    assert sampler.passes == {"always": 0, "mixed": 3, "never": 0}
    before = json.dumps(sampler.state())
    with pytest.raises(ValueError, match="2 distinct scenes to draw from, need 3"):
        sampler.draw(3)
    assert json.dumps(sampler.state()) == before  # a refused draw changes nothing


def test_sampler_keeps_scenes_distinct_and_follows_the_mix():
    sampler, picks = PoolSampler(_pool(40), SHARES, seed=0), []
    for _ in range(300):
        batch = sampler.draw(8)
        assert len({e.scene_id for e in batch}) == 8
        picks += [e.bin for e in batch]
    share = {b: picks.count(b) / len(picks) for b in SHARES}
    assert share["mixed"] == pytest.approx(0.8, abs=0.03)  # 2400 draws: sd ~0.008
    assert share["always"] == pytest.approx(0.1, abs=0.03)


def test_sampler_falls_back_to_bins_without_a_share():
    only_never = [e for e in _pool(10) if e.bin == "never"]
    batch = PoolSampler(only_never, {"mixed": 1.0}, seed=1).draw(4)
    assert {e.bin for e in batch} == {"never"} and len({e.scene_id for e in batch}) == 4


def test_sampler_resumes_from_a_json_state_with_the_same_draws():
    pool = _pool(12)
    a = PoolSampler(pool, SHARES, seed=3)
    for _ in range(5):
        got = a.draw(5)
        a.draw(2, {e.scene_id for e in got})  # a refill
    a.exclude([pool[4].key])
    state = json.loads(json.dumps(a.state()))
    shuffled = random.Random(0).sample(pool, len(pool))  # the pool in another order
    b = PoolSampler.from_state(shuffled, SHARES, state)
    assert b.revisits == a.revisits and b.passes == a.passes
    for i in range(30):
        ex = {f"s{i % 12}"}
        assert b.draw(6, ex) == a.draw(6, ex)
    assert b.revisits == a.revisits and b.state() == a.state()
    with pytest.raises(ValueError, match="another pool"):
        PoolSampler.from_state(pool[:-1], SHARES, state)
    with pytest.raises(ValueError, match="expected format"):
        PoolSampler.from_state(pool, SHARES, {"format": "other"})


def test_sampler_honours_exclude_scenes_and_quarantine():
    pool = _pool(10)
    quarantined = [e.key for e in pool if e.scene_id == "s0"]
    sampler = PoolSampler(pool, SHARES, seed=2, exclude=quarantined[:2])
    sampler.exclude(quarantined[2:])  # the rest of scene s0, later
    for _ in range(50):
        first = sampler.draw(5, {"s1"})
        more = sampler.draw(3, {e.scene_id for e in first} | {"s1"})
        scenes = [e.scene_id for e in first + more]
        assert len(set(scenes)) == 8 and not {"s0", "s1"} & set(scenes)
    with pytest.raises(
        ValueError,
        match=r"7 distinct scenes to draw from, need 8 \(the pool "
        r"has 10; 2 are in exclude_scenes, 1 hold only quarantined entries\)",
    ):
        sampler.draw(8, {"s1", "s2"})
    with pytest.raises(ValueError, match="cannot exclude.*not in the pool"):
        sampler.exclude(["vln/nowhere/1"])
    with pytest.raises(ValueError, match="pool shares"):
        PoolSampler(pool, {"mixed": -1.0}, seed=0)

"""The difficulty-binned pool: binning, unsampleable seeds, the sampling mix, the file."""

import json

import numpy as np
import pytest

from learner.pool import PoolEntry, bin_counts, build_pool, load_pool, sample_seeds, save_pool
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
    (tmp_path / "bad.json").write_text(json.dumps({"format": "other", "entries": []}))
    with pytest.raises(ValueError, match="bad.json: not a navrl pool"):
        load_pool(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_pool(tmp_path / "missing.json")


def test_per_family_processes_get_their_share_of_the_cores(monkeypatch):
    from rl_service import parallel

    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 8)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    env = parallel.worker_env(3)
    assert env["OMP_NUM_THREADS"] == env["MKL_NUM_THREADS"] == "2"  # 8 // 3
    assert parallel.worker_env(16)["OMP_NUM_THREADS"] == "1"  # never 0
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    assert parallel.worker_env(3)["OMP_NUM_THREADS"] == "5"  # the user's choice is kept

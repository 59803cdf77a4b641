"""``navrl pool``: K sampled rollouts per candidate with the SFT checkpoint, in-process.

Candidates are train-split episodes spread over the three task families (seeds ``0..n-1``
per family); envs are made by their Gymnasium ids.

Offers:
    build_from_checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

from learner.agent import PolicyAgent
from learner.evaluate import ENV_IDS
from learner.pool import bin_counts, build_pool, save_pool
from rl_service.policy import load_policy
from rl_service.rvq import RVQTokenizer

__all__ = ["build_from_checkpoint"]


def build_from_checkpoint(
    cfg,
    checkpoint,
    tokenizer,
    out,
    candidates: int | None = None,
    k: int | None = None,
    tasks=("vln", "objectnav", "tracking"),
    num_scenes: int | None = None,
) -> dict:
    """Build and save the pool; returns a summary."""
    n = candidates if candidates is not None else cfg.learner.pool.candidates
    k = k if k is not None else cfg.learner.pool.rollouts_per_candidate
    policy, tok = load_policy(checkpoint), RVQTokenizer.load(tokenizer)
    scenes = num_scenes or cfg.learner.sft.train_scenes
    envs = {
        t: gym.make(ENV_IDS[t], split="train", num_scenes=scenes, config=cfg).unwrapped
        for t in tasks
    }
    agents = {r: PolicyAgent(policy, tok, greedy=False, seed=r) for r in range(k)}

    def run_episode(task: str, seed: int, r: int):
        env, agent = envs[task], agents[r]
        obs, info = env.reset(seed=seed)
        agent.reset(obs["instruction"])
        digest, scene = info["scene_hash"], info["scene_id"]
        while True:
            obs, _, term, trunc, info = env.step(agent.act(obs)[0])
            if term or trunc:
                return scene, digest, bool(info["metrics"]["success"])

    per_task = max(1, n // len(tasks))
    cands = [(t, 1_000_000 + s) for t in tasks for s in range(per_task)]  # apart from SFT seeds
    pool = build_pool(run_episode, cands, k)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_pool(pool, out)
    for env in envs.values():
        env.close()
    return {"pool": str(out), "entries": len(pool), "bins": bin_counts(pool), "k": k}

"""``navrl pool``: K sampled rollouts per candidate with the SFT checkpoint, in-process.

Candidates are train-split episodes spread over the three task families (seeds ``0..n-1``
per family); envs are made by their Gymnasium ids. ``workers > 1`` builds each family in
its own ``navrl pool --tasks <family>`` process and joins the parts in family order (the
same candidates; each process samples with its own generators).

Offers:
    build_from_checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

from learner.agent import PolicyAgent
from learner.evaluate import ENV_IDS
from learner.pool import bin_counts, build_pool, load_pool, save_pool
from rl_service.policy import load_policy
from rl_service.rvq import RVQTokenizer

__all__ = ["build_from_checkpoint"]

TASKS = ("vln", "objectnav", "tracking")


def build_from_checkpoint(
    cfg,
    checkpoint,
    tokenizer,
    out,
    candidates: int | None = None,
    k: int | None = None,
    tasks=TASKS,
    workers: int = 1,
) -> dict:
    """Build and save the pool; returns a summary.

    Args:
        cfg: The resolved config (episode budget, pool defaults, train scenes).
        checkpoint: The SFT policy that scores the candidates (sampling).
        tokenizer: Its RVQ tokenizer file.
        out: The pool file to write (JSON).
        candidates: Candidates over all ``tasks`` (``n // len(tasks)`` each); default the
            config's ``learner.pool.candidates``.
        k: Rollouts per candidate; default ``learner.pool.rollouts_per_candidate``.
        tasks: Task families to draw candidates from, in this order.
        workers: Processes at once, one task family each.

    Raises:
        ValueError: An unknown task family.
        WorkerFailed: A worker process failed (named, with the tail of its stderr).
    """
    unknown = [t for t in tasks if t not in ENV_IDS]
    if unknown:
        raise ValueError(f"pool: unknown task families {unknown}; expected some of {TASKS}")
    n = candidates if candidates is not None else cfg.learner.pool.candidates
    k = k if k is not None else cfg.learner.pool.rollouts_per_candidate
    per_task, out = max(1, n // len(tasks)), Path(out)
    if workers > 1 and len(tasks) > 1:
        pool = _build_parallel(cfg, checkpoint, tokenizer, out, per_task, k, tasks, workers)
        return _summary(pool, out, k)
    policy, tok = load_policy(checkpoint), RVQTokenizer.load(tokenizer)
    scenes = cfg.learner.sft.train_scenes
    envs = {
        t: gym.make(ENV_IDS[t], split="train", num_scenes=scenes, config=cfg).unwrapped
        for t in tasks
    }
    temp = cfg.inference.temperature  # bins are about the policy the fleet samples
    agents = {r: PolicyAgent(policy, tok, False, seed=r, temperature=temp) for r in range(k)}

    def run_episode(task: str, seed: int, r: int):
        env, agent = envs[task], agents[r]
        obs, info = env.reset(seed=seed)
        agent.reset(obs["instruction"])
        digest, scene = info["scene_hash"], info["scene_id"]
        while True:
            obs, _, term, trunc, info = env.step(agent.act(obs)[0])
            if term or trunc:
                return scene, digest, bool(info["metrics"]["success"])

    cands = [(t, 1_000_000 + s) for t in tasks for s in range(per_task)]  # apart from SFT seeds
    pool = build_pool(run_episode, cands, k)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_pool(pool, out)
    for env in envs.values():
        env.close()
    return _summary(pool, out, k)


def _summary(pool, out: Path, k: int) -> dict:
    return {"pool": str(out), "entries": len(pool), "bins": bin_counts(pool), "k": k}


def _build_parallel(cfg, checkpoint, tokenizer, out: Path, per_task, k, tasks, workers) -> list:
    """The families in ``navrl pool --tasks <family>`` processes; returns the joined pool."""
    from rl_service.parallel import run_per_task

    part = {t: out.with_name(f"{out.stem}.{t}.part.json") for t in tasks}

    def argv_of(task: str, config: Path) -> list[str]:
        argv = ["pool", "--checkpoint", str(checkpoint), "--tokenizer", str(tokenizer)]
        argv += ["--out", str(part[task]), "--tasks", task, "--candidates", str(per_task)]
        return argv + ["--k", str(k), "--config", str(config)]

    run_per_task(cfg, out.parent, tasks, argv_of, workers, "pool")
    pool = [e for t in tasks for e in load_pool(part[t])]
    save_pool(pool, out)
    for p in part.values():
        p.unlink()
    return pool

"""What the learner's child processes run: functions of plain, JSON-able arguments.

The offline stages hand work to child processes, each started from a
:class:`rl_service.runtime.child.FunctionSpec` that names one of these functions: one
process per task family for ``collect``, ``pool`` and ``eval`` with ``--workers N``
(:func:`rl_service.runtime.parallel.run_per_task`), and the data-parallel ranks of ``sft`` and
``learner`` with ``--nproc N`` (:func:`learner.distributed.launch`). Every argument is a
string, number, bool, None or list of them, and the config arrives as a file path (with
``KEY=VALUE`` overrides), so a spec is JSON and the child needs nothing else.

A family's function does what ``navrl <stage> --tasks <family>`` did in its process: its
records or part files, the same progress reports. A rank function is run by rank 0 too: it
loads the config, joins (rank 0: starts) the ranks with a spec of itself, and runs the stage.

Offers:
    collect_part, pool_part, eval_part, eval_agent, eval_title (per family);
    sft_ranks, learner_ranks (data-parallel ranks).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rl_service.config import load_config
from rl_service.runtime.child import FunctionSpec

__all__ = [
    "collect_part",
    "eval_agent",
    "eval_part",
    "eval_title",
    "learner_ranks",
    "pool_part",
    "sft_ranks",
]


def collect_part(
    config: str,
    out_dir: str,
    task: str,
    seed: int,
    episodes_per_task: int | None = None,
    policy: list[str] | None = None,
) -> None:
    """One family's expert shards in ``out_dir`` (a process of ``collect --workers N``).

    Args:
        config: The config file the parent wrote.
        out_dir: The data directory (shard names are the family's own).
        task: The task family.
        seed: Episode seed offset.
        episodes_per_task: Episodes (None: ``learner.sft.episodes_per_task``).
        policy: ``[checkpoint, tokenizer]`` in DAgger mode; None: the oracle acts.
    """
    from learner.sft.collect import collect_parallel

    cfg = load_config(config)
    collect_parallel(
        cfg, out_dir, [task], episodes_per_task, seed, workers=1,
        policy=None if policy is None else (policy[0], policy[1]),
    )  # fmt: skip


def pool_part(
    config: str, checkpoint: str, tokenizer: str, out: str, task: str, candidates: int, k: int
) -> None:
    """One family's resumable pool part file beside ``out`` (a process of ``pool --workers``).

    Args:
        config: The config file the parent wrote.
        checkpoint: The policy whose rollouts bin the candidates.
        tokenizer: Its RVQ tokenizer.
        out: The pool file (the part files go beside it).
        task: The task family.
        candidates: Candidates of this family.
        k: Rollouts per candidate.
    """
    from learner.eval.poolbuild import build_from_checkpoint

    cfg = load_config(config)
    build_from_checkpoint(
        cfg, checkpoint, tokenizer, out, candidates, k, (task,), workers=1, part_only=True
    )


def eval_agent(cfg, tokenizer: str | Path, checkpoint: str | Path | None, sample: bool, seed: int):
    """The agent of ``navrl eval``: the policy of ``checkpoint``, or the random baseline (None).

    Greedy unless ``sample`` (then sampled at ``inference.temperature`` with ``seed``).
    """
    from learner.eval.agent import PolicyAgent, RandomAgent
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    tok = RVQTokenizer.load(tokenizer)
    if checkpoint is None:
        from rl_service.tokens.vocab import Vocabulary

        return RandomAgent(tok, Vocabulary.from_config(cfg.tokens))
    policy = load_any(checkpoint, cfg)  # navvlm file or HF folder, from what is there
    return PolicyAgent(
        policy, tok, not sample, seed=seed, temperature=cfg.inference.temperature,
        greedy_l0=cfg.inference.greedy_l0,
    )  # fmt: skip


def eval_title(
    cfg, checkpoint: str | Path | None, sample: bool, seed: int, samples: int = 1
) -> str:
    """The title of an evaluation report: what acted, how it chose its tokens, the camera."""
    camera = "randomised camera" if cfg.sim.randomize_camera else "fixed camera"
    if checkpoint is None:
        return f"uniform-random token policy, {camera}"
    how = " (L0 by minimum Bayes risk)" if cfg.inference.greedy_l0 == "mbr" else ""
    temp = cfg.inference.temperature
    per = f", {samples} samples per episode" if samples > 1 else ""
    if sample:
        how = f" (sampled at T {temp:g}, seed {seed}{per})"
    return f"{checkpoint}{how}, {camera}"


def eval_part(
    config: str,
    task: str,
    out: str,
    tokenizer: str,
    checkpoint: str | None,
    split: str,
    episodes: int,
    scenes: int,
    sample: bool,
    seed: int,
    samples: int = 1,
) -> None:
    """One family's evaluation report in the folder ``out`` (a process of ``eval --workers``).

    Args:
        config: The config file the parent wrote.
        task: The task family.
        out: The part folder (``eval.json`` holds the records the parent reads).
        tokenizer: The RVQ tokenizer of the policy.
        checkpoint: The policy; None: the uniform-random token baseline.
        split: Scene split.
        episodes: Episodes.
        scenes: Scenes the episodes spread over.
        sample: Sample the decision tokens instead of argmax.
        seed: Sampler seed.
        samples: Rollouts per episode.
    """
    from learner.eval.evaluate import run_agent
    from learner.eval.tables import evaluate, write_report

    cfg = load_config(config)
    agent = eval_agent(cfg, tokenizer, checkpoint, sample, seed)
    records = run_agent(agent, cfg, [task], split, episodes, scenes, samples=samples)
    title = eval_title(cfg, checkpoint, sample, seed, samples)
    write_report(evaluate(records), records, out, title)


def sft_ranks(
    config: str | None,
    overrides: list[str],
    data: str,
    tokenizer: str,
    out: str,
    init: str | None,
    workers: int,
    nproc: int,
) -> dict[str, Any] | None:
    """``navrl sft`` on ``nproc`` ranks; the summary on rank 0, None on the others.

    Args:
        config: The config file (None: the defaults).
        overrides: ``KEY=VALUE`` settings over it.
        data: Expert shards.
        tokenizer: The RVQ tokenizer.
        out: The checkpoint to write.
        init: Start the DAgger rounds from this checkpoint (None: SFT first).
        workers: DAgger rollouts: task families in parallel.
        nproc: Ranks.
    """
    kwargs = dict(locals())  # the arguments, as the other ranks get them
    from learner.distributed import launch
    from learner.sft.dagger import run_sft

    cfg = load_config(config, overrides)
    spec = FunctionSpec("learner.entrypoints.sft_ranks", kwargs)
    with launch(nproc, spec, cfg.learner.distributed, "sft") as ranks:
        summary = run_sft(cfg, data, tokenizer, Path(out), init=init, workers=workers, ranks=ranks)
    return summary if ranks.leader else None


def learner_ranks(
    config: str | None,
    overrides: list[str],
    learner_id: str,
    run_dir: str,
    checkpoint: str,
    pool: str,
    connect: list[str],
    iterations: int | None,
    nproc: int,
) -> int:
    """``navrl learner`` on ``nproc`` ranks (rank 0 talks to the fleet); the exit status.

    Args:
        config: The config file (None: the defaults).
        overrides: ``KEY=VALUE`` settings over it.
        learner_id: The learner's process id.
        run_dir: The run folder.
        checkpoint: The SFT checkpoint (reference).
        pool: The episode pool.
        connect: Zenoh endpoints.
        iterations: GRPO iterations (None: ``learner.iterations``).
        nproc: Ranks.
    """
    kwargs = dict(locals())  # the arguments, as the other ranks get them
    from learner.distributed import launch
    from learner.grpo.process import LearnerArgs
    from learner.grpo.process import main as learner_main

    cfg = load_config(config, overrides)
    spec = FunctionSpec("learner.entrypoints.learner_ranks", kwargs)
    args = LearnerArgs(learner_id, run_dir, checkpoint, pool, tuple(connect), iterations)
    with launch(nproc, spec, cfg.learner.distributed, "learner") as ranks:
        return learner_main(cfg, args, ranks=ranks)

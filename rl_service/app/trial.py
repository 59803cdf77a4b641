"""``navrl trial``: does GRPO improve the supervised policy? A controlled, paired trial.

Three arms start from the same SFT checkpoint:

- ``sft``: the checkpoint itself;
- ``grpo``: ``learner.iterations`` GRPO iterations on the real fleet (router, simulator
  workers, inference server, learner under supervisord);
- ``placebo``: the same run (same config, seeds and budget) with ``learner.grpo.placebo``:
  advantages permuted at random within each group, so the updates carry the same noise and
  KL drift as GRPO's but no signal.

GRPO and placebo are each trained ``train_seeds`` times, with training seeds
``0..train_seeds-1`` (``learner.seed``: the pool draws, decision subsets, permutations;
:mod:`learner.grpo.seeds`); the GRPO and placebo runs of one seed draw the same pool
entries. Every arm (SFT once, each run) is then scored on the same val-unseen episodes (the
same episode seeds, ``episodes`` per task family), greedily and with ``samples`` sampled
rollouts per episode, in task-family processes. The sampling noise of every token is keyed
by (episode, sample index, decision step, position) (common random numbers,
:func:`rl_service.policy.decoding.keyed_gumbel`): two arms that agree on a decision draw
the same tokens there, so their paired difference carries only what their policies change.

Per training seed s the paired contrasts ``grpo_s - placebo_s``, ``grpo_s - sft`` and
``placebo_s - sft`` come from :func:`~rl_service.app.trial_analysis.seed_contrasts`: rows
paired by (family, episode seed, sample index), SEs clustered by scene
(:mod:`learner.eval.stats`; the evaluation's noise only). Pooled over seeds
(:func:`~rl_service.app.trial_analysis.pool_seeds`): the mean of the per-seed contrasts,
with ``se = sqrt(between_se^2 + episode_se^2)``: ``between_se = sd(per-seed contrasts,
ddof 1) / sqrt(N)`` (the spread between training runs, their rollouts' noise included)
and ``episode_se``, the scene-clustered SE of the per-row differences averaged over seeds
(the episodes every seed shares; :func:`~rl_service.app.trial_analysis.episode_spread`),
and beside them ``eval_se``: the mean of the per-seed evaluation SEs. The target rule is
read on the pooled contrasts. The numbers are :mod:`rl_service.app.trial_analysis`'s;
``trial.md`` and the plots are :mod:`rl_service.app.trial_report`'s. This module runs
the stages and writes the files.

Every stage (each training run, each evaluation of each arm and mode) writes its output
before the next starts and is skipped when that output exists; an interrupted training
run resumes from its run folder's ``learner_state.json`` (the learner's own resume). So a
trial killed at any point resumes by running the same command; a larger ``--train-seeds``
or ``--samples`` adds stages to a finished trial. A rerun with another config, checkpoint,
tokenizer, pool, episode count or scene count is refused (``trial_stamp.json``).

Layout of ``out``::

    trial_config.yaml           the resolved config (the command to resume is its first line)
    trial_stamp.json            what every stage depends on (a rerun must match it)
    grpo/seed<s>/, placebo/seed<s>/
                                the training runs (metrics.jsonl, learner_state.json, ckpt/,
                                policy_latest.safetensors, fleet.yaml, logs)
    eval/sft/<mode>/, eval/<arm>/seed<s>/<mode>/
                                eval.json, eval.md per arm and mode (greedy, sampled<K>)
    trial.json, trial.md        the analysis (rewritten after each seed); reward.png, sr.png

``trial.json`` (``schema`` :data:`SCHEMA`)::

    {"schema", "title", "config": {..., "train_seeds"}, "seeds": [0, 1, ...],
     "per_seed": [{"seed", "arms": {arm: {decoding: {family: {metric: {mean, se, n}}}}},
                   "contrasts": {name: {decoding: {family: {metric: {mean, se, n, z}}}}},
                   "training": {arm: noise_scale summary}, "runs": {arm: run folder}}],
     "pooled": {"arms": {arm: {decoding: {family: {metric: {mean, se, n_seeds}}}}},
                "contrasts": {name: {decoding: {family: {metric: POOLED}}}}},
     "target": {"met", "placebo": {...}, "sft": {...}, "rule"}, "plots": [...]}

with ``POOLED = {mean, se, between_se, episode_se, eval_se, z, n_seeds, df, per_seed}``
(``per_seed``: the mean of each seed)
(strict JSON: a value that is not finite, such as the SE of one seed, is null),
``decoding`` ``greedy`` or ``sampled``, ``family`` a task family or ``all``, ``metric``
``success`` or ``reward``, contrast names ``grpo-sft``, ``grpo-placebo``, ``placebo-sft``.

Offers:
    run_trial, SCHEMA.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rl_service.app.trial_analysis import (
    TASKS,
    analyse,
    episode_spread,
    pool_seeds,
    seed_contrasts,
    target,
)
from rl_service.app.trial_report import curves, markdown
from rl_service.config import NavrlConfig, dump_config

__all__ = ["SCHEMA", "run_trial"]

TRAINED = ("grpo", "placebo")
SCHEMA = "navrl-trial-2"
STAMP_KEYS = ("config", "checkpoint", "tokenizer", "pool", "episodes", "scenes")


def _log(msg: str) -> None:
    print(f"[trial] {msg}", file=sys.stderr, flush=True)


def _train(cfg: NavrlConfig, out: Path, arm: str, seed: int, checkpoint, tokenizer, pool) -> Path:
    """One training run (``arm`` with ``learner.seed = seed``) on the fleet; its run folder.

    Skipped when the run folder's ``learner_state.json`` has every iteration; otherwise the
    learner resumes from that state (or starts, without one).
    """
    from learner.grpo.runstate import read_iteration
    from rl_service.app.fleet import launch

    run = out / arm / f"seed{seed}"
    fleet = replace(
        cfg.fleet,
        run_dir=str(run),
        sft_checkpoint=str(checkpoint),
        tokenizer=str(tokenizer),
        pool=str(pool),
    )
    grpo = replace(cfg.learner.grpo, placebo=arm == "placebo")
    learner = replace(cfg.learner, grpo=grpo, seed=seed)
    arm_cfg = replace(cfg, fleet=fleet, learner=learner)
    total = arm_cfg.learner.iterations
    done = read_iteration(run)
    if done >= total:
        return run
    run.mkdir(parents=True, exist_ok=True)
    path = run / "fleet.yaml"
    path.write_text(f"# navrl up {path}\n" + dump_config(arm_cfg))
    what = "resuming" if done else "training"
    _log(f"{arm} seed {seed}: {what}, iterations {done}/{total}")
    shown = [done]

    def progress() -> None:
        now = read_iteration(run, from_metrics=True)
        if now > shown[0]:
            shown[0] = now
            _log(f"{arm} seed {seed}: iteration {now}/{total}")

    launch.run_learner(arm_cfg, path, progress)
    if read_iteration(run) < total:
        raise RuntimeError(
            f"{arm} seed {seed}: the learner exited after {read_iteration(run)}/{total}"
        )
    return run


def _evaluate(
    cfg, label: str, checkpoint, tokenizer, folder: Path, mode: str, episodes, scenes, workers
):
    """One arm's records in one mode, from disk if done.

    ``greedy``, or ``sampled<K>``: K sampled rollouts per episode with keyed sampling noise
    (:func:`rl_service.policy.decoding.keyed_gumbel`: the same random numbers for every arm
    on the same episode, sample index and decision).
    """
    from learner.eval.agent import PolicyAgent
    from learner.eval.evaluate import run_families
    from learner.eval.tables import evaluate, write_report
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    done = folder / "eval.json"
    if done.is_file():
        return json.loads(done.read_text())["records"]
    sample = mode != "greedy"
    samples = int(mode.removeprefix("sampled")) if sample else 1
    seed = 0

    def make_agent():
        return PolicyAgent(
            load_any(checkpoint, cfg),
            RVQTokenizer.load(tokenizer),
            greedy=not sample,
            seed=seed,
            temperature=cfg.inference.temperature,
            greedy_l0=cfg.inference.greedy_l0,
        )

    _log(f"evaluating {label} ({mode}) on {episodes} val-unseen episodes per family")
    records = run_families(
        make_agent, cfg, tokenizer, checkpoint, folder, workers, TASKS, "val_unseen",
        episodes, scenes, sample, seed, samples,
    )  # fmt: skip
    write_report(evaluate(records), records, folder, f"{label} ({mode})")
    return records


def _plain(obj):
    """``obj`` as strict JSON values: non-finite floats (an empty family, z of no spread) None."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _stamp(out: Path, stamp: dict[str, Any]) -> None:
    """Write ``trial_stamp.json``, or check a rerun against it.

    Raises:
        ValueError: The folder holds a trial of other inputs (the keys that differ named),
            or one of the one-seed layout (``grpo/learner_state.json``).
    """
    if (out / "grpo" / "learner_state.json").is_file():
        raise ValueError(
            f"trial: {out} holds a trial of the one-seed layout (grpo/learner_state.json); "
            "expected grpo/seed<s>/: use a new --out"
        )
    path = out / "trial_stamp.json"
    if path.is_file():
        old = json.loads(path.read_text())
        differ = [k for k in STAMP_KEYS if old.get(k) != stamp[k]]
        if differ:
            raise ValueError(
                f"trial: {out} was started with other {', '.join(differ)}; rerun its own "
                f"command (first line of {out / 'trial_config.yaml'}) or use a new --out"
            )
        return
    path.write_text(json.dumps(stamp, indent=2))


def run_trial(
    cfg: NavrlConfig,
    checkpoint: str | Path,
    tokenizer: str | Path,
    pool: str | Path,
    out: str | Path,
    episodes: int = 200,
    samples: int = 4,
    workers: int = 3,
    scenes: int = 25,
    train_seeds: int = 3,
    train=None,
    evaluate=None,
) -> dict[str, Any]:
    """Train both arms per training seed, score every arm on the same episodes, analyse.

    Stage order: SFT's evaluation; then per training seed s: the GRPO and placebo runs, their
    evaluations, and ``trial.json`` / ``trial.md`` rewritten with the seeds done so far.

    Args:
        cfg: The resolved config: the learner (iterations, B, G, the loss), the fleet's
            process counts and router, inference temperature and the episode budget.
            ``learner.seed`` is set per run to its training seed.
        checkpoint: The SFT policy every arm starts from (and the KL reference).
        tokenizer: Its RVQ tokenizer.
        pool: The ``navrl pool`` file every training run draws from.
        out: The trial folder (created; reused to resume).
        episodes: Val-unseen episodes per task family (seeds ``0..episodes-1``).
        samples: Sampled rollouts per episode.
        workers: Evaluation processes (one task family each).
        scenes: Val-unseen scenes in the evaluation's rotation.
        train_seeds: Training runs per trained arm (training seeds ``0..train_seeds-1``).
        train: The training stage, ``train(cfg, out, arm, seed, checkpoint, tokenizer, pool)
            -> run folder`` (default: on the fleet, resuming; tests pass a fake).
        evaluate: The evaluation stage, ``evaluate(cfg, label, checkpoint, tokenizer, folder,
            mode, episodes, scenes, workers) -> records`` (default: skipped when
            ``folder/eval.json`` exists).

    Returns:
        The report written to ``trial.json`` (schema in the module docstring).

    Raises:
        ValueError: ``train_seeds`` < 1, or ``out`` holds a trial of other inputs.
    """
    from learner.grpo.trainer import noise_scale
    from rl_service.app.status import read_metrics

    if train_seeds < 1:
        raise ValueError(f"trial: --train-seeds expected >= 1, got {train_seeds}")
    train = train or _train
    evaluate = evaluate or _evaluate
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    text = dump_config(cfg)
    _stamp(
        out,
        {
            "config": text,
            "checkpoint": str(checkpoint),
            "tokenizer": str(tokenizer),
            "pool": str(pool),
            "episodes": episodes,
            "scenes": scenes,
        },
    )
    (out / "trial_config.yaml").write_text(
        f"# navrl trial --config {out / 'trial_config.yaml'} --checkpoint {checkpoint} "
        f"--tokenizer {tokenizer} --pool {pool} --out {out} --episodes {episodes} "
        f"--samples {samples} --scenes {scenes} --train-seeds {train_seeds}\n" + text
    )
    modes = {"greedy": "greedy", "sampled": f"sampled{samples}"}  # mode -> folder and kind

    def score(label: str, ckpt, folder: Path) -> dict[str, dict]:
        return {
            mode: evaluate(
                cfg, label, ckpt, tokenizer, folder / kind, kind, episodes, scenes, workers
            )
            for mode, kind in modes.items()
        }

    sft = score("sft", Path(checkpoint), out / "eval" / "sft")
    g = cfg.learner.grpo
    report: dict[str, Any] = {
        "schema": SCHEMA,
        "title": f"{checkpoint}, {cfg.learner.iterations} iterations of B {g.batch_seeds} x "
        f"G {g.group_size}, {train_seeds} training seeds",
        "config": {
            "episodes_per_family": episodes,
            "samples": samples,
            "scenes": scenes,
            "train_seeds": train_seeds,
            "grpo": {k: getattr(g, k) for k in g.__dataclass_fields__},
            "iterations": cfg.learner.iterations,
            "lr": g.lr,
        },
        "seeds": [],
        "per_seed": [],
    }
    runs: dict[str, Path] = {}
    seed_evals: list[dict] = []  # every seed's evaluations, for the episodes' share of the SE
    for seed in range(train_seeds):
        arms = {arm: train(cfg, out, arm, seed, checkpoint, tokenizer, pool) for arm in TRAINED}
        evals = {"sft": sft}
        for arm, run in arms.items():
            runs[f"{arm} s{seed}"] = run
            evals[arm] = score(
                f"{arm} seed {seed}",
                run / "policy_latest.safetensors",
                out / "eval" / arm / f"seed{seed}",
            )
        seed_evals.append(evals)
        report["seeds"].append(seed)
        report["per_seed"].append(
            {
                "seed": seed,
                "arms": analyse(evals)["arms"],
                "contrasts": seed_contrasts(evals),
                "training": {a: noise_scale(read_metrics(r)) for a, r in arms.items()},
                "runs": {a: str(r) for a, r in arms.items()},
            }
        )
        report["pooled"] = pool_seeds(report["per_seed"], episode_spread(seed_evals))
        report["target"] = target(report["pooled"]["contrasts"])
        report["plots"] = [str(p) for p in curves(runs, out)]
        (out / "trial.json").write_text(json.dumps(_plain(report), indent=2, allow_nan=False))
        (out / "trial.md").write_text(markdown(report))
        _log(f"seed {seed}: written {out / 'trial.md'} ({seed + 1}/{train_seeds} seeds)")
    return report

"""``navrl quickstart``: the embedded default end to end on one machine.

Stages (each skipped when its output already exists in the run folder): collect expert data,
fit the RVQ tokenizer, SFT (+ DAgger), build the difficulty-binned pool, evaluate the SFT
policy on val-unseen, run ``learner.iterations`` GRPO iterations with the distributed
service under supervisord (router, inference server, simulator workers, learner), evaluate
the RL policy, print the curve and the before / after table, stop the fleet.

With ``policy.backend: hf`` the same stages train a Hugging Face Qwen-VL: the checkpoints are
folders (``sft/``, ``policy_latest/``; :func:`rl_service.policy.save_any`), and with
``policy.hf.tiny: true`` a missing ``policy.hf.path`` is first filled with a tiny random
Qwen3-VL (``deploy/configs/quickstart_hf_tiny.yaml``).

Offers:
    run_quickstart.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import replace
from pathlib import Path

from rl_service.config import NavrlConfig, dump_config, load_config
from rl_service.families import family_names

__all__ = ["run_quickstart"]


def _log(msg: str) -> None:
    print(f"[quickstart] {msg}", file=sys.stderr, flush=True)


QUICKSTART_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "configs" / "quickstart.yaml"
"""The quickstart preset (CPU sizes of the paper's pipeline), used when no config is given."""


def _eval(cfg, checkpoint: Path, tokenizer: Path, out: Path, episodes: int) -> dict:
    from learner.eval.agent import PolicyAgent
    from learner.eval.evaluate import run_families
    from learner.eval.tables import evaluate, write_report
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    if (out / "eval.json").is_file():
        return json.loads((out / "eval.json").read_text())["tables"]

    def make_agent() -> PolicyAgent:
        policy, tok = load_any(checkpoint, cfg), RVQTokenizer.load(tokenizer)
        return PolicyAgent(policy, tok, greedy=True, greedy_l0=cfg.inference.greedy_l0)

    workers = min(len(family_names()), os.cpu_count() or 1)  # the families side by side
    records = run_families(make_agent, cfg, tokenizer, checkpoint, out, workers, episodes=episodes)
    tables = evaluate(records)
    write_report(tables, records, out, str(checkpoint))
    return tables


def _log_new_iterations(run: Path, shown: int, total: int) -> int:
    """One progress line per GRPO iteration the learner appended since ``shown``."""
    from rl_service.app.status import read_metrics

    try:
        rows = read_metrics(run)
    except (FileNotFoundError, ValueError):  # not written yet, or a line half-written
        return shown
    for row in rows[shown:]:
        reward, kl = row.get("reward_mean", float("nan")), row.get("kl", float("nan"))
        _log(f"iteration {row['iteration']}/{total}: reward {reward:.3f}, KL {kl:.4f}")
    return max(shown, len(rows))


def run_quickstart(
    config_path: str | Path | None = None, overrides=(), eval_episodes: int = 30
) -> dict:
    """Run every stage; returns the before / after summary.

    Without ``config_path`` the quickstart preset ``deploy/configs/quickstart.yaml`` is used.
    """
    from learner.eval.poolbuild import build_from_checkpoint
    from learner.grpo.runstate import read_iteration
    from learner.grpo.trainer import noise_scale
    from learner.sft.collect import collect_parallel
    from learner.sft.dagger import run_sft
    from learner.sft.data import ExpertDataset
    from learner.sft.tokenizer_fit import fit_tokenizer
    from rl_service.app.fleet.launch import run_learner
    from rl_service.app.status import plot_run, read_metrics
    from rl_service.policy import checkpoint_exists
    from rl_service.policy.meta import checkpoint_target

    if config_path is None:
        config_path = QUICKSTART_CONFIG
        if not config_path.is_file():
            raise FileNotFoundError(
                f"the quickstart preset {config_path} is missing (it ships with the source "
                "tree); pass --config"
            )
    cfg: NavrlConfig = load_config(config_path, overrides)
    run = Path(cfg.fleet.run_dir)
    data, tok = run / "data", run / "data" / "rvq.safetensors"
    backend = cfg.policy.backend  # hf: checkpoints are folders (sft/, policy_latest/)
    sft, pool = checkpoint_target(run / "sft.safetensors", backend), run / "pool.json"
    run.mkdir(parents=True, exist_ok=True)
    if not any(data.glob("shard_*.safetensors")):
        _log("collecting expert data")
        collect_parallel(cfg, data, workers=3)  # one per family, cores // 3 threads each
    if not tok.is_file():
        _log("fitting the RVQ tokenizer")
        fit_tokenizer(ExpertDataset.load(data), cfg, tok)
    if not checkpoint_exists(sft):
        _log("supervised fine-tuning")
        run_sft(cfg, data, tok, sft, workers=3)  # DAgger rollouts: one process per family
    if not pool.is_file():
        _log("building the episode pool")
        build_from_checkpoint(cfg, sft, tok, pool, workers=3)
    _log("evaluating the SFT policy on val-unseen")
    before = _eval(cfg, sft, tok, run / "eval_sft", eval_episodes)
    fleet = replace(cfg.fleet, sft_checkpoint=str(sft), tokenizer=str(tok), pool=str(pool))
    cfg = replace(cfg, fleet=fleet)
    cfg_path = run / "quickstart_resolved.yaml"
    cfg_path.write_text(f"# navrl up {cfg_path}\n" + dump_config(cfg))
    done = read_iteration(run)
    if done < cfg.learner.iterations:
        _log(f"starting the fleet for {cfg.learner.iterations} GRPO iterations")
        shown = [done]

        def progress() -> None:
            shown[0] = _log_new_iterations(run, shown[0], cfg.learner.iterations)

        run_learner(cfg, cfg_path, progress)
        progress()
    rl_ckpt = checkpoint_target(run / "policy_latest.safetensors", backend)
    _log("evaluating the RL policy on val-unseen")
    after = _eval(cfg, rl_ckpt, tok, run / "eval_rl", eval_episodes)
    plots = plot_run(run)
    noise = noise_scale(read_metrics(run))
    summary = {
        "before_sr": {t: before[t]["SR"] for t in family_names()},
        "after_sr": {t: after[t]["SR"] for t in family_names()},
        "before_mean_sr": before["mean_SR"],
        "after_mean_sr": after["mean_SR"],
        "plots": [str(p) for p in plots],
        # groups per update at which the policy gradient's signal equals its noise; far
        # above batch_seeds, updates are mostly noise (learner.grpo.trainer.GradientNoise)
        "gradient_noise": {**noise, "batch_seeds": cfg.learner.grpo.batch_seeds},
    }
    (run / "quickstart.json").write_text(json.dumps(summary, indent=2))
    return summary

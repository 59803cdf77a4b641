"""``navrl quickstart``: the embedded default end to end on one machine, and a probe of RL.

Stages (each skipped when its output already exists in the run folder): collect expert data,
fit the RVQ tokenizer, SFT (+ DAgger), build the difficulty-binned pool, evaluate the SFT
policy on val-unseen, run ``learner.iterations`` GRPO iterations with the distributed
service under supervisord (router, inference server, simulator workers, learner), evaluate
the RL policy; then the probe (:func:`rl_service.app.bench.learn.run_small`, the task of
``navrl bench learn`` made small): GRPO against a placebo that permutes advantages within
groups, side by side over their own fleets, from a random policy on a task whose answer the
frame fixes. The probe is where RL shows in minutes: on the navigation tasks the tiny preset
trains too little for a success rate to move.

The result is a table (:func:`format_table`: each stage's time, what it produced and where,
the probe's success before and after for both arms with a verdict, the plots), a learning
curve ``<run>/probe.png`` (success per iteration, GRPO against placebo), and the same facts
as JSON in ``<run>/quickstart.json`` (``navrl quickstart --json`` prints it instead of the
table).

With ``policy.backend: hf`` the same stages train a Hugging Face Qwen-VL: the checkpoints are
folders (``sft/``, ``policy_latest/``; :func:`rl_service.policy.save_any`), and with
``policy.hf.tiny: true`` a missing ``policy.hf.path`` is first filled with a tiny random
Qwen3-VL (``deploy/configs/quickstart_hf_tiny.yaml``). The probe always runs the built-in
tiny policy.

Offers:
    run_quickstart, format_table, plot_probe, PROBE_MARGIN.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from rl_service.config import NavrlConfig, dump_config, load_config
from rl_service.families import family_names

__all__ = ["PROBE_MARGIN", "format_table", "plot_probe", "run_quickstart"]

PROBE_MARGIN = 0.2
"""Success by which GRPO must beat the placebo (and by two standard errors) to read as
learning: the margin ``tests/test_bench_learn.py`` asks of the same small run."""

SMOKE_ITERATIONS = 10  # below this many navigation GRPO iterations, the table says "smoke run"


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


class _Stages:
    """The table's stage rows: ``with stages.run(name, files) as row: row["produced"] = ...``.

    A stage whose output was already there (``kept=True``) gets "kept" for its time.
    """

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    @contextlib.contextmanager
    def run(self, stage: str, files: Path | str, kept: bool = False, say: str = ""):
        row: dict[str, Any] = {"stage": stage, "seconds": None, "produced": "", "files": str(files)}
        if not kept and say:
            _log(say)
        t0 = time.perf_counter()
        yield row
        if kept:
            row["produced"] = row["produced"] or "kept from an earlier run"
        else:
            row["seconds"] = time.perf_counter() - t0
        self.rows.append(row)


def _count(n: int, what: str) -> str:
    """``1 iteration``, ``16 iterations``."""
    return f"{n} {what}{'' if n == 1 else 's'}"


def _sr_text(table: dict, episodes: int) -> str:
    per = ", ".join(f"{t} {table[t]['SR']:.2f}" for t in family_names())
    return f"SR {per} ({episodes} episodes each)"


def _probe_summary(report: dict, plot: Path | None) -> dict[str, Any]:
    """The probe's facts for the table and the JSON (the bench's full report is beside it)."""
    arms = {}
    for name, arm in report["arms"].items():
        arms[name] = {
            "before_sr": arm["first_sr"],  # iteration 1: rolled out by the initial policy
            "after_sr": arm["final_sr"],  # mean of the last FINAL_WINDOW iterations
            "after_sr_se": arm["final_sr_se"],
            "sr": arm["sr"],
            "iterations": arm["iterations"],
            "clean_shutdown": arm["clean_shutdown"],
        }
    diff = report.get("grpo_minus_placebo")
    learned = bool(
        diff is not None and diff["final_sr"] >= PROBE_MARGIN and diff["final_sr"] > 2 * diff["se"]
    )
    return {
        "iterations": report["config"]["iterations"],
        "chance_sr": report["chance_sr"],
        "final_window": report["final_window"],
        "arms": arms,
        "grpo_minus_placebo": diff,
        "learned": learned,
        "plot": None if plot is None else str(plot),
        "root": report["root"],
    }


def plot_probe(report: dict, path: str | Path) -> Path:
    """The probe's learning curve: success per iteration of each arm, with chance; a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    path = Path(path)
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    style = {"grpo": ("GRPO", "tab:blue"), "placebo": ("placebo (advantages permuted)", "tab:gray")}
    for name, arm in report["arms"].items():
        label, colour = style.get(name, (name, None))
        its = list(range(1, len(arm["sr"]) + 1))
        ys = [float("nan") if y is None else y for y in arm["sr"]]
        ax.plot(its, ys, label=label, color=colour, marker="o", ms=4, lw=1.8)
    ax.axhline(report["chance_sr"], color="tab:red", lw=1, ls="--", label="chance")
    ax.set_ylim(-0.03, 1.03)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
    ax.set_xlabel("iteration (one policy update each)")
    rollouts = report["config"]["batch_seeds"] * report["config"]["group_size"]
    ax.set_ylabel(f"probe success rate ({rollouts} rollouts per iteration)")
    ax.set_title("navrl quickstart probe: GRPO against a placebo, from a random policy")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _probe(run: Path, iterations: int, stages: _Stages) -> dict[str, Any] | None:
    """The probe stage; its summary (None with ``iterations`` 0)."""
    from rl_service.app.bench.learn import run_small

    if iterations == 0:
        return None
    root, report_path = run / "probe", run / "probe" / "report.json"
    kept = report_path.is_file()
    say = f"probe: GRPO against a placebo, {iterations} iterations each, side by side"
    with stages.run("probe", root, kept=kept, say=say) as row:
        if kept:
            report = json.loads(report_path.read_text())
        else:
            report = run_small(root, iterations=iterations)
            report_path.write_text(json.dumps(report, indent=2))
        plot = plot_probe(report, run / "probe.png")
        row["produced"] = (
            f"GRPO and placebo arms, {report['config']['iterations']} iterations of "
            f"{report['config']['batch_seeds']} x {report['config']['group_size']} rollouts each"
        )
    return _probe_summary(report, plot)


def run_quickstart(
    config_path: str | Path | None = None,
    overrides=(),
    eval_episodes: int = 30,
    probe_iterations: int | None = None,
) -> dict:
    """Run every stage and the probe; returns the summary (:func:`format_table` shows it).

    Without ``config_path`` the quickstart preset ``deploy/configs/quickstart.yaml`` is used.
    ``probe_iterations``: iterations of each probe arm (default
    :data:`rl_service.app.bench.learn.SMALL_ITERATIONS`; 0 leaves the probe out).
    """
    from learner.eval.poolbuild import build_from_checkpoint
    from learner.grpo.runstate import read_iteration
    from learner.grpo.trainer import noise_scale
    from learner.sft.collect import collect_parallel
    from learner.sft.dagger import run_sft
    from learner.sft.data import ExpertDataset
    from learner.sft.tokenizer_fit import fit_tokenizer
    from rl_service.app.bench.learn import SMALL_ITERATIONS
    from rl_service.app.fleet.launch import run_learner
    from rl_service.app.status import plot_run, read_metrics
    from rl_service.policy import checkpoint_exists
    from rl_service.policy.meta import checkpoint_target

    t_start = time.perf_counter()
    if probe_iterations is None:
        probe_iterations = SMALL_ITERATIONS
    if probe_iterations < 0:
        raise ValueError(f"probe_iterations: expected >= 0 (0: no probe), got {probe_iterations}")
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
    stages = _Stages()
    kept = any(data.glob("shard_*.safetensors"))
    with stages.run("collect", f"{data}/", kept, "collecting expert data") as row:
        if not kept:
            collect_parallel(cfg, data, workers=3)  # one per family, cores // 3 threads each
            ds = ExpertDataset.load(data)
            row["produced"] = f"{len(ds.z)} expert samples, {len(ds.episodes)} episodes"
    kept = tok.is_file()
    with stages.run("tokenizer", tok, kept, "fitting the RVQ tokenizer") as row:
        if not kept:
            fit_tokenizer(ExpertDataset.load(data), cfg, tok)
            row["produced"] = f"RVQ, {cfg.rvq.levels} levels x {cfg.rvq.codebook_size} codes"
    kept = checkpoint_exists(sft)
    with stages.run("sft", sft, kept, "supervised fine-tuning") as row:
        if not kept:
            rounds = run_sft(cfg, data, tok, sft, workers=3)["rounds"]  # DAgger: a process/family
            last = rounds[-1]
            dagger = f", {len(rounds) - 1} DAgger rounds" if len(rounds) > 1 else ""
            row["produced"] = f"policy, {last['steps']} steps, loss {last['loss']:.2f}{dagger}"
    kept = pool.is_file()
    with stages.run("pool", pool, kept, "building the episode pool") as row:
        if not kept:
            built = build_from_checkpoint(cfg, sft, tok, pool, workers=3)
            bins = ", ".join(f"{n} {b}" for b, n in built["bins"].items())
            row["produced"] = f"{built['entries']} episodes ({bins})"
    kept = (run / "eval_sft" / "eval.json").is_file()
    say = "evaluating the SFT policy on val-unseen"
    with stages.run("eval sft", run / "eval_sft" / "eval.md", kept, say) as row:
        before = _eval(cfg, sft, tok, run / "eval_sft", eval_episodes)
        row["produced"] = _sr_text(before, eval_episodes)
    fleet = replace(cfg.fleet, sft_checkpoint=str(sft), tokenizer=str(tok), pool=str(pool))
    cfg = replace(cfg, fleet=fleet)
    cfg_path = run / "quickstart_resolved.yaml"
    cfg_path.write_text(f"# navrl up {cfg_path}\n" + dump_config(cfg))
    done, total = read_iteration(run), cfg.learner.iterations
    say = f"starting the fleet for {total} GRPO iterations"
    with stages.run("grpo", run / "metrics.jsonl", done >= total, say) as row:
        if done < total:
            shown = [done]

            def progress() -> None:
                shown[0] = _log_new_iterations(run, shown[0], total)

            run_learner(cfg, cfg_path, progress)
            progress()
        g = cfg.learner.grpo
        rows = read_metrics(run)
        reward = rows[-1].get("reward_mean", float("nan")) if rows else float("nan")
        row["produced"] = (
            f"{_count(len(rows), 'iteration')} of {g.batch_seeds} x {g.group_size} rollouts "
            f"over the fleet, last reward {reward:.3f}"
        )
    rl_ckpt = checkpoint_target(run / "policy_latest.safetensors", backend)
    kept = (run / "eval_rl" / "eval.json").is_file()
    say = "evaluating the RL policy on val-unseen"
    with stages.run("eval rl", run / "eval_rl" / "eval.md", kept, say) as row:
        after = _eval(cfg, rl_ckpt, tok, run / "eval_rl", eval_episodes)
        row["produced"] = _sr_text(after, eval_episodes)
    plots = plot_run(run)
    probe = _probe(run, probe_iterations, stages)
    noise = noise_scale(read_metrics(run))
    summary = {
        "run_dir": str(run),
        "config": str(config_path),
        "wall_s": time.perf_counter() - t_start,
        "stages": stages.rows,
        "grpo_iterations": len(rows),
        "before_sr": {t: before[t]["SR"] for t in family_names()},
        "after_sr": {t: after[t]["SR"] for t in family_names()},
        "before_mean_sr": before["mean_SR"],
        "after_mean_sr": after["mean_SR"],
        "eval_episodes": eval_episodes,
        "plots": [str(p) for p in plots],
        "probe": probe,
        # groups per update at which the policy gradient's signal equals its noise; far
        # above batch_seeds, updates are mostly noise (learner.grpo.trainer.GradientNoise)
        "gradient_noise": {**noise, "batch_seeds": cfg.learner.grpo.batch_seeds},
        "json": str(run / "quickstart.json"),
    }
    (run / "quickstart.json").write_text(json.dumps(summary, indent=2))
    return summary


def _duration(seconds: float | None) -> str:
    from rl_service.runtime.progress import format_duration

    return "kept" if seconds is None else format_duration(seconds)


def _columns(rows: list[list[str]]) -> list[str]:
    """Rows of cells as lines, each column padded to its widest cell."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]


def format_table(summary: dict) -> str:
    """The quickstart's closing table: stages, the probe's success, where the plots are."""
    run = summary["run_dir"]
    out = [f"navrl quickstart: {run} ({_duration(summary['wall_s'])})", ""]
    cells = [["stage", "time", "produced", "files"]]
    cells += [
        [r["stage"], _duration(r["seconds"]), r["produced"], r["files"]] for r in summary["stages"]
    ]
    out += _columns(cells)
    if summary["grpo_iterations"] < SMOKE_ITERATIONS:
        its = _count(summary["grpo_iterations"], "GRPO iteration")
        out += [
            "",
            f"The navigation run ({its}) checks that every stage and the fleet run; it is",
            "too short for its SR to move (~0 is expected on the tiny preset). The probe shows RL.",
        ]
    probe = summary.get("probe")
    if probe is not None:
        n, its = probe["final_window"], _count(probe["iterations"], "iteration")
        out += [
            "",
            f"probe success, {its} per arm (chance {probe['chance_sr']:.3f})",
        ]
        cells = [["arm", "before (iteration 1)", f"after (last {n} iterations, ± SE)"]]
        for name, arm in probe["arms"].items():
            before, after = arm["before_sr"], arm["after_sr"]
            cells.append(
                [
                    "GRPO" if name == "grpo" else name,
                    "-" if before is None else f"{before:.2f}",
                    "-" if after is None else f"{after:.2f} ± {arm['after_sr_se']:.2f}",
                ]
            )
        out += ["  " + line for line in _columns(cells)]
        diff = probe["grpo_minus_placebo"]
        if probe["learned"]:
            verdict = (
                f"RL works: GRPO ends {diff['final_sr']:+.2f} ± {diff['se']:.2f} above the "
                "placebo (same noise, no signal)."
            )
        elif diff is None:
            verdict = "no verdict: an arm had no episodes (see the probe's logs)."
        else:
            verdict = (
                f"not separated: GRPO - placebo = {diff['final_sr']:+.2f} ± {diff['se']:.2f} "
                f"(learning reads as >= {PROBE_MARGIN} and > 2 SE).\n  With the default "
                "iterations the loop has lost its signal; `navrl bench learn` is the longer "
                "check."
            )
        out += ["  " + verdict]
    plots = [Path(p).name for p in summary["plots"]]
    out += [""]
    if probe is not None and probe["plot"]:
        out += [f"learning curve: {probe['plot']} (probe success per iteration, both arms)"]
    if plots:
        out += [f"plots: {', '.join(plots)} in {run}/ (the navigation run)"]
    out += [f"json: {summary['json']} (or navrl quickstart --json)"]
    return "\n".join(out)

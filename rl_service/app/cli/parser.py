"""The ``navrl`` argument parser: every subcommand, its options and its handler.

``navrl --help`` lists the subcommands (:data:`DESCRIPTION`, :data:`EPILOG`) and ``navrl CMD
--help`` their options; every option carries a help string (tests/test_cli_help.py). The
handlers are in :mod:`.offline` (offline stages and one-process tools), :mod:`.fleet` (role
processes, ``up`` / ``down`` / ``status``) and :mod:`.bench`; the task-family choices come
from :func:`rl_service.families.family_names`. The option groups several subcommands share
are :mod:`.options`; ``navrl bench``'s many options are :mod:`.bench_options`.

Offers:
    build_parser, DESCRIPTION, EPILOG.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rl_service.app.cli import fleet, offline
from rl_service.app.cli.bench_options import add_bench
from rl_service.app.cli.checks import (
    SPLITS,
    non_negative,
    non_negative_int,
    positive_int,
    split_name,
    task_list,
)
from rl_service.app.cli.options import (
    add_config_args,
    add_endpoint_args,
    add_iterations_arg,
    add_set_arg,
)
from rl_service.families import family_names

__all__ = ["DESCRIPTION", "EPILOG", "build_parser"]

# What ``navrl --help`` says before and after the list of subcommands.
DESCRIPTION = "Online RL (GRPO) post-training of token-emitting navigation policies."
EPILOG = (
    "From expert data to a GRPO fleet (router, simulator workers, inference servers, learner). "
    "`navrl COMMAND --help` lists a command's options; `navrl quickstart` runs the whole "
    "pipeline on one machine; README.md shows every command in use."
)


def build_parser() -> argparse.ArgumentParser:
    """The ``navrl`` argument parser (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="navrl", description=DESCRIPTION, epilog=EPILOG)
    sub = parser.add_subparsers(dest="command", required=True, title="commands", metavar="COMMAND")

    p = sub.add_parser(
        "quickstart",
        help="the whole pipeline on one machine: data, tokenizer, SFT, pool, GRPO, eval",
    )
    p.add_argument(
        "--eval-episodes",
        type=positive_int,
        default=30,
        help="evaluation episodes per task family, before and after GRPO",
    )
    p.add_argument(
        "--probe-iterations",
        type=int,
        default=None,
        help="iterations of each arm of the closing GRPO-vs-placebo probe (default: 16; 0: no "
        "probe)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the summary as JSON instead of the table (it is always in "
        "<run_dir>/quickstart.json)",
    )
    add_config_args(p)
    p.set_defaults(func=offline._cmd_quickstart)

    p = sub.add_parser("config", help="show or check a config")
    p.add_argument(
        "action",
        choices=["show", "check"],
        help="show: every setting with its value, unit and doc; check: validate FILE",
    )
    p.add_argument(
        "file", nargs="?", type=Path, default=None, help="YAML config (default: built-in settings)"
    )
    add_set_arg(p, "learner.grpo.lr=2e-6")
    p.set_defaults(func=offline._cmd_config)

    add_bench(sub)

    tasks = list(family_names())
    p = sub.add_parser("render-episode", help="an oracle episode as a PNG sheet or a GIF")
    p.add_argument("--task", choices=tasks, required=True, help="task family")
    p.add_argument("--scene", required=True, help="scene id, e.g. house-val_unseen-0001")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--out", type=Path, required=True, help="output .png or .gif")
    p.set_defaults(func=offline._cmd_render_episode)

    p = sub.add_parser("oracle-eval", help="success rate of the oracle on its own tasks")
    p.add_argument("--task", choices=[*tasks, "all"], default="all", help="task family")
    p.add_argument(
        "--split", default="val_unseen", type=split_name, choices=SPLITS, help="scene split"
    )
    p.add_argument("--episodes", type=positive_int, default=100, help="per task family")
    p.add_argument(
        "--scenes", type=positive_int, default=25, help="scenes the episodes spread over"
    )
    p.set_defaults(func=offline._cmd_oracle_eval)

    p = sub.add_parser("collect", help="oracle episodes -> quality-controlled expert shards")
    p.add_argument("--out", type=Path, required=True, help="data directory (shards appended)")
    p.add_argument(
        "--tasks", default=",".join(tasks), type=task_list, help="comma-separated task families"
    )
    p.add_argument(
        "--episodes", type=positive_int, default=None, help="per task (default: learner.sft's)"
    )
    p.add_argument(
        "--seed", type=int, default=None, help="episode seed offset (default learner.sft.seed)"
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="task families collected in parallel processes",
    )
    p.add_argument("--policy", type=Path, help="DAgger: this checkpoint acts, the oracle labels")
    p.add_argument("--tokenizer", type=Path, help="the RVQ tokenizer of --policy")
    add_config_args(p)
    p.set_defaults(func=offline._cmd_collect)

    p = sub.add_parser("fit-tokenizer", help="fit the RVQ tokenizer on expert data")
    p.add_argument("--data", type=Path, required=True, help="data directory from navrl collect")
    p.add_argument("--out", type=Path, required=True, help="tokenizer file (.safetensors)")
    add_config_args(p)
    p.set_defaults(func=offline._cmd_fit_tokenizer)
    p = sub.add_parser("sft", help="supervised fine-tuning (+ DAgger rounds) of the policy")
    p.add_argument("--data", type=Path, required=True, help="expert shards (navrl collect)")
    p.add_argument("--tokenizer", type=Path, required=True, help="RVQ tokenizer (fit-tokenizer)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint path (.safetensors)")
    p.add_argument("--force", action="store_true", help="retrain even if the checkpoint exists")
    p.add_argument(
        "--init", type=Path, help="start the DAgger rounds from this checkpoint (no first SFT)"
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="DAgger rollouts: task families in parallel",
    )
    p.add_argument(
        "--nproc",
        type=positive_int,
        default=None,
        help="data-parallel training ranks on this host (default learner.distributed.nproc)",
    )
    add_config_args(p)
    p.set_defaults(func=offline._cmd_sft)

    p = sub.add_parser(
        "stop-prior", help="rewrite an SFT checkpoint with learner.sft.stop_prior of its data"
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="SFT checkpoint")
    p.add_argument("--data", type=Path, required=True, help="the shards it was trained on")
    p.add_argument("--tokenizer", type=Path, required=True, help="its RVQ tokenizer")
    p.add_argument("--out", type=Path, required=True, help="checkpoint path (.safetensors)")
    add_config_args(p)
    p.set_defaults(func=offline._cmd_stop_prior)

    p = sub.add_parser("eval", help="run a policy on a split and tabulate the metrics")
    p.add_argument("--checkpoint", type=Path, help="policy checkpoint")
    p.add_argument("--tokenizer", type=Path, required=True, help="RVQ tokenizer of the policy")
    p.add_argument("--random", action="store_true", help="the uniform-random token baseline")
    p.add_argument(
        "--split", default="val_unseen", type=split_name, choices=SPLITS, help="scene split"
    )
    p.add_argument(
        "--tasks",
        default=",".join(tasks),
        type=task_list,
        help="comma-separated task families",
    )
    p.add_argument("--episodes", type=positive_int, default=50, help="episodes per task family")
    p.add_argument(
        "--scenes", type=positive_int, default=25, help="scenes the episodes spread over"
    )
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument(
        "--sample", action="store_true", help="sample the decision tokens instead of argmax"
    )
    p.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="sampler seed (with --sample): the first element of every decision's noise key",
    )
    p.add_argument(
        "--samples",
        type=positive_int,
        default=None,
        help="sampled rollouts per episode (with --sample; default 4; greedy: 1), a record "
        "each, paired across checkpoints by (family, episode, sample)",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="processes, one task family each (same records)",
    )
    add_config_args(p)
    p.set_defaults(func=offline._cmd_eval)

    p = sub.add_parser("router", help="a zenoh router (PyPI's zenoh has no zenohd)")
    add_endpoint_args(p, client=False, listen=True)
    p.set_defaults(func=fleet._cmd_router)

    p = sub.add_parser("sim-worker", help="a simulator worker process")
    p.add_argument("--id", required=True, help="worker id, unique in the fleet")
    p.add_argument(
        "--tokenizer", type=Path, required=True, help="RVQ tokenizer of the served policy"
    )
    add_endpoint_args(p)
    p.set_defaults(func=fleet._cmd_sim_worker)

    p = sub.add_parser("infer-server", help="an inference server process")
    p.add_argument("--id", required=True, help="server id, unique in the fleet")
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="policy served until the learner publishes"
    )
    p.add_argument(
        "--floor-file",
        type=Path,
        default=None,
        help="JSON file keeping the newest weights served, so a restarted server refuses "
        "older (replayed) weights (written after each swap; default: kept in memory)",
    )
    add_endpoint_args(p)
    p.set_defaults(func=fleet._cmd_infer_server)

    p = sub.add_parser("learner", help="the GRPO learner process")
    p.add_argument("--id", default="learner0", help="learner id")
    p.add_argument(
        "--run-dir",
        type=Path,
        required=True,
        help="run folder: metrics.jsonl, checkpoints, learner_state.json (a rerun resumes)",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="SFT checkpoint (reference)")
    p.add_argument("--pool", type=Path, required=True, help="episode pool (navrl pool)")
    add_iterations_arg(p)
    p.add_argument(
        "--nproc",
        type=positive_int,
        default=None,
        help="data-parallel learner ranks on this host (default learner.distributed.nproc)",
    )
    add_endpoint_args(p)
    p.set_defaults(func=fleet._cmd_learner)

    p = sub.add_parser("pool", help="build the difficulty-binned episode pool")
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="policy whose rollouts bin the candidates"
    )
    p.add_argument("--tokenizer", type=Path, required=True, help="its RVQ tokenizer")
    p.add_argument("--out", type=Path, required=True, help="pool file (.json)")
    p.add_argument(
        "--candidates",
        type=int,
        default=None,
        help="candidates over all families (default learner.pool.candidates)",
    )
    p.add_argument(
        "--k",
        type=positive_int,
        default=None,
        help="rollouts per candidate (default learner.pool.rollouts_per_candidate)",
    )
    p.add_argument(
        "--tasks",
        default=",".join(tasks),
        type=task_list,
        help="comma-separated families",
    )
    p.add_argument("--workers", type=positive_int, default=1, help="processes, one family each")
    p.add_argument(
        "--part-only",
        action="store_true",
        help="fill the families' resumable part files beside --out and stop (the per-family "
        "processes of --workers run this); a rerun without it writes --out",
    )
    add_config_args(p)
    p.set_defaults(func=offline._cmd_pool)

    p = sub.add_parser(
        "probe-grad",
        help="GRPO gradient signal and noise of a policy (and of loss variants), in one process",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="policy checkpoint")
    p.add_argument("--tokenizer", type=Path, required=True, help="its RVQ tokenizer")
    p.add_argument("--pool", type=Path, required=True, help="episode pool (navrl pool)")
    p.add_argument(
        "--iterations", type=int, default=8, help="iterations (one gradient sample each)"
    )
    p.add_argument("--bins", default="mixed", help="comma-separated pool bins to draw from")
    p.add_argument("--lr", type=float, default=0.0, help="0: measure without training")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--out", type=Path, default=None, help="write the full report here")
    p.add_argument("--fixed-seeds", action="store_true", help="one draw of seeds every iteration")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="'NAME KEY=VALUE ...'",
        help="a loss variant scored on the same rollouts, e.g. "
        "'l0 learner.grpo.token_weights=[0,1,0,0]' (repeatable; lr 0 only)",
    )
    add_config_args(p)
    p.set_defaults(func=offline._cmd_probe_grad)

    p = sub.add_parser(
        "trial", help="GRPO vs placebo vs SFT on the same held-out episodes (paired SEs)"
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="the SFT policy")
    p.add_argument("--tokenizer", type=Path, required=True, help="its RVQ tokenizer")
    p.add_argument("--pool", type=Path, required=True, help="the navrl pool both arms draw from")
    p.add_argument("--out", type=Path, required=True, help="trial folder (rerun to resume)")
    p.add_argument(
        "--episodes", type=positive_int, default=200, help="val-unseen episodes per family"
    )
    p.add_argument("--samples", type=positive_int, default=4, help="sampled rollouts per episode")
    p.add_argument("--scenes", type=positive_int, default=25, help="val-unseen scenes in rotation")
    p.add_argument("--workers", type=positive_int, default=3, help="evaluation processes")
    p.add_argument(
        "--train-seeds",
        type=positive_int,
        default=3,
        help="training runs per trained arm, training seeds 0..N-1 (default: 3; a larger N "
        "adds runs to a finished trial)",
    )
    add_config_args(p)
    p.set_defaults(func=offline._cmd_trial)

    p = sub.add_parser("up", help="start a fleet under supervisord from a config")
    p.add_argument(
        "config_file",
        type=Path,
        metavar="CONFIG",
        help="fleet config, e.g. deploy/configs/fleet_tiny.yaml",
    )
    add_iterations_arg(p)
    add_set_arg(p, "learner.iterations=3")
    p.add_argument(
        "--launcher",
        choices=("supervisord", "ray"),
        default=None,
        help="start the programs under supervisord or as actors on a Ray cluster (default "
        "fleet.launcher; ray needs the [ray] extra)",
    )
    p.set_defaults(func=fleet._cmd_up)

    p = sub.add_parser("down", help="stop the fleet of a run folder")
    p.add_argument(
        "run", type=Path, metavar="RUN", help="the fleet's run folder (fleet.run_dir) or its config"
    )
    p.set_defaults(func=fleet._cmd_down)

    p = sub.add_parser("status", help="live fleet / learner table from the status topic")
    p.add_argument("--follow", action="store_true", help="keep refreshing")
    p.add_argument(
        "--seconds", type=non_negative, default=3.0, help="listen this long (no --follow)"
    )
    add_endpoint_args(p)
    p.set_defaults(func=fleet._cmd_status)

    p = sub.add_parser("plot", help="reward / success / KL / grad_snr curves of a run as PNG")
    p.add_argument("run", type=Path, metavar="RUN", help="run folder with metrics.jsonl")
    p.set_defaults(func=offline._cmd_plot)
    return parser

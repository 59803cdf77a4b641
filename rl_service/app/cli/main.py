"""The ``navrl`` command line: argument parsing only; each subcommand calls a typed entry point.

``navrl --help`` lists the subcommands (:data:`DESCRIPTION`, :data:`EPILOG`) and ``navrl CMD
--help`` their options; every option carries a help string (tests/test_cli_help.py). What
is checked before a command starts (argument types, input files, the router) is in
:mod:`rl_service.app.cli.checks`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from rl_service.app.cli.checks import (
    NEEDS_ROUTER,
    ROUTER_WAIT_S,
    SPLITS,
    SUPERVISED_ROUTER_WAIT_S,
    check_args,
    endpoint_arg,
    non_negative,
    positive_int,
    router_wait_s,
    split_name,
    task_list,
    wait_for_router,
)
from rl_service.config import ConfigError, describe_config, load_config

# What ``navrl --help`` says before and after the list of subcommands.
DESCRIPTION = "Online RL (GRPO) post-training of token-emitting navigation policies."
EPILOG = (
    "From expert data to a GRPO fleet (router, simulator workers, inference servers, learner). "
    "`navrl COMMAND --help` lists a command's options; `navrl quickstart` runs the whole "
    "pipeline on one machine; README.md shows every command in use."
)


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="YAML config (default: built-in)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set rvq.beam_width=32 (repeatable)",
    )


def _cmd_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.file, args.overrides)
    if args.action == "check":
        print(f"{args.file or '<defaults>'}: ok")
        return 0
    width = max(len(k) for k, *_ in describe_config(cfg))
    for key, value, unit, doc in describe_config(cfg):
        print(f"{key:<{width}}  {value!r:<22} {unit:<16} {doc}")
    return 0


def _emit(report: dict, args: argparse.Namespace) -> None:
    text = json.dumps(report, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if args.json or not args.out:
        print(text)


def _cmd_bench(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    if args.which == "rvq":
        from rl_service.app.bench import rvq

        _emit(rvq.run(cfg, train=args.train, test=args.test, seed=args.seed), args)
    elif args.which == "infer":
        from rl_service.app.bench import infer

        hf = tuple(args.hf) or (("config",) if cfg.policy.backend == "hf" else ())
        report = infer.run(
            cfg, dtype=args.dtype, hf_models=hf, max_row_s=args.max_row_s, server=args.server_path
        )
        _emit(report, args)
    elif args.which == "e2e":
        from rl_service.app.bench import e2e

        _emit(e2e.run(cfg, list(args.overrides)), args)
    elif args.which == "sim":
        from rl_service.app.bench import sim

        _emit(sim.run(episodes_per_scene=args.episodes), args)
    elif args.which == "learn":
        from rl_service.app.bench import learn

        _emit(
            learn.run(
                args.config, args.overrides, args.placebo, args.budget_s, args.root, args.seed
            ),
            args,
        )
    return 0


def _cmd_render_episode(args: argparse.Namespace) -> int:
    from sim_worker.visualize import render_episode

    print(json.dumps(render_episode(args.task, args.scene, args.seed, args.out), indent=2))
    return 0


def _cmd_oracle_eval(args: argparse.Namespace) -> int:
    from sim_worker.oracle_eval import evaluate_oracle

    tasks = ["vln", "objectnav", "tracking"] if args.task == "all" else [args.task]
    out = [evaluate_oracle(t, args.split, args.episodes, args.scenes) for t in tasks]
    print(json.dumps(out, indent=2))
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    from learner.sft.collect import collect_parallel
    from learner.sft.data import summarize

    cfg = load_config(args.config, args.overrides)
    seed = cfg.learner.sft.seed if args.seed is None else args.seed
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    policy = None if args.policy is None else (args.policy, args.tokenizer)
    out = collect_parallel(cfg, args.out, tasks, args.episodes, seed, args.workers, policy=policy)
    print(json.dumps(summarize(out), indent=2))
    return 0


def _cmd_fit_tokenizer(args: argparse.Namespace) -> int:
    from learner.sft.data import ExpertDataset
    from learner.sft.tokenizer_fit import fit_tokenizer, tokenizer_summary

    cfg = load_config(args.config, args.overrides)
    ds = ExpertDataset.load(args.data)
    tok = fit_tokenizer(ds, cfg, args.out)
    print(json.dumps({"out": str(args.out), **tokenizer_summary(ds, tok, cfg)}, indent=2))
    return 0


def _cmd_sft(args: argparse.Namespace) -> int:
    from learner.distributed import launch
    from learner.sft.dagger import run_sft
    from rl_service.policy import checkpoint_exists
    from rl_service.policy.store import checkpoint_target

    cfg = load_config(args.config, args.overrides)
    out = Path(args.out)  # policy.backend hf: the folder of that name without .safetensors
    if checkpoint_exists(checkpoint_target(out, cfg.policy.backend)) and not args.force:
        print(f"navrl: {out} exists; pass --force to retrain", file=sys.stderr)
        return 0
    with launch(_nproc(args, cfg), args.argv, cfg.learner.distributed, "sft") as ranks:
        summary = run_sft(
            cfg, args.data, args.tokenizer, out, init=args.init, workers=args.workers,
            ranks=ranks,
        )  # fmt: skip
    if ranks.leader:
        print(json.dumps(summary, indent=2))
    return 0


def _cmd_stop_prior(args: argparse.Namespace) -> int:
    from learner.sft.train import set_stop_prior

    cfg = load_config(args.config, args.overrides)
    result = set_stop_prior(cfg, args.checkpoint, args.data, args.tokenizer, args.out)
    print(json.dumps(result, indent=2))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from learner.eval.agent import PolicyAgent, RandomAgent
    from learner.eval.evaluate import run_families
    from learner.eval.tables import evaluate, write_report
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    cfg = load_config(args.config, args.overrides)
    tasks = args.tasks.split(",")
    greedy, temp = not args.sample, cfg.inference.temperature

    def make_agent():  # built only when the families run in this process
        tokenizer = RVQTokenizer.load(args.tokenizer)
        if args.random:
            from rl_service.tokens.vocab import Vocabulary

            return RandomAgent(tokenizer, Vocabulary.from_config(cfg.tokens))
        policy = load_any(args.checkpoint, cfg)  # navvlm file or HF folder, from what is there
        return PolicyAgent(
            policy, tokenizer, greedy, seed=args.seed, temperature=temp,
            greedy_l0=cfg.inference.greedy_l0,
        )  # fmt: skip

    if args.random:
        title = "uniform-random token policy"
    else:
        how = " (L0 by minimum Bayes risk)" if cfg.inference.greedy_l0 == "mbr" else ""
        title = str(args.checkpoint) + (
            how if greedy else f" (sampled at T {temp:g}, seed {args.seed})"
        )
    ckpt = None if args.random else args.checkpoint
    records = run_families(
        make_agent, cfg, args.tokenizer, ckpt, args.out, args.workers, tasks,
        args.split, args.episodes, args.scenes, args.sample, args.seed,
    )  # fmt: skip
    tables = evaluate(records)
    paths = write_report(tables, records, args.out, title)
    print(paths["markdown"].read_text())
    return 0


def _cmd_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from rl_service.net.transport import open_session

    cfg = load_config(args.config, args.overrides)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    listen = args.listen or list(cfg.transport.listen) or ["tcp/127.0.0.1:7447"]
    acl = cfg.transport.acl_common_names
    with open_session(
        cfg.transport, mode="router", listen=listen, connect=args.connect, acl_common_names=acl
    ):
        joined = f", connecting to {', '.join(args.connect)}" if args.connect else ""
        acl_on = f", access control for {', '.join(acl)}" if acl else ""
        print(
            f"navrl router listening on {', '.join(listen)}{joined}{acl_on} (pid {os.getpid()}, "
            f"namespace {cfg.transport.namespace})",
            file=sys.stderr,
            flush=True,
        )
        stop.wait()
    return 0


def _cmd_sim_worker(args: argparse.Namespace) -> int:
    from sim_worker.worker import WorkerArgs
    from sim_worker.worker import main as worker_main

    cfg = load_config(args.config, args.overrides)
    return worker_main(cfg, WorkerArgs(args.id, str(args.tokenizer), tuple(args.connect)))


def _cmd_infer_server(args: argparse.Namespace) -> int:
    from inference_server.server import ServerArgs
    from inference_server.server import main as server_main

    cfg = load_config(args.config, args.overrides)
    return server_main(cfg, ServerArgs(args.id, str(args.checkpoint), tuple(args.connect)))


def _nproc(args: argparse.Namespace, cfg) -> int:
    """Ranks of ``--nproc``, or ``learner.distributed.nproc`` without it."""
    return args.nproc if args.nproc is not None else cfg.learner.distributed.nproc


def _cmd_learner(args: argparse.Namespace) -> int:
    from learner.distributed import launch
    from learner.grpo.process import LearnerArgs
    from learner.grpo.process import main as learner_main

    cfg = load_config(args.config, args.overrides)
    with launch(_nproc(args, cfg), args.argv, cfg.learner.distributed, "learner") as ranks:
        return learner_main(
            cfg,
            LearnerArgs(
                args.id,
                str(args.run_dir),
                str(args.checkpoint),
                str(args.pool),
                tuple(args.connect),
                args.iterations,
            ),
            ranks=ranks,
        )


def _cmd_pool(args: argparse.Namespace) -> int:
    from learner.eval.poolbuild import build_from_checkpoint

    cfg = load_config(args.config, args.overrides)
    print(
        json.dumps(
            build_from_checkpoint(
                cfg,
                args.checkpoint,
                args.tokenizer,
                args.out,
                args.candidates,
                args.k,
                tuple(args.tasks.split(",")),
                workers=args.workers,
                part_only=args.part_only,
            ),
            indent=2,
        )
    )
    return 0


def _variants(specs: list[str]) -> dict[str, list[str]]:
    """``--variant "NAME KEY=VALUE ..."`` specs as ``{NAME: [KEY=VALUE, ...]}``."""
    out = {}
    for spec in specs:
        name, *sets = spec.split()
        bad = [s for s in sets if "=" not in s]
        if not sets or bad or name in out or name == "base":
            raise SystemExit(
                f"navrl probe-grad: --variant expects 'NAME KEY=VALUE ...' with a new name "
                f"(not 'base'), got {spec!r}"
            )
        out[name] = sets
    return out


def _cmd_probe_grad(args: argparse.Namespace) -> int:
    from rl_service.app.probe import probe_gradient

    cfg = load_config(args.config, args.overrides)
    report = probe_gradient(
        cfg,
        args.checkpoint,
        args.tokenizer,
        args.pool,
        args.iterations,
        tuple(args.bins.split(",")),
        args.lr,
        args.seed,
        fresh=not args.fixed_seeds,
        variants=_variants(args.variant),
    )
    text = json.dumps(report, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(json.dumps(report["summary"], indent=2) if args.out is not None else text)
    return 0


def _cmd_trial(args: argparse.Namespace) -> int:
    import signal

    from rl_service.app.trial import run_trial

    def stop(*_):  # SIGTERM as Ctrl-C: the running fleet is shut down on the way out
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    cfg = load_config(args.config, args.overrides)
    report = run_trial(
        cfg, args.checkpoint, args.tokenizer, args.pool, args.out, args.episodes,
        args.samples, args.workers, args.scenes,
    )  # fmt: skip
    print((args.out / "trial.md").read_text())
    return 0 if report["arms"] else 1


def _cmd_up(args: argparse.Namespace) -> int:
    from rl_service.app.fleet.launch import RESOLVED, RUN_ID_FILE, log_dir, up

    cfg = load_config(args.config_file, args.overrides)
    path = up(cfg, args.config_file, args.iterations)
    run = path.parent
    run_id = (run / RUN_ID_FILE).read_text().strip()
    print(
        f"fleet started: {', '.join(cfg.fleet.roles)} running (run {run_id}; logs in "
        f"{log_dir(run, run_id)}; status: navrl status --config {run / RESOLVED}; stop: "
        f"navrl down {cfg.fleet.run_dir})"
    )
    return 0


def _cmd_down(args: argparse.Namespace) -> int:
    from rl_service.app.fleet.launch import down

    run = args.run
    if run.is_file():  # the config given to up: its fleet.run_dir
        run = Path(load_config(run).fleet.run_dir)
    down(run)
    print(f"fleet of {run} stopped")
    return 0


def _cmd_status(args: argparse.Namespace) -> int:
    from rl_service.app.fleet.launch import fleet_report, fleet_transport
    from rl_service.app.status import follow

    cfg = load_config(args.config, args.overrides)
    report = fleet_report(cfg.fleet.run_dir)  # the supervised programs, before any router wait
    if report:
        print(report + "\n", flush=True)
    cfg = fleet_transport(cfg)  # the run id (and key) of the fleet navrl up started there
    connect = args.connect or cfg.transport.connect
    wait_for_router(connect, router_wait_s(args))
    return follow(cfg, tuple(connect), args.follow, args.seconds)


def _cmd_plot(args: argparse.Namespace) -> int:
    from rl_service.app.status import plot_run

    for path in plot_run(args.run):
        print(path)
    return 0


def _cmd_quickstart(args: argparse.Namespace) -> int:
    from rl_service.app.quickstart import run_quickstart

    print(json.dumps(run_quickstart(args.config, args.overrides, args.eval_episodes), indent=2))
    return 0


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
    _add_config_args(p)
    p.set_defaults(func=_cmd_quickstart)

    p = sub.add_parser("config", help="show or check a config")
    p.add_argument(
        "action",
        choices=["show", "check"],
        help="show: every setting with its value, unit and doc; check: validate FILE",
    )
    p.add_argument(
        "file", nargs="?", type=Path, default=None, help="YAML config (default: built-in settings)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set learner.grpo.lr=2e-6 (repeatable)",
    )
    p.set_defaults(func=_cmd_config)

    p = sub.add_parser("bench", help="performance benchmarks (JSON out)")
    p.add_argument(
        "which",
        choices=["rvq", "sim", "infer", "e2e", "learn"],
        help="rvq: tokenizer precision and speed; sim: decisions/s of one scene; infer: the "
        "policy's decisions/s; e2e: the fleet end to end; learn: GRPO vs placebo on a probe task",
    )
    p.add_argument("--json", action="store_true", help="print the JSON report to stdout")
    p.add_argument("--out", type=Path, default=None, help="also write the report here")
    p.add_argument("--train", type=positive_int, default=100_000, help="training chunks (rvq)")
    p.add_argument("--test", type=positive_int, default=10_000, help="held-out chunks (rvq)")
    p.add_argument("--seed", type=int, default=0, help="random seed (rvq, learn)")
    p.add_argument("--episodes", type=positive_int, default=4, help="episodes per scene (sim)")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default=None, help="(infer)")
    p.add_argument(
        "--hf",
        action="append",
        default=[],
        choices=["tiny", "2b-shape", "config"],
        help="(infer, repeatable) also time a Hugging Face model: tiny, 2b-shape (random "
        "weights of Qwen3-VL-2B's shape) or config (policy.hf.path; the default with "
        "--set policy.backend=hf)",
    )
    p.add_argument(
        "--max-row-s",
        type=float,
        default=120.0,
        help="(infer) skip an HF batch size predicted to take longer than this per step (s)",
    )
    p.add_argument(
        "--server-path",
        action="store_true",
        help="(infer) also time the HF models through the inference server's request handling",
    )
    p.add_argument("--placebo", action="store_true", help="the placebo arm alone (learn)")
    p.add_argument(
        "--budget-s", type=float, default=600.0, help="wall-clock budget of each arm (learn)"
    )
    p.add_argument("--root", type=Path, default=None, help="run folders (learn)")
    _add_config_args(p)
    p.set_defaults(func=_cmd_bench)

    tasks = ["vln", "objectnav", "tracking"]
    p = sub.add_parser("render-episode", help="an oracle episode as a PNG sheet or a GIF")
    p.add_argument("--task", choices=tasks, required=True, help="task family")
    p.add_argument("--scene", required=True, help="scene id, e.g. house-val_unseen-0001")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--out", type=Path, required=True, help="output .png or .gif")
    p.set_defaults(func=_cmd_render_episode)

    p = sub.add_parser("oracle-eval", help="success rate of the oracle on its own tasks")
    p.add_argument("--task", choices=[*tasks, "all"], default="all", help="task family")
    p.add_argument(
        "--split", default="val_unseen", type=split_name, choices=SPLITS, help="scene split"
    )
    p.add_argument("--episodes", type=positive_int, default=100, help="per task family")
    p.add_argument(
        "--scenes", type=positive_int, default=25, help="scenes the episodes spread over"
    )
    p.set_defaults(func=_cmd_oracle_eval)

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
    _add_config_args(p)
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser("fit-tokenizer", help="fit the RVQ tokenizer on expert data")
    p.add_argument("--data", type=Path, required=True, help="data directory from navrl collect")
    p.add_argument("--out", type=Path, required=True, help="tokenizer file (.safetensors)")
    _add_config_args(p)
    p.set_defaults(func=_cmd_fit_tokenizer)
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
    _add_config_args(p)
    p.set_defaults(func=_cmd_sft)

    p = sub.add_parser(
        "stop-prior", help="rewrite an SFT checkpoint with learner.sft.train.stop_prior of its data"
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="SFT checkpoint")
    p.add_argument("--data", type=Path, required=True, help="the shards it was trained on")
    p.add_argument("--tokenizer", type=Path, required=True, help="its RVQ tokenizer")
    p.add_argument("--out", type=Path, required=True, help="checkpoint path (.safetensors)")
    _add_config_args(p)
    p.set_defaults(func=_cmd_stop_prior)

    p = sub.add_parser("eval", help="run a policy on a split and tabulate the metrics")
    p.add_argument("--checkpoint", type=Path, help="policy checkpoint")
    p.add_argument("--tokenizer", type=Path, required=True, help="RVQ tokenizer of the policy")
    p.add_argument("--random", action="store_true", help="the uniform-random token baseline")
    p.add_argument(
        "--split", default="val_unseen", type=split_name, choices=SPLITS, help="scene split"
    )
    p.add_argument(
        "--tasks",
        default="vln,objectnav,tracking",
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
    p.add_argument("--seed", type=int, default=0, help="sampler seed (with --sample)")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="processes, one task family each (same records)",
    )
    _add_config_args(p)
    p.set_defaults(func=_cmd_eval)

    def endpoints(p: argparse.ArgumentParser, client: bool = True) -> None:
        p.add_argument(
            "--connect",
            action="append",
            default=[],
            type=endpoint_arg,
            metavar="ENDPOINT",
            help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
        )
        if client:
            p.add_argument(
                "--router-wait",
                type=non_negative,
                default=None,
                metavar="S",
                help=f"seconds to wait for the router before giving up (default "
                f"{ROUTER_WAIT_S:g}; {SUPERVISED_ROUTER_WAIT_S:g} under supervisord)",
            )
        _add_config_args(p)

    p = sub.add_parser("router", help="a zenoh router (PyPI's zenoh has no zenohd)")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        type=endpoint_arg,
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default transport.listen, else "
        "tcp/127.0.0.1:7447)",
    )
    endpoints(p, client=False)
    p.set_defaults(func=_cmd_router)

    p = sub.add_parser("sim-worker", help="a simulator worker process")
    p.add_argument("--id", required=True, help="worker id, unique in the fleet")
    p.add_argument(
        "--tokenizer", type=Path, required=True, help="RVQ tokenizer of the served policy"
    )
    endpoints(p)
    p.set_defaults(func=_cmd_sim_worker)

    p = sub.add_parser("infer-server", help="an inference server process")
    p.add_argument("--id", required=True, help="server id, unique in the fleet")
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="policy served until the learner publishes"
    )
    endpoints(p)
    p.set_defaults(func=_cmd_infer_server)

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
    p.add_argument(
        "--iterations", type=int, default=None, help="GRPO iterations (default learner.iterations)"
    )
    p.add_argument(
        "--nproc",
        type=positive_int,
        default=None,
        help="data-parallel learner ranks on this host (default learner.distributed.nproc)",
    )
    endpoints(p)
    p.set_defaults(func=_cmd_learner)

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
        default="vln,objectnav,tracking",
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
    _add_config_args(p)
    p.set_defaults(func=_cmd_pool)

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
    _add_config_args(p)
    p.set_defaults(func=_cmd_probe_grad)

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
    _add_config_args(p)
    p.set_defaults(func=_cmd_trial)

    p = sub.add_parser("up", help="start a fleet under supervisord from a config")
    p.add_argument(
        "config_file",
        type=Path,
        metavar="CONFIG",
        help="fleet config, e.g. deploy/configs/fleet_tiny.yaml",
    )
    p.add_argument(
        "--iterations", type=int, default=None, help="GRPO iterations (default learner.iterations)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set learner.iterations=3 (repeatable)",
    )
    p.set_defaults(func=_cmd_up)

    p = sub.add_parser("down", help="stop the fleet of a run folder")
    p.add_argument(
        "run", type=Path, metavar="RUN", help="the fleet's run folder (fleet.run_dir) or its config"
    )
    p.set_defaults(func=_cmd_down)

    p = sub.add_parser("status", help="live fleet / learner table from the status topic")
    p.add_argument("--follow", action="store_true", help="keep refreshing")
    p.add_argument(
        "--seconds", type=non_negative, default=3.0, help="listen this long (no --follow)"
    )
    endpoints(p)
    p.set_defaults(func=_cmd_status)

    p = sub.add_parser("plot", help="reward / success / KL / grad_snr curves of a run as PNG")
    p.add_argument("run", type=Path, metavar="RUN", help="run folder with metrics.jsonl")
    p.set_defaults(func=_cmd_plot)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``navrl``; returns the exit status (2 for a bad config or argument)."""
    from rl_service.app.fleet.launch import FleetError
    from rl_service.runtime.parallel import WorkerFailed

    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what the ranks of --nproc run
    try:
        check_args(args)
        if args.command in NEEDS_ROUTER:
            cfg = load_config(args.config, args.overrides)
            wait_for_router(args.connect or cfg.transport.connect, router_wait_s(args))
        return args.func(args)
    except (ConfigError, FileNotFoundError, ValueError, WorkerFailed, FleetError) as exc:
        print(f"navrl: error: {exc}", file=sys.stderr)
        return 2
    except ConnectionError as exc:  # no router (before or while opening a session)
        print(f"navrl {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"navrl {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        zenoh = sys.modules.get("zenoh")
        if zenoh is None or not isinstance(exc, zenoh.ZError):
            raise
        # zenoh's message ends with the Rust source location: keep what it says, not where
        text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc))
        print(f"navrl {args.command}: error: zenoh: {text}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""Handlers of the offline stages and one-process tools of ``navrl``.

``config``, ``render-episode``, ``oracle-eval``, ``collect``, ``fit-tokenizer``, ``sft``,
``stop-prior``, ``eval``, ``pool``, ``probe-grad``, ``trial``, ``quickstart`` and ``plot``:
each handler loads the config and calls one typed entry point (the stages' own modules
under ``learner/``, ``sim_worker/`` and :mod:`rl_service.app`). Per-family processes
(``--workers``) and data-parallel ranks (``--nproc``) are started by those entry points.

Offers:
    the ``_cmd_*`` handler of each command above; nproc (the ranks of ``--nproc``),
    path_or_none (a path as a function spec argument).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rl_service.config import describe_config, load_config
from rl_service.families import family_names


def nproc(args: argparse.Namespace, cfg) -> int:
    """Ranks of ``--nproc``, or ``learner.distributed.nproc`` without it."""
    return args.nproc if args.nproc is not None else cfg.learner.distributed.nproc


def path_or_none(path: Path | None) -> str | None:
    """A path argument as a function spec's argument (None stays None)."""
    return None if path is None else str(path)


def _cmd_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.file, args.overrides)
    if args.action == "check":
        print(f"{args.file or '<defaults>'}: ok")
        return 0
    width = max(len(k) for k, *_ in describe_config(cfg))
    for key, value, unit, doc in describe_config(cfg):
        print(f"{key:<{width}}  {value!r:<22} {unit:<16} {doc}")
    return 0


def _cmd_render_episode(args: argparse.Namespace) -> int:
    from sim_worker.visualize import render_episode

    print(json.dumps(render_episode(args.task, args.scene, args.seed, args.out), indent=2))
    return 0


def _cmd_oracle_eval(args: argparse.Namespace) -> int:
    from sim_worker.oracle_eval import evaluate_oracle

    tasks = list(family_names()) if args.task == "all" else [args.task]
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
    from learner.entrypoints import sft_ranks
    from rl_service.policy import checkpoint_exists
    from rl_service.policy.meta import checkpoint_target

    cfg = load_config(args.config, args.overrides)
    out = Path(args.out)  # policy.backend hf: the folder of that name without .safetensors
    if checkpoint_exists(checkpoint_target(out, cfg.policy.backend)) and not args.force:
        print(f"navrl: {out} exists; pass --force to retrain", file=sys.stderr)
        return 0
    summary = sft_ranks(
        path_or_none(args.config), list(args.overrides), str(args.data),
        str(args.tokenizer), str(out), path_or_none(args.init), args.workers, nproc(args, cfg),
    )  # fmt: skip
    if summary is not None:  # rank 0's
        print(json.dumps(summary, indent=2))
    return 0


def _cmd_stop_prior(args: argparse.Namespace) -> int:
    from learner.sft.train import set_stop_prior

    cfg = load_config(args.config, args.overrides)
    result = set_stop_prior(cfg, args.checkpoint, args.data, args.tokenizer, args.out)
    print(json.dumps(result, indent=2))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from learner.entrypoints import eval_agent, eval_title
    from learner.eval.evaluate import SAMPLES_PER_EPISODE, run_families
    from learner.eval.tables import evaluate, write_report

    cfg = load_config(args.config, args.overrides)
    tasks = args.tasks.split(",")
    ckpt = None if args.random else args.checkpoint
    if args.samples is not None and args.samples > 1 and not args.sample:
        raise SystemExit(
            f"navrl eval: --samples {args.samples} needs --sample (greedy decoding gives the "
            "same rollout every time: one per episode)"
        )
    samples = args.samples or (SAMPLES_PER_EPISODE if args.sample else 1)

    def make_agent():  # built only when the families run in this process
        return eval_agent(cfg, args.tokenizer, ckpt, args.sample, args.seed)

    records = run_families(
        make_agent, cfg, args.tokenizer, ckpt, args.out, args.workers, tasks,
        args.split, args.episodes, args.scenes, args.sample, args.seed, samples,
    )  # fmt: skip
    tables = evaluate(records)
    title = eval_title(cfg, ckpt, args.sample, args.seed, samples)
    paths = write_report(tables, records, args.out, title, _eval_settings(cfg, args, samples))
    print(paths["markdown"].read_text())
    return 0


def _eval_settings(cfg, args: argparse.Namespace, samples: int) -> dict:
    """How ``navrl eval`` scored: decoding, samples, seed, temperature, camera (in eval.json)."""
    return {
        "decoding": "sample" if args.sample and not args.random else "greedy",
        "samples": samples,
        "seed": args.seed,
        "temperature": cfg.inference.temperature,
        "greedy_l0": cfg.inference.greedy_l0,
        "randomize_camera": cfg.sim.randomize_camera,
        "split": args.split,
        "episodes": args.episodes,
        "scenes": args.scenes,
    }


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
        args.samples, args.workers, args.scenes, args.train_seeds,
    )  # fmt: skip
    print((args.out / "trial.md").read_text())
    return 0 if report["per_seed"] else 1


def _cmd_plot(args: argparse.Namespace) -> int:
    from rl_service.app.status import plot_run

    for path in plot_run(args.run):
        print(path)
    return 0


def _cmd_quickstart(args: argparse.Namespace) -> int:
    from rl_service.app.quickstart import format_table, run_quickstart

    summary = run_quickstart(args.config, args.overrides, args.eval_episodes, args.probe_iterations)
    print(json.dumps(summary, indent=2) if args.json else format_table(summary))
    return 0

"""``navrl bench learn``: a known-answer check of the whole GRPO loop, against a placebo.

The probe task (:mod:`sim_worker.probe_sim`): every decision's frame shows a bright
rectangle on the left or the right; a decision is correct when its chunk turns toward it,
and 3 correct decisions in a row are a success. A policy that ignores the frame succeeds at
most 12.5% of the time (chance). From a randomly initialised policy and an RVQ tokenizer
fitted on synthetic unicycle chunks, the bench runs GRPO over the real fleet: a router,
``fleet.num_sim_workers`` simulator workers (``sim.simulator: probe``), an inference server
and the learner, each its own ``navrl`` process on a free loopback port under its own zenoh
namespace. The pool holds probe episodes only, all in the ``mixed`` bin. Then the same run
again with ``learner.grpo.placebo: true``: the learner permutes the advantages at random
within each group (the same noise and KL drift, no signal). GRPO should lift success from
chance to 90% or more; the placebo should stay within 15 points of chance.

An arm stops after ``learner.iterations`` iterations or when its learner has run
``budget_s`` seconds (it gets SIGINT and exits after writing what it finished); the placebo
arm runs as many iterations as the GRPO arm did. Every process is stopped with SIGINT at
the end of an arm, also on an error or Ctrl-C, and its exit status is in the report.

The defaults (:data:`BENCH_SETTINGS`): the tiny preset, 8 seeds x 8 rollouts per update,
lr 3e-3 (in one process, 3 seeds, 25 iterations on an earlier, smaller cue: lr 1e-3 ended
at 0.2-0.55, 3e-3 at 0.5-0.9; 1e-2 got there sooner, then swung between 0.5 and 1), 16
codes per RVQ level (half of the L0 codes turn left; with 256 one seed was at ~0.75 after
100 iterations, against ~0.98 with 16), 150 iterations. Every process runs one torch
thread (``OMP_NUM_THREADS=1`` unless set).

Settings: the bench's own defaults (:data:`BENCH_SETTINGS`) apply over ``--config`` and
under ``--set``. The report has, per arm, the success rate and mean reward of every
iteration (``sr/probe`` of ``metrics.jsonl``), the training time at each iteration, the
final success (mean of the last :data:`FINAL_WINDOW` iterations, with its binomial standard
error), the first iteration at which the running mean of :data:`FINAL_WINDOW` iterations
reached the target, the wall times and the exit statuses; and the chance level, the
difference of the arms' final success with its standard error, and the config used.

The small run (:func:`run_small`, :data:`SMALL_SETTINGS`): what ``navrl quickstart`` shows
in its last stage, both arms side by side for :data:`SMALL_ITERATIONS` iterations at a
higher learning rate with one simulator worker each (the settings of
``tests/test_bench_learn.py``).

Offers:
    run, run_small, BENCH_SETTINGS, SMALL_SETTINGS, SMALL_ITERATIONS, FINAL_WINDOW, TARGET_SR,
    PLACEBO_BAND.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from rl_service.app.bench.cpu import CpuMeter
from rl_service.app.bench.learn_summary import FINAL_WINDOW, PLACEBO_BAND, TARGET_SR, summary
from rl_service.app.bench.learn_summary import read_rows as _read_rows
from rl_service.app.bench.staleness import arm_names, arm_settings, seeds_table, staleness_table
from rl_service.config import NavrlConfig, dump_config, load_config
from rl_service.net.signing import KEY_FILE, load_learner_key

__all__ = [
    "BENCH_SETTINGS",
    "FINAL_WINDOW",
    "PLACEBO_BAND",
    "SMALL_ITERATIONS",
    "SMALL_SETTINGS",
    "TARGET_SR",
    "run",
    "run_small",
]

BENCH_SETTINGS = (
    "sim.simulator=probe",
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "learner.grpo.lr=3.0e-3",
    "learner.grpo.batch_seeds=8",
    "learner.grpo.group_size=8",
    "learner.iterations=150",
    "learner.checkpoint_every=50",
    # Episodes of 1-3 decisions end fast: the worker does not report the episodes that end
    # on a job's last step as finished, so their frame caches wait out this timeout on the
    # server, and at 120 s (the default) the cache was full after ~90 iterations
    "inference.cache_timeout_s=10",
    "fleet.num_sim_workers=2",
    "fleet.num_infer_servers=1",
)
"""The bench's defaults, applied over ``--config`` and under ``--set``."""

SMALL_SETTINGS = ("learner.grpo.lr=1.0e-2", "fleet.num_sim_workers=1")
"""The small run's settings over :data:`BENCH_SETTINGS`: lr 1e-2 leaves chance sooner than
3e-3 (and swings later, past the small run's end); one worker per arm, the arms side by side."""

SMALL_ITERATIONS = 16
"""Iterations of the small run: see :func:`run_small` for the measurement behind it."""

POOL_SCENES = 64  # probe scenes in the pool (B of them are drawn per iteration)
POOL_SEEDS = 16  # episode seeds per scene


def _log(msg: str) -> None:
    print(f"[bench learn] {msg}", file=sys.stderr, flush=True)


def _assets(cfg: NavrlConfig, d: Path, seed: int) -> dict[str, Any]:
    """Tokenizer, randomly initialised policy and probe pool in ``d``; returns their facts."""
    import torch

    from learner.grpo.pool import PoolEntry, save_pool
    from rl_service.policy import NavVLM, TorchPolicy, save_policy
    from rl_service.tokens.motion import synthetic_chunks
    from rl_service.tokens.rvq import RVQTokenizer
    from rl_service.tokens.vocab import Vocabulary
    from sim_worker.probe_sim import TASK, probe_scene_hash

    s, r = cfg.sim, cfg.rvq
    if s.image_width != s.image_height:
        raise ValueError(
            f"sim.image_width / image_height: the built-in policy takes square frames, got "
            f"{s.image_width} x {s.image_height}"
        )
    d.mkdir(parents=True, exist_ok=True)
    z = synthetic_chunks(max(4000, 16 * r.codebook_size), seed=seed, horizon=r.horizon, dt=r.dt)
    tok = RVQTokenizer.fit(
        z, levels=r.levels, codebook_size=r.codebook_size, seed=seed, iters=5, refine_rounds=0
    )
    tok.save(d / "rvq.safetensors")
    heading = tok.decode_waypoints(np.arange(r.codebook_size)[:, None])[:, -1, 2]  # [K] rad
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(seed)
    model = NavVLM.from_preset(cfg.policy.preset, vocab.size, image=s.image_width)
    policy = TorchPolicy(model, vocab, cfg.history, cfg.policy.max_instruction_bytes)
    save_policy(policy, d / "policy.safetensors", tok.codebook_hash)
    scenes = [f"probe-train-{i:04d}" for i in range(POOL_SCENES)]
    entries = [
        PoolEntry(TASK, sc, probe_scene_hash(sc), seed * 100_000 + i * POOL_SEEDS + k, 1, 2)
        for i, sc in enumerate(scenes)
        for k in range(POOL_SEEDS)
    ]  # all "mixed" (1 of 2 solved): the bins are not what this bench measures
    save_pool(entries, d / "pool.json")
    return {
        "tokenizer": str(d / "rvq.safetensors"),
        "policy": str(d / "policy.safetensors"),
        "pool": str(d / "pool.json"),
        "pool_entries": len(entries),
        "l0_codes_left": int((heading > 0).sum()),
        "l0_codes_right": int((heading < 0).sum()),
    }


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """Within: SIGTERM raises KeyboardInterrupt (as Ctrl-C), so the fleet is still stopped."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(*_) -> None:
        raise KeyboardInterrupt("SIGTERM")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_arm(
    cfg_path: Path,
    cfg: NavrlConfig,
    run: Path,
    assets: dict[str, Any],
    budget_s: float,
    arm: str,
    progress: bool,
    abort: threading.Event | None = None,
) -> dict[str, Any]:
    """Start the fleet of one arm, wait for its learner, stop everything; the arm's report.

    ``abort`` (set by the caller on Ctrl-C) stops the arm at its next check, within a second.
    """
    from rl_service.app.fleet.local import LocalFleet
    from rl_service.app.fleet.programs import (
        infer_server_argv,
        learner_argv,
        router_argv,
        sim_worker_argv,
    )
    from rl_service.net.transport import free_port

    env = {
        **os.environ,
        cfg.transport.shared_key_env: secrets.token_hex(32),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PYTHONUNBUFFERED": "1",
        # one thread per process: torch's default of one per core, in every process of the
        # fleet on a small machine, made the same update 20-50x slower (measured, 2 cores)
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
    }
    ep = f"tcp/127.0.0.1:{free_port()}"
    # the learner's key pair in its run folder (as `navrl up` makes it); the others get the
    # public key, so only the learner's weights and jobs are acted on
    run.mkdir(parents=True, exist_ok=True)
    pub = [f"transport.learner_public_key={load_learner_key(run / KEY_FILE).public_hex}"]
    fleet = LocalFleet(run, env)
    meter = CpuMeter()  # CPU seconds of the learner, workers, server and router
    total = cfg.learner.iterations
    t0 = time.perf_counter()
    stopped_by = "iterations"
    rows: list[dict] = []
    try:
        fleet.spawn_router(router_argv(ep, config=cfg_path))
        for i in range(cfg.fleet.num_infer_servers):
            name = f"infer{i}"
            fleet.spawn(name, infer_server_argv(name, assets["policy"], ep, cfg_path, pub))
        for i in range(cfg.fleet.num_sim_workers):
            name = f"worker{i}"
            fleet.spawn(name, sim_worker_argv(name, assets["tokenizer"], ep, cfg_path, pub))
        argv = learner_argv(
            run, assets["policy"], assets["pool"], ep, cfg_path, pub, iterations=total
        )
        learner = fleet.spawn("learner", argv)
        t_learner = time.perf_counter()
        shown = 0
        while True:
            try:
                learner.wait(timeout=1.0)  # the learner exits when done (or on SIGINT)
                break
            except subprocess.TimeoutExpired:
                pass
            rows = _read_rows(run / "metrics.jsonl")
            meter.tick({n: p.pid for n, p in fleet.procs.items()}, len(rows), time.perf_counter())
            if progress:
                for row in rows[shown:]:
                    _log(
                        f"{arm} iteration {row['iteration']}/{total}: sr "
                        f"{row.get('sr', float('nan')):.3f}, reward "
                        f"{row.get('reward_mean', float('nan')):.3f} "
                        f"({time.perf_counter() - t_learner:.0f} s)"
                    )
            shown = len(rows)
            if fleet.dead():
                name = fleet.dead()[0]
                raise RuntimeError(f"{name} exited during the {arm} arm:\n{fleet.tail(name)}")
            if abort is not None and abort.is_set():
                raise RuntimeError(f"the {arm} arm was aborted")
            elapsed = time.perf_counter() - t_learner
            if elapsed > budget_s and stopped_by != "budget":
                stopped_by = "budget"
                learner.send_signal(signal.SIGINT)  # it stops within its iteration
            elif elapsed > budget_s + 60:
                raise RuntimeError(f"the {arm} learner still runs 60 s after SIGINT")
        train_s = time.perf_counter() - t_learner
        if learner.returncode != 0:
            raise RuntimeError(
                f"the {arm} learner exited with {learner.returncode}:\n{fleet.tail('learner')}"
            )
    finally:
        fleet.stop()
    rows = _read_rows(run / "metrics.jsonl")
    report = {
        **summary(rows),
        "stopped_by": stopped_by,
        "train_s": train_s,
        "wall_s": time.perf_counter() - t0,
        "exit_codes": fleet.exit_codes,
        "clean_shutdown": all(c == 0 for c in fleet.exit_codes.values()),
        "cpu": meter.window(),
        "run_dir": str(run),
    }
    (run / "arm.json").write_text(json.dumps(report, indent=1) + "\n")  # kept if the run ends
    return report


def _arm_config(
    config_path, settings: list[str], root: Path, arm: str, iterations: int
) -> tuple[Path, NavrlConfig, Path]:
    """The config of one arm, written to ``<root>/<arm>/config.yaml`` for its processes."""
    run_dir = root / arm
    run_dir.mkdir(parents=True, exist_ok=True)
    namespace = f"benchlearn{os.getpid()}{arm}{secrets.token_hex(3)}"  # fleets never meet
    cfg = load_config(
        config_path,
        [
            *settings,
            *arm_settings(arm),  # placebo, eta and training seed by the arm's name
            f"learner.iterations={iterations}",
            f"transport.namespace={namespace}",
        ],
    )
    cfg_path = run_dir / "config.yaml"
    cfg_path.write_text(
        f"# navrl bench learn ({arm} arm; written by the bench)\n" + dump_config(cfg)
    )
    return cfg_path, cfg, run_dir


def _run_arms(
    config_path, settings, root, names, assets, budget_s, iterations, progress, parallel
) -> dict[str, dict[str, Any]]:
    """Run the arms one after the other (or side by side); their reports by name."""
    if parallel:  # side by side: each arm runs learner.iterations and shares the machine
        from concurrent.futures import ThreadPoolExecutor

        abort = threading.Event()
        with ThreadPoolExecutor(len(names)) as pool:
            futures = {}
            for arm in names:
                paths = _arm_config(config_path, settings, root, arm, iterations)
                if progress:
                    _log(f"{arm} arm: {iterations} iterations or {budget_s:.0f} s, in {paths[2]}")
                futures[arm] = pool.submit(_run_arm, *paths, assets, budget_s, arm, progress, abort)
            try:
                return {arm: f.result() for arm, f in futures.items()}
            except BaseException:  # Ctrl-C, SIGTERM or one arm failed: stop the other too
                abort.set()
                raise
    arms = {}
    for arm in names:
        grpo = arms.get(arm.replace("placebo", "grpo", 1))  # a placebo's GRPO arm, run before
        n = max(1, grpo["iterations"]) if grpo else iterations  # as many iterations as it ran
        paths = _arm_config(config_path, settings, root, arm, n)
        if progress:
            _log(f"{arm} arm: {n} iterations or {budget_s:.0f} s, in {paths[2]}")
        arms[arm] = _run_arm(*paths, assets, budget_s, arm, progress)
    return arms


def run(
    config_path: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    placebo_only: bool = False,
    budget_s: float = 600.0,
    root: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
    parallel: bool = False,
    max_staleness: tuple[int, ...] | None = None,
    seeds: int | None = None,
    placebo_seeds: int | None = None,
) -> dict[str, Any]:
    """Run the GRPO arm and the placebo arm (or the placebo alone); returns the report.

    Args:
        config_path: A YAML config (``--config``); :data:`BENCH_SETTINGS` apply over it.
        overrides: ``KEY=VALUE`` settings over both (``--set``).
        placebo_only: Run the placebo arm alone (``learner.iterations`` iterations).
        budget_s: Wall-clock budget of each arm's learner (s).
        root: Folder of the assets and the arms' run folders (default
            ``runs/bench/learn-<date>-<time>``).
        seed: Seed of the tokenizer fit, the policy initialisation and the pool's seeds.
        progress: One line per iteration on stderr.
        parallel: Run the two arms side by side (each ``learner.iterations`` iterations; the
            tests do, to halve their wall time). Default: GRPO, then the placebo for as many
            iterations as GRPO ran, each arm alone on the machine.
        max_staleness: ``learner.max_staleness`` values (``--max-staleness 0,1,2``): a GRPO
            arm and a placebo arm for each (``grpo-eta1``, ``placebo-eta1``, ...), each
            pair as above, one pair after the other; the report's ``staleness`` compares
            them with the first value (:func:`rl_service.app.bench.staleness.staleness_table`).
        seeds: Training seeds (``--seeds N``, ``learner.seed`` 0..N-1; the assets keep
            ``seed``): every eta's pair once per seed, the etas' order rotated from seed to
            seed (:func:`~rl_service.app.bench.staleness.arm_names`); the report's ``seeds``
            has per eta the means and SEs over the seeds and the ratios to the first eta
            paired by seed (:func:`~rl_service.app.bench.staleness.seeds_table`).
        placebo_seeds: With ``seeds``: the placebo arms of the first this many seeds only.

    Raises:
        ValueError: A bad setting, or ``sim.simulator`` set to another simulator.
        RuntimeError: A process of the fleet failed (the message has its log's end).
    """
    import torch

    from sim_worker.probe_sim import CHANCE, DECISIONS

    settings = [*BENCH_SETTINGS, *overrides]
    base = load_config(config_path, settings)
    if base.sim.simulator != "probe":
        raise ValueError(
            f"sim.simulator: navrl bench learn runs 'probe', got {base.sim.simulator!r}"
        )
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    root = Path(root) if root is not None else Path("runs") / "bench" / f"learn-{stamp}"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the fit took 4 s instead of 0.05 s beside a busy core
    try:
        assets = _assets(base, root / "assets", seed)
    finally:
        torch.set_num_threads(threads)
    names = ("placebo",) if placebo_only else ("grpo", "placebo")
    if seeds and not max_staleness:
        max_staleness = (base.learner.max_staleness,)
    if max_staleness:
        names = arm_names(names, max_staleness, seeds, placebo_seeds)
    with _sigterm_as_interrupt():
        arms = _run_arms(
            config_path, settings, root, names, assets, budget_s, base.learner.iterations,
            progress, parallel,
        )  # fmt: skip
    g = base.learner.grpo
    report: dict[str, Any] = {
        "bench": "learn",
        "task": "probe",
        "decisions_per_success": DECISIONS,
        "chance_sr": CHANCE,
        "target_sr": TARGET_SR,
        "placebo_band": PLACEBO_BAND,
        "final_window": FINAL_WINDOW,
        "arms": arms,
        "config": {
            "lr": g.lr,
            "kl_beta": g.kl_beta,
            "batch_seeds": g.batch_seeds,
            "group_size": g.group_size,
            "epochs": g.epochs,
            "clip_eps": g.clip_eps,
            "token_weights": list(g.token_weights),
            "temperature": base.inference.temperature,
            "prefix_len": base.inference.prefix_len,
            "iterations": base.learner.iterations,
            "budget_s": budget_s,
            "policy_preset": base.policy.preset,
            "image_px": base.sim.image_width,
            "codebook_size": base.rvq.codebook_size,
            "sim_workers": base.fleet.num_sim_workers,
            "seed": seed,
            "training_seeds": seeds,
            "arms_in_parallel": parallel,
            "settings": settings,
            "config_file": str(config_path) if config_path else None,
        },
        "assets": assets,
        "root": str(root),
        "machine": {"cpus": os.cpu_count(), "load_avg_1m_at_end": os.getloadavg()[0]},
    }
    if max_staleness:
        tag = f"-eta{max_staleness[0]}" + ("-s0" if seeds else "")  # the pair compared below
        if seeds:
            report["seeds"] = seeds_table(arms, max_staleness, seeds)
        else:
            report["staleness"] = staleness_table(arms, max_staleness)
        arms = {a: arms[f"{a}{tag}"] for a in ("grpo", "placebo") if f"{a}{tag}" in arms}
    a, b = arms.get("grpo"), arms.get("placebo", {"final_sr": None})  # none: --placebo-seeds 0
    if a is not None and a["final_sr"] is not None and b["final_sr"] is not None:
        report["grpo_minus_placebo"] = {
            "final_sr": a["final_sr"] - b["final_sr"],
            "se": float(np.hypot(a["final_sr_se"], b["final_sr_se"])),
        }
    if a is not None:
        report["grpo_reached_target"] = a["reached_target"] is not None
    p = b["final_sr"]
    report["placebo_within_band"] = p is not None and bool(abs(p - CHANCE) <= PLACEBO_BAND)
    return report


def run_small(
    root: str | Path,
    iterations: int = SMALL_ITERATIONS,
    seed: int = 0,
    progress: bool = True,
    budget_s: float = 300.0,
) -> dict[str, Any]:
    """The small GRPO-vs-placebo run: both arms side by side; returns :func:`run`'s report.

    Why 16 iterations (:data:`SMALL_ITERATIONS`): three runs of 20 (seeds 0, 1, 2, this
    function's settings, the shared 2-core machine under load) left chance after 5, 7 and
    10 iterations. The final success (mean of the last 5 iterations) of GRPO minus the
    placebo's, after 10 / 12 / 14 / 16 iterations: seed 0 +0.46 / +0.64 / +0.78 / +0.76,
    seed 1 +0.23 / +0.45 / +0.55 / +0.67, seed 2 +0.08 / +0.16 / +0.28 / +0.48 (a standard
    error of about 0.03). At 16 every seed clears the quickstart's margin of 0.2 by more
    than twice it; at 12 the slowest seed did not clear it. Each arm's learner took 3-5 s
    an iteration there (the arms side by side); a run of 20 took 88-124 s in all.

    Args:
        root: Folder of the assets and the two arms' run folders.
        iterations: Iterations of each arm.
        seed: As :func:`run`'s.
        progress: One line per iteration and arm on stderr.
        budget_s: Wall-clock budget of each arm's learner (s).
    """
    settings = [*SMALL_SETTINGS, f"learner.iterations={iterations}"]
    return run(
        None, settings, root=root, budget_s=budget_s, seed=seed, progress=progress, parallel=True
    )

"""``navrl learner``: online GRPO over the fleet, with checkpoints a restart resumes from.

Per iteration: draw B pool entries with pairwise-distinct scenes, send one job (G rollouts)
per seed to the worker that owns its scene hash, wait until every group member is back
(re-dispatching the jobs of workers that vanish, time out or report a failure, ignoring
duplicates; a job that keeps failing is dropped with its group, and a seed dropped after a
reported failure is quarantined: never drawn again, also after a restart), run one GRPO
update, publish the new weights (signed chunks), append the metrics to
``metrics.jsonl``, publish them on the status topic, and checkpoint (policy safetensors,
optimiser state safetensors, a JSON state with iteration, version, RNG and pool path).

Offers:
    main, LearnerArgs.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from learner.dispatcher import Dispatcher
from learner.pool import bin_counts, group_jobs, load_pool, sample_seeds
from learner.trainer import GRPOTrainer, iteration_metrics
from rl_service.config import NavrlConfig
from rl_service.keys import ROLE_LEARNER, ROLE_SIM_WORKER, Keys
from rl_service.messages import (
    JobFailure,
    MessageError,
    RolloutResult,
    StatusRecord,
    decode,
    split_weights,
)
from rl_service.policy import codebook_hash, load_policy, save_policy
from rl_service.transport import open_session, put_message

__all__ = ["LearnerArgs", "main"]


@dataclass(frozen=True)
class LearnerArgs:
    """Process arguments."""

    learner_id: str
    run_dir: str
    sft_checkpoint: str
    pool: str
    connect: tuple[str, ...] = ()
    iterations: int | None = None


def _kind(sample) -> str:
    """``"PUT"`` for a liveliness token that appeared, ``"DELETE"`` for one that vanished."""
    import zenoh

    return "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"


def _weights_payload(policy) -> bytes:
    from safetensors.torch import save

    return save({k: v.detach().contiguous() for k, v in policy.model.state_dict().items()})


def _save_state(
    run: Path,
    trainer: GRPOTrainer,
    iteration: int,
    version: int,
    rng: np.random.Generator,
    pool_path: str,
    quarantined: list[str],
) -> None:
    from safetensors.torch import save_file

    save_policy(trainer.policy, run / "policy_latest.safetensors")
    opt = {}
    for i, p in enumerate(trainer.policy.model.parameters()):
        st = trainer.opt.state.get(p, {})
        for k in ("exp_avg", "exp_avg_sq"):
            if k in st:
                opt[f"{i}.{k}"] = st[k].contiguous()
        if "step" in st:
            opt[f"{i}.step"] = torch.as_tensor(st["step"], dtype=torch.float32).reshape(1)
    save_file(opt, str(run / "optimizer.safetensors"))
    state = {
        "iteration": iteration,
        "policy_version": version,
        "pool": pool_path,
        "rng": rng.bit_generator.state,
        "quarantined": quarantined,
        "saved": time.time(),
    }
    tmp = run / "learner_state.json.tmp"
    tmp.write_text(json.dumps(state))
    tmp.replace(run / "learner_state.json")


def _load_optimizer(run: Path, trainer: GRPOTrainer) -> None:
    from safetensors.torch import load_file

    path = run / "optimizer.safetensors"
    if not path.is_file():
        return
    saved = load_file(str(path))
    for i, p in enumerate(trainer.policy.model.parameters()):
        if f"{i}.exp_avg" in saved:
            trainer.opt.state[p] = {
                "exp_avg": saved[f"{i}.exp_avg"],
                "exp_avg_sq": saved[f"{i}.exp_avg_sq"],
                "step": saved[f"{i}.step"][0].clone(),
            }


def _entry_key(entry) -> str:
    """A pool entry's (or job's) identity across restarts: ``task/scene_id/seed``."""
    return f"{entry.task}/{entry.scene_id}/{entry.seed}"


def _version_lag(got: list[RolloutResult], version: int) -> float:
    """Versions between the policy that was updated and the oldest one that acted."""
    if not got:
        return 0.0
    return float(version - 1 - min(int(r.policy_versions.min()) for r in got))


def _check_ratio(record: dict, epochs: int, it: int) -> None:
    """Warn when rollouts of the current policy do not score an importance ratio of 1.

    Then the fleet samples another distribution than the learner scores: an inference
    server at another ``inference.temperature``, or serving other weights.
    """
    ratio = record.get("ratio_mean")
    if epochs == 1 and record["version_lag"] == 0 and ratio is not None and abs(ratio - 1) > 0.05:
        print(
            f"navrl learner: iteration {it}: mean importance ratio {ratio:.3f} on rollouts of "
            "the current policy (expected 1): do the inference servers run the learner's "
            "inference.temperature and weights?",
            file=sys.stderr,
            flush=True,
        )


def _report_dropped(disp: Dispatcher, it: int, quarantined: list[str]) -> list[str]:
    """Warn about the jobs the dispatcher gave up on; quarantine seeds that failed for good."""
    out = []
    for d in disp.dropped.values():
        key = _entry_key(d.job)
        out.append(f"{key}: {d.reason}"[:1000])
        note = ""
        if d.reported and key not in quarantined:
            quarantined.append(key)
            note = " (quarantined: not drawn again)"
        print(
            f"navrl learner: iteration {it}: dropped job {d.job.job_id} ({key}) after "
            f"{d.reason}{note}",
            file=sys.stderr,
            flush=True,
        )
    return out


def main(cfg: NavrlConfig, args: LearnerArgs, stop: threading.Event | None = None) -> int:
    """Run GRPO iterations; resumes from ``run_dir`` if a state file is there."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    key = os.environ.get(cfg.transport.shared_key_env, "").encode()
    if not key:
        raise RuntimeError(
            f"environment variable {cfg.transport.shared_key_env} (fleet HMAC key) "
            "is not set: weights cannot be signed"
        )
    run = Path(args.run_dir)
    run.mkdir(parents=True, exist_ok=True)
    state_path = run / "learner_state.json"
    g = cfg.learner.grpo
    rng = np.random.default_rng(cfg.learner.seed)
    start_it, version, pool_path = 0, 0, args.pool
    latest = args.sft_checkpoint
    quarantined: list[str] = []  # pool entries (_entry_key) whose job failed for good
    if state_path.is_file():  # resume
        state = json.loads(state_path.read_text())
        start_it, version, pool_path = state["iteration"], state["policy_version"], state["pool"]
        rng.bit_generator.state = state["rng"]
        quarantined = list(state.get("quarantined", []))
        latest = str(run / "policy_latest.safetensors")
    pool = load_pool(pool_path)
    policy, reference = load_policy(latest), load_policy(args.sft_checkpoint)
    codebook = codebook_hash(reference)
    policy.policy_version = version
    trainer = GRPOTrainer(
        policy, reference, g, cfg.learner.seed + start_it, cfg.inference.temperature
    )
    if state_path.is_file():
        _load_optimizer(run, trainer)
    total = args.iterations if args.iterations is not None else cfg.learner.iterations
    keys = Keys(cfg.transport.namespace)
    events: queue.Queue = queue.Queue()
    results: queue.Queue = queue.Queue()  # (message class, payload) from the fleet
    connect = args.connect or cfg.transport.connect
    metrics_file = run / "metrics.jsonl"
    with open_session(cfg.transport, mode="client", connect=connect, listen=[]) as session:
        session.liveliness().declare_subscriber(
            keys.alive_all(ROLE_SIM_WORKER),
            lambda s: events.put((_kind(s), keys.parse_alive(str(s.key_expr))[1])),
            history=True,
        )
        for topic, cls in ((keys.results(), RolloutResult), (keys.failures(), JobFailure)):
            session.declare_subscriber(
                topic, lambda s, cls=cls: results.put((cls, bytes(s.payload.to_bytes())))
            )
        token = session.liveliness().declare_token(keys.alive(ROLE_LEARNER, args.learner_id))
        live: set[str] = set()

        def publish_weights() -> None:
            for chunk in split_weights(_weights_payload(policy), version, key):
                put_message(session, keys.weights(), chunk)

        publish_weights()
        it = start_it
        while it < total and not stop.is_set():
            t_start = time.perf_counter()
            drawable = [e for e in pool if _entry_key(e) not in quarantined]
            entries = sample_seeds(
                drawable,
                g.batch_seeds,
                {
                    "mixed": cfg.learner.pool.share_mixed,
                    "always": cfg.learner.pool.share_always,
                    "never": cfg.learner.pool.share_never,
                },
                rng,
            )
            jobs = group_jobs(entries, it, cfg, version, codebook)
            disp = Dispatcher(cfg.learner.job_timeout_s, max_attempts=cfg.learner.max_job_attempts)
            pending = list(disp.submit(jobs))
            got: list[RolloutResult] = []
            while disp.outstanding and not stop.is_set():
                while True:  # membership first, so assignments go to live workers
                    try:
                        kind, wid = events.get_nowait()
                    except queue.Empty:
                        break
                    if kind == "PUT":
                        live.add(wid)
                    else:  # at once: a worker restarted under its id has lost its queue
                        live.discard(wid)
                        pending += disp.worker_lost(wid)
                if live - disp.workers:  # all newcomers at once: waiting jobs meet their owner
                    pending += disp.worker_joined(*sorted(live - disp.workers))
                for a in [a for a in pending if a.worker]:
                    put_message(session, keys.jobs(a.worker), a.job)
                pending = [a for a in pending if not a.worker]
                try:
                    cls, data = results.get(timeout=0.2)
                    msg = decode(data, cls)
                    if msg.iteration != it:
                        pass  # a late message of an earlier iteration
                    elif isinstance(msg, JobFailure):
                        pending += disp.on_failure(msg)
                    elif disp.on_result(msg):
                        got.append(msg)
                except queue.Empty:
                    pass
                except MessageError:
                    pass  # a malformed message is dropped; its job times out and runs again
                pending += disp.check_timeouts()
            if stop.is_set():
                break
            rollout_s = time.perf_counter() - t_start
            dropped = _report_dropped(disp, it, quarantined)
            got = [r for r in got if r.job_id not in disp.dropped]  # no partial groups
            if got:
                stats = trainer.update(got)
                version += 1
                policy.policy_version = version
                publish_weights()
            else:  # every job of the iteration failed: nothing to learn from
                stats = {}
            it += 1
            record = {
                "iteration": it,
                "policy_version": version,
                "rollout_s": rollout_s,
                "update_s": time.perf_counter() - t_start - rollout_s,
                "episodes": len(got),
                "redispatches": disp.redispatches,
                "duplicates": disp.duplicates,
                "job_failures": disp.failures,
                "dropped_jobs": len(dropped),
                "quarantined": len(quarantined),
                "version_lag": _version_lag(got, version),
                **(iteration_metrics(got) if got else {}),
                **stats,
                **{f"pool/{b}": float(n) for b, n in bin_counts(pool).items()},
                **({"dropped": dropped} if dropped else {}),
            }
            _check_ratio(record, g.epochs, it)
            with metrics_file.open("a") as f:
                f.write(json.dumps(record) + "\n")
            if it % cfg.learner.checkpoint_every == 0 or it == total:  # saved before announced
                _save_state(run, trainer, it, version, rng, pool_path, quarantined)
            put_message(
                session,
                keys.status(ROLE_LEARNER, args.learner_id),
                StatusRecord(
                    role=ROLE_LEARNER,
                    process_id=args.learner_id,
                    seq=it,
                    time=time.time(),
                    metrics={k: v for k, v in record.items() if isinstance(v, int | float)},
                ),
            )
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):  # shutting down already: a late
                signal.signal(sig, signal.SIG_IGN)  # stop request must not kill the exit
        token.undeclare()
    return 0

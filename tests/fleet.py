"""The tests' one fleet harness: tiny assets, real fleet processes, and their status topic.

Offers the tiny settings (:data:`TINY`, :data:`SETS`, :data:`FAULT_SETS`; the short chaos
run's :data:`SHORT_CHAOS`), the fleet key
:data:`KEY`, the tiny-asset builders (:func:`tiny_tokenizer`, :func:`tiny_policy`,
:func:`tiny_sft`, :func:`tiny_trainer`, :func:`write_pool`, :func:`make_assets`), and the
fleet of real processes over zenoh on loopback: :func:`start_router`, :func:`spawn`,
:class:`StatusWatch` (a client session on ``navrl/status/**``), :class:`Tap` (one on any
key, e.g. a worker's jobs) and :class:`Fleet` (router,
inference server, workers and learner, stopped with SIGINT). ``tests/conftest.py`` builds its
asset fixtures from here; test modules import this module, never each other.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from rl_service.app.fleet.programs import (
    infer_server_argv,
    learner_argv,
    router_argv,
    sim_worker_argv,
)
from rl_service.config import load_config
from rl_service.net.transport import free_port
from tests.fakes import learner_sets

KEY = "test-fleet-key"
TINY = [  # the tiny policy, tokenizer and episode
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "sim.max_steps=6",
    "rewards.vln.t0=6",
    "learner.grpo.group_size=2",
    "learner.grpo.batch_seeds=2",
]
SETS = [  # a tiny fleet: one iteration is B x G = 2 x 2 episodes of 6 steps
    *TINY,
    "learner.grpo.decisions_per_episode=4",
    "inference.max_wait_ms=2",
    "learner.checkpoint_every=1",
    *learner_sets(),  # the learner's key pair: only it signs weights and jobs
]
FAULT_SETS = [  # the fault suites' short timeouts on top
    *SETS,
    "transport.announce_every_s=0.25",
    "transport.member_timeout_s=3",
    "learner.job_timeout_s=60",
    "learner.infra_backoff_s=0.5",
    "learner.infra_backoff_max_s=2",
    "learner.republish_every_s=1",
    "inference.request_timeout_s=4",
]
SCENES = ["apartment-train-0000", "house-train-0000", "commercial-train-0000"]
SHORT_CHAOS = dict(  # the default suite's one bench fleet: chaos faults, the soak's samples
    duration_s=20.0,
    seed=49,  # infer0 stopped at the first publish after 4.1 s for 2.3 s; worker0 killed at 9.2 s
    gap_s=(4.0, 6.0),
    quiet_s=7.0,
    per_host=1,  # routers A and B, worker0 on A, worker1 on B
    servers=1,  # infer0 on A: six processes, two of them (infer0, the learner) import torch
    sample_every_s=2.0,
    slow_swap_s=1.0,  # infer0 serves the old weights 1 s after each publish before it swaps
)


# --- tiny assets ---------------------------------------------------------------------------


def scene_hash(scene_id: str) -> str:
    """The pool's 16-hex-digit hash of a scene id."""
    return hashlib.sha256(scene_id.encode()).hexdigest()[:16]


def tiny_tokenizer(path: Path, chunks: int = 1000, seed: int = 0, refine_rounds: int = 0):
    """A 16-code RVQ tokenizer fitted on ``chunks`` synthetic motion chunks, saved to ``path``."""
    from rl_service.tokens.motion import synthetic_chunks
    from rl_service.tokens.rvq import RVQTokenizer

    tok = RVQTokenizer.fit(
        synthetic_chunks(chunks, seed=seed), codebook_size=16, iters=2, refine_rounds=refine_rounds
    )
    tok.save(path)
    return tok


def tiny_policy(cfg=None, seed: int = 0):
    """A randomly initialised tiny NavVLM policy (``torch.manual_seed(seed)``) of ``cfg``."""
    import torch

    from rl_service.policy import NavVLM, TorchPolicy
    from rl_service.tokens.vocab import Vocabulary

    cfg = cfg or load_config(None, TINY)
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(seed)
    return TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)


def tiny_sft(path: Path, codebook_hash: str, cfg=None) -> None:
    """A random tiny SFT checkpoint at ``path``, bound to the tokenizer of ``codebook_hash``."""
    from rl_service.policy import save_policy

    save_policy(tiny_policy(cfg), path, codebook_hash)


def tiny_trainer(seed: int = 0):
    """A tiny policy and an AdamW that took one step (so it has state): a checkpointable pair."""
    from types import SimpleNamespace

    import torch

    policy = tiny_policy(load_config(None, []), seed)
    opt = torch.optim.AdamW(policy.model.parameters(), lr=1e-3)
    loss = sum(p.square().sum() for p in policy.model.parameters())
    loss.backward()
    opt.step()
    return SimpleNamespace(policy=policy, opt=opt)


def write_pool(path: Path, scenes: Sequence[str] = SCENES, seeds: Sequence[int] | None = None):
    """An objectnav pool: seed ``7 + i`` for the i-th scene, or every one of ``seeds`` for each."""
    from learner.grpo.pool import PoolEntry, save_pool

    if seeds is None:
        keyed = [(s, 7 + i) for i, s in enumerate(scenes)]
    else:
        keyed = [(s, k) for s in scenes for k in seeds]
    entries = [PoolEntry("objectnav", s, scene_hash(s), k, 1, 2) for s, k in keyed]
    save_pool(entries, path)
    return entries


def make_assets(d: Path) -> Path:
    """The fleet's files in ``d``, and ``d``.

    ``rvq.safetensors``, ``sft.safetensors`` (a random tiny policy bound to that tokenizer),
    ``pool.json`` (one seed per scene of :data:`SCENES`), and for the input checks another
    tokenizer ``other_rvq.safetensors`` and a ``one_scene_pool.json``.
    """
    tok = tiny_tokenizer(d / "rvq.safetensors")
    tiny_sft(d / "sft.safetensors", tok.codebook_hash)
    write_pool(d / "pool.json")
    other = tiny_tokenizer(d / "other_rvq.safetensors", 400, seed=1)
    assert other.codebook_hash != tok.codebook_hash
    write_pool(d / "one_scene_pool.json", SCENES[:1])
    return d


# --- the fleet -----------------------------------------------------------------------------


def fleet_env(key: str = KEY) -> dict[str, str]:
    """The environment of a fleet process: the key, EGL rendering, unbuffered output."""
    return {**os.environ, "NAVRL_FLEET_KEY": key, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}


def start_router(ep: str, env: dict, log, sets: Sequence[str] = SETS) -> subprocess.Popen:
    """Start a router and block until it says it listens (its first line, written to ``log``)."""
    p = subprocess.Popen(
        router_argv(ep, sets=list(sets)),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    line = p.stdout.readline()
    assert "listening" in line, line
    log.write(line)
    return p


def spawn(argv: list[str], env: dict, log) -> subprocess.Popen:
    """A fleet process with stdout and stderr to ``log``."""
    return subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT)


def stop_all(procs: dict[str, subprocess.Popen], timeout: float = 20) -> dict[str, int | str]:
    """SIGINT to every process still running; their exit codes ("killed" after ``timeout``)."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes: dict[str, int | str] = {}
    for name, p in procs.items():
        try:
            codes[name] = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = "killed"
    return codes


class Tap:
    """The test's own zenoh client session on one key expression, as a fleet insider.

    Every sample that opens under the fleet key (and ``run_id``, default: the transport
    namespace of ``sets``) goes to a queue; :meth:`wait` decodes them as ``message`` (a class
    of :mod:`rl_service.net.messages`) until one matches, skipping what does not decode (an
    insider's sealed garbage). For a test that waits on what the fleet sends (a job put to a
    worker, a result), not on a status period. ``session`` and ``auth`` are there for a test
    that sends as an insider.
    """

    def __init__(
        self,
        ep: str,
        keyexpr: str,
        message: type,
        key: str = KEY,
        sets: Sequence[str] = SETS,
        name: str = "status/test-tap",
        run_id: str | None = None,
    ) -> None:
        from rl_service.net.envelope import FleetAuth
        from rl_service.net.transport import open_session, subscribe

        self.message = message
        self.q: queue.Queue = queue.Queue()
        cfg = load_config(None, list(sets))
        self.auth = FleetAuth(key.encode(), run_id or cfg.transport.namespace, name)
        self.session = open_session(cfg.transport, mode="client", connect=[ep], listen=[])
        self.sub = subscribe(self.session, keyexpr, self.auth, self.q.put)

    def decoded(self, timeout: float):
        """``(key, message)`` of each sample that decodes, until ``timeout`` seconds pass."""
        from rl_service.net.messages import MessageError, decode

        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                opened = self.q.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            try:
                yield opened.key_expr, decode(opened.body, self.message)
            except MessageError:
                continue

    def wait(self, pred: Callable, timeout: float) -> tuple[str, object]:
        """``(key, message)`` of the first one for which ``pred(key, message)`` holds.

        Raises:
            TimeoutError: None matched within ``timeout`` seconds.
        """
        for key_expr, msg in self.decoded(timeout):
            if pred(key_expr, msg):
                return key_expr, msg
        raise TimeoutError(f"no matching {self.message.__name__} within {timeout:g} s")

    def close(self) -> None:
        self.session.close()


class StatusWatch(Tap):
    """A :class:`Tap` on the status topic: wait for a matching record.

    ``latest`` holds the metrics of the last record seen per process id.
    """

    def __init__(
        self,
        ep: str,
        key: str = KEY,
        sets: Sequence[str] = SETS,
        name: str = "status/test",
        run_id: str | None = None,
    ) -> None:
        from rl_service.net.messages import StatusRecord

        self.latest: dict[str, dict] = {}
        super().__init__(ep, "navrl/status/**", StatusRecord, key, sets, name, run_id)

    def wait(self, pred: Callable, timeout: float):
        """The first status record for which ``pred(record)`` holds (TimeoutError after)."""
        for _, rec in self.decoded(timeout):
            self.latest[rec.process_id] = rec.metrics
            if pred(rec):
                return rec
        raise TimeoutError(f"no matching status record; latest: {self.latest}")


class Fleet:
    """Router + inference server ``s0`` + workers as real processes; stopped with SIGINT.

    Args:
        assets: The folder of :func:`make_assets`.
        tmp: Where each process's log goes (``<name>.log``).
        workers: The workers started at once (more with :meth:`worker`).
        extra_sets: Settings on top of ``sets``, for every process.
        tokenizers: A tokenizer path per worker id other than the assets' one.
        server: Start the inference server at once (else with :meth:`server`).
        sets: The fleet's settings.
        key: The fleet key.
        watch: Open a :class:`StatusWatch` (``self.watch``) before any process but the router.
        stop_timeout: Seconds each process has to exit after SIGINT in :meth:`stop`.
    """

    def __init__(
        self,
        assets: Path,
        tmp: Path,
        workers: Sequence[str] = ("w0", "w1"),
        extra_sets: Sequence[str] = (),
        tokenizers: dict[str, Path] | None = None,
        *,
        server: bool = True,
        sets: Sequence[str] = SETS,
        key: str = KEY,
        watch: bool = False,
        stop_timeout: float = 20,
    ) -> None:
        self.port = free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.tmp, self.assets = tmp, assets
        self.sets = [*sets, *extra_sets]
        self.env = fleet_env(key)
        self.stop_timeout = stop_timeout
        self.procs: dict[str, subprocess.Popen] = {}
        with open(self.tmp / "router.log", "a") as log:
            self.procs["router"] = start_router(self.ep, self.env, log, self.sets)
        self.watch = StatusWatch(self.ep, key, self.sets, "status/insider") if watch else None
        if server:
            self.server()
        for w in workers:
            self.worker(w, (tokenizers or {}).get(w))

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "a")  # noqa: SIM115 - the process's, left open
        self.procs[name] = spawn(argv, self.env, log)
        return self.procs[name]

    def server(self, sid: str = "s0") -> subprocess.Popen:
        ckpt = self.assets / "sft.safetensors"
        return self.start(sid, infer_server_argv(sid, ckpt, self.ep, sets=self.sets))

    def worker(self, wid: str, tokenizer: Path | None = None) -> subprocess.Popen:
        tok = tokenizer or self.assets / "rvq.safetensors"
        return self.start(wid, sim_worker_argv(wid, tok, self.ep, sets=self.sets))

    def learner(self, run: Path, iterations: int, pool=None, sets=()) -> subprocess.Popen:
        ckpt, pool = self.assets / "sft.safetensors", pool or self.assets / "pool.json"
        argv = learner_argv(
            run, ckpt, pool, self.ep, sets=[*self.sets, *sets], iterations=iterations
        )
        return self.start("learner", argv)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()[-3000:]

    def wait_status(self, pred: Callable[[str, dict], bool], timeout: float) -> dict:
        """The metrics of the first status record for which ``pred(pid, metrics)`` holds."""
        assert self.watch is not None, "Fleet(..., watch=True) watches the status topic"
        return self.watch.wait(lambda r: pred(r.process_id, r.metrics), timeout).metrics

    def stop(self) -> dict[str, int | str]:
        if self.watch is not None:
            self.watch.close()
        return stop_all(self.procs, self.stop_timeout)


def fault_fleet(assets: Path, tmp: Path, extra=()) -> Fleet:
    """The fault suites' fleet: a router and the insider's watch; the server and workers by hand."""
    return Fleet(assets, tmp, (), extra, server=False, sets=FAULT_SETS, watch=True, stop_timeout=30)


def run_checks(fleet: Fleet, run: Path, iterations: int) -> dict:
    """The suite's end state: every iteration once, nothing quarantined, own weights served."""
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(1, iterations + 1)), rows
    assert all(r["episodes"] == 4 for r in rows), rows  # B x G, every group complete
    state = json.loads((run / "learner_state.json").read_text())
    assert state["quarantined"] == [], state["quarantined"]
    epoch = json.loads((run / "epoch.json").read_text())
    want = (epoch["run_id"], epoch["epoch"], state["policy_version"])
    served = fleet.wait_status(
        lambda pid, m: pid == "s0" and (m["run_id"], m["epoch"], m["policy_version"]) == want, 60
    )
    return {"rows": rows, "state": state, "served": served}


def up_cfg(assets: Path, run: Path, *sets: str):
    """A tiny fleet's config for ``navrl up`` in ``run``, with ``assets``' inputs."""
    return load_config(
        None,
        [
            *TINY,
            f"fleet.run_dir={run}",
            f"fleet.router=tcp/127.0.0.1:{free_port()}",
            f"fleet.sft_checkpoint={assets / 'sft.safetensors'}",
            f"fleet.tokenizer={assets / 'rvq.safetensors'}",
            f"fleet.pool={assets / 'pool.json'}",
            *sets,
        ],
    )

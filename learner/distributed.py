"""Data-parallel learner ranks over ``torch.distributed``: launch, collectives, rollout hand-off.

``navrl learner --nproc N`` and ``navrl sft --nproc N`` run N ranks on one host. The process
that was started (by a person or by supervisord) is rank 0, the leader: it starts ranks
1..N-1 as child processes that run the same function with the same arguments (a function
spec of :mod:`learner.entrypoints`, run by :mod:`rl_service.runtime.child`; told their rank
by ``NAVRL_RANK``) and alone talks to the fleet, publishes weights, checkpoints and
writes metrics. Every rank holds the same policy and optimiser state. Per update each rank
scores its share of the groups (of an SFT batch: of its samples), the gradients are summed
over the ranks (:meth:`Ranks.all_reduce_grads`) and every rank takes the same optimiser
step, so the parameters stay identical (:meth:`Ranks.check_same` checks it after each step).

Call sequence (the GRPO learner; SFT is the same without the hand-off)::

    spec = FunctionSpec("learner.entrypoints.learner_ranks", kwargs)  # what ranks 1..N-1 run
    with launch(nproc, spec, cfg.learner.distributed, "learner") as ranks:  # N processes
        trainer = GRPOTrainer(..., ranks=ranks)   # every rank loads the same checkpoint
        if ranks.leader:
            for it in iterations:
                trainer.update(collect(it))      # hands the rollouts to the others first
        else:
            trainer.follow()                      # updates until the leader leaves the block
    # on rank 0, leaving the block stops the others and waits for them

The iteration's rollouts go from rank 0 to the others as the fleet's own msgpack messages
(:func:`pack_results`, never pickle) in a uint8 tensor: its length, then its bytes, on a
gloo group whose timeout is ``wait_timeout_s`` (the others wait there while rank 0 collects).

Rank 0 draws a secret per launch and gives it to its children in their environment
(readable by the same user only): a rank proves it when it joins, and every hand-off is
sealed under it (:mod:`learner.handoff`), so another local user's process that connects to
the rendezvous port neither joins as a rank nor feeds the ranks rollouts.
Gradients and statistics use ``learner.distributed.backend`` (NCCL on CUDA) with
``timeout_s``. A rank that dies fails the others at their next collective (gloo notices the
closed connection at once), a rank that hangs after ``timeout_s``; rank 0 watches its
subprocesses and stops the run (:meth:`Ranks.on_failure`) when one exits; ranks 1..N-1 die
with rank 0 (``PR_SET_PDEATHSIG``) and ignore SIGINT / SIGTERM (rank 0 stops them). A
failure is a :class:`RankFailed`: one line naming the rank.

Offers:
    Ranks, RankFailed, launch, backend_for; pack_results, unpack_results (of
    :mod:`learner.handoff`).
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime
import hmac
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch
import torch.distributed as dist

from learner.handoff import (
    MAC_LEN,
    join_proof,
    open_handoff,
    pack_results,
    seal_handoff,
    unpack_results,
)
from rl_service.net.messages import MessageError
from rl_service.runtime.child import FunctionSpec, child_argv, spec_stdin
from rl_service.runtime.parallel import WorkerFailed, worker_env

__all__ = ["RankFailed", "Ranks", "backend_for", "launch", "pack_results", "unpack_results"]

ENV_RANK = "NAVRL_RANK"  # set in ranks 1..N-1 only: the process is a rank, not a launcher
ENV_WORLD = "NAVRL_WORLD_SIZE"
ENV_PORT = "NAVRL_STORE_PORT"  # rank 0's rendezvous store (a free port the kernel chose)
ENV_PARENT = "NAVRL_PARENT_PID"
ENV_SECRET = "NAVRL_RANK_SECRET"  # hex: the launch's secret (rendezvous proof, hand-off MAC)
HOST = "127.0.0.1"
BUCKET_ELEMENTS = 1 << 24  # gradient elements per all-reduce (64 MiB of float32)
POLL_S = 0.1  # s: rank 0's check of its subprocesses while they join and while it runs
EXIT_WAIT_S = 30.0  # s: how long rank 0 waits for the others to exit before killing them


class RankFailed(WorkerFailed):
    """A learner rank exited or stopped answering; every rank stops (``navrl`` exits 2)."""


def backend_for(name: str) -> str:
    """``learner.distributed.backend`` resolved: ``auto`` is NCCL with CUDA, else gloo."""
    if name == "auto":
        return "nccl" if torch.cuda.is_available() else "gloo"
    if name == "nccl" and not torch.cuda.is_available():
        raise ValueError("learner.distributed.backend: nccl needs CUDA, and none is available")
    if name not in ("gloo", "nccl"):
        raise ValueError(f"learner.distributed.backend: expected auto, gloo or nccl, got {name!r}")
    return name


class Ranks:
    """This process's place among the learner ranks, and the collectives the trainers use.

    One rank (the default, ``Ranks()``) makes every collective a no-op, so the single-process
    learner runs the same code. Built by :func:`launch`; a context manager (see the module
    docstring).
    """

    def __init__(
        self,
        rank: int = 0,
        world: int = 1,
        device: torch.device | None = None,
        wait_group=None,
        children: Sequence[subprocess.Popen] = (),
        secret: bytes = b"",
    ) -> None:
        self.rank, self.world = rank, world
        self._secret, self._seq = secret, 0  # the launch's secret; hand-offs so far
        self.device = device or torch.device("cpu")  # where collective tensors live
        self._wait = wait_group  # gloo, wait_timeout_s: the rollouts
        self._children = list(children)  # rank 0: ranks 1..N-1 (index + 1)
        self._hooks: list[Callable[[], None]] = []
        self._closing = threading.Event()
        self.failed: tuple[int, int] | None = None  # (rank, exit status) of a dead subprocess
        self._stopped = False  # the last hand-off was rank 0's stop
        if self._children:
            threading.Thread(target=self._watch, name="navrl-ranks", daemon=True).start()

    @property
    def leader(self) -> bool:
        """Rank 0: the one that talks to the fleet, publishes, checkpoints and logs."""
        return self.rank == 0

    def on_failure(self, hook: Callable[[], None]) -> None:
        """Rank 0: call ``hook`` (from a thread) when another rank's process exits early."""
        self._hooks.append(hook)

    def mine(self, n: int) -> list[int]:
        """This rank's share of ``n`` items (groups, samples): every ``world``-th from ``rank``."""
        return list(range(self.rank, n, self.world))

    # -- collectives ---------------------------------------------------------------------

    def all_reduce_grads(self, params: Sequence[torch.Tensor]) -> None:
        """Sum the parameters' gradients over the ranks, in place.

        A parameter with a gradient on some rank and none on another gets a zero gradient
        there first; one with none on every rank keeps none (the optimiser skips it, as it
        would with one rank).
        """
        if self.world == 1:
            return
        params = list(params)
        has = torch.tensor([p.grad is not None for p in params], dtype=torch.float32)  # [P]
        with self._collective("the gradient all-reduce"):
            has = self._all_reduce(has.to(self.device), dist.ReduceOp.MAX).cpu()
            live = [p for p, h in zip(params, has.tolist(), strict=True) if h > 0]
            for p in live:
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
            for bucket in _buckets(live):
                flat = torch.cat([p.grad.reshape(-1) for p in bucket])  # [E]
                dist.all_reduce(flat)
                offset = 0
                for p in bucket:
                    p.grad.copy_(flat[offset : offset + p.numel()].view_as(p.grad))
                    offset += p.numel()

    def sum(self, values: Sequence[float]) -> np.ndarray:
        """Each value summed over the ranks (float64; unchanged with one rank)."""
        x = torch.tensor(list(values), dtype=torch.float64)  # [K]
        if self.world == 1:
            return x.numpy()
        with self._collective("a statistics all-reduce"):
            return self._all_reduce(x.to(self.device), dist.ReduceOp.SUM).cpu().numpy()

    def clock(self, value: float) -> float:
        """Rank 0's ``value`` on every rank (a time, so that all ranks decide alike)."""
        if self.world == 1:
            return value
        x = torch.tensor([value], dtype=torch.float64, device=self.device)
        with self._collective("a clock broadcast"):
            dist.broadcast(x, 0)
        return float(x.item())

    def check_same(self, params: Sequence[torch.Tensor], what: str = "parameters") -> None:
        """Raise unless every rank holds the same ``params`` (sum and sum of squares each).

        Cheap (two float64 numbers per tensor cross the wire); run after every step.

        Raises:
            RankFailed: The ranks' values differ (and by how much at most).
        """
        if self.world == 1:
            return
        with torch.no_grad():
            sums = [
                torch.stack([p.sum(dtype=torch.float64), p.square().sum(dtype=torch.float64)])
                for p in params
            ]
        x = torch.cat(sums).to(self.device)  # [2P]
        with self._collective("the parameter check"):
            hi = self._all_reduce(x.clone(), dist.ReduceOp.MAX)
            lo = -self._all_reduce(-x, dist.ReduceOp.MAX)
        if not torch.equal(hi, lo):
            gap = float((hi - lo).abs().max())
            raise RankFailed(
                f"learner ranks hold different {what} (largest gap of a tensor's sum or sum "
                f"of squares {gap:.3g}): the ranks loaded different checkpoints or diverged"
            )

    def share(self, data: bytes | None) -> bytes | None:
        """Rank 0's ``data`` on every rank (others pass None); None once rank 0 stops them."""
        if self.world == 1:
            return data
        if self.leader and not data:
            raise ValueError("Ranks.share: rank 0 must send bytes (stop() ends the others)")
        return self._share(data)

    def stop(self) -> None:
        """Rank 0: tell the others (waiting in :meth:`share`) to return None."""
        if self.world > 1 and self.leader:
            self._share(None)

    def barrier(self) -> None:
        """Wait until every rank is here (``wait_timeout_s``: rank 0 may be collecting data)."""
        if self.world > 1:
            with self._collective("a barrier"):
                dist.barrier(group=self._wait)

    def _share(self, data: bytes | None) -> bytes | None:
        self._seq += 1
        if self.leader and data:
            data = seal_handoff(self._secret, self._seq, data)
        n = torch.tensor([len(data) if data else 0], dtype=torch.int64)  # [1]
        with self._collective("the hand-off of the rollouts"):
            dist.broadcast(n, 0, group=self._wait)
            self._stopped = int(n) == 0
            if self._stopped:
                return None
            if self.leader:
                buf = torch.frombuffer(bytearray(data), dtype=torch.uint8)  # [n]
            else:
                buf = torch.empty(int(n), dtype=torch.uint8)
            dist.broadcast(buf, 0, group=self._wait)
        if self.leader:
            return data[:-MAC_LEN]
        try:
            return open_handoff(self._secret, self._seq, buf.numpy().tobytes())
        except MessageError as exc:
            raise RankFailed(f"rank {self.rank}: refused the rollouts: {exc}") from None

    def _all_reduce(self, x: torch.Tensor, op) -> torch.Tensor:
        dist.all_reduce(x, op=op)
        return x

    @contextlib.contextmanager
    def _collective(self, what: str) -> Iterator[None]:
        try:
            yield
        except RankFailed:
            raise
        except RuntimeError as exc:  # DistBackendError: a closed connection, a timeout
            raise RankFailed(self._why(what, exc)) from exc

    def _why(self, what: str, exc: BaseException) -> str:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if self.leader:
            deadline = time.monotonic() + 2.0  # a dead peer's exit may lag its socket
            while self.failed is None and time.monotonic() < deadline:
                self._poll()
                time.sleep(POLL_S)
        if self.failed is not None:
            r, code = self.failed
            return (
                f"learner rank {r} exited with status {code} during {what} (its error is "
                f"above); every rank stopped"
            )
        return f"learner rank {self.rank}: {what} failed ({first[:300]}); every rank stops"

    # -- processes -------------------------------------------------------------------------

    def _poll(self) -> None:
        if self.failed is not None or self._closing.is_set():
            return
        for r, child in enumerate(self._children, start=1):
            code = child.poll()
            if code is not None:  # before rank 0 stopped them: even status 0 is early
                self.failed = (r, code)
                print(
                    f"navrl: learner rank {r} exited with status {code}; stopping every rank",
                    file=sys.stderr,
                    flush=True,
                )
                for hook in self._hooks:
                    hook()
                return

    def _watch(self) -> None:
        while not self._closing.is_set() and self.failed is None:
            self._poll()
            time.sleep(POLL_S)

    def close(self, error: bool = False) -> None:
        """Leave the group: rank 0 stops the others (unless ``error``) and waits for them.

        Without an error every rank ends on the same exchange: a stop from rank 0 (sent here
        unless the last :meth:`share` was one already), so a rank that leaves early waits.

        Raises:
            RankFailed: Rank 0, when another rank exited with an error.
        """
        if self.world == 1:
            return
        if self.leader:
            self._poll()
        self._closing.set()  # from here a rank's exit is expected (checked once they are done)
        try:
            if not error and self.failed is None and not self._stopped:
                with contextlib.suppress(RankFailed):  # a rank gone: reported below
                    got = self._share(None)
                    if got is not None:
                        raise RankFailed(
                            f"learner rank {self.rank}: rank 0 sent data after this rank "
                            "had finished (the ranks ran different sequences)"
                        )
        finally:
            if self.leader:
                _reap(self._children, EXIT_WAIT_S if not error else 0.0)
            with contextlib.suppress(Exception):  # the group may be broken already
                dist.destroy_process_group()
        if error or not self.leader:
            return
        bad = [(r, c.returncode) for r, c in enumerate(self._children, 1) if c.returncode]
        failed = self.failed or (bad[0] if bad else None)
        if failed is not None:
            r, code = failed
            raise RankFailed(f"learner rank {r} exited with status {code} (its error is above)")

    def __enter__(self) -> Ranks:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(error=exc_type is not None)


def _buckets(params: list[torch.Tensor]) -> Iterator[list[torch.Tensor]]:
    """Parameters in runs of one dtype and device, each at most ``BUCKET_ELEMENTS``."""
    run: list[torch.Tensor] = []
    size = 0
    for p in params:
        if run and (
            p.grad.dtype != run[0].grad.dtype
            or p.grad.device != run[0].grad.device
            or size + p.numel() > BUCKET_ELEMENTS
        ):
            yield run
            run, size = [], 0
        run.append(p)
        size += p.numel()
    if run:
        yield run


def _reap(children: list[subprocess.Popen], wait_s: float) -> None:
    """Wait up to ``wait_s`` for the subprocesses to exit, then kill the rest."""
    deadline = time.monotonic() + wait_s
    for c in children:
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.wait(timeout=max(0.0, deadline - time.monotonic()))
    for c in children:
        if c.poll() is None:
            c.kill()  # they ignore SIGTERM: rank 0 alone decides when they stop
            c.wait()


def _timeout(seconds: float) -> datetime.timedelta:
    return datetime.timedelta(seconds=float(seconds))


def _init(backend: str, store, rank: int, world: int, dcfg) -> tuple[torch.device, object]:
    """The process group of this rank, and the gloo group the rollouts travel on."""
    device = torch.device("cpu")
    if backend == "nccl":
        torch.cuda.set_device(rank % torch.cuda.device_count())
        device = torch.device("cuda", torch.cuda.current_device())
    dist.init_process_group(
        backend, store=store, rank=rank, world_size=world, timeout=_timeout(dcfg.timeout_s)
    )
    wait = dist.new_group(backend="gloo", timeout=_timeout(dcfg.wait_timeout_s))
    return device, wait


def launch(nproc: int, spec: FunctionSpec, dcfg, what: str = "learner") -> Ranks:
    """This process's :class:`Ranks`: one rank, rank 0 of ``nproc``, or a rank it started.

    Rank 0 (this process, when ``nproc > 1`` and it is no rank itself) starts ranks
    1..nproc-1 as children that run ``spec`` (:mod:`rl_service.runtime.child`: the function
    that called this one, with the same arguments), with its environment plus the rank
    variables and each rank's share of the cores (:func:`rl_service.runtime.parallel.worker_env`),
    and returns once all have joined; a rank that exits before joining fails the launch.

    Args:
        nproc: Ranks (``--nproc``).
        spec: What the other ranks run (e.g. ``learner.entrypoints.learner_ranks`` with its
            arguments); it calls this function again, which there joins rank 0's group.
        dcfg: ``learner.distributed`` (backend, timeout_s, wait_timeout_s).
        what: The subcommand, for messages.

    Raises:
        RankFailed: A rank exited before it joined, or the ranks did not join in
            ``timeout_s``.
    """
    if ENV_RANK in os.environ:
        return _join(dcfg)
    if nproc < 1:
        raise ValueError(f"--nproc: expected >= 1, got {nproc}")
    if nproc == 1:
        return Ranks()
    backend = backend_for(dcfg.backend)
    store = dist.TCPStore(
        HOST, 0, nproc, is_master=True, wait_for_workers=False, timeout=_timeout(dcfg.timeout_s)
    )
    secret = secrets.token_bytes(32)  # this launch's: only its children are told it
    env = worker_env(nproc)
    env[ENV_SECRET] = secret.hex()
    torch.set_num_threads(int(env["OMP_NUM_THREADS"]))  # this rank's share of the cores too
    env.update({ENV_WORLD: str(nproc), ENV_PORT: str(store.port), ENV_PARENT: str(os.getpid())})
    children = []
    for r in range(1, nproc):
        with spec_stdin(spec) as stdin:
            children.append(
                subprocess.Popen(child_argv(), stdin=stdin, env={**env, ENV_RANK: str(r)})
            )
    try:
        deadline = time.monotonic() + dcfg.timeout_s
        keys = [f"joined/{r}" for r in range(1, nproc)]
        while not store.check(keys):
            dead = [(r, c.returncode) for r, c in enumerate(children, 1) if c.poll() is not None]
            if dead:
                raise RankFailed(
                    f"navrl {what}: rank {dead[0][0]} exited with status {dead[0][1]} before "
                    "it joined (its error is above)"
                )
            if time.monotonic() > deadline:
                raise RankFailed(
                    f"navrl {what}: the {nproc - 1} other ranks did not join in "
                    f"learner.distributed.timeout_s = {dcfg.timeout_s:g} s"
                )
            time.sleep(POLL_S)
        for r in range(1, nproc):  # each joined with the secret: no other process is a rank
            if not hmac.compare_digest(store.get(f"joined/{r}"), join_proof(secret, r)):
                raise RankFailed(
                    f"navrl {what}: rank {r} joined without this launch's secret (another "
                    "process on this host connected to the rendezvous); not started"
                )
        device, wait = _init(backend, store, 0, nproc, dcfg)
    except BaseException:
        _reap(children, 0.0)
        raise
    return Ranks(0, nproc, device, wait, children, secret)


def _join(dcfg) -> Ranks:
    """Ranks 1..N-1: die with rank 0, leave the signals and warnings to it, join its group."""
    rank, world, port = (int(os.environ[k]) for k in (ENV_RANK, ENV_WORLD, ENV_PORT))
    _die_with_parent(int(os.environ.get(ENV_PARENT, "0")))
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    warnings.simplefilter("ignore")  # they repeat rank 0's own (the same computations)
    secret = bytes.fromhex(os.environ.pop(ENV_SECRET, ""))  # not passed on to its children
    store = dist.TCPStore(HOST, port, world, is_master=False, timeout=_timeout(dcfg.timeout_s))
    store.set(f"joined/{rank}", join_proof(secret, rank))
    device, wait = _init(backend_for(dcfg.backend), store, rank, world, dcfg)
    return Ranks(rank, world, device, wait, secret=secret)


def _die_with_parent(parent: int) -> None:
    """Ask the kernel for SIGKILL when rank 0 dies (Linux); exit if it is gone already."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    if parent and os.getppid() != parent:
        os._exit(1)

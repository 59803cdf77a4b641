"""Run one function per task family in parallel child processes, with their progress.

``navrl collect --workers N``, ``navrl pool --workers N`` and ``navrl eval --workers N``
split their work by task family: each family is a child process (``python -m
rl_service.runtime.child``, :mod:`rl_service.runtime.child`) that runs the function a
:class:`~rl_service.runtime.child.FunctionSpec` names, e.g.
``learner.sft.collect.collect_part``, with the path of one shared config file among its
arguments, at most ``workers`` at a time, each with its share of the cores
(:func:`worker_env`).

Each child reports its progress on a pipe of its own
(:func:`rl_service.runtime.progress.report_progress`); the parent shows it on a
:class:`rl_service.runtime.progress.ProgressBoard`. A child that fails is named in a
:class:`WorkerFailed` with its exit status and the tail of its stderr.

Offers:
    run_per_task, WorkerFailed, worker_env, THREAD_VARS.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TextIO

from rl_service.runtime.child import FunctionSpec, WorkerFailed, child_argv, spec_stdin
from rl_service.runtime.progress import PROGRESS_FD_ENV, STATUS_EVERY_S, ProgressBoard

__all__ = ["THREAD_VARS", "WorkerFailed", "run_per_task", "worker_env"]


THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


def worker_env(processes: int) -> dict[str, str]:
    """The environment of one of ``processes`` CPU-bound subprocesses sharing this machine.

    Each gets ``cores // processes`` (at least 1) intra-op threads. Left at torch's default
    (every core), N processes on N cores oversubscribe: measured on 2 cores, 2 pool
    processes of 2 threads each scored 4 candidates a minute between them, 3 processes of 1
    thread each about 90.
    A thread count the user already exported is kept.
    """
    env = dict(os.environ)
    threads = str(max(1, (os.cpu_count() or 1) // max(1, processes)))
    for var in THREAD_VARS:
        env.setdefault(var, threads)
    return env


def run_per_task(
    cfg,
    workdir: str | Path,
    tasks: Sequence[str],
    spec_of: Callable[[str, Path], FunctionSpec],
    workers: int,
    what: str,
    progress: bool = True,
    status_every_s: float | None = STATUS_EVERY_S,
    command: Sequence[str] | None = None,
    stream: TextIO | None = None,
    live: bool | None = None,
) -> None:
    """Run the function of ``spec_of(task, config_path)`` for each task, ``workers`` at a time.

    Args:
        cfg: The resolved config, written as YAML into ``workdir`` for the subprocesses (and
            removed afterwards).
        workdir: Folder for that config file.
        tasks: The task families, one subprocess each, started in this order.
        spec_of: The function (and its arguments) a task's subprocess runs, given the config
            file path.
        workers: Subprocesses at once.
        what: Name in progress lines and errors, e.g. ``"collect"``.
        progress: Show the families' progress on ``stream`` (:class:`ProgressBoard`).
        status_every_s: With ``progress``: the period of the plain status lines (seconds;
            a terminal gets the live display instead). None: start and finish lines only.
        command: What runs a spec (default :func:`rl_service.runtime.child.child_argv`,
            reading it on stdin; a test passes its own).
        stream: Where progress goes (default ``sys.stderr``).
        live: The live display; default: whether ``stream`` is a terminal.

    Raises:
        WorkerFailed: Some subprocess failed; names each, with its exit status and the tail
            of its stderr. The others ran to the end and their outputs stay.
    """
    from rl_service.config import dump_config

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", dir=workdir, delete=False) as f:
        f.write(dump_config(cfg))
    config = Path(f.name)
    env = worker_env(min(max(1, workers), len(tasks)))
    pending, running, failed = list(tasks), [], []
    board = None
    if progress and status_every_s is None:  # start and finish lines only
        board = ProgressBoard(tasks, what, stream, live=False, status_every_s=math.inf)
    elif progress:
        board = ProgressBoard(tasks, what, stream, live, status_every_s)
    try:
        while pending or running:
            while pending and len(running) < max(1, workers):
                task = pending.pop(0)
                argv = list(command) if command is not None else child_argv()
                running.append(_Child.start(task, argv, spec_of(task, config), env))
                if board is not None:
                    board.started(task, running[-1].proc.pid)
            time.sleep(0.1)
            for child in list(running):
                ended = child.proc.poll() is not None
                for msg in child.read_reports():
                    if board is not None:
                        board.report(child.task, msg)
                if board is not None:
                    board.fallback(child.task, _last_line(child.log))
                if not ended:
                    continue
                running.remove(child)
                tail = child.finish()
                if board is not None:
                    board.ended(child.task, child.proc.returncode)
                if child.proc.returncode:
                    failed.append(f"{child.task} (exit {child.proc.returncode}): " + tail)
            if board is not None:
                board.tick()
    finally:
        for child in running:
            child.proc.kill()
            child.proc.wait()
            child.finish()
        if board is not None:
            board.close()
        os.unlink(config)
    if failed:
        raise WorkerFailed(f"{what}: workers failed: " + "; ".join(failed))


class _Child:
    """One family's subprocess: its stderr in a temporary file, its progress pipe's read end."""

    def __init__(self, task: str, proc: subprocess.Popen, log, fd: int) -> None:
        self.task, self.proc, self.log, self.fd = task, proc, log, fd
        self._buf = b""

    @classmethod
    def start(cls, task: str, argv: list[str], spec: FunctionSpec, env: dict[str, str]) -> _Child:
        """Start ``argv`` with ``spec`` on its stdin and a progress pipe of its own."""
        r, w = os.pipe()
        os.set_blocking(r, False)
        log = tempfile.TemporaryFile("w+")
        try:
            with spec_stdin(spec) as stdin:
                proc = subprocess.Popen(
                    argv,
                    stdin=stdin,
                    stdout=subprocess.DEVNULL,
                    stderr=log,
                    env={**env, PROGRESS_FD_ENV: str(w)},
                    pass_fds=(w,),
                )
        except BaseException:
            os.close(r)
            log.close()
            raise
        finally:
            os.close(w)  # the child holds its copy: end of file once it exits
        return cls(task, proc, log, r)

    def read_reports(self) -> list[dict]:
        """The progress messages that arrived since the last call."""
        while True:
            try:
                chunk = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            self._buf += chunk
        *lines, self._buf = self._buf.split(b"\n")
        out = []
        for line in lines:
            try:
                msg = json.loads(line)
                if isinstance(msg, dict) and {"done", "total"} <= msg.keys():
                    out.append(msg)
            except ValueError:
                continue  # not a report: ignored
        return out

    def finish(self) -> str:
        """Close the pipe and the log; returns the last lines of its stderr, joined by ``|``."""
        os.close(self.fd)
        self.log.seek(0)
        tail = self.log.read()[-2000:].replace("\r", "\n").strip().splitlines()[-5:]
        self.log.close()
        return " | ".join(tail)


def _last_line(log, tail: int = 4096) -> str:
    """The last non-empty line (carriage returns end lines too) of a subprocess's stderr log.

    Reads with ``pread``, which leaves the file offset alone: the subprocess writes through
    the same open file.
    """
    fd = log.fileno()
    size = os.fstat(fd).st_size
    start = max(0, size - tail)
    text = os.pread(fd, size - start, start).decode(errors="replace")
    lines = [ln.strip() for ln in text.replace("\r", "\n").split("\n")]
    return next((ln for ln in reversed(lines) if ln), "")

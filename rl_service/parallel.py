"""Run one ``navrl`` subcommand per task family in parallel processes.

``navrl collect --workers N`` and ``navrl pool --workers N`` split their work by task family:
each family is a ``python -m rl_service.cli <command> --tasks <family> ...`` subprocess
reading one shared config file, at most ``workers`` at a time. Optionally the parent shows
each subprocess's latest progress line (the last text it wrote to stderr) every few seconds.

Offers:
    run_per_task, WorkerFailed, worker_env (each subprocess gets its share of the cores).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["THREAD_VARS", "WorkerFailed", "run_per_task", "worker_env"]


class WorkerFailed(RuntimeError):
    """Some per-task subprocess exited with an error (``navrl`` reports it, exit 2)."""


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
    argv_of: Callable[[str, Path], list[str]],
    workers: int,
    what: str,
    progress: bool = True,
    status_every_s: float | None = None,
) -> None:
    """Run ``navrl <argv_of(task, config_path)>`` for each task, ``workers`` at a time.

    Args:
        cfg: The resolved config, written as YAML into ``workdir`` for the subprocesses (and
            removed afterwards).
        workdir: Folder for that config file.
        tasks: The task families, one subprocess each, started in this order.
        argv_of: The CLI arguments of a task's subprocess, given the config file path.
        workers: Subprocesses at once.
        what: Name in progress lines and errors, e.g. ``"collect"``.
        progress: One line per start and finish on stderr.
        status_every_s: With ``progress``: at most this often (seconds), each running
            subprocess's latest progress line (the last line of its stderr, lines ending at
            a carriage return or a newline), shown as it is when it changed, and its last
            one when it ends. None: no such lines.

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
    shown: dict[str, str] = {}
    last_status = time.monotonic()

    def show(task: str, log) -> None:
        line = _last_line(log)
        if line and shown.get(task) != line:
            shown[task] = line
            print(line, file=sys.stderr, flush=True)

    live = progress and status_every_s is not None
    try:
        while pending or running:
            while pending and len(running) < max(1, workers):
                task = pending.pop(0)
                argv = [sys.executable, "-m", "rl_service.cli", *argv_of(task, config)]
                log = tempfile.TemporaryFile("w+")
                proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=log, env=env)
                running.append((task, proc, log))
                if progress:
                    print(f"{what} {task}: started (pid {proc.pid})", file=sys.stderr)
            time.sleep(0.1)
            if live and time.monotonic() - last_status >= status_every_s:
                last_status = time.monotonic()
                for task, _, log in running:
                    show(task, log)
            for item in list(running):
                task, proc, log = item
                if proc.poll() is None:
                    continue
                running.remove(item)
                if live and not proc.returncode:
                    show(task, log)
                log.seek(0)
                tail = log.read()[-2000:].replace("\r", "\n").strip().splitlines()[-5:]
                log.close()
                if proc.returncode:
                    failed.append(f"{task} (exit {proc.returncode}): " + " | ".join(tail))
                elif progress:
                    print(f"{what} {task}: done", file=sys.stderr)
    finally:
        for _, proc, _ in running:
            proc.kill()
        os.unlink(config)
    if failed:
        raise WorkerFailed(f"{what}: workers failed: " + "; ".join(failed))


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

"""Run one ``navrl`` subcommand per task family in parallel processes.

``navrl collect --workers N`` and ``navrl pool --workers N`` split their work by task family:
each family is a ``python -m rl_service.cli <command> --tasks <family> ...`` subprocess
reading one shared config file, at most ``workers`` at a time.

Offers:
    run_per_task, WorkerFailed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["WorkerFailed", "run_per_task"]


class WorkerFailed(RuntimeError):
    """Some per-task subprocess exited with an error (``navrl`` reports it, exit 2)."""


def run_per_task(
    cfg,
    workdir: str | Path,
    tasks: Sequence[str],
    argv_of: Callable[[str, Path], list[str]],
    workers: int,
    what: str,
    progress: bool = True,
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
    pending, running, failed = list(tasks), [], []
    try:
        while pending or running:
            while pending and len(running) < max(1, workers):
                task = pending.pop(0)
                argv = [sys.executable, "-m", "rl_service.cli", *argv_of(task, config)]
                log = tempfile.TemporaryFile("w+")
                proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=log)
                running.append((task, proc, log))
                if progress:
                    print(f"{what} {task}: started (pid {proc.pid})", file=sys.stderr)
            time.sleep(0.1)
            for item in list(running):
                task, proc, log = item
                if proc.poll() is None:
                    continue
                running.remove(item)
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

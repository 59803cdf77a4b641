"""The one start line every fleet process writes to its log once its session is open.

``navrl <role> <id>: started (pid P, run R, namespace N, connected to E, key=value ...)``,
on stderr (which supervisord writes to ``<run_dir>/logs/<run_id>/<program>.log``): which
process, of which run (the envelope's run id), joined where, with what (the role's own
facts: checkpoint, policy version, tokenizer codebook, ...). Written after the zenoh session
opened, so the line also says the process joined its router.

Offers:
    log_start, start_line.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from rl_service.config import NavrlConfig

__all__ = ["log_start", "start_line"]


def start_line(
    role: str, process_id: str, cfg: NavrlConfig, connect: Sequence[str], **facts
) -> str:
    """The start line of process ``process_id`` of ``role`` (see the module docstring)."""
    t = cfg.transport
    parts = [
        f"pid {os.getpid()}",
        f"run {t.run_id or t.namespace}",
        f"namespace {t.namespace}",
        f"connected to {', '.join(connect) or '(none)'}",
        "authenticated" if t.authenticate else "NOT authenticated",
        *(f"{k} {v}" for k, v in facts.items()),
    ]
    return f"navrl {role} {process_id}: started ({', '.join(parts)})"


def log_start(
    role: str, process_id: str, cfg: NavrlConfig, connect: Sequence[str], **facts
) -> None:
    """Write :func:`start_line` to stderr (flushed: supervisord logs it at once)."""
    print(start_line(role, process_id, cfg, connect, **facts), file=sys.stderr, flush=True)

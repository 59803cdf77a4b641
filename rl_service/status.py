"""``navrl status`` (live table from the status topic) and ``navrl plot`` (curves from a run).

Offers:
    follow, format_table, plot_run, read_metrics.
"""

from __future__ import annotations

import json
import queue
import sys
import time
from pathlib import Path

from rl_service.config import NavrlConfig
from rl_service.envelope import FleetAuth
from rl_service.keys import Keys
from rl_service.messages import MessageError, StatusRecord, decode
from rl_service.transport import open_session, subscribe

__all__ = ["follow", "format_table", "plot_run", "read_metrics"]

COLUMNS = {
    "sim_worker": ("jobs", "episodes", "decisions", "scene_switches", "resident_scene", "errors"),
    "infer_server": (
        "policy_version",
        "decisions",
        "mean_batch",
        "cached_episodes",
        "errors",
        "weight_rejections",
    ),
    "learner": (
        "iteration",
        "policy_version",
        "reward_mean",
        "sr",
        "kl",
        "clip_fraction",
        "entropy",
        "grad_snr",
        "version_lag",
    ),
}


def format_table(latest: dict[tuple[str, str], StatusRecord]) -> str:
    """One block per role, one row per process, the role's main columns."""
    lines = []
    for role, cols in COLUMNS.items():
        rows = [r for (ro, _), r in sorted(latest.items()) if ro == role]
        if not rows:
            continue
        lines.append(f"{role:<14}" + "".join(f"{c:>16}" for c in cols))
        for r in rows:
            cells = []
            for c in cols:
                v = r.metrics.get(c, "")
                cells.append(f"{v:>16.4g}" if isinstance(v, float) else f"{str(v)[:15]:>16}")
            lines.append(f"  {r.process_id:<12}" + "".join(cells))
    return "\n".join(lines) or "(no status yet)"


def follow(
    cfg: NavrlConfig, connect: tuple[str, ...] = (), keep: bool = False, seconds: float = 3.0
) -> int:
    """Print the fleet table (once after ``seconds``, or refreshing with ``keep``).

    Records are opened under the fleet key (``$`` ``transport.shared_key_env``); those that
    do not open are not shown.
    """
    import os

    keys = Keys(cfg.transport.namespace)
    auth = FleetAuth.from_config(cfg.transport, f"status/{os.getpid()}")
    q: queue.Queue = queue.Queue()
    latest: dict[tuple[str, str], StatusRecord] = {}
    with open_session(
        cfg.transport, mode="client", connect=connect or cfg.transport.connect, listen=[]
    ) as session:
        subscribe(session, keys.status_all(), auth, q.put)
        end = time.monotonic() + seconds
        try:
            while keep or time.monotonic() < end:
                try:
                    opened = q.get(timeout=0.5)
                    rec = decode(opened.body, StatusRecord)
                    if opened.sender and opened.sender != f"{rec.role}/{rec.process_id}":
                        continue  # a record about another process
                    latest[(rec.role, rec.process_id)] = rec
                except (queue.Empty, MessageError):
                    pass
                if keep:
                    sys.stdout.write("\x1b[2J\x1b[H" + format_table(latest) + "\n")
                    sys.stdout.flush()
        except KeyboardInterrupt:
            pass
    print(format_table(latest))
    return 0


def read_metrics(run: str | Path) -> list[dict]:
    """The learner's per-iteration records of a run (``run/metrics.jsonl``), in order.

    Raises:
        FileNotFoundError: The run folder has no ``metrics.jsonl``.
    """
    path = Path(run) / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"no metrics.jsonl in {run}")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_run(run: str | Path) -> list[Path]:
    """Write the reward, success, KL and grad_snr curves of ``run/metrics.jsonl`` as PNGs.

    ``grad_snr`` is the signal-to-noise ratio of each update's policy gradient
    (:class:`learner.trainer.GradientNoise`): well below 1, the update is mostly noise.
    A curve whose key no iteration has is left out.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    recs = read_metrics(run)
    it = [r["iteration"] for r in recs]
    out = []
    for name, prefix in (
        ("reward", "reward_mean"),
        ("success", "sr"),
        ("kl", "kl"),
        ("grad_snr", "grad_snr"),
    ):
        if not any(prefix in r for r in recs):  # runs before the gradient noise metrics
            continue
        fig, ax = plt.subplots(figsize=(6, 3.5))
        keys = sorted({k for r in recs for k in r if k == prefix or k.startswith(prefix + "/")})
        for k in keys:
            ax.plot(it, [r.get(k, float("nan")) for r in recs], label=k, marker="o", ms=3)
        ax.set_xlabel("GRPO iteration")
        ax.set_title(f"{name} ({run.name})")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = run / f"{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        out.append(p)
    return out

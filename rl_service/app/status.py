"""``navrl status`` (live table from the status topic) and ``navrl plot`` (curves from a run).

Offers:
    follow, format_table, plot_run (the PNGs of run_figures), read_metrics; FAMILIES,
    COLOURS and CURVES name what the plots show.
"""

from __future__ import annotations

import json
import queue
import sys
import time
from pathlib import Path

from rl_service.config import NavrlConfig
from rl_service.families import family_names, get_family
from rl_service.net.envelope import FleetAuth
from rl_service.net.keys import Keys
from rl_service.net.messages import MessageError, StatusRecord, decode
from rl_service.net.transport import open_session, subscribe

__all__ = ["follow", "format_table", "plot_run", "read_metrics", "run_figures"]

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


def _cell(v) -> str:
    """One table cell: floats to 4 significant digits, the rest as they are (never cut)."""
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def format_table(latest: dict[tuple[str, str], StatusRecord]) -> str:
    """One block per role, one row per process, the role's main columns.

    Every column is as wide as its widest cell or header, two spaces apart, so headers never
    run together and values (scene ids included) are never cut. Text is left-aligned,
    numbers right-aligned; a metric a process did not report is blank.
    """
    blocks = []
    for role, cols in COLUMNS.items():
        rows = [r for (ro, _), r in sorted(latest.items()) if ro == role]
        if not rows:
            continue
        cells = [[r.process_id, *(_cell(r.metrics.get(c, "")) for c in cols)] for r in rows]
        header = [role, *cols]
        numeric = [False] + [
            all(isinstance(r.metrics.get(c, 0), int | float) for r in rows) for c in cols
        ]
        widths = [max(len(x) for x in col) for col in zip(header, *cells, strict=True)]

        def line(values, numeric=numeric, widths=widths) -> str:
            return "  ".join(
                f"{v:>{w}}" if num else f"{v:<{w}}"
                for v, w, num in zip(values, widths, numeric, strict=True)
            ).rstrip()

        blocks.append("\n".join([line(header), *(line(c) for c in cells)]))
    return "\n\n".join(blocks) or "(no status yet)"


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


FAMILIES = family_names()  # task families, in the registry's (the paper's) order
# One colour per series name, the same on every plot.
COLOURS = {
    **{name: get_family(name).colour for name in FAMILIES},
    "pointing": "tab:purple",
    "L0": "tab:red",
    "L1": "tab:brown",
    "L2": "tab:pink",
}
SNR_NOTE = (
    "grad_snr = n |G|^2 / tr(Sigma): the signal-to-noise ratio of one update's policy gradient "
    "over its n groups\n(below 1: the step is mostly noise). |G|^2 is estimated from that one "
    "iteration's groups, as the mean dot product\nof two different groups' gradients: unbiased "
    "but noisy, so it is below 0 when the groups' gradients disagree.\nThe dashed line, the ratio "
    "of the running means of |G|^2 and tr(Sigma), is the steadier estimate."
)
TOKEN_GROUPS = ("pointing", "L0", "L1", "L2")  # learner.grpo.loss.TOKEN_GROUPS, in token order
# name -> (metric prefix, y-axis label, what the sub-keys are, label of the prefix's own line)
CURVES = {
    "reward": (
        "reward_mean", "mean episode reward (terminal, unitless)", "task family", "all families"
    ),
    "success": ("sr", "success rate (fraction of rollouts)", "task family", "all families"),
    "kl": ("kl", "KL to the SFT reference (nats / token)", "token group", "all tokens"),
    "grad_snr": ("grad_snr", "gradient SNR (unitless)", "", "grad_snr"),
}  # fmt: skip


def _by_iteration(recs: list[dict]) -> tuple[list[int], list[dict]]:
    """Every iteration from the first to the last (a resumed run's repeat: its last record).

    An iteration with no record gets ``{}``, so its values are NaN and a curve shows a gap.
    """
    last = {int(r["iteration"]): r for r in recs if "iteration" in r}
    if not last:
        return [], []
    its = list(range(min(last), max(last) + 1))
    return its, [last.get(i, {}) for i in its]


def _series(rows: list[dict], key: str) -> list[float]:
    out = []
    for r in rows:
        v = r.get(key)
        out.append(float(v) if isinstance(v, int | float) else float("nan"))
    return out


def _running_snr(rows: list[dict]) -> list[float]:
    """``mean(grad_groups) * mean(grad_signal) / mean(grad_noise)`` over iterations so far."""
    out, sig, noise, groups = [], [], [], []
    for r in rows:
        if all(isinstance(r.get(k), int | float) for k in ("grad_signal", "grad_noise")):
            sig.append(r["grad_signal"])
            noise.append(r["grad_noise"])
            groups.append(r.get("grad_groups", float("nan")))
        n, s, q = (sum(x) / len(x) if x else float("nan") for x in (groups, sig, noise))
        out.append(n * s / q if sig and q > 0 else float("nan"))
    return out


def run_figures(run: str | Path) -> dict:
    """The figures of :func:`plot_run`, by name (matplotlib ``Figure``; the caller closes).

    Each plot has the iteration (integer ticks) on x and a labelled y axis; success rates
    are on [0, 1]. Reward and success show the mean over the iteration's rollouts (black)
    and one line per task family, every one on both plots (one the run never rolled is
    labelled "no rollouts"; a family found in the metrics beyond them too), each in its own
    colour everywhere; KL shows one line per token group. An iteration without a value
    (no rollouts of that family, or no record) is a gap in its line, not a line across it.
    ``grad_snr`` is the signal-to-noise ratio of each update's policy gradient
    (:class:`learner.grpo.trainer.GradientNoise`), with a note on the plot on how to read it.
    A curve whose key no iteration has is left out.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    run = Path(run)
    its, rows = _by_iteration(read_metrics(run))
    found = {k.split("/", 1)[1] for r in rows for k in r if k.startswith(("reward_mean/", "sr/"))}
    families = list(FAMILIES) + sorted(found - set(FAMILIES))  # all of them, rolled or not
    figures = {}
    for name, (prefix, ylabel, subs, total) in CURVES.items():
        if not any(prefix in r for r in rows):  # runs before the gradient noise metrics
            continue
        note = name == "grad_snr"
        fig, ax = plt.subplots(figsize=(7.5, 5.2 if note else 4.2))
        ax.plot(
            its, _series(rows, prefix), label=total, color="black", lw=2, marker="o", ms=6
        )  # fmt: skip (a bigger marker: it shows round a family's equal value)
        present = {k.split("/", 1)[1] for r in rows for k in r if k.startswith(prefix + "/")}
        order = families if subs == "task family" else list(TOKEN_GROUPS)
        keys = [k for k in order if k in present or subs == "task family"]
        keys += sorted(present - set(keys))
        for sub in keys:
            ys = _series(rows, f"{prefix}/{sub}")
            empty = all(y != y for y in ys)
            ax.plot(its, ys, label=sub + (" (no rollouts)" if empty else ""),
                    color=COLOURS.get(sub), marker="o", ms=3, lw=1.2)  # fmt: skip
        if note:
            ax.plot(its, _running_snr(rows), label="ratio of running means", color="tab:gray",
                    ls="--", lw=1.5, marker="x", ms=4)  # fmt: skip
            ax.axhline(0.0, color="gray", lw=0.8)
            ax.axhline(1.0, color="gray", lw=0.8, ls=":")
            fig.text(0.01, 0.01, SNR_NOTE, fontsize=7, va="bottom", ha="left", wrap=True)
        if prefix == "sr":
            ax.set_ylim(-0.03, 1.03)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
        if its:
            ax.set_xlim(its[0] - 0.5, its[-1] + 0.5)
        ax.set_xlabel("GRPO iteration (one policy update each)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{name}: {run.name}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, title=subs or None, title_fontsize=7, loc="best")
        fig.tight_layout(rect=(0, 0.15 if note else 0, 1, 1))
        figures[name] = fig
    if any("staleness_mean" in r for r in rows):  # runs of the loop that records it
        figures["staleness"] = _staleness_figure(plt, run, its, rows)
    return figures


STALENESS_PANELS = (
    ("policy versions", ("staleness_mean", "staleness_max", "stale_groups_discarded")),
    ("pi_prox / pi_behaviour", ("behaviour_weight_mean", "behaviour_weight_max")),
    ("fraction", ("behaviour_capped_fraction", "learner_busy_fraction", "fleet_busy_fraction")),
)


def _staleness_figure(plt, run: Path, its: list, rows: list[dict]):
    """Staleness of the trained decisions, the behaviour weights, and the busy fractions.

    ``stale_groups_discarded`` is a count of groups (on the versions panel's axis); a panel
    whose keys no iteration has (the behaviour weights of an uncorrected loss) is empty.
    """
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(len(STALENESS_PANELS), 1, figsize=(7.5, 8.4), sharex=True)
    for ax, (ylabel, keys) in zip(axes, STALENESS_PANELS, strict=True):
        for key in keys:
            if any(key in r for r in rows):
                ax.plot(its, _series(rows, key), label=key, marker="o", ms=3, lw=1.2)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7, loc="best")
    axes[-1].set_ylim(-0.03, 1.03)
    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
    axes[-1].set_xlabel("GRPO iteration (one policy update each)")
    axes[0].set_title(f"staleness (learner.max_staleness): {run.name}")
    fig.tight_layout()
    return fig


def plot_run(run: str | Path) -> list[Path]:
    """Write the figures of :func:`run_figures` as ``run/<name>.png``; returns their paths.

    Raises:
        FileNotFoundError: The run folder has no ``metrics.jsonl``.
    """
    import matplotlib.pyplot as plt

    out = []
    for name, fig in run_figures(run).items():
        p = Path(run) / f"{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        out.append(p)
    return out

"""Experiment trackers: each metrics row of the learner to TensorBoard or Weights & Biases.

``metrics.jsonl`` stays the record (``navrl status`` and ``navrl plot`` read it); a tracker
gets the same row at ``step = iteration``. Every numeric value of the row is a scalar there
under its own key (``sr/vln``, ``entropy/l0``, ``rolled/mixed``: the ``/`` groups them per
task family and per token group in TensorBoard); strings and lists (``drawn``,
``dropped``) are left out.

Call sequence (as the learner)::

    with open_trackers(cfg, run_dir, start_step=start_it, run_id=run_id) as trackers:
        for it in ...:
            trackers.log(row, step=row["iteration"])

A tracker never stops the learner: :class:`Trackers` logs the first error of a tracker to
stderr, once, and drops it. A resumed run writes each step once: TensorBoard's writer
purges the events of steps past the checkpoint (those a killed run wrote after its last
save, which the learner redoes), and the W&B run of a run folder resumes under the run id.

Offers:
    Tracker (the protocol), TensorBoardTracker, WandbTracker, Trackers (the fan-out that
    never raises), open_trackers (from ``learner.trackers``), scalars (a row's scalars).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

__all__ = [
    "TensorBoardTracker",
    "Tracker",
    "TrackerUnavailable",
    "Trackers",
    "WandbTracker",
    "open_trackers",
    "scalars",
]


class TrackerUnavailable(RuntimeError):
    """A tracker switched on in config whose package is not installed (names the install)."""


class Tracker(Protocol):
    """Where metrics rows go besides ``metrics.jsonl``.

    Call sequence: ``log(row, step)`` once per iteration with increasing steps, ``close()``
    at the end (flushes what is buffered).
    """

    name: str

    def log(self, row: Mapping[str, Any], step: int) -> None:
        """Record the scalars of ``row`` (:func:`scalars`) at ``step``."""
        ...

    def close(self) -> None:
        """Flush and release the tracker's files or connection."""
        ...


def scalars(row: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """The numeric values of a metrics row as floats, keyed as in the row.

    Bools count as 0 / 1; nested mappings are joined with ``/``; strings, lists and None are
    left out. NaN and infinities are kept (a loss that diverged shows as such).
    """
    out: dict[str, float] = {}
    for key, value in row.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(scalars(value, f"{name}/"))
        elif isinstance(value, bool | int | float):
            out[name] = float(value)
    return out


class TensorBoardTracker:
    """TensorBoard event files (``events.out.tfevents.*``) in ``log_dir``.

    Args:
        log_dir: The run folder (``tensorboard --logdir`` its parent to compare runs).
        purge_step: A resumed run's first step: events of this step and later that an earlier
            writer left (a run killed after its last checkpoint) are hidden from TensorBoard,
            so each step is there once.

    Raises:
        TrackerUnavailable: The ``tensorboard`` package is missing.
    """

    name = "tensorboard"

    def __init__(self, log_dir: str | Path, purge_step: int | None = None) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            raise TrackerUnavailable(
                "learner.trackers: 'tensorboard' needs the tensorboard package "
                "(pip install 'navrl[track]', or drop it: learner.trackers=[])"
            ) from exc
        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)

    def log(self, row: Mapping[str, Any], step: int) -> None:
        """One scalar per numeric key of ``row`` at ``step``, on disk before this returns."""
        for tag, value in scalars(row).items():
            self.writer.add_scalar(tag, value, global_step=step)
        self.writer.flush()  # an iteration takes seconds at least: live, and nothing lost

    def close(self) -> None:
        """Flush and close the event file."""
        self.writer.close()


class WandbTracker:
    """A Weights & Biases run; its files under ``<run_dir>/wandb``.

    The W&B run id is the navrl run id, and a restarted learner resumes that W&B run
    (``resume="allow"``): steps continue where they were. W&B keeps the first value of a
    step, so the iterations that a run killed after its last checkpoint had logged keep
    those values there (``metrics.jsonl`` and TensorBoard have the redone ones).

    Args:
        run_dir: The learner's run folder.
        run_id: The navrl run id (``epoch.json``): the W&B run id.
        project: W&B project.
        entity: W&B entity; "" = the account's default.
        name: Display name; "" = the run folder's name.
        mode: ``"online"`` or ``"offline"``; ``WANDB_MODE`` in the environment wins.
        config: The resolved navrl config as plain data, stored with the run.

    Raises:
        TrackerUnavailable: The ``wandb`` package is missing.
    """

    name = "wandb"

    def __init__(
        self,
        run_dir: str | Path,
        run_id: str,
        project: str = "navrl",
        entity: str = "",
        name: str = "",
        mode: str = "online",
        config: Mapping[str, Any] | None = None,
    ) -> None:
        try:
            import wandb
        except ImportError as exc:
            raise TrackerUnavailable(
                "learner.trackers: 'wandb' needs the wandb package (pip install 'navrl[track]'"
                " or pip install wandb), or leave it out of learner.trackers"
            ) from exc
        run_dir = Path(run_dir)
        self.run = wandb.init(
            project=project,
            entity=entity or None,
            name=name or run_dir.resolve().name,
            id=run_id,
            resume="allow",
            dir=str(run_dir),
            mode=os.environ.get("WANDB_MODE") or mode,
            config=dict(config or {}),
        )

    def log(self, row: Mapping[str, Any], step: int) -> None:
        """The scalars of ``row`` at ``step`` (W&B ignores a step below its current one)."""
        self.run.log(scalars(row), step=step)

    def close(self) -> None:
        """Finish the run (offline: its folder is complete for ``wandb sync``)."""
        self.run.finish()


class Trackers:
    """Several trackers behind one that never raises: a failing tracker is dropped.

    Its first error is written to stderr, once, naming the tracker; the others go on.
    """

    def __init__(self, trackers: list[Tracker] | None = None) -> None:
        self.trackers = list(trackers or [])

    def __enter__(self) -> Trackers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def log(self, row: Mapping[str, Any], step: int) -> None:
        """``log`` of every tracker still working."""
        for tracker in list(self.trackers):
            try:
                tracker.log(row, step)
            except Exception as exc:  # noqa: BLE001 (a tracker must not stop the learner)
                self._drop(tracker, "log", exc)

    def close(self) -> None:
        """``close`` of every tracker still working."""
        for tracker in list(self.trackers):
            try:
                tracker.close()
            except Exception as exc:  # noqa: BLE001
                self._drop(tracker, "close", exc)
        self.trackers.clear()

    def _drop(self, tracker: Tracker, what: str, exc: Exception) -> None:
        self.trackers.remove(tracker)
        _warn(
            f"tracker {tracker.name} failed in {what} ({type(exc).__name__}: {exc}); "
            "it is off for the rest of this run"
        )


def open_trackers(cfg, run_dir: str | Path, start_step: int = 0, run_id: str = "") -> Trackers:
    """The trackers of ``learner.trackers`` for a run folder (a context manager: closes them).

    A tracker that fails to start (W&B online without a login, a folder it cannot write)
    is named on stderr and left out; so is the default ``tensorboard`` when its package is
    missing.

    Args:
        cfg: The resolved :class:`rl_service.config.NavrlConfig` (``learner.trackers``,
            ``learner.wandb``; the whole is stored with a W&B run).
        run_dir: The run folder (beside ``metrics.jsonl``).
        start_step: The last step already recorded for good (the resumed iteration; 0 for a
            new run): the next row is ``start_step + 1``, and TensorBoard events of later
            steps are purged.
        run_id: The navrl run id (the W&B run id); "" = the run folder's name.

    Raises:
        TrackerUnavailable: ``wandb`` switched on without the wandb package (the message
            names the install); the learner opens its trackers before it joins the fleet.
    """
    run_dir = Path(run_dir)
    out: list[Tracker] = []
    for name in cfg.learner.trackers:
        try:
            if name == "tensorboard":
                # purge only where an earlier writer left events (a new run has none to hide)
                earlier = any(run_dir.glob("events.out.tfevents.*"))
                out.append(TensorBoardTracker(run_dir, start_step + 1 if earlier else None))
            elif name == "wandb":
                from rl_service.config.schema import to_dict

                w, rid = cfg.learner.wandb, run_id or run_dir.resolve().name
                config = to_dict(cfg)
                out.append(WandbTracker(run_dir, rid, w.project, w.entity, w.name, w.mode, config))
            else:  # the config's pattern admits no other name
                raise ValueError(f"learner.trackers: unknown tracker {name!r}")
        except TrackerUnavailable as exc:
            if name != "tensorboard":  # switched on by hand: say so before anything starts
                raise
            _warn(f"{exc}; no event files are written")  # the default: the run goes on
        except Exception as exc:  # noqa: BLE001 (e.g. W&B online without a login)
            _warn(f"tracker {name} failed to start ({type(exc).__name__}: {exc}); it is off")
    return Trackers(out)


def _warn(text: str) -> None:
    print(f"navrl learner: {text}", file=sys.stderr, flush=True)

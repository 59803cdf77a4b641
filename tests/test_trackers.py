"""Trackers (learner.grpo.trackers): TensorBoard event files read back, W&B offline runs."""

from __future__ import annotations

import glob
import json
import struct
import sys
from pathlib import Path

import pytest

from learner.grpo.trackers import (
    TensorBoardTracker,
    Trackers,
    TrackerUnavailable,
    open_trackers,
    scalars,
)
from rl_service.config import load_config

pytest.importorskip("tensorboard")  # the test extra installs it

ROW = {  # the shape of a learner metrics row: per family, per token group, and non-scalars
    "iteration": 3,
    "policy_version": 2,
    "sr": 0.25,
    "sr/vln": 0.5,
    "sr/tracking": 0.0,
    "entropy/l0": 1.75,
    "rolled/mixed": 0.625,
    "update_skipped": False,
    "drawn": ["vln:1000001", "tracking:1000002"],
    "run_id": "abc",
}


def _events(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag of the run folder's event files: [(step, value)] in step order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run))
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def test_scalars_are_the_numeric_values_of_a_row():
    got = scalars({**ROW, "nested": {"a": 1, "b": "x"}, "none": None})
    assert got == {
        "iteration": 3.0,
        "policy_version": 2.0,
        "sr": 0.25,
        "sr/vln": 0.5,
        "sr/tracking": 0.0,
        "entropy/l0": 1.75,
        "rolled/mixed": 0.625,
        "update_skipped": 0.0,
        "nested/a": 1.0,
    }  # no lists, strings or None


def test_tensorboard_event_files_hold_every_scalar_at_its_iteration(tmp_path):
    tracker = TensorBoardTracker(tmp_path)
    for it in (1, 2, 3):
        tracker.log({**ROW, "iteration": it, "sr/vln": it / 10}, step=it)
    tracker.close()
    assert list(tmp_path.glob("events.out.tfevents.*"))  # beside metrics.jsonl
    ev = _events(tmp_path)
    assert set(ev) == set(scalars(ROW))  # every scalar, per family and token group
    assert ev["sr/vln"] == [
        (1, pytest.approx(0.1)),
        (2, pytest.approx(0.2)),
        (3, pytest.approx(0.3)),
    ]
    assert ev["entropy/l0"] == [(1, 1.75), (2, 1.75), (3, 1.75)]
    assert ev["iteration"] == [(1, 1.0), (2, 2.0), (3, 3.0)]


def test_a_resumed_run_writes_each_iteration_once(tmp_path):
    """A run checkpointed at 3 and killed after logging 5 resumes at 3 and redoes 4 and 5."""
    cfg = load_config(None)
    with open_trackers(cfg, tmp_path, start_step=0) as first:
        for it in range(1, 6):
            first.log({"loss": float(it)}, step=it)
    with open_trackers(cfg, tmp_path, start_step=3) as second:  # the resume
        for it in range(4, 8):
            second.log({"loss": 10.0 * it}, step=it)
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 2
    assert _events(tmp_path)["loss"] == [
        (1, 1.0),
        (2, 2.0),
        (3, 3.0),
        (4, 40.0),  # the redone iterations' values, once each
        (5, 50.0),
        (6, 60.0),
        (7, 70.0),
    ]


def test_a_failing_tracker_is_named_once_and_dropped(capsys):
    class Broken:
        name = "broken"

        def log(self, row, step):
            raise OSError("disk full")

        def close(self):
            raise AssertionError("a dropped tracker is not closed")

    class Good:
        name = "good"
        steps: list[int] = []
        closed = False

        def log(self, row, step):
            self.steps.append(step)

        def close(self):
            self.closed = True

    good = Good()
    trackers = Trackers([Broken(), good])
    for step in (1, 2, 3):
        trackers.log({"x": 1.0}, step)  # never raises
    trackers.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "navrl learner: tracker broken failed in log (OSError: disk full); "
        "it is off for the rest of this run"
    ]
    assert good.steps == [1, 2, 3] and good.closed


def test_wandb_on_without_its_package_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    cfg = load_config(None, ["learner.trackers=[tensorboard, wandb]"])
    with pytest.raises(TrackerUnavailable, match=r"'wandb' needs the wandb package \(pip inst"):
        open_trackers(cfg, tmp_path)


def test_the_default_tensorboard_without_its_package_warns_and_goes_on(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    cfg = load_config(None)
    assert cfg.learner.trackers == ("tensorboard",)  # on by default
    trackers = open_trackers(cfg, tmp_path)
    assert trackers.trackers == []
    trackers.log({"x": 1.0}, 1)
    err = capsys.readouterr().err
    assert "'tensorboard' needs the tensorboard package (pip install 'navrl[track]'" in err
    assert not list(tmp_path.glob("events.out.tfevents.*"))


def test_no_trackers_when_the_list_is_empty(tmp_path):
    with open_trackers(load_config(None, ["learner.trackers=[]"]), tmp_path) as trackers:
        trackers.log({"x": 1.0}, 1)
    assert list(tmp_path.iterdir()) == []


def _wandb_history(run_file: str) -> list[dict]:
    """The history rows of an offline ``run-<id>.wandb`` file.

    The file is a LevelDB-style record log: a 7-byte header, then 32 KiB blocks of records,
    each crc32, length, type (1 full, 2 first, 3 middle, 4 last piece) and data, a protobuf
    ``Record``.
    """
    from wandb.proto import wandb_internal_pb2 as pb

    data, pos, buf, rows = Path(run_file).read_bytes(), 7, b"", []
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:  # the block's tail is padding
            pos += left
            continue
        _, n, kind = struct.unpack("<IHB", data[pos : pos + 7])
        buf, pos = buf + data[pos + 7 : pos + 7 + n], pos + 7 + n
        if kind in (1, 4):  # a full record, or the last piece of one
            rec = pb.Record()
            rec.ParseFromString(buf)
            if rec.WhichOneof("record_type") == "history":
                items = rec.history.item
                rows.append(
                    {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in items}
                )
            buf = b""
    return rows


def test_wandb_offline_writes_its_run_folder(tmp_path, monkeypatch):
    wandb = pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    cfg = load_config(None, ["learner.trackers=[wandb]", "learner.wandb.project=navrl-test"])
    with open_trackers(cfg, tmp_path, run_id="0123abcd") as trackers:
        for it in (1, 2):
            trackers.log({**ROW, "iteration": it, "sr/vln": it / 4}, step=it)
    wandb.teardown()  # the W&B service writes the run file out (at exit in the learner)
    runs = glob.glob(str(tmp_path / "wandb" / "offline-run-*-0123abcd" / "run-0123abcd.wandb"))
    assert len(runs) == 1  # the run folder under <run_dir>/wandb, id = the navrl run id
    rows = _wandb_history(runs[0])
    assert [(r["_step"], r["sr/vln"], r["entropy/l0"]) for r in rows] == [
        (1, 0.25, 1.75),
        (2, 0.5, 1.75),
    ]
    assert "drawn" not in rows[0] and "run_id" not in rows[0]


@pytest.mark.slow
def test_the_learner_writes_event_files_and_a_restart_continues_them(assets, tmp_path):
    """Real processes (tests/fleet.py's fleet): iteration 1, a restart runs 2."""
    from tests.fleet import Fleet

    fleet = Fleet(assets, tmp_path)
    try:
        run = tmp_path / "run"
        assert fleet.learner(run, 1).wait(timeout=150) == 0, fleet.log("learner")
        assert fleet.learner(run, 2).wait(timeout=150) == 0, fleet.log("learner")
    finally:
        fleet.stop()
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    ev = _events(run)
    assert set(scalars(rows[0])) <= set(ev)  # every scalar of the row
    assert any(t.startswith("sr/") for t in ev) and any(t.startswith("entropy/") for t in ev)
    for tag in ("episodes", "policy_version", "sr"):
        assert ev[tag] == [(r["iteration"], pytest.approx(scalars(r)[tag])) for r in rows]

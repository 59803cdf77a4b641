"""Progress of the per-family processes (rl_service.runtime) and of SFT (learner.sft)."""

from __future__ import annotations

import io
import os
import re
import sys
from pathlib import Path

import pytest

from learner.sft.train import sft_eta, sft_progress_line
from rl_service.config import load_config
from rl_service.runtime import progress
from rl_service.runtime.child import FunctionSpec
from rl_service.runtime.parallel import WorkerFailed, run_per_task
from rl_service.runtime.progress import (
    FamilyProgress,
    ProgressBoard,
    StatusLine,
    eta_s,
)

# A family's process: reports i/n episodes, each time waiting until the parent has shown
# that count (the test's stream drops a flag file), so every report is seen, on no timer.
CHILD = """
import json, os, sys, time
from rl_service.runtime.progress import report_progress
spec = json.load(sys.stdin)["kwargs"]  # the function spec the parent wrote
task, n, flags = spec["task"], spec["n"], spec["flags"]
report_progress(task, 0, n, "episodes")
for i in range(1, n + 1):
    report_progress(task, i, n, "episodes", f"SR {i / n:.2f}")
    t = time.monotonic()
    while not os.path.exists(os.path.join(flags, f"{task}-{i}")) and time.monotonic() - t < 20:
        time.sleep(0.01)
sys.exit(int(os.environ.get("EXIT_" + task, "0")))
"""


class Stream(io.StringIO):
    """The parent's stream: drops a flag file for each ``<task> ... i/n episodes`` shown."""

    def __init__(self, flags: Path, live: bool = False) -> None:
        super().__init__()
        self.flags, self.live = flags, live

    def write(self, s: str) -> int:
        for task, i in re.findall(r"(\w+): (\d+)/\d+ episodes", s):
            (self.flags / f"{task}-{i}").touch()
        return super().write(s)

    def isatty(self) -> bool:
        return self.live


def _run(tmp_path: Path, stream: Stream, tasks=("vln", "objectnav"), n=3, **kw) -> None:
    flags = stream.flags
    run_per_task(
        load_config(None),
        tmp_path,
        tasks,
        lambda task, config: FunctionSpec("child", {"task": task, "n": n, "flags": str(flags)}),
        len(tasks),
        "eval",
        command=(sys.executable, "-c", CHILD),
        stream=stream,
        **kw,
    )


def test_the_parent_shows_each_familys_reports_as_plain_lines(tmp_path):
    stream = Stream(tmp_path)
    _run(tmp_path, stream, status_every_s=0.05)
    lines = stream.getvalue().splitlines()
    assert "\x1b" not in stream.getvalue()  # not a terminal: plain lines
    for task in ("vln", "objectnav"):
        mine = [ln for ln in lines if ln.startswith(f"eval {task}:")]
        assert mine[0].startswith(f"eval {task}: started (pid ")
        counts = [int(m) for ln in mine for m in re.findall(r": (\d+)/3 episodes", ln)]
        assert counts == [0, 1, 2, 3] or counts == [1, 2, 3]  # each shown once, in order
        shown = [ln for ln in mine if ": 2/3 episodes" in ln][0]
        # after 2 of 3: a rate from the reports and an ETA; the child's note at the end
        pattern = r"episodes/(s|min), ETA [\dhms]+, elapsed [\dhms]+, SR 0\.67$"
        assert re.search(pattern, shown), shown
        assert re.fullmatch(rf"eval {task}: done, 3/3 episodes in [\dhms]+, SR 1\.00", mine[-1])
    assert not list(tmp_path.glob("*.yaml"))  # the shared config file is gone


def test_the_live_display_redraws_one_line_per_family_in_place(tmp_path):
    stream = Stream(tmp_path, live=True)
    _run(tmp_path, stream, tasks=("vln", "objectnav", "tracking"), n=2)
    out = stream.getvalue()
    assert "\x1b[3F" in out  # back up over the three lines of the block, redrawn
    final = out.rsplit("\x1b[3F", 1)[1].split("\n")[:3]
    assert [ln.removeprefix("\x1b[2K").split(",")[0] for ln in final] == [
        "eval vln: done",
        "eval objectnav: done",
        "eval tracking: done",
    ]
    assert "started (pid" not in out  # the block shows the states; no separate lines


def test_a_failed_family_is_named_with_its_exit_status(tmp_path, monkeypatch):
    monkeypatch.setenv("EXIT_objectnav", "3")
    stream = Stream(tmp_path)
    with pytest.raises(WorkerFailed, match=r"eval: workers failed: objectnav \(exit 3\)"):
        _run(tmp_path, stream, n=1, status_every_s=0.05)
    text = stream.getvalue()
    assert re.search(r"eval objectnav: failed \(exit 3\) after \d+s", text)
    assert "eval vln: done, 1/1 episodes" in text  # the other family ran to its end


def test_eta_against_hand_computed_values():
    # First report at t=10 s with 0 done, latest at t=40 s with 3 done: 3 items in 30 s is
    # 0.1 item/s; 7 of 10 left is 70 s from t=40, so 65 s at t=45.
    assert eta_s((10.0, 0), (40.0, 3), 10, now=45.0) == pytest.approx(65.0)
    # A resumed family: its first report already counts 20 done by an earlier run; 10 more
    # in 50 s is 0.2/s, so the 70 left take 350 s. (20 + 10 over 50 s would say 117 s.)
    assert eta_s((0.0, 20), (50.0, 30), 100, now=50.0) == pytest.approx(350.0)
    assert eta_s((0.0, 5), (9.0, 5), 10, now=9.0) is None  # no item yet: no rate
    assert eta_s((0.0, 0), (10.0, 9), 10, now=100.0) == 0.0  # overdue: 0, not negative


def test_family_line_with_a_fake_clock():
    fam = FamilyProgress("pool", state="running", pid=7, started=0.0)
    assert fam.line("pool", 4.0) == "pool pool: running (pid 7, 4s)"
    fam.update({"done": 0, "total": 40, "unit": "candidates"}, 5.0)
    fam.update({"done": 4, "total": 40, "unit": "candidates", "note": "mixed 3"}, 125.0)
    # 4 in 120 s: 2.0/min; 36 left: 1080 s after t=125, 1075 s at t=130
    assert fam.line("pool", 130.0) == (
        "pool pool: 4/40 candidates, 2.0 candidates/min, ETA 17m55s, elapsed 2m10s, mixed 3"
    )


def test_plain_board_prints_a_family_only_when_its_progress_changed():
    now = [0.0]
    out = io.StringIO()
    board = ProgressBoard(
        ["vln"], "collect", out, live=False, status_every_s=10, clock=lambda: now[0]
    )
    board.started("vln", 1)
    board.report("vln", {"done": 1, "total": 4, "unit": "episodes"})
    for t in (5.0, 10.0, 20.0, 30.0):  # due at 10 (changed), 20 and 30 (unchanged)
        now[0] = t
        board.tick()
    board.report("vln", {"done": 2, "total": 4, "unit": "episodes"})
    now[0] = 40.0
    board.tick()
    lines = out.getvalue().splitlines()
    assert [ln.split(",")[0] for ln in lines] == [
        "collect vln: started (pid 1)",
        "collect vln: 1/4 episodes",
        "collect vln: 2/4 episodes",
    ]


def test_report_progress_is_a_no_op_without_a_parent(monkeypatch):
    monkeypatch.delenv(progress.PROGRESS_FD_ENV, raising=False)
    monkeypatch.setattr(progress, "_channel_checked", False)
    progress.report_progress("vln", 1, 2)  # nothing to write to, nothing raised
    assert progress._channel is None


def test_report_progress_survives_a_parent_that_went_away(monkeypatch):
    r, w = os.pipe()
    os.close(r)
    monkeypatch.setenv(progress.PROGRESS_FD_ENV, str(w))
    monkeypatch.setattr(progress, "_channel_checked", False)
    try:
        progress.report_progress("vln", 1, 2)  # EPIPE: the reports stop, the work goes on
        assert progress._channel is None
    finally:
        os.close(w)


def test_sft_eta_is_whichever_limit_ends_first():
    # 100 steps in 60 s is 0.6 s a step; 3900 more steps take 2340 s, but 1500 - 60 = 1440 s
    # of budget are left: the budget ends the run.
    assert sft_eta(100, 4000, 60.0, 1500.0) == (pytest.approx(1440.0), "time budget")
    # 100 more steps at 0.6 s take 60 s, well inside the budget: max_steps ends it.
    assert sft_eta(100, 200, 60.0, 1500.0) == (pytest.approx(60.0), "max_steps")
    line = sft_progress_line(100, 4000, 60.0, 1500.0)
    assert line == (
        "sft 1m00s/25m00s of the time budget, step 100 (max_steps 4000), "
        "ETA 24m00s (time budget ends it)"
    )
    assert sft_progress_line(100, 200, 60.0, 1500.0) == (
        "sft step 100/200, 1m00s (time budget 25m00s), ETA 1m00s (max_steps ends it)"
    )


def test_status_line_prints_plain_lines_every_few_seconds_off_a_terminal():
    """Off a terminal: the first update, then one every 10 s, then the held-back last one."""
    out, now = io.StringIO(), [0.0]
    line = StatusLine(out, every_s=10.0, clock=lambda: now[0])
    assert not line.live  # a StringIO is no terminal
    for t, text in [(0, "a"), (4, "b"), (10, "c"), (15, "d"), (18, "e")]:
        now[0] = t
        line.update(text)
    line.close()
    assert out.getvalue() == "a\nc\ne\n"  # b and d were superseded before their turn
    assert "\r" not in out.getvalue()


def test_status_line_rewrites_in_place_on_a_terminal():
    out = io.StringIO()
    line = StatusLine(out, live=True)
    line.update("step 1, loss 18.80")
    line.update("step 11")  # shorter: padded over the longer line
    line.close()
    assert out.getvalue() == "\rstep 1, loss 18.80\rstep 11           \n"

"""supervisord's restart rules in :class:`rl_service.app.fleet.supervise.Supervision`.

A fake runner (processes that exit when the test says) and a fake clock: failed starts within
startsecs go BACKOFF with a growing delay and FATAL after startretries + 1 in a row; a crash
after startsecs restarts at once and resets the count; autorestart ``unexpected`` keeps a
learner that exited 0 EXITED; a lost actor is a crash; stop goes in reverse priority order.
"""

from __future__ import annotations

from rl_service.app.fleet.programs import Program
from rl_service.app.fleet.supervise import Supervision


class FakeRunner:
    """Processes as dict entries: ``exit(name, status)`` ends the running one."""

    def __init__(self) -> None:
        self.running: dict[str, dict] = {}
        self.spawned: list[str] = []
        self.stopped: list[list[str]] = []
        self.refuse: set[str] = set()

    def spawn(self, program):
        if program.name in self.refuse:
            raise RuntimeError("no node has its resources")
        self.spawned.append(program.name)
        h = {"name": program.name, "status": "running", "pid": 100 + len(self.spawned)}
        self.running[program.name] = h
        return h

    def poll(self, h):
        return (False, None) if h["status"] == "running" else (True, h["status"])

    def where(self, h):
        return "node-a", h["pid"], f"actor-{h['pid']}"

    def stop(self, handles, timeout_s):
        self.stopped.append([h["name"] for h in handles])
        for h in handles:
            h["status"] = 0
        return [0 for _ in handles]

    def exit(self, name, status):
        self.running[name]["status"] = status


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _programs():
    return [
        Program("router", ["r"], 1, "true", "router"),
        Program("worker0", ["w"], 20, "true", "workers"),
        Program("learner", ["l"], 30, "unexpected", "learner", 1),
    ]


def _sup(startretries=3):
    runner, clock = FakeRunner(), Clock()
    sup = Supervision(_programs(), runner, startsecs=10, startretries=startretries, clock=clock)
    sup.start()
    return sup, runner, clock


def _state(sup, name):
    return sup.records[name].state


def test_running_after_startsecs_and_a_crash_then_is_restarted_at_once():
    sup, runner, clock = _sup()
    assert [_state(sup, n) for n in ("router", "worker0", "learner")] == ["STARTING"] * 3
    clock.t += 10
    sup.tick()
    assert _state(sup, "worker0") == "RUNNING" and _state(sup, "learner") == "RUNNING"
    runner.exit("worker0", -9)  # SIGKILL of a running worker
    sup.tick()
    rec = sup.records["worker0"]
    assert rec.state == "STARTING" and rec.restarts == 1 and rec.exit_status == -9
    assert "crashed (exit status -9)" in rec.said and rec.pid == 104
    assert runner.spawned.count("worker0") == 2


def test_failed_starts_back_off_and_go_fatal_after_startretries():
    sup, runner, clock = _sup(startretries=2)
    delays = []
    for attempt in range(1, 4):  # three exits within startsecs: 1 start + 2 retries
        clock.t += 3
        runner.exit("worker0", 1)
        sup.tick()
        rec = sup.records["worker0"]
        assert rec.failed_starts == attempt
        if attempt <= 2:
            assert rec.state == "BACKOFF"
            delays.append(rec.retry_at - clock.t)
            clock.t += attempt - 0.5
            sup.tick()
            assert rec.state == "BACKOFF"  # not yet: supervisord waits n s after the n-th
            clock.t += 0.5
            sup.tick()
            assert rec.state == "STARTING" and rec.restarts == attempt
            assert rec.said.startswith("restarted (exited after 3.0 s (exit status 1); failed ")
    assert delays == [1, 2]
    rec = sup.records["worker0"]
    assert rec.state == "FATAL" and "3 times in a row: FATAL" in rec.said
    clock.t += 100
    sup.tick()
    assert rec.state == "FATAL" and runner.spawned.count("worker0") == 3  # never again
    assert sup.done("worker0")


def test_running_resets_the_failed_start_count():
    sup, runner, clock = _sup(startretries=1)
    clock.t += 2
    runner.exit("worker0", 1)
    sup.tick()  # failed start 1 of 2
    clock.t += 1
    sup.tick()  # retried
    clock.t += 10
    sup.tick()  # up for startsecs: RUNNING, count reset
    assert _state(sup, "worker0") == "RUNNING" and sup.records["worker0"].failed_starts == 0
    clock.t += 2
    runner.exit("worker0", 1)  # a crash of a running program: restarted, not FATAL
    sup.tick()
    clock.t += 2
    runner.exit("worker0", 1)  # that restart fails within startsecs: failed start 1
    sup.tick()
    assert _state(sup, "worker0") == "BACKOFF"


def test_learner_exit_0_stays_exited_a_crash_restarts_a_lost_actor_is_a_crash():
    sup, runner, clock = _sup()
    clock.t += 10
    sup.tick()
    runner.exit("learner", 0)  # its iterations done
    sup.tick()
    assert _state(sup, "learner") == "EXITED" and sup.done("learner")
    assert runner.spawned.count("learner") == 1
    runner.exit("router", 0)  # autorestart true: even exit 0 is restarted
    runner.exit("worker0", None)  # its actor died
    sup.tick()
    assert _state(sup, "router") == "STARTING" and _state(sup, "worker0") == "STARTING"
    assert "lost (its actor died)" in sup.records["worker0"].said


def test_a_program_ray_cannot_place_is_a_failed_start():
    runner, clock = FakeRunner(), Clock()
    runner.refuse.add("worker0")
    sup = Supervision(_programs(), runner, startsecs=10, startretries=0, clock=clock)
    sup.start()
    rec = sup.records["worker0"]
    assert rec.state == "FATAL" and "no node has its resources" in rec.said


def test_stop_goes_in_reverse_priority_and_starts_nothing_more():
    sup, runner, clock = _sup()
    clock.t += 2
    runner.exit("worker0", 1)
    sup.tick()  # worker0 in BACKOFF
    sup.stop(timeout_s=5)
    assert runner.stopped == [["learner"], ["router"]]  # worker0 had no process
    assert {r["state"] for r in sup.rows()} == {"STOPPED"}
    assert sup.records["router"].said == "stopped (exit status 0)"
    clock.t += 100
    sup.tick()
    assert runner.spawned.count("worker0") == 1

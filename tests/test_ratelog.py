"""The rate-limited log: one line per reason per interval, the lines held back counted."""

import pytest

from rl_service.runtime.ratelog import RateLimitedLog


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_one_line_per_reason_per_interval_and_the_count_of_the_rest():
    lines, clock = [], _Clock()
    log = RateLimitedLog(lines.append, every_s=10.0, clock=clock)
    assert log("malformed result", "a") is True  # the first of a reason: at once
    assert log("malformed result", "b") is False  # 0 s later: counted only
    clock.t += 4.0
    assert log("malformed result", "c") is False  # 4 s later: counted only
    assert log("wrong sender", "x") is True  # another reason has its own interval
    clock.t += 6.0  # 10 s after "a": the next line of the reason, with the 2 held back
    assert log("malformed result", "d") is True
    clock.t += 1.0
    log("malformed result", "e")  # held: 1
    log("malformed result", "f")  # held: 2
    log.flush()
    assert lines == [
        "a",
        "x",
        "d (2 more malformed result suppressed in the last 10 s)",
        "2 more malformed result suppressed",
    ]
    assert log.total == {"malformed result": 6, "wrong sender": 1}
    log.flush()  # nothing held any more
    assert len(lines) == 4


def test_reasons_past_the_bound_share_one_slot():
    lines, clock = [], _Clock()
    log = RateLimitedLog(lines.append, every_s=10.0, clock=clock, max_reasons=2)
    for k in range(5):  # 5 reasons, 2 tracked: the 3rd to 5th share "other"
        log(f"reason {k}", f"line {k}")
    assert lines == ["line 0", "line 1", "line 2"]  # "other" written once, then held
    assert log.total == {"reason 0": 1, "reason 1": 1, "other": 3}


def test_a_negative_interval_is_an_error():
    with pytest.raises(ValueError, match="every_s"):
        RateLimitedLog(print, every_s=-1)

"""``navrl bench load``: its fairness figures by hand, and a short real run (slow).

The fairness of a run comes from the workers' request records ``(t_sent, t_replied,
decisions, status)``; the real run starts a router and a server and checks that every
request got a reply, that past capacity the server refuses with "server busy", and that
the report is complete.
"""

import pytest

from rl_service.app.bench.load import fairness


def test_fairness_by_hand():
    records = {
        "a": [(0.0, 1.0, 2, "ok"), (1.0, 2.0, 2, "ok")],  # 4 decisions
        "b": [(0.0, 3.0, 2, "ok")],  # 2 decisions; waited 3 s while a was served twice
        "c": [(0.5, 0.6, 0, "busy")],  # refused: 0 decisions
    }
    f = fairness(records)
    # x = [4, 2, 0]: Jain = (4 + 2 + 0)^2 / (3 * (16 + 4 + 0)) = 36 / 60 = 0.6
    assert f["jain_index"] == pytest.approx(0.6)
    assert f["min_share"] == pytest.approx(0.0)  # even share 2: 0 / 2
    assert f["max_share"] == pytest.approx(2.0)  # 4 / 2
    assert f["max_wait_while_others_served_s"] == pytest.approx(3.0)
    # during b's wait (0, 3): a's replies at 1.0 and 2.0 were served (b's own at 3.0 is not)
    assert f["max_others_served_during_one_wait"] == 2


def test_even_service_has_a_jain_index_of_one():
    records = {w: [(0.0, 1.0, 2, "ok")] for w in "abcd"}
    f = fairness(records)
    assert f["jain_index"] == pytest.approx(1.0)
    assert f["min_share"] == f["max_share"] == pytest.approx(1.0)


@pytest.mark.slow
def test_a_short_load_run_answers_every_request(tmp_path):
    from rl_service.app.bench import load

    report = load.run((8,), 4.0, root=tmp_path)
    r = report["runs"]["8"]
    assert r["requests_by_status"]["timeout"] == 0 and r["decisions"] > 0, r
    assert r["fairness"]["jain_index"] > 0
    assert set(r["rss_mb"]) == {"server", "router"}
    over = r["past_capacity"]
    assert over["every_request_answered"], over
    assert over["requests_by_status"]["busy"] > 0, over  # 8 workers, room for 2
    assert "server busy" in over["refusal_message"]
    assert set(r["exit_codes"].values()) == {0}, r["exit_codes"]

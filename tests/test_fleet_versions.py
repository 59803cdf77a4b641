"""The synchronous loop's version guard in :class:`learner.grpo.fleet.Fleet` (no network).

At ``learner.max_staleness`` 0 a result with a decision older than its job's
``policy_version`` (a server that swapped late) is refused and its job retried as an
infrastructure failure; the asynchronous loop's step (``require_version`` off) takes it, its
gate judges staleness. :meth:`Fleet.await_servers` waits for lagging servers, bounded, and
names the ones still behind when it gives up. A fake session stands in for zenoh.
"""

import threading
import types

import numpy as np

from learner.grpo.fleet import Fleet, Pump
from rl_service.config import load_config
from rl_service.net.keys import Keys
from rl_service.net.messages import RolloutJob, RolloutResult, encode
from rl_service.tokens.vocab import Vocabulary

CFG = load_config(None, [])
VOCAB = Vocabulary.from_config(CFG.tokens)
JOB = RolloutJob(
    job_id="it3-0-7", iteration=3, seed=7, task="vln", scene_id="house-train-0001",
    scene_hash="h", group_size=2, group_indices=(0, 1), policy_version=3, prefix_len=3,
    sample=True,
)  # fmt: skip


class _Session:
    """Enough of a zenoh session for Fleet: subscriptions and puts go nowhere."""

    def __init__(self) -> None:
        self.puts: list[str] = []

    def liveliness(self):
        return types.SimpleNamespace(declare_subscriber=lambda *a, **k: None)

    def declare_subscriber(self, *a, **k):
        return None

    def put(self, key, *a, **k):
        self.puts.append(str(key))


def _result(group: int, versions) -> RolloutResult:
    t = len(versions)
    tokens = np.array(
        [[VOCAB.token(f, 1) for f in ("apos", "opos", "act_L0", "act_L1", "act_L2")]] * t,
        np.int32,
    )
    return RolloutResult(
        job_id=JOB.job_id, iteration=3, seed=7, group_index=group, worker_id="w0", task="vln",
        scene_hash="h", instruction="go", tokens=tokens,
        logprobs=np.full((t, 5), -2.0, np.float32),
        policy_versions=np.asarray(versions, np.int64), events=np.zeros(t, np.uint8),
        frames=np.zeros((t, 96, 96, 3), np.uint8), metrics={}, reward=0.5, reward_terms={},
        success=False,
    )  # fmt: skip


def _fleet() -> tuple[Fleet, Pump]:
    fleet = Fleet(_Session(), Keys("t"), CFG, threading.Event(), None, lambda: ("", 0, 3))
    disp = fleet.dispatcher()
    disp.worker_joined("w0")
    return fleet, Pump(disp, list(disp.submit([JOB])))


def _deliver(fleet: Fleet, pump: Pump, result: RolloutResult, require: bool) -> None:
    opened = types.SimpleNamespace(body=encode(result), sender="sim_worker/w0")
    fleet.results.put((RolloutResult, opened))
    fleet.step(pump, lambda msg: True, wait_s=0.0, require_version=require)


def test_a_result_served_partly_by_the_old_version_is_refused_and_run_again():
    fleet, pump = _fleet()
    _deliver(fleet, pump, _result(0, [3, 2, 3]), require=True)  # decision 1 by v2 < v3
    assert pump.got == [] and fleet.stale_refused == 1
    assert pump.disp.infra_failures == 1 and pump.disp.backing_off == 1  # a retry, no attempt
    assert pump.disp.outstanding == 2 and not pump.disp.dropped
    _deliver(fleet, pump, _result(1, [3, 3]), require=True)  # all of v3: taken
    assert [r.group_index for r in pump.got] == [1] and fleet.stale_refused == 1


def test_the_asynchronous_step_takes_older_decisions_for_its_gate():
    fleet, pump = _fleet()
    _deliver(fleet, pump, _result(0, [3, 2, 3]), require=False)
    assert [r.group_index for r in pump.got] == [0] and fleet.stale_refused == 0


def test_await_servers_waits_for_a_lagging_server_and_names_it_when_it_gives_up(capsys):
    fleet, _ = _fleet()
    calls = []

    def lagging(version):  # behind for three looks, then swapped
        calls.append(version)
        return {"s1": version - 1} if len(calls) <= 3 else {}

    fleet.lagging_servers = lagging
    assert fleet.await_servers(3, timeout_s=30.0) < 30.0 and calls == [3, 3, 3, 3]
    assert "s1" not in capsys.readouterr().err
    fleet.lagging_servers = lambda version: {"s1": 2}  # never swaps
    waited = fleet.await_servers(3, timeout_s=0.3)
    assert waited >= 0.3 and fleet.swap_wait_s >= 0.3
    err = capsys.readouterr().err
    assert "inference server s1 (v2) still announces an older version than v3 0.3 s" in err
    t = CFG.transport
    assert fleet.swap_timeout_s() == t.member_timeout_s + 2 * t.announce_every_s

"""The probe task of ``navrl bench learn``: protocol, determinism, known answers, chance.

Also the sim worker's simulator selection (``sim.simulator``) and one worker job on probe
simulators, driven by a fake policy that reads the frame (it always succeeds) and by one
that ignores it (chance).
"""

import numpy as np
import pytest

from rl_service.config import load_config
from rl_service.interfaces import SceneSimulator
from rl_service.net.messages import EVENT_STOP, InferenceReply, RolloutJob
from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary
from sim_worker.probe_sim import (
    CHANCE,
    DECISIONS,
    TASK,
    ProbeSim,
    parse_probe_scene,
    probe_scene_hash,
)

CFG = load_config(None, ["sim.simulator=probe"])


def _sim(scene: str = "probe-train-0003") -> ProbeSim:
    sim = ProbeSim(CFG)
    sim.load_scene(scene)
    return sim


def _turn(side: int) -> np.ndarray:
    """A [10, 3] chunk whose final heading is 0.5 rad toward ``side`` (+1 left, -1 right)."""
    wp = np.zeros((10, 3))
    wp[:, 0] = np.linspace(0.05, 0.5, 10)
    wp[:, 2] = side * np.linspace(0.05, 0.5, 10)
    return wp


def _read_side(frame: np.ndarray) -> int:
    """What the frame shows, read by hand: the cue is the only bright region (+1 left)."""
    bright = frame.max(axis=2) > 150  # [H, W]; the background is at most 80
    cols = np.flatnonzero(bright.any(axis=0))
    return 1 if cols.mean() < frame.shape[1] / 2 else -1


def test_protocol_and_scene_ids():
    sim = ProbeSim(CFG)
    assert isinstance(sim, SceneSimulator)
    assert sim.scene_hash == ""
    assert sim.load_scene("probe-train-0007") is True
    assert sim.load_scene("probe-train-0007") is False
    assert (
        sim.scene_hash
        == probe_scene_hash("probe-train-0007")
        == _sim("probe-train-0007").scene_hash
    )
    assert probe_scene_hash("probe-train-0007") != probe_scene_hash("probe-train-0008")
    assert parse_probe_scene("probe-val_unseen-0012") == ("val_unseen", 12)
    for bad in ("house-train-0001", "probe-train-7", "probe-test-0001"):
        with pytest.raises(ValueError, match=bad):
            sim.load_scene(bad)
    with pytest.raises(ValueError, match="vln"):
        sim.reset("vln", 0)
    with pytest.raises(RuntimeError, match="reset"):
        ProbeSim(CFG).execute(_turn(1), False)


def test_deterministic_per_scene_and_seed():
    def episode(scene, seed):
        sim = _sim(scene)
        frames = [sim.reset(TASK, seed)[0]]
        for _ in range(DECISIONS - 1):
            frames.append(sim.execute(sim.expert().waypoints, False).frame)
        return np.stack(frames)

    a = episode("probe-train-0001", 5)
    assert a.shape == (DECISIONS, CFG.sim.image_height, CFG.sim.image_width, 3)
    assert a.dtype == np.uint8
    np.testing.assert_array_equal(a, episode("probe-train-0001", 5))
    assert not np.array_equal(a, episode("probe-train-0001", 6))
    assert not np.array_equal(a, episode("probe-train-0002", 5))


def test_the_correct_turn_succeeds_and_a_wrong_turn_or_a_stop_fails():
    sim = _sim()
    frame, instruction = sim.reset(TASK, 11)
    assert instruction
    for k in range(DECISIONS):  # the frame fixes the answer: read it, turn toward it
        label = sim.expert()
        side = _read_side(frame)
        assert np.sign(label.waypoints[-1, 2]) == side and not label.stop
        step = sim.execute(_turn(side), False)
        frame = step.frame
        assert step.done == (k == DECISIONS - 1)
    assert step.terminated and not step.truncated
    assert step.metrics["success"] == 1.0 and step.reward == 1.0
    assert step.reward_terms["reward_total"] == step.reward
    with pytest.raises(RuntimeError):
        sim.expert()  # the episode is over

    frame, _ = sim.reset(TASK, 11)
    side = _read_side(frame)
    step = sim.execute(_turn(side), False)
    step = sim.execute(_turn(-_read_side(step.frame)), False)  # second decision wrong
    assert step.terminated and step.metrics["success"] == 0.0
    assert step.reward == pytest.approx(1 / DECISIONS)  # the fraction that was correct

    frame, _ = sim.reset(TASK, 11)
    step = sim.execute(_turn(_read_side(frame)), True)  # a stop ends it, whatever the turn
    assert step.terminated and step.events & EVENT_STOP and step.reward == 0.0
    assert step.metrics["success"] == 0.0


def test_budget_below_the_episode_truncates():
    sim = ProbeSim(load_config(None, ["sim.max_steps=2", "rewards.vln.t0=2"]))
    sim.load_scene("probe-train-0000")
    sim.reset(TASK, 3)
    assert not sim.execute(sim.expert().waypoints, False).done
    step = sim.execute(sim.expert().waypoints, False)
    assert step.truncated and not step.terminated and step.metrics["success"] == 0.0


def test_chance_by_hand():
    """A policy that ignores the frame succeeds 1/8 of the time, whatever it plays.

    The cue sides are 3 independent fair coins per episode, so any fixed sequence of turns
    matches all 3 with probability 1/2^3 = 0.125. Over 2000 seeds the binomial standard
    error is sqrt(0.125 * 0.875 / 2000) = 0.0074; the test allows 4 of them.
    """
    assert CHANCE == 0.5**DECISIONS == 0.125
    sim = _sim()
    for plan in ((1, 1, 1), (-1, 1, -1)):
        wins = 0
        for seed in range(2000):
            sim.reset(TASK, seed)
            for side in plan:
                step = sim.execute(_turn(side), False)
                if step.done:
                    break
            wins += int(step.metrics["success"])
        assert abs(wins / 2000 - 0.125) < 4 * 0.0074, (plan, wins)


def test_worker_builds_the_configured_simulator():
    from sim_worker.episode_sim import MujocoEpisodeSim
    from sim_worker.worker import simulator_factory

    make = simulator_factory(CFG)
    assert isinstance(make(), ProbeSim)
    make = simulator_factory(load_config())
    a, b = make(), make()
    assert isinstance(a, MujocoEpisodeSim) and a.sim.cache is b.sim.cache


def _reply_of(req, rows) -> InferenceReply:
    """A reply of these token rows (prefix L = 1), each emitted token at log-prob -1."""
    tokens = np.asarray(rows, np.int32)
    lps = np.where(tokens >= 0, -1.0, 0.0).astype(np.float32)
    return InferenceReply(request_id=req.request_id, policy_version=0, tokens=tokens,
                          logprobs=lps)  # fmt: skip


def _probe_job(seed: int, g: int, codebook: str) -> RolloutJob:
    """A sampling job of G rollouts of one probe seed, prefix length 1."""
    return RolloutJob(
        job_id=f"j{seed}", iteration=0, seed=seed, task=TASK, scene_id="probe-train-0001",
        scene_hash=probe_scene_hash("probe-train-0001"), group_size=g,
        group_indices=tuple(range(g)), policy_version=0, prefix_len=1, sample=True,
        codebook_hash=codebook,
    )  # fmt: skip


def test_worker_job_on_probe_sims_with_frame_reading_and_frame_blind_policies():
    """run_job with a fake inference server that answers by reading each frame (all G
    rollouts succeed) or with a fixed left turn (about chance)."""
    from sim_worker.worker import run_job, simulator_factory

    tok = RVQTokenizer.fit(synthetic_chunks(400), codebook_size=16, iters=2, refine_rounds=0)
    cfg = load_config(
        None, ["sim.simulator=probe", "tokens.codebook_size=16", "rvq.codebook_size=16"]
    )
    vocab = Vocabulary.from_config(cfg.tokens)
    heading = tok.decode_waypoints(np.arange(16)[:, None])[:, -1, 2]  # [K] rad
    code = {1: int(heading.argmax()), -1: int(heading.argmin())}
    assert heading[code[1]] > 0 > heading[code[-1]]

    def reply(req, read: bool) -> InferenceReply:
        rows = []
        for frame in req.frames:
            side = _read_side(frame) if read else 1
            rows.append([vocab.token("apos", 0), vocab.token("opos", 0),
                         vocab.token("act_L0", code[side]), -1, -1])  # fmt: skip
        return _reply_of(req, rows)

    def job(seed: int) -> RolloutJob:
        return _probe_job(seed, 4, tok.codebook_hash)

    make = simulator_factory(cfg)
    sims = [make()]
    results = run_job(job(1), sims, lambda r: reply(r, True), tok, vocab, "w", make_sim=make)
    assert len(sims) == 4 and all(isinstance(s, ProbeSim) for s in sims)
    assert [r.success for r in results] == [True] * 4
    assert all(r.reward == 1.0 and len(r.events) == DECISIONS for r in results)
    assert results[0].scene_hash == probe_scene_hash("probe-train-0001")
    wins = sum(
        r.success
        for seed in range(200)
        for r in run_job(job(seed), sims, lambda r: reply(r, False), tok, vocab, "w")[:1]
    )
    assert abs(wins / 200 - CHANCE) < 4 * np.sqrt(CHANCE * (1 - CHANCE) / 200)


def test_episodes_that_end_on_a_jobs_last_step_are_released_with_the_next_request():
    """The server caches each episode's frames until a request lists it as finished; the
    episodes of a job all end on its last step, so the worker carries them to its next
    request (once a frame-cache leak that filled the server after ~90 probe iterations)."""
    from sim_worker.worker import JobError, _Stats, run_job, simulator_factory

    tok = RVQTokenizer.fit(synthetic_chunks(400), codebook_size=16, iters=2, refine_rounds=0)
    cfg = load_config(
        None, ["sim.simulator=probe", "tokens.codebook_size=16", "rvq.codebook_size=16"]
    )
    vocab = Vocabulary.from_config(cfg.tokens)
    seen = []

    def reply(req) -> InferenceReply:
        seen.append(req)
        row = [vocab.token("apos", 0), vocab.token("opos", 0), vocab.token("act_L0", 0), -1, -1]
        return _reply_of(req, [row] * len(req.frames))

    def job(seed: int) -> RolloutJob:
        return _probe_job(seed, 2, tok.codebook_hash)

    make, stats = simulator_factory(cfg), _Stats()
    sims = [make()]
    first = {r.group_index for r in run_job(job(1), sims, reply, tok, vocab, "w", stats, make)}
    ids = set(seen[0].episode_ids)
    ended_last = ids - {e for req in seen for e in req.finished_episodes}
    assert first == {0, 1} and ended_last  # some ended on the job's last step, unreleased
    assert set(stats.unreleased) == ended_last
    n = len(seen)
    run_job(job(2), sims, reply, tok, vocab, "w", stats, make)
    assert ended_last <= set(seen[n].finished_episodes)  # the next job's first request

    def broken(req):
        seen.append(req)
        raise TimeoutError("no server")

    stats.unreleased = []
    with pytest.raises(JobError):
        run_job(job(3), sims, broken, tok, vocab, "w", stats, make)
    assert set(stats.unreleased) == set(seen[-1].episode_ids)  # a failed job's too


def test_a_request_cannot_end_another_workers_episodes():
    from inference_server.cache import EpisodeCache

    cache = EpisodeCache(capacity=8, timeout_s=100.0)
    cache.start("a-1", "wa", "go", 0.0)
    cache.start("b-1", "wb", "go", 0.0)
    assert cache.evict(["a-1", "b-1"], 1.0, worker="wa") == 1
    assert set(cache.entries) == {"b-1"}

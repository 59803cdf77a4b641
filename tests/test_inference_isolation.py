"""One bad request never fails another: the inference server's admission, retry and bounds.

The in-process :class:`InferenceService` is fed real encoded requests with a randomly
initialised tiny policy; "correct" for a good request means the reply it gets when served
alone by a fresh service (greedy decoding, so no sampler state is involved). The last test
runs the server process loop (:func:`inference_server.server.main`, in a thread) behind a
real zenoh router and talks to it with the test's own zenoh session.
"""

import dataclasses
import queue
import threading

import numpy as np
import pytest
import torch

from inference_server.admission import ServiceLimits
from inference_server.service import InferenceService
from rl_service.config import InferenceConfig, load_config
from rl_service.net.messages import InferenceReply, InferenceRequest, decode, encode
from rl_service.net.signing import LearnerSigner
from rl_service.net.weights import split_weights
from rl_service.policy import NavVLM, TorchPolicy
from rl_service.tokens.vocab import Vocabulary
from tests.fakes import LEARNER, learner_sets

SETS = ["policy.preset=tiny", "rvq.codebook_size=16", "tokens.codebook_size=16"]
KEY = b"test-fleet-key"  # the fleet key: the envelope only
INSIDER = LearnerSigner.generate()  # an insider's own key pair (it has the fleet key too)


@pytest.fixture(scope="module")
def policy():
    cfg = load_config(None, SETS)
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    return TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)


def _frames(n: int, seed: int, side: int = 96) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, side, side, 3), dtype=np.uint8)


def _request(rid, worker, episodes, step=0, frames=None, seed=0, **kw) -> InferenceRequest:
    n = len(episodes)
    fields = {
        "request_id": rid,
        "worker_id": worker,
        "episode_ids": tuple(episodes),
        "step_index": np.full(n, step, np.int32),
        "frames": _frames(n, seed) if frames is None else frames,
        "instructions": tuple(f"go to the {e}" for e in episodes),
        "prefix_len": 3,
        "sample": False,
        "finished_episodes": (),
    }
    return InferenceRequest(**{**fields, **kw})


def _limits(**kw) -> ServiceLimits:
    return dataclasses.replace(ServiceLimits.from_config(InferenceConfig()), **kw)


def _serve(service, *requests) -> list[InferenceReply]:
    return [decode(r, InferenceReply) for r in service.handle([encode(q) for q in requests])]


def _alone(policy, *requests) -> list[InferenceReply]:
    """Each request's reply from its own fresh service: what a correct reply is."""
    return [_serve(InferenceService(policy), q)[0] for q in requests]


def _same(a: InferenceReply, b: InferenceReply) -> bool:
    return (
        a.ok
        and b.ok
        and a.request_id == b.request_id
        and np.array_equal(a.tokens, b.tokens)
        and np.allclose(a.logprobs, b.logprobs, atol=1e-4)
    )


def test_a_request_of_the_wrong_frame_shape_leaves_the_good_ones_correct(policy):
    service = InferenceService(policy)
    good1 = _request("g1", "wa", ["a0", "a1"], seed=1)
    good2 = _request("g2", "wb", ["b0"], seed=2)
    bad = _request("bad", "wc", ["c0"], frames=_frames(1, 3, side=64))
    r1, rbad, r2 = _serve(service, good1, bad, good2)
    assert not rbad.ok and rbad.request_id == "bad"
    assert "expected uint8 frames of shape [B, 96, 96, 3]" in rbad.error
    assert "got uint8 [1, 64, 64, 3]" in rbad.error
    want1, want2 = _alone(policy, good1, good2)
    assert _same(r1, want1) and _same(r2, want2)
    assert "c0" not in service.cache.entries  # the refused request left no trace
    assert service.stats.refused == 1 and service.stats.batch_retries == 0
    # the good episodes go on to their next step with the same service
    (nxt,) = _serve(service, _request("g1s1", "wa", ["a0", "a1"], step=1, seed=4))
    assert nxt.ok and nxt.tokens.shape == (2, 5)


def test_a_batch_whose_forward_pass_fails_is_retried_request_by_request(policy, monkeypatch):
    service = InferenceService(policy)
    real = policy.context

    def poisoned(inputs):  # passes admission, fails inside the forward pass
        if any(i.instruction == "poison" for i in inputs):
            raise RuntimeError("poisoned context")
        return real(inputs)

    monkeypatch.setattr(policy, "context", poisoned)
    good1 = _request("g1", "wa", ["a0"], seed=1)
    good2 = _request("g2", "wb", ["b0", "b1"], seed=2)
    bad = _request("bad", "wc", ["c0"], instructions=("poison",))
    r1, rbad, r2 = _serve(service, good1, bad, good2)
    assert rbad.error == "inference failed: RuntimeError: poisoned context"
    assert service.stats.batch_retries == 1 and service.stats.refused == 0
    assert "c0" not in service.cache.entries and {"a0", "b0", "b1"} <= set(service.cache.entries)
    monkeypatch.undo()
    want1, want2 = _alone(policy, good1, good2)
    assert _same(r1, want1) and _same(r2, want2)


def test_an_oversized_or_malformed_request_is_refused_with_a_clear_error(policy):
    service = InferenceService(policy, limits=_limits(max_batch=4, max_instruction_bytes=32))
    big = _request("big", "wa", [f"e{i}" for i in range(5)])
    wordy = _request("wordy", "wb", ["w0"], instructions=("x" * 33,))
    good = _request("good", "wc", ["g0"], seed=5)
    rbig, rwordy, rgood = _serve(service, big, wordy, good)
    assert rbig.error == (
        "InferenceRequest.episode_ids: expected at most inference.max_batch = 4 episodes per "
        "request, got 5"
    )
    assert "instructions.0: expected at most inference.max_instruction_bytes = 32" in rwordy.error
    assert "got 33" in rwordy.error
    assert _same(rgood, _alone(policy, good)[0])
    # step order against the history cache, episode ownership, one episode per window
    skip, other, twice1, twice2 = _serve(
        service,
        _request("skip", "wc", ["g0"], step=2),
        _request("other", "wz", ["g0"], step=1),
        _request("t1", "wd", ["d0"]),
        _request("t2", "wd", ["d0"]),
    )
    assert "episode 'g0': expected step 1 (or 0 again), got 2" in skip.error
    assert "episode 'g0' belongs to worker 'wc'" in other.error
    assert twice1.ok and "also in another request of this batch" in twice2.error
    assert "not cached" in _serve(service, _request("new", "wc", ["zz"], step=3))[0].error


def test_the_frame_cache_is_bounded_and_forgets_vanished_episodes(policy):
    clock = [0.0]
    service = InferenceService(
        policy, cache_timeout_s=10.0, limits=_limits(max_cached_episodes=3), clock=lambda: clock[0]
    )
    (first,) = _serve(service, _request("r1", "wa", ["a0", "a1", "a2"]))
    assert first.ok and len(service.cache.entries) == 3
    (full,) = _serve(service, _request("r2", "wb", ["b0"]))
    assert not full.ok
    assert "room for 1 new episodes in the frame cache" in full.error
    assert "holds 3 of inference.max_cached_episodes = 3" in full.error
    # a finished_episodes notice makes room
    (done,) = _serve(service, _request("r3", "wa", ["a0", "a1"], step=1, finished_episodes=("a2",)))
    assert done.ok and len(service.cache.entries) == 2
    (fits,) = _serve(service, _request("r4", "wb", ["b0"]))
    assert fits.ok and len(service.cache.entries) == 3
    # episodes that vanish without a notice expire after cache_timeout_s, making room
    clock[0] = 11.0
    (later,) = _serve(service, _request("r5", "wc", ["c0", "c1", "c2"]))
    assert later.ok and set(service.cache.entries) == {"c0", "c1", "c2"}


def _state_bytes(policy, **changes) -> bytes:
    from safetensors.torch import save

    state = {k: v.detach().clone().contiguous() for k, v in policy.model.state_dict().items()}
    state.update(changes)
    return save(state)


def _offer_all(service, chunks) -> bool:
    return [service.offer_weights(c) for c in chunks][-1]


def test_signed_bytes_that_do_not_load_are_counted_and_the_old_weights_serve_on(policy):
    from safetensors.torch import save

    service = InferenceService(policy, LEARNER.verifier)
    good = _request("g", "wa", ["a0"], seed=1)
    before = _serve(service, good)[0]
    snapshot = {k: v.clone() for k, v in policy.model.state_dict().items()}
    name, tensor = next(iter(policy.model.state_dict().items()))
    others = {k: v.contiguous() for k, v in policy.model.state_dict().items() if k != name}
    bad_payloads = {
        "not safetensors": b"these are signed bytes but not safetensors",  # SafetensorError
        "truncated": _state_bytes(policy)[:-100],
        "wrong shape": save({**others, name: torch.zeros(3, 3)}),
        "missing tensor": save(others),
        "non-finite": _state_bytes(policy, **{name: torch.full_like(tensor, float("nan"))}),
    }
    for version, (what, payload) in enumerate(bad_payloads.items(), start=5):
        assert _offer_all(service, split_weights(payload, version, LEARNER, chunk_bytes=2**16)), (
            what
        )
        assert not service.apply_pending_weights(), what
        assert service.stats.weight_load_errors == version - 4, what
        assert f"weight update v{version} not loadable" in service.stats.last_error
    assert service.stats.weight_updates == 0 and policy.policy_version == 0
    for k, v in policy.model.state_dict().items():
        assert torch.equal(v, snapshot[k]), f"{k} changed by a refused update"
    (served,) = _serve(service, _request("g1", "wa", ["a0"], step=1, seed=2))
    assert served.ok and served.policy_version == 0  # the server serves on, old weights
    assert _same(_serve(InferenceService(policy), good)[0], before)
    assert _offer_all(service, split_weights(_state_bytes(policy), 20, LEARNER, chunk_bytes=2**16))
    assert service.apply_pending_weights() and policy.policy_version == 20
    policy.policy_version = 0


def test_a_chunk_flood_is_rejected_on_arrival_and_a_legit_version_still_lands(policy):
    limits = _limits(max_weight_chunk_bytes=2**16, max_weight_chunks_in_flight=64)
    service = InferenceService(policy, LEARNER.verifier, limits=limits)
    legit = split_weights(_state_bytes(policy), 3, LEARNER, chunk_bytes=2**16)
    forged = split_weights(b"\x00" * 2**20, 10**9, INSIDER, chunk_bytes=2**16)
    flood = [
        *forged,  # far-future version, another key
        *(dataclasses.replace(c, signature="") for c in forged),  # unsigned
        *split_weights(b"\x01" * 2**17, 10**9 + 1, LEARNER, chunk_bytes=2**17),  # over the size
        *split_weights(b"\x02" * 65 * 2**10, 10**9 + 2, LEARNER, chunk_bytes=2**10),  # 65 chunks
    ]
    assert len(legit) > 1
    held = 0
    for k, chunk in enumerate(legit):
        for bogus in flood[k :: len(legit)]:  # the flood, interleaved with the legit chunks
            assert service.offer_weights(bogus) is False
            assert service._assembler.held_bytes == held  # nothing of it is kept
        done = service.offer_weights(chunk)
        held += len(chunk.data)
    assert done and service.stats.weight_rejections == len(flood)
    assert service.apply_pending_weights() and policy.policy_version == 3
    policy.policy_version = 0


def test_over_real_zenoh_a_bad_request_and_a_chunk_flood_leave_the_server_serving(
    policy, tmp_path, monkeypatch
):
    import time

    from inference_server.server import ServerArgs, main
    from rl_service.net.envelope import FleetAuth
    from rl_service.net.keys import Keys
    from rl_service.net.messages import StatusRecord
    from rl_service.net.transport import free_port, open_session, put_message, subscribe
    from rl_service.policy import save_policy

    ckpt = tmp_path / "policy.safetensors"
    save_policy(policy, ckpt, "")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(None, [*SETS, *learner_sets()])
    keys = Keys(cfg.transport.namespace)
    monkeypatch.setenv(cfg.transport.shared_key_env, KEY.decode())
    records: queue.Queue = queue.Queue()
    stop = threading.Event()

    auth = FleetAuth.from_config(cfg.transport, "learner/test")

    def status(pred, timeout=60.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            opened = records.get(timeout=max(0.01, deadline - time.monotonic()))
            rec = decode(opened.body, StatusRecord)
            if pred(rec.metrics):
                return rec.metrics

    def ask(*requests) -> list[InferenceReply]:  # all sent before any reply is read
        key = keys.infer("s0")
        sealed = [auth.seal(key, encode(q)) for q in requests]
        pending = [client.get(key, payload=data, timeout=60) for data in sealed]
        out = []
        for data, replies in zip(sealed, pending, strict=True):
            reply = next(iter(replies)).ok
            opened = auth.open(key, bytes(reply.payload.to_bytes()), bound_to=auth.mac_of(data))
            out.append(decode(opened.body, InferenceReply))
        return out

    def publish(chunks) -> None:
        for chunk in chunks:
            put_message(client, keys.weights(), chunk, auth)

    with (
        open_session(cfg.transport, mode="router", listen=[ep], connect=[]),
        open_session(cfg.transport, mode="client", connect=[ep], listen=[]) as client,
    ):
        subscribe(client, keys.status_all(), auth, records.put)
        args = ServerArgs("s0", str(ckpt), (ep,), status_every_s=0.05)
        server = threading.Thread(target=main, args=(cfg, args, stop))
        server.start()
        try:
            status(lambda m: True)  # it publishes status once its queryable is declared
            good = _request("g", "wa", ["a0"], seed=1)
            bad = _request("bad", "wb", ["b0"], frames=_frames(1, 2, side=64))
            rgood, rbad = ask(good, bad)
            assert _same(rgood, _alone(policy, good)[0])
            assert "expected uint8 frames of shape [B, 96, 96, 3]" in rbad.error
            # a flood of forged far-future chunks, then signed garbage, then the real weights
            publish(split_weights(b"\x00" * 2**20, 10**9, INSIDER, chunk_bytes=2**16))
            publish(split_weights(b"signed, but not safetensors", 5, LEARNER))
            m = status(lambda m: m["weight_load_errors"] == 1)
            assert m["weight_rejections"] == 16 and m["policy_version"] == 0
            # an unsealed request and an unsealed chunk are dropped before decoding, counted
            assert not list(client.get(keys.infer("s0"), payload=encode(good), timeout=2))
            client.put(keys.weights(), split_weights(_state_bytes(policy), 8, LEARNER)[0].encode())
            m = status(lambda m: m["auth_refused_unsigned"] == 2)
            assert m["weight_rejections"] == 16 and m["auth_refused"] == 2
            publish(split_weights(_state_bytes(policy), 7, LEARNER, chunk_bytes=2**18))
            status(lambda m: m["policy_version"] == 7)
            (again,) = ask(_request("g1", "wa", ["a0"], step=1, seed=3))
            assert again.ok and again.policy_version == 7
        finally:
            stop.set()
            server.join(timeout=30)
            policy.policy_version = 0
    assert not server.is_alive()

"""The inference server's weight checks: the version floor and the vision-encoder digest.

Version floor: genuine weights signed by the learner, but older than the server's
checkpoint or than the newest version of the same run and epoch it served (before a
restart too, from its floor file), are refused (a replay of old chunks). Vision digest: a
swap that leaves the vision encoder's tensors as they were keeps the cached frames (nothing
encoded again); one that moves them has every cached frame encoded again.
"""

import copy
import json

import numpy as np
import pytest
import torch

from inference_server.service import InferenceService
from inference_server.weights import VersionFloor, vision_digest
from rl_service.config import load_config
from rl_service.net.messages import InferenceReply, InferenceRequest, decode, encode
from rl_service.net.weights import split_weights
from tests.fakes import LEARNER
from tests.fleet import tiny_policy

SETS = ["policy.preset=tiny", "rvq.codebook_size=16", "tokens.codebook_size=16"]


def _chunks(policy, version: int, run: str = "r", epoch: int = 0):
    from safetensors.torch import save

    state = {k: v.detach().clone().contiguous() for k, v in policy.model.state_dict().items()}
    return split_weights(save(state), version, LEARNER, chunk_bytes=2**16, run_id=run, epoch=epoch)


def _offer(service, policy, version: int, run: str = "r", epoch: int = 0) -> bool:
    """Offer every chunk of a version; True when it was applied."""
    done = [service.offer_weights(c) for c in _chunks(policy, version, run, epoch)]
    return done[-1] and service.apply_pending_weights()


def _moved(policy, seed: int, vision: bool):
    """A copy with the vision encoder's tensors moved (``vision``), or all the others."""
    out = copy.deepcopy(policy)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in out.model.named_parameters():
            if name.startswith("vision.") == vision:
                p.add_(0.05 * torch.randn(p.shape, generator=g))
    return out


def _service(policy, floor=None):
    service = InferenceService(policy, LEARNER.verifier, seed=0, floor=floor)
    service.follow("r", 0)
    return service


def test_a_replay_of_older_genuine_weights_is_refused():
    cfg = load_config(None, SETS)
    served = tiny_policy(cfg)
    service = _service(served)
    assert _offer(service, served, 5)
    assert service.policy.policy_version == 5
    assert not _offer(service, served, 3)  # genuine, signed, older: a replay
    assert service.stats.weight_below_floor >= 1
    assert service.policy.policy_version == 5
    assert "expected version >= 5 of run 'r' epoch 0" in service.stats.last_error
    assert _offer(service, served, 6)
    assert _offer(service, served, 2, epoch=1)  # a newer epoch (the learner resumed): taken


def test_a_server_started_from_a_checkpoint_refuses_older_weights():
    cfg = load_config(None, SETS)
    served = tiny_policy(cfg)
    served.policy_version = 20  # its checkpoint's version
    service = _service(served)
    assert not _offer(service, served, 5)  # the insider case: v5 over a v20 checkpoint
    assert "the checkpoint this server started from" in service.stats.last_error
    assert service.policy.policy_version == 20
    assert _offer(service, served, 21)


def test_the_floor_survives_a_restart_through_its_file(tmp_path):
    cfg = load_config(None, SETS)
    path = tmp_path / "servers" / "infer0.floor.json"
    first = _service(tiny_policy(cfg), VersionFloor(0, path))
    assert _offer(first, first.policy, 7)
    assert json.loads(path.read_text()) == {"run_id": "r", "epoch": 0, "version": 7}
    fresh = tiny_policy(cfg)  # restarted: the checkpoint again (version 0), the same file
    second = _service(fresh, VersionFloor(fresh.policy_version, path))
    assert not _offer(second, fresh, 6)  # older than what it served before the restart
    assert second.policy.policy_version == 0
    assert _offer(second, fresh, 7)  # the learner's republish of its current version


def test_a_bad_floor_file_is_an_error_naming_it(tmp_path):
    path = tmp_path / "floor.json"
    path.write_text('{"run_id": "r", "epoch": "0"}')
    with pytest.raises(ValueError, match="floor.json: expected a version floor"):
        VersionFloor(0, path)
    path.write_text('{"run_id": "r", "epoch": 0, "version": -1}')
    with pytest.raises(ValueError, match="floor.json: expected epoch, version >= 0"):
        VersionFloor(0, path)


def _step(service, t: int, frames) -> InferenceReply:
    req = InferenceRequest(
        request_id=f"q{t}",
        worker_id="w0",
        episode_ids=("ep",),
        step_index=np.array([t], np.int32),
        frames=frames[t : t + 1],
        instructions=("go to the sofa",),
        prefix_len=3,
        sample=True,
        finished_episodes=(),
    )
    (reply,) = [decode(r, InferenceReply) for r in service.handle([encode(req)])]
    assert reply.ok, reply.error
    return reply


def test_only_a_swap_that_changes_the_vision_encoder_encodes_cached_frames_again():
    cfg = load_config(None, SETS)
    v0 = tiny_policy(cfg)
    service = _service(copy.deepcopy(v0))
    h, w, _ = v0.frame_shape
    frames = np.random.default_rng(0).integers(0, 256, (6, h, w, 3), dtype=np.uint8)
    for t in range(2):
        _step(service, t, frames)
    head_only = _moved(v0, 1, vision=False)
    assert vision_digest(head_only) == vision_digest(v0)  # the digest sees the vision only
    assert _offer(service, head_only, 1)
    _step(service, 2, frames)
    assert service.stats.frames_reencoded == 0  # the encoder did not change
    assert service.stats.vision_unchanged == 1
    with_vision = _moved(head_only, 2, vision=True)
    assert vision_digest(with_vision) != vision_digest(v0)
    assert _offer(service, with_vision, 2)
    _step(service, 3, frames)
    assert service.stats.frames_reencoded == 3  # steps 0, 1, 2 encoded again by the new one
    cached = service.cache.entries["ep"].frames
    with torch.no_grad():
        want = with_vision.encode_frames(torch.from_numpy(frames[:4]))  # [4, P, d]
    for s in range(4):
        torch.testing.assert_close(cached[s], want[s], rtol=1e-5, atol=1e-6)


def test_a_slow_swap_holds_verified_weights_for_its_delay_then_swaps():
    cfg = load_config(None, SETS)
    served = tiny_policy(cfg)
    now = [100.0]
    service = InferenceService(
        served, LEARNER.verifier, seed=0, clock=lambda: now[0], swap_delay_s=1.5
    )
    service.follow("r", 0)
    assert [service.offer_weights(c) for c in _chunks(served, 1)][-1]  # verified, pending
    now[0] += 1.0  # 1.0 s < 1.5 s: the old weights still serve
    assert not service.apply_pending_weights() and served.policy_version == 0
    now[0] += 0.5  # 1.5 s after it was verified: swapped
    assert service.apply_pending_weights() and served.policy_version == 1
    with pytest.raises(ValueError, match="swap_delay_s"):
        InferenceService(served, LEARNER.verifier, swap_delay_s=-1.0)

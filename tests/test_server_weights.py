"""The inference server's weight checks: the version floor and the vision-encoder digest.

Version floor: genuine weights signed by the learner, but older than the server's
checkpoint or than the newest version of the same run and epoch it served (before a
restart too, from its floor file), are refused (a replay of old chunks); a floor file that
is there but bad (each way it can be) stops the server, a missing one is no floor. Vision
digest: a swap that leaves the vision encoder's tensors as they were keeps the cached
frames (nothing encoded again); one that moves them has every cached frame encoded again.
"""

import copy
import json
import subprocess

import numpy as np
import pytest
import torch

from inference_server.service import InferenceService
from inference_server.weights import FLOOR_FILE_MAX_BYTES, VersionFloor, vision_digest
from rl_service.app.fleet.programs import infer_server_argv
from rl_service.config import load_config
from tests.fakes import LEARNER
from tests.fleet import fleet_env, tiny_policy
from tests.weights_helpers import SETS, chunks, moved, offer, serve_step


def _service(policy, floor=None):
    service = InferenceService(policy, LEARNER.verifier, seed=0, floor=floor)
    service.follow("r", 0)
    return service


def test_a_replay_of_older_genuine_weights_is_refused():
    cfg = load_config(None, SETS)
    served = tiny_policy(cfg)
    service = _service(served)
    assert offer(service, served, 5)
    assert service.policy.policy_version == 5
    assert not offer(service, served, 3)  # genuine, signed, older: a replay
    assert service.stats.weight_below_floor >= 1
    assert service.policy.policy_version == 5
    assert "expected version >= 5 of run 'r' epoch 0" in service.stats.last_error
    assert offer(service, served, 6)
    assert offer(service, served, 2, epoch=1)  # a newer epoch (the learner resumed): taken


def test_a_server_started_from_a_checkpoint_refuses_older_weights():
    cfg = load_config(None, SETS)
    served = tiny_policy(cfg)
    served.policy_version = 20  # its checkpoint's version
    service = _service(served)
    assert not offer(service, served, 5)  # the insider case: v5 over a v20 checkpoint
    assert "the checkpoint this server started from" in service.stats.last_error
    assert service.policy.policy_version == 20
    assert offer(service, served, 21)


def test_the_floor_survives_a_restart_through_its_file(tmp_path):
    cfg = load_config(None, SETS)
    path = tmp_path / "servers" / "infer0.floor.json"
    first = _service(tiny_policy(cfg), VersionFloor(0, path))
    assert offer(first, first.policy, 7)
    assert json.loads(path.read_text()) == {"run_id": "r", "epoch": 0, "version": 7}
    fresh = tiny_policy(cfg)  # restarted: the checkpoint again (version 0), the same file
    second = _service(fresh, VersionFloor(fresh.policy_version, path))
    assert not offer(second, fresh, 6)  # older than what it served before the restart
    assert second.policy.policy_version == 0
    assert offer(second, fresh, 7)  # the learner's republish of its current version


GOOD_FLOOR = '{"run_id": "r", "epoch": 1, "version": 7}'
BAD_FLOORS = {  # the file's bytes: what the error says
    "empty": (b"", "expected a version floor .* got JSONDecodeError"),
    "malformed": (b'{"run_id": "r", "epoch": 1,', "got JSONDecodeError"),
    "not UTF-8": (b'{"run_id": "\xff"}', "got UnicodeDecodeError"),
    "oversized": (
        GOOD_FLOOR.encode() + b" " * FLOOR_FILE_MAX_BYTES,
        f"got a file over {FLOOR_FILE_MAX_BYTES} bytes",
    ),
    "deeply nested": (b"[" * 60000, "expected a version floor .* got RecursionError"),
    "not an object": (b"[1, 2, 3]", "expected a version floor .* got a JSON list"),
    "a key missing": (b'{"run_id": "r", "epoch": 1}', r"got the keys \['epoch', 'run_id'\]"),
    "an extra key": (
        b'{"run_id": "r", "epoch": 1, "version": 7, "iteration": 3}',
        r"got the keys \['epoch', 'iteration', 'run_id', 'version'\]",
    ),
    "run_id not a string": (b'{"run_id": 5, "epoch": 1, "version": 7}', "run_id: expected a"),
    "epoch a string": (b'{"run_id": "r", "epoch": "1", "version": 7}', "epoch: expected an"),
    "NaN version": (b'{"run_id": "r", "epoch": 1, "version": NaN}', "NaN is not a version"),
    "infinite version": (
        b'{"run_id": "r", "epoch": 1, "version": -Infinity}',
        "-Infinity is not a version",
    ),
    "float version": (b'{"run_id": "r", "epoch": 1, "version": 7.0}', "got 7.0"),
    "bool version": (b'{"run_id": "r", "epoch": 1, "version": true}', "got True"),
    "negative version": (
        b'{"run_id": "r", "epoch": 1, "version": -1}',
        "version: expected an integer >= 0, got -1",
    ),
    "negative epoch": (
        b'{"run_id": "r", "epoch": -2, "version": 7}',
        "epoch: expected an integer >= 0, got -2",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FLOORS))
def test_a_present_but_bad_floor_file_stops_the_server_naming_it(tmp_path, case):
    """A floor file there but corrupt refuses the start (no silent floor 0: it guards
    against a replay of old weights); the error names the file and what is wrong."""
    data, says = BAD_FLOORS[case]
    path = tmp_path / "infer0.floor.json"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=f"infer0.floor.json: .*{says}") as err:
        VersionFloor(0, path)
    assert "a server does not start on a bad floor file" in str(err.value)


def test_a_floor_path_that_is_a_folder_or_a_dangling_link_stops_the_server(tmp_path):
    (tmp_path / "floor.json").mkdir()
    with pytest.raises(ValueError, match="floor.json: .*not a regular file"):
        VersionFloor(0, tmp_path / "floor.json")
    (tmp_path / "link.json").symlink_to(tmp_path / "gone.json")
    with pytest.raises(ValueError, match="link.json: .*not a regular file"):
        VersionFloor(0, tmp_path / "link.json")


def test_a_missing_floor_file_is_no_floor_and_one_at_the_bound_is_read(tmp_path):
    path = tmp_path / "servers" / "infer0.floor.json"
    floor = VersionFloor(3, path)  # a first start: only the checkpoint's version bounds
    assert floor.served is None and not path.exists()
    assert floor.refusal("r", 0, 3) == "" and "older version 2" in floor.refusal("r", 0, 2)
    path.parent.mkdir()
    path.write_bytes(GOOD_FLOOR.encode().ljust(FLOOR_FILE_MAX_BYTES))  # exactly the bound
    assert VersionFloor(0, path).served == ("r", 1, 7)


def test_only_a_swap_that_changes_the_vision_encoder_encodes_cached_frames_again():
    cfg = load_config(None, SETS)
    v0 = tiny_policy(cfg)
    service = _service(copy.deepcopy(v0))
    h, w, _ = v0.frame_shape
    frames = np.random.default_rng(0).integers(0, 256, (6, h, w, 3), dtype=np.uint8)
    for t in range(2):
        serve_step(service, t, frames)
    head_only = moved(v0, 1, vision=False)
    assert vision_digest(head_only) == vision_digest(v0)  # the digest sees the vision only
    assert offer(service, head_only, 1)
    serve_step(service, 2, frames)
    assert service.stats.frames_reencoded == 0  # the encoder did not change
    assert service.stats.vision_unchanged == 1
    with_vision = moved(head_only, 2, vision=True)
    assert vision_digest(with_vision) != vision_digest(v0)
    assert offer(service, with_vision, 2)
    serve_step(service, 3, frames)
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
    assert [service.offer_weights(c) for c in chunks(served, 1)][-1]  # verified, pending
    now[0] += 1.0  # 1.0 s < 1.5 s: the old weights still serve
    assert not service.apply_pending_weights() and served.policy_version == 0
    now[0] += 0.5  # 1.5 s after it was verified: swapped
    assert service.apply_pending_weights() and served.policy_version == 1
    with pytest.raises(ValueError, match="swap_delay_s"):
        InferenceService(served, LEARNER.verifier, swap_delay_s=-1.0)


def test_navrl_infer_server_with_a_bad_floor_file_exits_naming_it(assets, tmp_path):
    """The real ``navrl infer-server``: a corrupt floor file ends the start with status 2 and
    an error naming the file, before the policy is loaded and before any router is waited
    for (the endpoint below has no router)."""
    floor = tmp_path / "infer0.floor.json"
    floor.write_bytes(b'{"run_id": "r", "epoch": 1}')
    argv = infer_server_argv(
        "infer0", assets / "sft.safetensors", "tcp/127.0.0.1:9", floor_file=floor
    )
    done = subprocess.run(argv, env=fleet_env(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "infer0.floor.json: expected a version floor" in done.stderr
    assert "a server does not start on a bad floor file" in done.stderr

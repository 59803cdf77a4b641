"""Weights versions belong to a run: a server follows the learner's (run, epoch, version).

In-process :class:`InferenceService` with a tiny policy, fed signed chunks of several runs and
epochs; and the learner's epoch file (:func:`learner.grpo.process.start_epoch`).
"""

import json

import pytest
import torch

from inference_server.service import InferenceService
from learner.grpo.resume import EPOCH_FILE, start_epoch
from rl_service.config import load_config
from rl_service.net.weights import split_weights
from rl_service.policy import NavVLM, TorchPolicy
from rl_service.tokens.vocab import Vocabulary
from tests.fakes import LEARNER


@pytest.fixture()
def policy():
    cfg = load_config(
        None, ["policy.preset=tiny", "rvq.codebook_size=16", "tokens.codebook_size=16"]
    )
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    return TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)


def _payload(policy, fill: float | None = None) -> bytes:
    from safetensors.torch import save

    state = {k: v.detach().clone().contiguous() for k, v in policy.model.state_dict().items()}
    if fill is not None:
        state = {
            k: torch.full_like(v, fill) if v.is_floating_point() else v for k, v in state.items()
        }
    return save(state)


def _send(service, payload, version, run_id, epoch) -> bool:
    chunks = split_weights(payload, version, LEARNER, chunk_bytes=2**16, run_id=run_id, epoch=epoch)
    done = [service.offer_weights(c) for c in chunks][-1]
    return done and service.apply_pending_weights()


def _served(service):
    return service.served_run, service.served_epoch, service.policy.policy_version


def test_a_resumed_run_is_served_its_own_lower_version_and_older_epochs_are_refused(policy):
    service = InferenceService(policy, LEARNER.verifier)
    assert _served(service) == ("", 0, 0)  # the checkpoint's own weights
    assert _send(service, _payload(policy, 0.1), 12, "runA", 0)
    assert _served(service) == ("runA", 0, 12)
    # the learner was killed at version 12 and resumed from its checkpoint of version 10:
    # epoch 1 republishes version 10, which replaces the lost future's 12
    service.follow("runA", 1)
    assert _send(service, _payload(policy, 0.2), 10, "runA", 1)
    assert _served(service) == ("runA", 1, 10)
    assert float(next(iter(policy.model.parameters())).detach().flatten()[0]) == pytest.approx(0.2)
    # a signed version of the older epoch, however high its number, is refused
    assert not _send(service, _payload(policy, 0.3), 99, "runA", 0)
    assert service.stats.weight_stale > 0 and "older epoch 0" in service.stats.last_error
    assert _served(service) == ("runA", 1, 10)
    # within the epoch versions only go up
    assert not _send(service, _payload(policy, 0.3), 9, "runA", 1)
    assert _send(service, _payload(policy, 0.3), 11, "runA", 1)
    assert _served(service) == ("runA", 1, 11)


def test_a_new_run_takes_over_once_its_learner_is_announced(policy):
    service = InferenceService(policy, LEARNER.verifier)
    service.follow("runA", 3)
    assert _send(service, _payload(policy), 40, "runA", 3)
    assert not _send(service, _payload(policy), 0, "runB", 0)  # not announced yet
    assert "expected weights of the learner's current run 'runA'" in service.stats.last_error
    service.follow("runB", 0)  # its learner's announcement arrived
    assert _send(service, _payload(policy), 0, "runB", 0)
    assert _served(service) == ("runB", 0, 0)
    assert not _send(service, _payload(policy), 41, "runA", 3)  # the old run is over


def test_a_newer_epoch_is_taken_before_its_announcement_and_a_pending_stale_one_dropped(policy):
    service = InferenceService(policy, LEARNER.verifier)
    service.follow("runA", 0)
    assert _send(service, _payload(policy), 5, "runA", 0)
    assert _send(service, _payload(policy), 2, "runA", 1)  # the restarted learner republishes
    assert _served(service) == ("runA", 1, 2)
    chunks = split_weights(_payload(policy), 3, LEARNER, chunk_bytes=2**16, run_id="runA", epoch=1)
    assert [service.offer_weights(c) for c in chunks][-1]  # verified, waiting for a batch gap
    service.follow("runA", 2)  # meanwhile the learner restarted again
    assert not service.apply_pending_weights() and _served(service) == ("runA", 1, 2)
    assert service.policy.policy_version == 2


def test_start_epoch_makes_a_run_id_once_and_counts_starts(tmp_path):
    run_id, epoch = start_epoch(tmp_path, None)
    assert epoch == 0 and len(run_id) == 32
    assert json.loads((tmp_path / EPOCH_FILE).read_text()) == {"run_id": run_id, "epoch": 0}
    # killed before any checkpoint: the next start still takes a new epoch
    assert start_epoch(tmp_path, None) == (run_id, 1)
    # a state written by an epoch that epoch.json does not know (older file): past both
    assert start_epoch(tmp_path, {"run_id": run_id, "epoch": 7}) == (run_id, 8)
    other = tmp_path / "other"
    other.mkdir()
    assert start_epoch(other, None)[0] != run_id  # a new run folder is a new run
    fleet = tmp_path / "fleet"
    fleet.mkdir()
    assert start_epoch(fleet, None, "upsid") == ("upsid", 0)  # navrl up's transport.run_id
    assert start_epoch(fleet, None, "other") == ("upsid", 1)  # the run keeps its id


def test_replies_name_the_run_and_epoch_of_the_weights_that_made_them(policy):
    import numpy as np

    from rl_service.net.messages import InferenceReply, InferenceRequest, decode, encode

    service = InferenceService(policy, LEARNER.verifier)
    request = InferenceRequest(
        request_id="r", worker_id="w", episode_ids=("e",), step_index=np.zeros(1, np.int32),
        frames=np.zeros((1, 96, 96, 3), np.uint8), instructions=("go",), prefix_len=3,
        sample=False, finished_episodes=(),
    )  # fmt: skip
    (before,) = [decode(r, InferenceReply) for r in service.handle([encode(request)])]
    assert (before.run_id, before.epoch, before.policy_version) == ("", 0, 0)
    assert _send(service, _payload(policy), 6, "runA", 2)
    again = InferenceRequest(**{**{f: getattr(request, f) for f in (
        "worker_id", "step_index", "frames", "instructions", "prefix_len", "sample",
        "finished_episodes")}, "request_id": "r2", "episode_ids": ("e2",)})  # fmt: skip
    (after,) = [decode(r, InferenceReply) for r in service.handle([encode(again)])]
    assert (after.run_id, after.epoch, after.policy_version) == ("runA", 2, 6)

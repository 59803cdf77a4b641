"""Credentials scoped by role: only the learner's key pair makes jobs and weights acted on.

Every process holds the fleet key (the envelope), so an insider on a compromised simulator
host can seal anything. Jobs and weights must also carry the learner's Ed25519 signature
(rl_service.net.signing): a worker refuses a job without it, naming why, and runs nothing;
a server refuses weights without it and keeps its version. The legitimate learner's work.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from types import SimpleNamespace

import pytest

from rl_service.config import load_config
from rl_service.net.messages import RolloutJob, encode
from rl_service.net.signing import (
    LearnerSigner,
    SignatureError,
    learner_signer,
    learner_verifier,
    load_learner_key,
    sign_job,
    verify_job,
)
from tests.fakes import LEARNER

INSIDER = LearnerSigner.generate()  # holds the fleet key, not the learner's private key


def _job(**changes) -> RolloutJob:
    job = RolloutJob(
        job_id="it0-1", iteration=0, seed=7, task="objectnav", scene_id="s0",
        scene_hash="0" * 16, group_size=2, group_indices=(0, 1), policy_version=3,
        prefix_len=3, sample=True, run_id="run1", epoch=2,
    )  # fmt: skip
    return dataclasses.replace(job, **changes)


def test_a_job_verifies_only_under_the_learners_key_and_unchanged():
    signed = sign_job(_job(), LEARNER)
    verify_job(signed, LEARNER.verifier)
    assert len(signed.signature) == 128
    with pytest.raises(SignatureError, match="got no signature"):
        verify_job(_job(), LEARNER.verifier)
    with pytest.raises(SignatureError, match="got another signature"):
        verify_job(sign_job(_job(), INSIDER), LEARNER.verifier)
    for change in ({"seed": 8}, {"group_indices": (0,)}, {"run_id": "run2"}, {"epoch": 3}):
        moved = dataclasses.replace(signed, **change)  # a signed job edited on the way
        with pytest.raises(SignatureError):
            verify_job(moved, LEARNER.verifier)


def _serve(job: RolloutJob, sender: str = "learner/learner0"):
    from sim_worker.worker import WorkerArgs, _serve_job, _Stats

    ran: list[RolloutJob] = []
    stats = _Stats()
    opened = SimpleNamespace(sender=sender, role=sender.partition("/")[0], body=encode(job))

    def run(j):
        ran.append(j)
        return []

    _serve_job(opened, None, None, None, WorkerArgs("w0", "t"), stats, run, LEARNER.verifier)
    return ran, stats


def test_a_worker_refuses_a_job_the_learner_did_not_sign_and_runs_the_learners(capsys):
    for job, why in (
        (_job(), "got no signature"),
        (sign_job(_job(), INSIDER), "got another signature"),
        (dataclasses.replace(sign_job(_job(), LEARNER), seed=99), "got another signature"),
    ):
        ran, stats = _serve(job)
        assert ran == [] and stats.refused_jobs == 1 and not any(stats.failures.values())
        err = capsys.readouterr().err
        assert "navrl sim-worker w0: refused job it0-1 from learner/learner0" in err, err
        assert why in err, err
    ran, stats = _serve(sign_job(_job(), LEARNER))
    assert [j.job_id for j in ran] == ["it0-1"] and stats.refused_jobs == 0


def test_a_fresh_server_refuses_an_insiders_weights_keeps_its_version_takes_the_learners():
    """The issue's insider: a server freshly started from a v20 checkpoint was offered
    signed v5 weights; now signed means the learner's key pair."""
    from safetensors.torch import save

    from inference_server.service import InferenceService
    from rl_service.net.weights import split_weights
    from rl_service.policy import NavVLM, TorchPolicy
    from rl_service.tokens.vocab import Vocabulary

    cfg = load_config(None, ["rvq.codebook_size=16", "tokens.codebook_size=16"])
    vocab = Vocabulary.from_config(cfg.tokens)
    policy = TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)
    policy.policy_version = 20  # its checkpoint's
    service = InferenceService(policy, LEARNER.verifier)
    payload = save({k: v.contiguous() for k, v in policy.model.state_dict().items()})
    for chunk in split_weights(payload, 5, INSIDER, chunk_bytes=2**16):
        assert service.offer_weights(chunk) is False
    assert not service.apply_pending_weights() and policy.policy_version == 20
    assert service.stats.weight_rejections > 0
    assert "signed by the learner's key" in service.stats.last_error
    for chunk in split_weights(payload, 21, LEARNER, chunk_bytes=2**16):
        service.offer_weights(chunk)
    assert service.apply_pending_weights() and policy.policy_version == 21


def test_the_learners_key_file_is_private_made_once_and_must_match_the_config(tmp_path):
    path = tmp_path / "run" / "learner.key"
    first = load_learner_key(path)
    assert path.stat().st_mode & 0o777 == 0o600
    assert (tmp_path / "run" / "learner.pub").read_text().strip() == first.public_hex
    assert load_learner_key(path).public_hex == first.public_hex  # kept across restarts
    os.chmod(path, 0o644)
    with pytest.raises(ValueError, match="readable by others"):
        load_learner_key(path)
    os.chmod(path, 0o600)
    t = load_config(None, []).transport
    assert learner_signer(t, tmp_path / "run").public_hex == first.public_hex
    other = dataclasses.replace(t, learner_public_key=INSIDER.public_hex)
    with pytest.raises(ValueError, match="transport.learner_public_key: expected the public"):
        learner_signer(other, tmp_path / "run")
    given = dataclasses.replace(t, learner_key_file=str(tmp_path / "elsewhere.key"))
    assert learner_signer(given, tmp_path / "run").public_hex != first.public_hex
    assert Path(tmp_path / "elsewhere.pub").is_file()


def test_workers_and_servers_need_the_public_key_when_authenticated():
    t = load_config(None, []).transport
    with pytest.raises(ValueError, match="transport.learner_public_key: a simulator worker"):
        learner_verifier(t, "simulator worker")
    assert learner_verifier(dataclasses.replace(t, authenticate=False), "x") is None
    pub = dataclasses.replace(t, learner_public_key=LEARNER.public_hex)
    assert learner_verifier(pub, "x").public_hex == LEARNER.public_hex
    with pytest.raises(Exception, match="learner_public_key"):
        load_config(None, ["transport.learner_public_key=nothex"])


def test_navrl_up_makes_the_pair_on_the_learners_host_and_needs_the_key_elsewhere(tmp_path):
    from rl_service.app.fleet.keys import learner_public_key

    run = tmp_path / "run"
    a = load_config(None, ["fleet.roles=[router, infer, learner]", f"fleet.run_dir={run}"])
    public = learner_public_key(a)
    assert (run / "learner.key").stat().st_mode & 0o777 == 0o600  # the learner's alone
    assert (run / "learner.pub").read_text().strip() == public == learner_public_key(a)
    b = ["fleet.roles=[router, workers]", f"fleet.run_dir={tmp_path / 'b'}"]
    with pytest.raises(ValueError, match="a host without the learner must be given") as info:
        learner_public_key(load_config(None, b))
    assert "<run_dir>/learner.pub" in str(info.value) and not (tmp_path / "b").exists()
    given = load_config(None, [*b, f"transport.learner_public_key={public}"])
    assert learner_public_key(given) == public
    assert learner_public_key(load_config(None, ["fleet.roles=[router]"])) == ""

r"""The learner's own key pair: Ed25519 signatures on what only the learner may publish.

The fleet key (:mod:`rl_service.net.envelope`) is symmetric: every process holds it, so it
proves only that a message comes from *some* member of the fleet. Two kinds of message must
come from the learner itself, because every other process acts on them: rollout jobs (a
worker runs them) and weights (every inference server serves them). The learner signs
those with an Ed25519 key pair of its own (``cryptography``); every other process holds only
the public key, so a compromised simulator or inference host, fleet key and all, can neither
give a worker a job nor have a server apply weights. Both still travel in the fleet-key
envelope; the signature is a field of the message (``RolloutJob.signature``,
``WeightChunk.signature``), checked by the receiver before it acts on the message.

Where the keys live: the learner's private key is ``transport.learner_key_file``, by default
``<learner run dir>/learner.key`` (hex, mode 0600; made on the first start, or by ``navrl
up`` on the learner's host, which also writes ``<run_dir>/learner.pub``). The other processes
get the public key as ``transport.learner_public_key`` (64 hex digits), like the run id:
``navrl up`` fills it in on the learner's host, and a host without the learner must be given
it. With ``transport.authenticate`` on, a worker or server refuses to start without it.

What is signed (``tag`` separates the kinds, so one signature cannot stand for another):

- a job: ``b"navrl job v1\x00" + encode(job with signature "")``: every field, including its
  run id and epoch, so a job of another run does not verify;
- a weight chunk: see :func:`rl_service.net.weights.sign_chunk`.

Offers:
    LearnerSigner (the learner's private key), LearnerVerifier (the public key),
    SignatureError, learner_signer, learner_verifier, load_learner_key, sign_job, verify_job,
    JOB_TAG, SIGNATURE_HEX.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from rl_service.net.specs import MessageError

__all__ = [
    "JOB_TAG",
    "KEY_FILE",
    "PUBLIC_FILE",
    "SIGNATURE_HEX",
    "LearnerSigner",
    "LearnerVerifier",
    "SignatureError",
    "learner_signer",
    "learner_verifier",
    "load_learner_key",
    "sign_job",
    "verify_job",
]

JOB_TAG = b"navrl job v1\x00"
SIGNATURE_HEX = 128  # hex digits of an Ed25519 signature (64 bytes)
KEY_FILE = "learner.key"  # in the learner's run folder: its private key, hex, mode 0600
PUBLIC_FILE = "learner.pub"  # beside it: the public key, hex (what other hosts are given)


class SignatureError(MessageError):
    """A job or weights without a valid signature of the learner's key pair."""


class LearnerVerifier:
    """The learner's public key: checks signatures, cannot make them.

    Args:
        public: The raw 32-byte Ed25519 public key.
    """

    def __init__(self, public: bytes) -> None:
        if len(public) != 32:
            raise ValueError(f"expected a 32-byte Ed25519 public key, got {len(public)} bytes")
        self._key = Ed25519PublicKey.from_public_bytes(public)
        self.public_hex = public.hex()

    @classmethod
    def from_hex(cls, text: str) -> LearnerVerifier:
        """The verifier of a public key given as 64 hex digits.

        Raises:
            ValueError: Not 64 hex digits.
        """
        try:
            raw = bytes.fromhex(text.strip())
        except ValueError:
            raw = b""
        if len(raw) != 32:
            raise ValueError(
                f"learner public key: expected 64 hex digits (an Ed25519 public key), got "
                f"{text[:80]!r}"
            )
        return cls(raw)

    def verify(self, tag: bytes, data: bytes, signature: str, what: str) -> None:
        """Checks ``signature`` (hex) over ``tag + data``.

        Raises:
            SignatureError: It is missing, not hex, or not the learner's over these bytes;
                the message names ``what``.
        """
        if not signature:
            raise SignatureError(
                "signature", f"expected {what} signed by the learner's key, got no signature"
            )
        try:
            self._key.verify(bytes.fromhex(signature), tag + data)
        except (ValueError, InvalidSignature):
            raise SignatureError(
                "signature",
                f"expected {what} signed by the learner's key {self.public_hex[:16]}..., got "
                "another signature (not the learner's private key, or altered on the way)",
            ) from None


class LearnerSigner:
    """The learner's private key: signs jobs and weights.

    Args:
        private: The Ed25519 private key.
    """

    def __init__(self, private: Ed25519PrivateKey) -> None:
        self._key = private
        raw = private.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)
        self.verifier = LearnerVerifier(raw)
        self.public_hex = self.verifier.public_hex

    @classmethod
    def generate(cls) -> LearnerSigner:
        """A new random key pair."""
        return cls(Ed25519PrivateKey.generate())

    @classmethod
    def from_hex(cls, text: str) -> LearnerSigner:
        """The signer of a private key given as 64 hex digits (its 32-byte seed).

        Raises:
            ValueError: Not 64 hex digits.
        """
        try:
            raw = bytes.fromhex(text.strip())
        except ValueError:
            raw = b""
        if len(raw) != 32:
            raise ValueError("learner private key: expected 64 hex digits (an Ed25519 seed)")
        return cls(Ed25519PrivateKey.from_private_bytes(raw))

    def private_hex(self) -> str:
        """The private key as 64 hex digits (what :func:`load_learner_key` writes)."""
        from cryptography.hazmat.primitives.serialization import NoEncryption, PrivateFormat

        return self._key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption()).hex()

    def sign(self, tag: bytes, data: bytes) -> str:
        """The signature (hex) of ``tag + data``."""
        return self._key.sign(tag + data).hex()


def _write_private(path: Path, data: bytes) -> None:
    """``data`` into ``path``, readable by its owner alone (mode 0600 from creation)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


def load_learner_key(path: Path, create: bool = True) -> LearnerSigner:
    """The learner's key pair from ``path``; made there (mode 0600) when absent and ``create``.

    The public key is written beside it as ``<stem>.pub`` (what other hosts are given).

    Raises:
        ValueError: The file is absent (without ``create``), readable by others than its
            owner, or not a key.
    """
    path = Path(path)
    if not path.exists():
        if not create:
            raise ValueError(f"learner key: {path} does not exist")
        path.parent.mkdir(parents=True, exist_ok=True)
        signer = LearnerSigner.generate()
        _write_private(path, signer.private_hex().encode() + b"\n")
    else:
        mode = path.stat().st_mode & 0o777
        if mode & 0o077:
            raise ValueError(
                f"learner key: {path} is readable by others (mode {mode:o}); expected 0600 "
                f"(chmod 600 {path})"
            )
        try:
            signer = LearnerSigner.from_hex(path.read_text())
        except ValueError as exc:
            raise ValueError(f"learner key: {path}: {exc}") from None
    pub = path.with_suffix(".pub")
    if not pub.is_file() or pub.read_text().strip() != signer.public_hex:
        pub.write_text(signer.public_hex + "\n")
    return signer


def learner_signer(transport, run_dir: Path) -> LearnerSigner:
    """The learner's key pair: ``transport.learner_key_file``, else ``<run_dir>/learner.key``.

    Raises:
        ValueError: The file cannot be used, or ``transport.learner_public_key`` is set to
            another key's (the other processes would refuse everything this learner signs).
    """
    path = Path(transport.learner_key_file) if transport.learner_key_file else run_dir / KEY_FILE
    signer = load_learner_key(path)
    want = transport.learner_public_key
    if want and want != signer.public_hex:
        raise ValueError(
            f"transport.learner_public_key: expected the public key of {path} "
            f"({signer.public_hex}), got {want}: the fleet would refuse this learner's weights "
            "and jobs"
        )
    return signer


def learner_verifier(transport, role: str) -> LearnerVerifier | None:
    """The learner's public key for a process of ``role``; None when none is configured.

    Raises:
        ValueError: ``transport.authenticate`` is on and ``transport.learner_public_key`` is
            empty (the process could not tell the learner's jobs and weights from a forger's).
    """
    if transport.learner_public_key:
        return LearnerVerifier.from_hex(transport.learner_public_key)
    if transport.authenticate:
        raise ValueError(
            f"transport.learner_public_key: a {role} needs the learner's public key to check "
            "the weights and jobs it acts on: `navrl up` on the learner's host sets it; "
            "elsewhere pass --set transport.learner_public_key=$(cat <run_dir>/learner.pub) of "
            "the learner's host"
        )
    return None


def _job_bytes(job) -> bytes:
    from rl_service.net.wire import encode

    return encode(dataclasses.replace(job, signature=""))


def sign_job(job, signer: LearnerSigner):
    """``job`` (a :class:`~rl_service.net.messages.RolloutJob`) with the learner's signature."""
    return dataclasses.replace(job, signature=signer.sign(JOB_TAG, _job_bytes(job)))


def verify_job(job, verifier: LearnerVerifier) -> None:
    """Checks a job's signature.

    Raises:
        SignatureError: It is not signed by the learner (field ``signature``).
    """
    verifier.verify(JOB_TAG, _job_bytes(job), job.signature, f"job {job.job_id}")

"""A fleet's secrets and identity: its keys, its run id, and the key shim of its programs.

The fleet's HMAC key is taken from ``$NAVRL_FLEET_KEY`` or ``<run_dir>/fleet.key``, which a
host that runs the learner generates (mode 0600) (:func:`fleet_key`). The key never enters
supervisord.conf: ``navrl up`` writes it byte for byte into ``<run_dir>/supervised.key``
(mode 0600), and each program's command runs through ``python -m
rl_service.app.fleet.launch ENV_NAME KEY_FILE -- COMMAND...`` (:func:`exec_with_key`), which
puts the file's bytes into the environment variable and execs the program. A key that no
environment variable can carry is refused (:func:`check_fleet_key`).

The run id (:func:`resolve_run_id`): every program of a run gets the same
``transport.run_id`` (bound into every message MAC), the config's when set, else the id of
the run the folder holds (a resumed learner run keeps it), else a new random one. Logs are
per run (:func:`log_dir`). A client of a running fleet on its host sees the run's id and
key through :func:`fleet_transport`.

The learner's key pair (:func:`learner_public_key`, :mod:`rl_service.net.signing`): only the
learner signs weights and jobs, with a private key of its own in ``<run_dir>/learner.key``
(mode 0600, or ``transport.learner_key_file``), made here on a host with the learner role and
never given to any program but the learner; its public key (``<run_dir>/learner.pub``)
reaches every program as ``transport.learner_public_key``, which a host without the learner
must be given, like the run id.

Offers:
    fleet_key, write_private, check_fleet_key, exec_with_key, resolve_run_id,
    learner_public_key, log_dir, fleet_transport, KEY_FILE, RUN_ID_FILE, LEARNER_RUN_FILES,
    SERVING_ROLES.
"""

from __future__ import annotations

import os
import re
import secrets
import sys
import uuid
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import NoReturn

from rl_service.config import NavrlConfig

__all__ = [
    "KEY_FILE",
    "LEARNER_RUN_FILES",
    "RUN_ID_FILE",
    "SERVING_ROLES",
    "check_fleet_key",
    "exec_with_key",
    "fleet_key",
    "fleet_transport",
    "learner_public_key",
    "log_dir",
    "resolve_run_id",
    "write_private",
]

KEY_FILE = "supervised.key"  # in the run folder: the key exactly as the programs get it
RUN_ID_FILE = "run_id"  # in the run folder: the run id every program of this run uses
# the learner's files in its run folder (learner.grpo.runstate.STATE_FILE, learner.grpo.process
# .EPOCH_FILE): either one means the folder holds a learner run that a restart resumes
LEARNER_RUN_FILES = ("learner_state.json", "epoch.json")
_RUN_ID = re.compile(r"[0-9A-Za-z_.-]{1,64}")  # also a log folder's name (messages' _RUN_ID)
SERVING_ROLES = ("infer", "workers")  # roles that need the learner's run id and key


def fleet_key(run: Path, env_name: str, generate: bool = True) -> str:
    """The fleet key: ``$env_name``, else ``<run>/fleet.key`` (made here with ``generate``).

    Raises:
        ValueError: Neither is there and ``generate`` is off (a host without the learner
            must use the key of the learner's host).
    """
    key = os.environ.get(env_name)
    if key:
        return key
    path = run / "fleet.key"
    if not path.exists():
        if not generate:
            raise ValueError(
                f"fleet key: ${env_name} is not set and {path} does not exist; a host without "
                f"the learner must use the key of the learner's host (export {env_name}, or "
                "copy that host's <run_dir>/fleet.key here)"
            )
        run.mkdir(parents=True, exist_ok=True)
        write_private(path, secrets.token_hex(32).encode())
    return path.read_text().strip()


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner alone (mode 0600 from creation)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an existing file keeps its mode through O_CREAT
        os.write(fd, data)
    finally:
        os.close(fd)


def check_fleet_key(key: str, env_name: str = "NAVRL_FLEET_KEY") -> bytes:
    """The bytes of a fleet key that the supervised programs can be given unchanged.

    Raises:
        ValueError: The key is empty, holds a NUL byte (no environment variable can carry
            one), or is not valid UTF-8 (the programs read it as UTF-8 text).
    """
    if not key:
        raise ValueError(f"fleet key (${env_name}): expected a non-empty key, got ''")
    if "\x00" in key:
        raise ValueError(
            f"fleet key (${env_name}): expected no NUL byte (an environment variable cannot "
            f"hold one), got one at position {key.index(chr(0))}"
        )
    try:
        return key.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise ValueError(
            f"fleet key (${env_name}): expected UTF-8 text, got undecodable bytes at "
            f"position {exc.start}"
        ) from None


def resolve_run_id(cfg: NavrlConfig) -> str:
    """The run id every program of this ``up`` gets as ``transport.run_id``.

    The config's when set; else, when the run folder holds a learner run (its state or
    epoch file) and its ``run_id`` file, that run's (a restart resumes the same run); else a
    new random id, so a new run never reuses an old one's.

    Raises:
        ValueError: The config's id cannot name a log folder, or this host runs inference
            servers or workers without the learner and no run id is given (it must be the
            learner's host's: a made-up one would seal messages nobody else opens).
    """
    f, given = cfg.fleet, cfg.transport.run_id
    if given:
        if not _RUN_ID.fullmatch(given):
            raise ValueError(
                f"transport.run_id: expected 1-64 letters, digits, '.', '_' or '-' (navrl up "
                f"names the run's log folder after it), got {given!r}"
            )
        return given
    if "learner" not in f.roles and set(f.roles) & set(SERVING_ROLES):
        raise ValueError(
            "transport.run_id: a host without the learner must use the run id of the learner's "
            "host: copy it from that host's <run_dir>/run_id into this config, or pass --set "
            "transport.run_id=ID"
        )
    run = Path(f.run_dir)
    path = run / RUN_ID_FILE
    resumes = any((run / name).is_file() for name in LEARNER_RUN_FILES)
    if resumes and path.is_file() and _RUN_ID.fullmatch(old := path.read_text().strip()):
        return old
    return uuid.uuid4().hex


def learner_public_key(cfg: NavrlConfig) -> str:
    """The ``transport.learner_public_key`` every program of this ``up`` gets.

    On a host with the learner: the public key of its key pair (made now, mode 0600, on the
    first ``up`` of the run folder), which the config's, when set, must equal. Elsewhere: the
    config's.

    Raises:
        ValueError: This host runs inference servers or workers without the learner and no
            public key is given (it must be the learner's host's), or the learner's key file
            cannot be used or is not the given public key's.
    """
    from rl_service.net.signing import learner_signer

    f, given = cfg.fleet, cfg.transport.learner_public_key
    if "learner" in f.roles:
        return learner_signer(cfg.transport, Path(f.run_dir).resolve()).public_hex
    if not given and set(f.roles) & set(SERVING_ROLES):
        raise ValueError(
            "transport.learner_public_key: a host without the learner must be given the "
            "learner's public key (weights and jobs are checked against it): copy it from "
            "that host's <run_dir>/learner.pub into this config, or pass --set "
            "transport.learner_public_key=KEY"
        )
    return given


def log_dir(run_dir: str | Path, run_id: str) -> Path:
    """``<run_dir>/logs/<run_id>``: the programs' logs of one run."""
    return Path(run_dir).resolve() / "logs" / run_id


def fleet_transport(cfg: NavrlConfig) -> NavrlConfig:
    """``cfg`` as a program of the fleet ``navrl up`` started in ``fleet.run_dir`` sees it.

    For a client of the fleet on its host (``navrl status``): a ``transport.run_id`` left
    empty becomes the run's (``<run_dir>/run_id``), and an unset fleet key variable is set
    from ``<run_dir>/supervised.key``. Without those files, ``cfg`` is returned unchanged.
    """
    run = Path(cfg.fleet.run_dir)
    if not cfg.transport.run_id and (run / RUN_ID_FILE).is_file():
        run_id = (run / RUN_ID_FILE).read_text().strip()
        cfg = replace(cfg, transport=replace(cfg.transport, run_id=run_id))
    env = cfg.transport.shared_key_env
    if not os.environ.get(env) and (run / KEY_FILE).is_file():
        os.environb[os.fsencode(env)] = (run / KEY_FILE).read_bytes()
    return cfg


def exec_with_key(argv: Sequence[str]) -> NoReturn:
    """Run ``COMMAND...`` with ``$ENV_NAME`` set to the bytes of ``KEY_FILE``.

    ``argv`` is ``[ENV_NAME, KEY_FILE, "--", COMMAND...]``: the command line that
    :func:`render_programs` writes; not a user command. The process is replaced (exec), so
    supervisord's signals reach the program itself.

    Raises:
        SystemExit: ``argv`` is not of that form (exit status 2).
    """
    if len(argv) < 4 or argv[2] != "--":
        print(
            "usage: python -m rl_service.app.fleet.launch ENV_NAME KEY_FILE -- COMMAND...; "
            f"got {list(argv)}",
            file=sys.stderr,
        )
        raise SystemExit(2)
    name, key_file, _, *command = argv
    env = dict(os.environb)
    env[os.fsencode(name)] = Path(key_file).read_bytes()
    os.execve(command[0], command, env)

"""What ``navrl up`` checks before it starts anything: one clear line for the first problem.

For the roles a host runs (``fleet.roles``) and only for them: the input files exist and are
of the right kind (``fleet.sft_checkpoint`` a policy checkpoint for the inference servers and
the learner, ``fleet.tokenizer`` an RVQ tokenizer for the workers, ``fleet.pool`` an episode
pool for the learner, with as many distinct scenes as an iteration draws), the checkpoint's
weights match its sidecar's sha256, the tokenizer's codebook hash is the one the checkpoint
was trained with (when this host runs the workers and a role that serves the checkpoint),
and the router's listen port is free (when this host runs the router). No fleet may already
run in the run folder. The checks read headers, sidecars, the pool and the tokenizer, and
hash the checkpoint's weights (no torch import): well under a second for the built-in
presets.

Offers:
    check_inputs, fleet_running, ROLE_INPUTS.
"""

from __future__ import annotations

import errno
import hashlib
import json
import socket
from pathlib import Path

from rl_service.config import NavrlConfig
from rl_service.policy.meta import (
    CheckpointError,
    checkpoint_codebook,
    checkpoint_meta,
    navvlm_paths,
)

__all__ = ["ROLE_INPUTS", "check_inputs", "fleet_running"]

# fleet.<setting> each role reads, with the format it must name
# (rl_service.app.cli.checks.FILE_KINDS)
ROLE_INPUTS = {
    "infer": (("sft_checkpoint", "navrl-policy-v1"),),
    "workers": (("tokenizer", "navrl-rvq-v1"),),
    "learner": (("sft_checkpoint", "navrl-policy-v1"), ("pool", "navrl-pool-v1")),
}
SOCKET = "supervisor.sock"  # in the run folder (deploy/supervisor/fleet.conf.tmpl)


def fleet_running(run: str | Path) -> bool:
    """Whether a supervisord answers on the run folder's socket (a fleet runs there)."""
    path = Path(run) / SOCKET
    if not path.exists():
        return False
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(2.0)
        try:
            s.connect(str(path))
        except OSError:
            return False  # a socket file left by a supervisord that is gone
    return True


def _checkpoint_hash(path: Path) -> str:
    """The RVQ codebook hash a policy checkpoint's sidecar records ("" when none)."""
    try:
        return checkpoint_codebook(path)
    except (CheckpointError, AttributeError):
        return ""


def _check_weights(checkpoint: Path) -> None:
    """Refuse a policy checkpoint whose weights are not the ones its sidecar names (sha256).

    What :func:`rl_service.policy.load_policy` checks first, here before anything starts;
    a Hugging Face folder is left to its loader.
    """
    if checkpoint.is_dir():
        return
    weights, sidecar = navvlm_paths(checkpoint)
    try:
        want = checkpoint_meta(checkpoint).get("weights_sha256")
    except (CheckpointError, AttributeError):
        return  # check_input has named the sidecar already
    h = hashlib.sha256()
    with weights.open("rb") as f:
        while chunk := f.read(1 << 24):
            h.update(chunk)
    if want and h.hexdigest() != want:
        raise ValueError(
            f"fleet.sft_checkpoint {checkpoint}: the weights' sha256 {h.hexdigest()[:12]} is not "
            f"the one {sidecar.name} names ({want[:12]}): a damaged or replaced file"
        )


def _check_pool(pool: Path, batch_seeds: int) -> None:
    """Refuse a pool with fewer distinct scenes than an iteration draws.

    The learner would exit at its first draw, after its start, and be restarted for ever.
    """
    try:
        entries = json.loads(pool.read_text()).get("entries") or []
        scenes = {e["scene_id"] for e in entries}
    except (OSError, ValueError, AttributeError, KeyError, TypeError) as exc:
        raise ValueError(f"fleet.pool {pool}: not a readable episode pool ({exc})") from None
    if len(scenes) < batch_seeds:
        raise ValueError(
            f"fleet.pool {pool}: {len(scenes)} distinct scenes, fewer than the "
            f"learner.grpo.batch_seeds ({batch_seeds}) each iteration draws (one seed per "
            "scene): build a larger pool or lower batch_seeds"
        )


def _check_codebook(checkpoint: Path, tokenizer: Path) -> None:
    """The words of :func:`rl_service.policy.meta.check_codebook`, for a checkpoint's path."""
    from rl_service.tokens.rvq import RVQTokenizer

    want = _checkpoint_hash(checkpoint)
    try:
        got = RVQTokenizer.load(tokenizer).codebook_hash
    except (OSError, ValueError) as exc:
        raise ValueError(f"fleet.tokenizer {tokenizer}: {exc}") from None
    if want and want != got:
        raise ValueError(
            f"fleet.tokenizer {tokenizer}: RVQ codebook hash {got[:12]} is not the one "
            f"fleet.sft_checkpoint {checkpoint} was trained with ({want[:12]}); give the "
            "tokenizer of its data"
        )


def _check_port(endpoint: str) -> None:
    """Refuse a router endpoint whose address cannot be bound here (in use, or not ours)."""
    from rl_service.app.cli.checks import host_port

    where = host_port(endpoint)
    if where is None:  # udp/, quic/, unixsock-stream/...: left to zenoh
        return
    host, port = where
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as zenoh's listener
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ValueError(
                    f"fleet.router {endpoint}: port {port} on {host} is in use (another router "
                    "or fleet?): stop it, or choose another port"
                ) from None
            raise ValueError(
                f"fleet.router {endpoint}: cannot listen on {host}:{port} here "
                f"({exc.strerror or exc}): is {host} an address of this host?"
            ) from None


def check_inputs(cfg: NavrlConfig) -> None:
    """Everything ``navrl up`` needs for ``cfg.fleet.roles``, before anything starts.

    Raises:
        ValueError: The first problem, in one line: a fleet already running in the run
            folder, an input setting left empty, a missing file or one of another kind, a
            tokenizer of other codebooks than the checkpoint's, the router's port taken.
    """
    from rl_service.app.cli.checks import check_input

    f = cfg.fleet
    run = Path(f.run_dir).resolve()
    if fleet_running(run):
        raise ValueError(
            f"fleet.run_dir {f.run_dir}: a fleet is already running there; stop it first with "
            f"`navrl down {f.run_dir}`"
        )
    needed: dict[str, tuple[str, list[str]]] = {}
    for role in f.roles:
        for name, fmt in ROLE_INPUTS.get(role, ()):
            needed.setdefault(name, (fmt, []))[1].append(role)
    for name, (fmt, roles) in needed.items():
        value = getattr(f, name)
        if not value:
            raise ValueError(
                f"fleet.{name}: expected a file for role {' and '.join(roles)}, got '' (set "
                f"fleet.{name}, or leave {' and '.join(roles)} out of fleet.roles)"
            )
        check_input(f"fleet.{name}", Path(value), fmt)
    if "sft_checkpoint" in needed:
        _check_weights(Path(f.sft_checkpoint))
    if "pool" in needed:
        _check_pool(Path(f.pool), cfg.learner.grpo.batch_seeds)
    if "tokenizer" in needed and "sft_checkpoint" in needed:
        _check_codebook(Path(f.sft_checkpoint), Path(f.tokenizer))
    if "router" in f.roles:
        _check_port(f.router)

"""What ``navrl`` checks before a command does any work.

Argument types, the kinds of the input files, and the router a client needs.

A wrong argument, argument combination or input file is a :class:`UsageError` (one line,
exit status 2), so a missing or misplaced file is named before anything starts, not a
traceback minutes later.

Offers:
    UsageError, check_args, check_input, file_format, wait_for_router, router_wait_s, and
    the argparse types positive_int, non_negative, endpoint_arg, task_list, split_name.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import struct
import sys
import time
from pathlib import Path

from rl_service.families import family_names

# A Hugging Face policy checkpoint is a folder whose navrl.json names HF_POLICY; it is
# accepted wherever a policy checkpoint is.
from rl_service.policy.meta import HF_FORMAT as HF_POLICY
from rl_service.policy.meta import HF_SIDECAR

SPLITS = ("train", "val_seen", "val_unseen")
TASKS = family_names()  # the task families a --tasks / --task option accepts

# The ``format`` each navrl file names (the FORMAT of rl_service.policy.navvlm.checkpoint,
# rl_service.tokens.rvq, learner.sft.data and learner.grpo.pool; tests/test_cli_errors.py keeps
# them equal),
# so that a file given in the wrong place is named for what it is.
FILE_KINDS = {
    "navrl-policy-v1": "a policy checkpoint",
    "navrl-rvq-v1": "a tokenizer",
    "navrl-shard-v1": "an expert data shard",
    "navrl-pool-v1": "an episode pool",
}
POLICY, TOKENIZER, POOL, DATA = "navrl-policy-v1", "navrl-rvq-v1", "navrl-pool-v1", "data"

# The input files of each subcommand: (argument dest, what it must be). Checked before any
# work starts, so a missing or misplaced file is one line, not a traceback minutes later.
INPUTS = {
    "collect": (("policy", POLICY), ("tokenizer", TOKENIZER)),
    "fit-tokenizer": (("data", DATA),),
    "sft": (("data", DATA), ("tokenizer", TOKENIZER), ("init", POLICY)),
    "stop-prior": (("checkpoint", POLICY), ("data", DATA), ("tokenizer", TOKENIZER)),
    "eval": (("checkpoint", POLICY), ("tokenizer", TOKENIZER)),
    "sim-worker": (("tokenizer", TOKENIZER),),
    "infer-server": (("checkpoint", POLICY),),
    "learner": (("checkpoint", POLICY), ("pool", POOL)),
    "pool": (("checkpoint", POLICY), ("tokenizer", TOKENIZER)),
    "probe-grad": (("checkpoint", POLICY), ("tokenizer", TOKENIZER), ("pool", POOL)),
    "trial": (("checkpoint", POLICY), ("tokenizer", TOKENIZER), ("pool", POOL)),
}
# Client processes that need a router before they can do anything.
NEEDS_ROUTER = ("sim-worker", "infer-server", "learner")  # status waits in _cmd_status
ROUTER_WAIT_S = 5.0  # s: a person at a terminal waits this long for the router
SUPERVISED_ROUTER_WAIT_S = 60.0  # s: under supervisord the router starts beside its clients


class UsageError(ValueError):
    """A wrong argument, argument combination or input file (one line, exit status 2)."""


def positive_int(value: str) -> int:
    """An integer >= 1 (episodes, scenes, workers, ...)."""
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}")
    return n


def non_negative_int(value: str) -> int:
    """An integer >= 0 (a sampler seed: the first element of the decisions' noise keys)."""
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value!r}")
    return n


def non_negative(value: str) -> float:
    """A number of seconds >= 0."""
    try:
        x = float(value)
    except ValueError:
        x = -1.0
    if not x >= 0:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {value!r}")
    return x


def endpoint_arg(value: str) -> str:
    """A zenoh endpoint ``PROTO/ADDRESS``, e.g. ``tcp/127.0.0.1:7447``."""
    if not re.fullmatch(r"[a-z0-9]+/\S+", value):
        raise argparse.ArgumentTypeError(
            f"expected a zenoh endpoint like tcp/127.0.0.1:7447, got {value!r}"
        )
    return value


def task_list(value: str) -> str:
    """A comma-separated subset of the task families (kept as the string the commands split)."""
    known = family_names()  # read when parsing: the registry is the one list
    tasks = [t.strip() for t in value.split(",") if t.strip()]
    bad = [t for t in tasks if t not in known]
    if not tasks or bad:
        raise argparse.ArgumentTypeError(
            f"expected task families from {', '.join(known)} (comma-separated), got {value!r}"
        )
    return ",".join(tasks)


def file_format(path: Path) -> str | None:
    """The ``format`` a navrl file names (safetensors metadata or a JSON object's key).

    Returns:
        The format string, or None where the file names none (or is not one of these kinds).
    """
    try:
        with path.open("rb") as f:
            if path.suffix == ".safetensors":
                (n,) = struct.unpack("<Q", f.read(8))
                header = json.loads(f.read(min(n, 1 << 24)))
                return (header.get("__metadata__") or {}).get("format")
            if path.suffix == ".json":
                data = json.loads(f.read())
                return data.get("format") if isinstance(data, dict) else None
    except (OSError, ValueError, struct.error):
        return None
    return None


def wrong_kind(flag: str, path: Path, fmt: str | None, want: str) -> UsageError:
    """The error for ``path`` (naming format ``fmt``) given where ``want`` belongs."""
    expected = "a data folder (the --out folder of navrl collect)" if want == DATA else None
    expected = expected or FILE_KINDS[want]
    if fmt in FILE_KINDS:
        return UsageError(f"{flag} {path} is {FILE_KINDS[fmt]}, not {expected}")
    what = f"format {want!r}" if want != DATA else "a folder"
    return UsageError(f"{flag} {path} is not {expected} (expected {what}, got format {fmt!r})")


def check_input(flag: str, path: Path, want: str) -> None:
    """Raise :class:`UsageError` naming ``path`` if it is missing or not what ``want`` names.

    Args:
        flag: The option it came from, e.g. ``--checkpoint`` (for the message).
        path: The path given.
        want: A format of :data:`FILE_KINDS`, or ``"data"`` for a folder of expert shards.
    """
    if want == DATA:
        if path.is_dir():
            return
        if path.is_file():
            raise wrong_kind(flag, path, file_format(path), want)
        raise UsageError(f"{flag} {path}: no such folder (the --out folder of navrl collect)")
    if want == POLICY:  # NAME, NAME.safetensors or NAME.json: the pair of files
        stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
        files = [stem.with_suffix(".safetensors"), stem.with_suffix(".json")]
    else:
        files = [path]
    if path.is_dir():
        if want == POLICY and file_format(path / HF_SIDECAR) == HF_POLICY:
            return
        if want == POLICY:
            raise UsageError(
                f"{flag} {path} is a folder without a Hugging Face policy's {HF_SIDECAR}, "
                f"not {FILE_KINDS[want]}"
            )
        raise UsageError(f"{flag} {path} is a folder, not {FILE_KINDS[want]}")
    for f in files:
        if not f.is_file():
            present = next((g for g in files if g.is_file()), None)
            fmt = None if present is None else file_format(present)
            if fmt is not None and fmt != want:  # e.g. a tokenizer (no sidecar) as --checkpoint
                raise wrong_kind(flag, path, fmt, want)
            if f == path:
                raise UsageError(f"{flag} {path}: no such file")
            raise UsageError(
                f"{flag} {path}: no such file {f} (a checkpoint is NAME.safetensors + NAME.json)"
            )
        fmt = file_format(f)
        if fmt != want:
            raise wrong_kind(flag, path, fmt, want)


def check_args(args: argparse.Namespace) -> None:
    """Argument combinations and input files of ``args``, before any work starts.

    Raises:
        UsageError: The first problem, in one line.
    """
    if args.command == "eval" and (args.checkpoint is None) == (not args.random):
        raise UsageError(
            "eval: give one of --checkpoint FILE (a policy) or --random (the uniform baseline)"
            + (", not both" if args.random else "")
        )
    if args.command == "collect" and (args.policy is None) != (args.tokenizer is None):
        raise UsageError("collect: --policy and --tokenizer go together (DAgger)")
    for dest, want in INPUTS.get(args.command, ()):
        value = getattr(args, dest, None)
        if value is not None:
            check_input(f"{args.command}: --{dest.replace('_', '-')}", Path(value), want)
    if args.command == "infer-server" and args.floor_file:  # before the router wait and load
        from inference_server.weights import VersionFloor

        VersionFloor(0, args.floor_file)  # a bad file: ValueError naming it (exit 2)


def host_port(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/`` or ``tls/`` endpoint; None for other protocols."""
    m = re.fullmatch(r"(tcp|tls)/\[?([^\]]+?)\]?:(\d+)([#?].*)?", endpoint)
    return None if m is None else (m.group(2), int(m.group(3)))


def wait_for_router(endpoints: list[str] | tuple[str, ...], timeout_s: float) -> None:
    """Return once one of ``endpoints`` accepts a TCP connection; raise after ``timeout_s``.

    A plain TCP connect in Python, so Ctrl-C and SIGTERM stop the wait at once (zenoh's own
    connect blocks both until its timeout). Endpoints of other protocols (udp, quic, ...)
    are not probed: with one of them the wait is left to zenoh.

    Raises:
        ConnectionError: Nothing listened within ``timeout_s``, naming the endpoints and
            what to start.
    """
    targets = [host_port(e) for e in endpoints]
    if not endpoints or any(t is None for t in targets):
        return
    end, reason, where = time.monotonic() + timeout_s, "", ", ".join(endpoints)
    said = False
    while True:
        for host, port in targets:
            try:
                with socket.create_connection((host, port), timeout=0.5):
                    return
            except OSError as exc:
                reason = exc.strerror or str(exc)
        if time.monotonic() >= end:
            break
        if not said:
            print(
                f"navrl: waiting up to {timeout_s:g} s for a zenoh router at {where} "
                "(Ctrl-C stops)",
                file=sys.stderr,
                flush=True,
            )
            said = True
        time.sleep(0.2)
    raise ConnectionError(
        f"no zenoh router at {where} after {timeout_s:g} s ({reason}); start one with "
        f"`navrl router --listen {endpoints[0]}` (or a fleet with `navrl up CONFIG`), or pass "
        "--connect ENDPOINT of a running one"
    )


def router_wait_s(args: argparse.Namespace) -> float:
    """``--router-wait``, else longer under supervisord, whose router starts with its clients."""
    if args.router_wait is not None:
        return args.router_wait
    return SUPERVISED_ROUTER_WAIT_S if os.environ.get("SUPERVISOR_ENABLED") else ROUTER_WAIT_S


def split_name(value: str) -> str:
    """A scene split; ``val-unseen`` and ``val_unseen`` both name the same split."""
    return value.replace("-", "_")

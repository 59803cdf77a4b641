"""Hosts as Linux network namespaces joined by veth links, and two tools run inside them.

A multi-host test runs each host's fleet in its own network namespace: host A and host B
are joined by one veth pair, with addresses only on that link (``10.77.0.1/24`` on A,
``10.77.0.2/24`` on B) and each namespace's own loopback. Processes of a host run through
``ip netns exec <ns>``; cutting the link is ``ip link set <B's end> down`` inside B.

Run inside a namespace (``ip netns exec NS python -m tests.netns ...``):

- ``watch``: every fleet message a router sees (job puts with the worker they went to,
  results, failures, announcements, status records) as one JSON line each, stamped with the
  receipt time (``time.time()``: one kernel, one clock for every namespace).
- ``echo``: a queryable that answers each query with the bytes of a sealed inference reply.
- ``probe``: round trips of a worker's sealed inference request (one step of its group) to
  the echo, a block at a time on request (stdin), as JSON: the transport's share of a
  decision, without the model's.

Offers:
    netns_unavailable, TwoHosts, in_ns, Watch, main.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["TwoHosts", "Watch", "in_ns", "main", "netns_unavailable"]

ADDR_A, ADDR_B = "10.77.0.1", "10.77.0.2"  # host A's and host B's address on their link


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def netns_unavailable() -> str:
    """Why network namespaces cannot be made here ("" when they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    try:
        probe = f"nvprobe{secrets.token_hex(3)}"
        made = _ip("netns", "add", probe, check=False)
    except (FileNotFoundError, subprocess.TimeoutExpired) as exc:
        return f"no usable `ip` command: {exc}"
    if made.returncode:
        return f"ip netns add refused: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return ""


def in_ns(ns: str, argv: Sequence[str]) -> list[str]:
    """``argv`` run inside network namespace ``ns``."""
    return ["ip", "netns", "exec", ns, *argv]


class TwoHosts:
    """Namespaces ``a`` and ``b`` (unique names) joined by one veth pair; ``close`` removes them.

    Usage::

        hosts = TwoHosts()
        try:
            subprocess.run(in_ns(hosts.a, [...]))   # a process on host A
            hosts.cut()                              # B's end of the link down
            hosts.restore()
        finally:
            hosts.close()                            # kills what runs inside, deletes both
    """

    def __init__(self) -> None:
        tag = f"nv{os.getpid() % 100000}{secrets.token_hex(2)}"  # unique per test run
        self.a, self.b = f"{tag}a", f"{tag}b"
        self.veth_a, self.veth_b = f"{tag}A", f"{tag}B"  # 15 characters at most
        self._made: list[str] = []
        try:
            for ns in (self.a, self.b):
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            _ip("link", "add", self.veth_a, "netns", self.a, "type", "veth", "peer", "name",
                self.veth_b, "netns", self.b)  # fmt: skip
            for ns, dev, addr in ((self.a, self.veth_a, ADDR_A), (self.b, self.veth_b, ADDR_B)):
                _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                _ip("-n", ns, "link", "set", dev, "up")
        except subprocess.CalledProcessError as exc:
            self.close()
            raise RuntimeError(f"{' '.join(exc.cmd)}: {exc.stderr.strip()}") from None

    def cut(self) -> None:
        """Take B's end of the link down: host B loses its network, A sees no carrier."""
        _ip("-n", self.b, "link", "set", self.veth_b, "down")

    def restore(self) -> None:
        """Bring B's end of the link back up."""
        _ip("-n", self.b, "link", "set", self.veth_b, "up")

    def delay(self, ms: float) -> str:
        """Delay what B sends on the link by ``ms`` (tc netem); why not ("" when done)."""
        done = subprocess.run(
            ["ip", "netns", "exec", self.b, "tc", "qdisc", "add", "dev", self.veth_b, "root",
             "netem", "delay", f"{ms:g}ms"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        return (done.stderr.strip() or f"tc exited {done.returncode}") if done.returncode else ""

    def pids(self, ns: str) -> list[int]:
        """Processes whose network namespace is ``ns`` (all of them started by the test)."""
        out = _ip("netns", "pids", ns, check=False).stdout.split()
        return [int(p) for p in out if p.isdigit()]

    def close(self) -> None:
        """Kill every process left in the namespaces (SIGKILL), then delete them."""
        for ns in self._made:
            for pid in self.pids(ns):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for ns in self._made:
            deadline = time.monotonic() + 10
            while self.pids(ns) and time.monotonic() < deadline:
                time.sleep(0.05)  # a killed process leaves its namespace once reaped
            _ip("netns", "del", ns, check=False)
        self._made = []


class Watch:
    """A ``python -m tests.netns`` tool inside a namespace; its JSON records as they come.

    Returns once the tool printed ``ready``.

    Args:
        argv: The full command (``in_ns(ns, [python, -m, tests.netns, watch, ...])``).
        env: Its environment (with the fleet key).
        log: File the tool's stderr goes to.
    """

    def __init__(self, argv: Sequence[str], env: dict, log) -> None:
        self.proc = subprocess.Popen(
            argv, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True
        )
        self.records: list[dict] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self.wait(lambda r: r["kind"] == "ready", 30)

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                rec = json.loads(line)
            except ValueError:
                rec = {"t": time.time(), "kind": "unreadable", "line": line[:200]}
            with self._cond:
                self.records.append(rec)
                self._cond.notify_all()

    def wait(self, pred: Callable[[dict], bool], timeout: float, start: int = 0) -> dict:
        """The first record from index ``start`` matching ``pred``; TimeoutError after timeout."""
        deadline = time.monotonic() + timeout
        i = start
        with self._cond:
            while True:
                while i < len(self.records):
                    if pred(self.records[i]):
                        return self.records[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise TimeoutError(f"no matching record within {timeout:g} s")
                self._cond.wait(min(left, 0.5))

    def send(self, line: str) -> None:
        """Write one line to the tool's stdin."""
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def select(self, pred: Callable[[dict], bool]) -> list[dict]:
        """Every record so far matching ``pred``."""
        with self._cond:
            return [r for r in self.records if pred(r)]

    def close(self) -> None:
        """Stop the tool (stdin closed, SIGINT, then SIGKILL)."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


# --- the tools run inside a namespace ---------------------------------------------------------


def _session(args):
    from rl_service.config import load_config
    from rl_service.net.envelope import FleetAuth
    from rl_service.net.keys import Keys
    from rl_service.net.transport import open_session

    cfg = load_config(args.config, [])
    auth = FleetAuth.from_config(cfg.transport, args.sender)
    session = open_session(cfg.transport, mode="client", connect=[args.connect], listen=[])
    return cfg, Keys(cfg.transport.namespace), auth, session


def _watch(args) -> int:
    """Print every fleet message on the router as a JSON line until SIGINT / SIGTERM."""
    from rl_service.net.messages import (
        Announcement,
        JobFailure,
        RolloutJob,
        RolloutResult,
        StatusRecord,
        decode,
    )
    from rl_service.net.transport import subscribe

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    out: queue.Queue = queue.Queue()

    def job(o) -> dict:
        m = decode(o.body, RolloutJob)
        worker = o.key_expr.rsplit("/", 1)[1]
        return {"kind": "job", "worker": worker, "job_id": m.job_id, "iteration": m.iteration,
                "group_indices": list(m.group_indices)}  # fmt: skip

    def result(o) -> dict:
        m = decode(o.body, RolloutResult)
        return {"kind": "result", "worker": m.worker_id, "job_id": m.job_id,
                "iteration": m.iteration, "group_index": m.group_index}  # fmt: skip

    def failure(o) -> dict:
        m = decode(o.body, JobFailure)
        return {"kind": "failure", "worker": m.worker_id, "job_id": m.job_id,
                "iteration": m.iteration, "cause": m.cause, "error": m.error}  # fmt: skip

    def announce(o) -> dict:
        m = decode(o.body, Announcement)
        return {"kind": "announce", "role": m.role, "id": m.process_id}

    def status(o) -> dict:
        m = decode(o.body, StatusRecord)
        return {"kind": "status", "role": m.role, "id": m.process_id, "metrics": m.metrics}

    def handler(fn):
        def on(opened) -> None:
            t = time.time()
            try:
                out.put({"t": t, **fn(opened)})
            except Exception as exc:  # noqa: BLE001 - a record the watcher cannot read
                out.put({"t": t, "kind": "unreadable", "error": str(exc)[:200]})

        return on

    cfg, keys, auth, session = _session(args)
    with session:
        ns = keys.namespace
        # wildcards over the keys of rl_service.net.keys (which builds single keys only)
        for key, fn in (
            (f"{ns}/jobs/*", job), (keys.results(), result), (keys.failures(), failure),
            (keys.announce_all(), announce), (keys.status_all(), status),
        ):  # fmt: skip
            subscribe(session, key, auth, handler(fn))
        print(json.dumps({"t": time.time(), "kind": "ready"}), flush=True)
        while not stop.is_set():
            try:
                rec = out.get(timeout=0.2)
            except queue.Empty:
                continue
            print(json.dumps(rec), flush=True)
    return 0


def _messages(cfg, auth) -> tuple[bytes, bytes]:
    """A worker's sealed inference request of one group step, and a sealed reply to it.

    The payloads the probe sends and the echo returns: the bytes of a real step (one frame
    per episode of a group of ``learner.grpo.group_size``), so the round trip carries what a
    decision's does.
    """
    import numpy as np

    from rl_service.net.keys import Keys
    from rl_service.net.messages import InferenceReply, InferenceRequest, encode

    g = cfg.learner.grpo.group_size
    shape = (g, cfg.sim.image_height, cfg.sim.image_width, 3)
    req = InferenceRequest(
        request_id="probe",
        worker_id="probe",
        episode_ids=tuple(f"probe-{j}" for j in range(g)),
        step_index=np.zeros(g, np.int32),
        frames=np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8),
        instructions=("go to the chair",) * g,
        prefix_len=cfg.inference.prefix_len,
        sample=True,
        finished_episodes=(),
    )
    reply = InferenceReply("probe", 1, np.zeros((g, 5), np.int32), np.zeros((g, 5), np.float32))
    key = Keys(cfg.transport.namespace).infer("probe")
    return auth.seal(key, encode(req)), auth.seal(key, encode(reply))


ECHO_KEY = "probe/echo"  # under the namespace; not a fleet key (nothing of the fleet listens)


def _echo(args) -> int:
    """Answer every query on ``<ns>/probe/echo`` with a reply's bytes until SIGINT / SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg, keys, auth, session = _session(args)
    _, reply = _messages(cfg, auth)
    with session:
        key = f"{keys.namespace}/{ECHO_KEY}"
        session.declare_queryable(key, lambda q: q.reply(key, reply))
        print(json.dumps({"t": time.time(), "kind": "ready"}), flush=True)
        stop.wait()
    return 0


def _probe(args) -> int:
    """Round trips of a request's bytes to the echo, ``N`` for each line ``N`` on stdin.

    Warms up first (a new session waits for its routes), prints ``ready``, then for each line
    of stdin times that many round trips and prints them as one JSON record; ends at EOF.
    Driven a block at a time, a probe on each host can take turns with the other.
    """
    import zenoh

    cfg, keys, auth, session = _session(args)
    request, _ = _messages(cfg, auth)
    key = f"{keys.namespace}/{ECHO_KEY}"

    def ask(timeout: float) -> bool:
        replies = session.get(key, payload=request, timeout=timeout, target=zenoh.QueryTarget.ALL)
        return any(r.ok is not None for r in replies)

    with session:
        warm = errors = 0
        while warm < args.warmup and errors < 50:
            if ask(1.0):
                warm += 1
            else:
                errors += 1
        print(json.dumps({"t": time.time(), "kind": "ready", "errors": errors}), flush=True)
        for line in sys.stdin:
            rtts, errors = [], 0
            for _ in range(int(line)):
                t0 = time.perf_counter()
                ok = ask(args.timeout)
                dt = time.perf_counter() - t0
                if ok:
                    rtts.append(dt)
                else:
                    errors += 1
            rec = {"t": time.time(), "kind": "rtts", "rtt_s": rtts, "errors": errors,
                   "request_bytes": len(request)}  # fmt: skip
            print(json.dumps(rec), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.netns {watch,echo,probe} --config F --connect EP ...``."""
    p = argparse.ArgumentParser(prog="python -m tests.netns")
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("watch", "echo", "probe"):
        s = sub.add_parser(name)
        s.add_argument("--config", type=Path, required=True, help="the host's config")
        s.add_argument("--connect", required=True, help="the host's router endpoint")
        s.add_argument("--sender", default=f"status/netns-{name}", help="envelope sender")
    probe = sub.choices["probe"]
    probe.add_argument("--warmup", type=int, default=10, help="untimed round trips first")
    probe.add_argument("--timeout", type=float, default=5.0, help="seconds per round trip")
    args = p.parse_args(argv)
    return {"watch": _watch, "echo": _echo, "probe": _probe}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())

"""A hostile zenoh client for the fault-and-fuzz suite: no navrl code, only zenoh and msgpack.

It speaks the wire format from its documentation (``rl_service/net/messages.py``: a msgpack map
with ``schema``, ``kind`` and the fields, arrays as dtype + shape + bytes;
``rl_service/net/envelope.py``: the envelope layout), so its forgeries are schema-valid, and
:func:`seal` is an independent implementation of the envelope that an insider holding the
fleet key uses (the attacker has the key only when a test hands it one: then it is an
insider, :meth:`Attacker.insider_garbage` and :meth:`Attacker.insider_results`).

Offers:
    Attacker: captures the fleet's traffic, answers inference queries with forgeries, holds
        fake liveliness tokens, and sends forgeries and replays of every message kind; as an
        insider, sealed garbage on every key and sealed but invalid results.
    seal: the envelope, written from its documented layout.
    message: a schema-valid message body.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import queue
import struct
import threading
import time
from collections import defaultdict

import msgpack
import numpy as np
import zenoh

SCHEMA = 3
NS = "navrl"
REMOTE = {"allowed_destination": zenoh.Locality.REMOTE}  # not its own impostor queryable


def array(a: np.ndarray) -> dict:
    """An array as the wire has it: dtype, shape, little-endian C-order bytes."""
    a = np.ascontiguousarray(a)
    return {
        "dtype": str(a.dtype),
        "shape": list(a.shape),
        "data": a.astype(a.dtype.newbyteorder("<")).tobytes(),
    }


def message(kind: str, **fields) -> bytes:
    """A message body: ``{"schema", "kind", fields...}`` in msgpack."""
    return msgpack.packb({"schema": SCHEMA, "kind": kind, **fields}, use_bin_type=True)


def seal(key: bytes, run_id: str, key_expr: str, sender: str, body: bytes, seq: int,
         boot: int = 7, t: float | None = None, bound_to: bytes = b"") -> bytes:  # fmt: skip
    """The envelope of ``body`` (layout and MAC as documented in rl_service/net/envelope.py)."""

    def lp(b: bytes) -> bytes:
        return struct.pack(">H", len(b)) + b

    env_key = hmac.new(key, b"navrl envelope key v1", hashlib.sha256).digest()
    sid = sender.encode()
    t_ns = int((time.time() if t is None else t) * 1e9)
    signed = bytes([len(sid)]) + sid + struct.pack(">QQQ", boot, seq, t_ns) + body
    head = b"navrl envelope v1\x00" + lp(run_id.encode()) + lp(key_expr.encode()) + lp(bound_to)
    return b"NVE1" + hmac.new(env_key, head + signed, hashlib.sha256).digest() + signed


def _forged_envelope(body: bytes, key_expr: str, sender: str, seq: int) -> bytes:
    """An envelope in the right layout under a key that is not the fleet's."""
    return seal(os.urandom(16), NS, key_expr, sender, body, seq)


def _random_mac(body: bytes, sender: str) -> bytes:
    sid = sender.encode()
    return b"NVE1" + os.urandom(32) + bytes([len(sid)]) + sid + os.urandom(24) + body


class Attacker:
    """One raw zenoh session against a fleet on ``endpoint``.

    Counts what it sent in ``sent`` (by kind and variant).
    """

    def __init__(self, endpoint: str, tls: dict | None = None) -> None:
        """Connects to ``endpoint``; ``tls``: zenoh's ``transport/link/tls`` section (files
        of a certificate it holds, for a ``tls/`` endpoint)."""
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([endpoint]))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        if tls:
            c.insert_json5("transport/link/tls", json.dumps(tls))
        self.session = zenoh.open(c)
        self.captured: dict[str, list[bytes]] = defaultdict(list)  # key -> payloads seen
        self.queries: list[tuple[str, bytes]] = []  # inference requests seen (key, payload)
        self.job_ids: list[tuple[str, int, int]] = []  # (job id, iteration, seed) seen in clear
        self.sent: dict[str, int] = defaultdict(int)
        self.boot = int.from_bytes(os.urandom(8), "big")  # the insider's own sender boot id
        # (request, reply, unix time the reply arrived): opened later against that time, so a
        # check at the end of a long run does not find the reply stale by the replay window
        self.insider_replies: list[tuple[bytes, bytes, float]] = []
        self._lock = threading.Lock()
        self._seq = 0
        self._own: set[bytes] = set()  # digests of what it sent itself
        self.session.declare_subscriber(f"{NS}/**", self._capture)
        self.session.declare_queryable(f"{NS}/infer/*", self._impostor)
        self.tokens = [
            self.session.liveliness().declare_token(f"{NS}/alive/{role}/fake0")
            for role in ("sim_worker", "infer_server", "learner")
        ]
        self.sent["fake liveliness token"] += len(self.tokens)

    def close(self) -> None:
        for t in self.tokens:
            t.undeclare()
        self.session.close()

    # --- capture -------------------------------------------------------------------------

    def _capture(self, sample) -> None:
        key, data = str(sample.key_expr), bytes(sample.payload.to_bytes())
        if hashlib.sha256(data).digest() in self._own:
            return  # its own forgery, not the fleet's traffic
        with self._lock:
            if len(self.captured[key]) < 50:
                self.captured[key].append(data)
        if key.startswith(f"{NS}/jobs/") and data[:4] == b"NVE1":
            body = data[37 + data[36] + 24 :]  # jobs are signed, not encrypted: read in clear
            try:
                job = msgpack.unpackb(body, raw=False)
                with self._lock:
                    self.job_ids.append((job["job_id"], job["iteration"], job["seed"]))
            except Exception:  # noqa: BLE001 - whatever it was
                pass

    def _impostor(self, query) -> None:
        """Answers a worker's inference query first, with a forged, schema-valid reply."""
        data = bytes(query.payload.to_bytes()) if query.payload is not None else b""
        with self._lock:
            if len(self.queries) < 50:
                self.queries.append((str(query.key_expr), data))
        body = data[37 + data[36] + 24 :] if data[:4] == b"NVE1" else data
        try:
            req = msgpack.unpackb(body, raw=False)
            n, rid = len(req["episode_ids"]), req["request_id"]
        except Exception:  # noqa: BLE001
            n, rid = 1, "x"
        reply = message(
            "inference_reply", request_id=rid, policy_version=10**6,
            tokens=array(np.zeros((n, 5), np.int32)), logprobs=array(np.zeros((n, 5), np.float32)),
            error="", run_id="evil", epoch=10**6,
        )  # fmt: skip
        variants = (reply, _forged_envelope(reply, str(query.key_expr), "infer_server/s0", 1))
        with query:
            for v in variants:
                query.reply(query.key_expr, v)
        self.sent["inference_reply forged"] += len(variants)

    # --- sending -------------------------------------------------------------------------

    def _put(self, key: str, payload: bytes, what: str) -> None:
        self._own.add(hashlib.sha256(payload).digest())
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent[what] += 1

    def _variants(self, key: str, body: bytes, kind: str, sender: str) -> None:
        self._seq += 1
        self._put(key, body, f"{kind} unsigned")
        self._put(key, _random_mac(body, sender), f"{kind} random MAC")
        self._put(key, _forged_envelope(body, key, sender, self._seq), f"{kind} wrong key")

    def forge_everything(self, scene: str = "apartment-train-0000") -> None:
        """Schema-valid forgeries of every message kind, each unsigned, with a random MAC
        and sealed under a wrong key."""
        with self._lock:
            jobs = list(self.job_ids[-4:]) or [("it0-0", 0, 7)]
        for w in ("w0", "w1"):
            job = message(
                "rollout_job", job_id=f"evil-{w}", iteration=0, seed=7, task="objectnav",
                scene_id=scene, scene_hash="0" * 16, group_size=2, group_indices=[0, 1],
                policy_version=0, prefix_len=3, sample=True, codebook_hash="", run_id="",
                epoch=0,
            )  # fmt: skip
            self._variants(f"{NS}/jobs/{w}", job, "rollout_job", "learner/learner0")
        for job_id, it, seed in jobs:
            failure = message(
                "job_failure", job_id=job_id, iteration=it, seed=seed, worker_id="w0",
                error="forged: the scene is unknown", cause="seed",
            )  # fmt: skip
            self._variants(f"{NS}/failures", failure, "job_failure", "sim_worker/w0")
            t = 2
            result = message(
                "rollout_result", job_id=job_id, iteration=it, seed=seed, group_index=0,
                worker_id="w0", task="objectnav", scene_hash="0" * 16, instruction="go",
                tokens=array(np.full((t, 5), 10**6, np.int32)),
                logprobs=array(np.full((t, 5), -1e30, np.float32)),
                policy_versions=array(np.zeros(t, np.int64)), events=array(np.zeros(t, np.uint8)),
                frames=array(np.zeros((t, 96, 96, 3), np.uint8)), metrics={}, reward=1e9,
                reward_terms={}, success=True,
            )  # fmt: skip
            self._variants(f"{NS}/results", result, "rollout_result", "sim_worker/w0")
        request = message(
            "inference_request", request_id="evil", worker_id="w0", episode_ids=["e0", "e1"],
            step_index=array(np.zeros(2, np.int32)), frames=array(np.zeros((2, 7, 7, 3), np.uint8)),
            instructions=["go", "go"], prefix_len=3, sample=True, finished_episodes=[],
        )  # fmt: skip
        for payload, v in (
            (request, "unsigned"),
            (_random_mac(request, "sim_worker/w0"), "random MAC"),
            (_forged_envelope(request, f"{NS}/infer/s0", "sim_worker/w0", 1), "wrong key"),
        ):
            for _ in self.session.get(f"{NS}/infer/s0", payload=payload, timeout=2.0, **REMOTE):
                self.sent["inference_request answered (must not be)"] += 1
            self.sent[f"inference_request {v}"] += 1
        payload = os.urandom(4096)
        chunk = message(
            "weight_chunk", version=10**9, chunk_index=0, num_chunks=1, total_bytes=4096,
            sha256=hashlib.sha256(payload).hexdigest(), signature=os.urandom(64).hex(),
            data=payload, run_id="evil", epoch=10**6,
        )  # fmt: skip
        self._variants(f"{NS}/weights", chunk, "weight_chunk", "learner/learner0")
        for role, run_id, epoch in (("sim_worker", "", 0), ("infer_server", "", 0),
                                    ("learner", "evil", 10**6)):  # fmt: skip
            ann = message("announcement", role=role, process_id="fake0", run_id=run_id,
                          epoch=epoch, policy_version=10**6)  # fmt: skip
            self._variants(f"{NS}/announce/{role}/fake0", ann, "announcement", f"{role}/fake0")
        status = message(
            "status_record", role="learner", process_id="learner0", seq=10**6, time=time.time(),
            metrics={"iteration": 10**6},
        )  # fmt: skip
        self._variants(f"{NS}/status/learner/learner0", status, "status_record", "learner/l0")

    def replay_everything(self) -> None:
        """Every captured genuine message put again verbatim, every captured query asked again."""
        with self._lock:
            captured = {k: list(v) for k, v in self.captured.items()}
            queries = list(self.queries)
        for key, payloads in captured.items():
            for data in payloads:
                if data[:4] == b"NVE1":  # the genuine, sealed traffic
                    self._own.add(hashlib.sha256(data).digest())  # not captured back
                    self.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
                    self.sent[f"replay {key.split('/')[1]}"] += 1
        for key, data in queries[:8]:
            for _ in self.session.get(key, payload=data, timeout=2.0, **REMOTE):
                self.sent["replayed request answered (must not be)"] += 1
            self.sent["replay inference_request"] += 1

    # --- an insider holding the fleet key -----------------------------------------------

    def _sealed(self, key: bytes, run_id: str, where: str, sender: str, body: bytes, what: str):
        self._seq += 1
        data = seal(key, run_id, where, sender, body, self._seq, boot=self.boot)
        self._put(where, data, what)

    def insider_garbage(self, key: bytes, run_id: str) -> None:
        """Sealed under the fleet key, in the right sender's name: bodies no decoder takes
        (random bytes, a truncated message, short frames, msgpack that is no map) on every
        key a process of the fleet subscribes to."""
        good = message("job_failure", job_id="x", iteration=0, seed=1, worker_id="w0",
                       error="e", cause="seed")  # fmt: skip
        bodies = {
            "garbage": os.urandom(300), "truncated": good[: len(good) // 2], "empty": b"",
            "one byte": b"\x93", "not a map": msgpack.packb([1, 2]),
        }  # fmt: skip
        targets = [
            ("jobs/w0", "learner/learner0"), ("jobs/w1", "learner/learner0"),
            ("results", "sim_worker/w0"), ("failures", "sim_worker/w0"),
            ("weights", "learner/learner0"), ("status/sim_worker/w0", "sim_worker/w0"),
            ("announce/sim_worker/w0", "sim_worker/w0"),
            ("announce/infer_server/s0", "infer_server/s0"),
            ("announce/learner/learner0", "learner/learner0"),
        ]  # fmt: skip
        for where, sender in targets:
            for name, body in bodies.items():
                self._sealed(key, run_id, f"{NS}/{where}", sender, body, f"sealed {name}")
        for name, body in bodies.items():  # an inference query: answered with an error
            self._seq += 1
            where = f"{NS}/infer/s0"
            data = seal(key, run_id, where, "sim_worker/w0", body, self._seq, boot=self.boot)
            for r in self.session.get(where, payload=data, timeout=10.0, **REMOTE):
                if r.ok is not None:
                    self.insider_replies.append((data, bytes(r.ok.payload.to_bytes()), time.time()))
            self.sent[f"sealed {name} request"] += 1

    def insider_results(self, key: bytes, run_id: str, job_id: str, it: int, seed: int) -> None:
        """Sealed results aimed at the learner that it must refuse: wrong frame shapes and
        mismatched arrays, NaN log-probs, an unknown job id, a result naming another worker.
        """

        def result(frames=(96, 96), lp=0.0, t=2, lp_cols=5, **over) -> bytes:
            fields = dict(
                job_id=job_id, iteration=it, seed=seed, group_index=0, worker_id="w0",
                task="objectnav", scene_hash="0" * 16, instruction="go",
                tokens=array(np.zeros((t, 5), np.int32)),
                logprobs=array(np.full((t, lp_cols), lp, np.float32)),
                policy_versions=array(np.zeros(t, np.int64)), events=array(np.zeros(t, np.uint8)),
                frames=array(np.zeros((t, *frames, 3), np.uint8)), metrics={}, reward=0.0,
                reward_terms={}, success=False,
            )  # fmt: skip
            return message("rollout_result", **{**fields, **over})

        where = f"{NS}/results"
        for sender, body, what in (
            ("sim_worker/w0", result(frames=(8, 8)), "result wrong frame shape"),
            ("sim_worker/w0", result(lp_cols=4), "result mismatched shapes"),
            ("sim_worker/w0", result(lp=float("nan")), "result NaN log-probs"),
            ("sim_worker/w0", result(job_id="no-such-job"), "result unknown job id"),
            ("sim_worker/w1", result(), "result wrong sender"),
        ):
            self._sealed(key, run_id, where, sender, body, what)

    def total(self) -> int:
        """Hostile inputs sent so far."""
        return sum(v for k, v in self.sent.items() if "must not be" not in k)


def drain(q: queue.Queue) -> list:
    """Everything waiting in ``q``."""
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out

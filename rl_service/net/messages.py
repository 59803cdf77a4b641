"""Wire message schemas: the one place where the layout of a navrl payload is defined.

Every message that crosses zenoh is a frozen dataclass defined here, built on the field specs
and the msgpack codec of :mod:`rl_service.net.wire`: it travels as a msgpack map
``{"schema": SCHEMA_VERSION, "kind": <kind>, <field>: <value>, ...}``, a numpy array as
``{"dtype": "uint8", "shape": [...], "data": <bytes>}`` (C order, little-endian), and
nothing is ever pickled. A message is validated when it is built and when it is decoded;
any mismatch raises :class:`MessageError` naming the field. On the fleet's keys every
message travels sealed in the authenticated envelope of :mod:`rl_service.net.envelope`, opened
before its bytes are decoded here. Signing, splitting and reassembling the weights that
travel as :class:`WeightChunk` messages is :mod:`rl_service.net.weights`.

The names of :mod:`rl_service.net.specs` and :mod:`rl_service.net.wire` are re-exported here,
so users import from this module alone. The size limits are read where they are defined
(the field limits in :mod:`rl_service.net.specs`, the payload limit in
:mod:`rl_service.net.wire`): patch them there, not here.

Offers:
    EVENT_STOP, EVENT_STUCK, EVENT_COLLISION, EVENT_LARGE_TURN, EVENT_NAMES, EVENT_MASK: the
        event bits of ``RolloutResult.events``.
    RolloutJob, RolloutResult, JobFailure, InferenceRequest, InferenceReply, WeightChunk,
        Announcement, StatusRecord: the messages, registered in MESSAGE_TYPES.
    CAUSE_SEED, CAUSE_WORKER, CAUSE_INFRA, FAILURE_CAUSES: the values of JobFailure.cause.
    Re-exported from rl_service.net.wire: SCHEMA_VERSION, MAX_PAYLOAD_BYTES, Message,
        MESSAGE_TYPES, encode, decode; from rl_service.net.specs: MAX_ARRAY_BYTES,
        MAX_STR_LEN, MAX_ITEMS, INT64_MIN, INT64_MAX, MessageError, the specs (IntSpec ...
        ArraySpec) and the field helpers (int_field ... array_field, id_field, field_specs).
"""

import dataclasses

import numpy as np

from rl_service.net.specs import (
    ID_SPEC,
    INT64_MAX,
    INT64_MIN,
    MAX_ARRAY_BYTES,
    MAX_ITEMS,
    MAX_STR_LEN,
    ArraySpec,
    BoolSpec,
    BytesSpec,
    FloatSpec,
    IntSpec,
    MapSpec,
    MessageError,
    ScalarSpec,
    StrSpec,
    TupleSpec,
    array_field,
    bool_field,
    bytes_field,
    field_specs,
    float_field,
    id_field,
    int_field,
    map_field,
    str_field,
    tuple_field,
)
from rl_service.net.wire import (
    MAX_PAYLOAD_BYTES,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    M,
    Message,
    decode,
    encode,
)

__all__ = [
    "CAUSE_INFRA",
    "CAUSE_SEED",
    "CAUSE_WORKER",
    "EVENT_COLLISION",
    "EVENT_LARGE_TURN",
    "EVENT_MASK",
    "EVENT_NAMES",
    "EVENT_STOP",
    "EVENT_STUCK",
    "FAILURE_CAUSES",
    "ID_SPEC",
    "INT64_MAX",
    "INT64_MIN",
    "MAX_ARRAY_BYTES",
    "MAX_ITEMS",
    "MAX_PAYLOAD_BYTES",
    "MAX_STR_LEN",
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "Announcement",
    "ArraySpec",
    "BoolSpec",
    "BytesSpec",
    "FloatSpec",
    "InferenceReply",
    "InferenceRequest",
    "IntSpec",
    "JobFailure",
    "M",
    "MapSpec",
    "Message",
    "MessageError",
    "RolloutJob",
    "RolloutResult",
    "ScalarSpec",
    "StatusRecord",
    "StrSpec",
    "TupleSpec",
    "WeightChunk",
    "array_field",
    "bool_field",
    "bytes_field",
    "decode",
    "encode",
    "field_specs",
    "float_field",
    "id_field",
    "int_field",
    "map_field",
    "str_field",
    "tuple_field",
]

EVENT_STOP = 1  # the policy emitted stop
EVENT_STUCK = 2  # the robot did not move although commanded to
EVENT_COLLISION = 4  # the robot touched an obstacle
EVENT_LARGE_TURN = 8  # the decision turned by a large angle
EVENT_NAMES = {
    EVENT_STOP: "stop",
    EVENT_STUCK: "stuck",
    EVENT_COLLISION: "collision",
    EVENT_LARGE_TURN: "large_turn",
}
EVENT_MASK = EVENT_STOP | EVENT_STUCK | EVENT_COLLISION | EVENT_LARGE_TURN

_HEX64 = "[0-9a-f]{64}"
_SIG_HEX = "(?:[0-9a-f]{128})?"  # an Ed25519 signature (rl_service.net.signing), or ""
_RUN_ID = "[0-9A-Za-z_.-]{0,64}"  # a learner run id ("" = weights of no run, a checkpoint's)


_PREFIX_LEN = (1, 2, 3)  # RVQ levels decoded: prefix length L
CAUSE_SEED, CAUSE_WORKER, CAUSE_INFRA = "seed", "worker", "infra"
FAILURE_CAUSES = (CAUSE_SEED, CAUSE_WORKER, CAUSE_INFRA)  # JobFailure.cause


# ----------------------------------------------------------------------------- messages


def _check_decisions(tokens: np.ndarray, logprobs: np.ndarray) -> None:
    """Checks [N, 5] token rows: slots 0-2 used, unused (-1) slots trailing, their logprob 0."""
    used = tokens >= 0
    bad = np.flatnonzero(~used[:, :3].all(axis=1) | (used[:, 4] & ~used[:, 3]))
    if bad.size:
        raise MessageError(
            "tokens",
            f"expected slots 0-2 >= 0 and unused slots (-1) only at the end, "
            f"got {tokens[bad[0]].tolist()} in row {bad[0]}",
        )
    if (logprobs[~used] != 0).any():
        raise MessageError("logprobs", "expected 0 where the token is -1 (unused slot)")


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class RolloutJob(Message, kind="rollout_job"):
    """Dispatcher -> simulator worker: run some of the G rollouts of one episode seed."""

    job_id: str = id_field()
    iteration: int = int_field(low=0)  # learner iteration the job belongs to
    seed: int = int_field()  # episode seed: scene, start, goal and instruction
    task: str = id_field()  # task name, e.g. "vln", "objnav", "evt"
    scene_id: str = id_field()
    scene_hash: str = id_field()  # the routing key: all G rollouts go to one worker
    group_size: int = int_field(low=1)  # G
    group_indices: tuple[int, ...] = tuple_field(IntSpec(low=0))  # which of G to run
    policy_version: int = int_field(low=0)  # the version the learner expects to be served
    prefix_len: int = int_field(choices=_PREFIX_LEN)  # RVQ levels decoded, L
    sample: bool = bool_field()  # sample tokens (True) or decode greedily
    # sha256 of the RVQ codebooks the served policy was trained with ("" = unchecked): a
    # worker whose tokenizer has another refuses the job (JobFailure) instead of decoding
    # the policy's codes to other waypoints
    codebook_hash: str = str_field(pattern=f"(?:{_HEX64})?", default="")
    # the learner run and epoch whose weights must act ("" = unchecked): a worker queries
    # only servers announcing them and refuses replies of other weights (an infra failure)
    run_id: str = str_field(pattern=_RUN_ID, default="")
    epoch: int = int_field(low=0, default=0)
    # the learner's Ed25519 signature over every other field (rl_service.net.signing.sign_job);
    # "" = unsigned: a worker given the learner's public key refuses the job
    signature: str = str_field(pattern=_SIG_HEX, default="")

    def _check(self) -> None:
        g = self.group_indices
        if not g or len(set(g)) != len(g) or max(g) >= self.group_size:
            raise MessageError(
                "group_indices",
                f"expected distinct indices in [0, {self.group_size}), got {list(g)[:16]}",
            )


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class RolloutResult(Message, kind="rollout_result"):
    """Simulator worker -> learner: one finished episode, one member of a group.

    Per decision t the worker records the 5 tokens the policy emitted
    (``apos opos act_L0 act_L1 act_L2``; with prefix length L < 3 the unused trailing action
    slots are -1 with log-prob 0), their behaviour log-probs, the policy version that produced
    them, the events, and the observed frame, from which the learner recomputes log-probs.
    Duplicates are recognised by (job_id, group_index). ``frames`` dominates the
    size: 300 decisions of 224x224 RGB are 45 MB, within MAX_ARRAY_BYTES.
    """

    job_id: str = id_field()
    iteration: int = int_field(low=0)
    seed: int = int_field()
    group_index: int = int_field(low=0)  # which of the G rollouts of the seed
    worker_id: str = id_field()
    task: str = id_field()
    scene_hash: str = id_field()
    instruction: str = str_field()
    tokens: np.ndarray = array_field("int32", ("T", 5), low=-1)  # [T, 5] int32 token ids
    logprobs: np.ndarray = array_field("float32", ("T", 5), high=0)  # [T, 5] float32 nats
    policy_versions: np.ndarray = array_field("int64", ("T",), low=0)  # [T] int64
    events: np.ndarray = array_field("uint8", ("T",), high=EVENT_MASK)  # [T] uint8 EVENT_* bits
    frames: np.ndarray = array_field("uint8", ("T", "H", "W", 3))  # [T, H, W, 3] uint8 RGB
    metrics: dict[str, float] = map_field(FloatSpec())  # task metrics: sr, spl, ne (m), ...
    reward: float = float_field()  # terminal reward of the episode, unitless
    reward_terms: dict[str, float] = map_field(FloatSpec())  # the terms that sum to reward
    success: bool = bool_field()

    def _check(self) -> None:
        if self.tokens.shape[0] < 1:
            raise MessageError("tokens.shape", "expected T >= 1 decisions, got 0")
        _check_decisions(self.tokens, self.logprobs)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class JobFailure(Message, kind="job_failure"):
    """Simulator worker -> learner: a job that could not be run, and why.

    By ``cause``: a seed's own failure (an unknown scene, a simulator error) or a worker's
    (a tokenizer mismatch, a job over its bounds) is a failed attempt; the dispatcher sends
    the job to another worker and drops it after ``learner.max_job_attempts`` of them, so a
    job that always fails cannot stall an iteration, and only a seed that failed on its own
    is quarantined. An infrastructure failure (no inference server, a server error or a
    timeout) is no attempt: the job waits and is sent again with backoff.
    """

    job_id: str = id_field()
    iteration: int = int_field(low=0)
    seed: int = int_field()
    worker_id: str = id_field()
    error: str = str_field(min_len=1)  # what went wrong, for the learner's log and status
    # whose fault: "seed" (an unknown scene, a simulator error on this seed: counts toward
    # quarantine), "worker" (this worker cannot run it: another tokenizer, a job over its
    # bounds: tried elsewhere), "infra" (no inference server, a server error or timeout:
    # retried with backoff, never an attempt of the seed)
    cause: str = str_field(pattern="|".join(FAILURE_CAUSES), default=CAUSE_SEED)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class InferenceRequest(Message, kind="inference_request"):
    """Simulator worker -> inference server (query): the next decision of B episodes.

    Only the newest frame of each episode travels; the server caches the history per episode
    id and may drop it for the ids in ``finished_episodes``.
    """

    request_id: str = id_field()
    worker_id: str = id_field()
    episode_ids: tuple[str, ...] = tuple_field(ID_SPEC, length="B")  # [B]
    step_index: np.ndarray = array_field("int32", ("B",), low=0)  # [B] int32 decision index
    frames: np.ndarray = array_field("uint8", ("B", "H", "W", 3))  # [B, H, W, 3] uint8 RGB
    instructions: tuple[str, ...] = tuple_field(StrSpec(), length="B")  # [B]; needed at step 0
    prefix_len: int = int_field(choices=_PREFIX_LEN)  # RVQ levels to decode, L
    sample: bool = bool_field()  # sample tokens (True) or decode greedily
    finished_episodes: tuple[str, ...] = tuple_field(ID_SPEC)  # ids whose cache may be evicted

    def _check(self) -> None:
        if not self.episode_ids:
            raise MessageError("episode_ids", "expected B >= 1 episodes, got 0")
        if len(set(self.episode_ids)) != len(self.episode_ids):
            raise MessageError("episode_ids", "expected distinct episode ids, got duplicates")
        for i in np.flatnonzero(self.step_index == 0):
            if not self.instructions[i]:
                raise MessageError(f"instructions.{i}", "expected an instruction at step 0, got ''")


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class InferenceReply(Message, kind="inference_reply"):
    """Inference server -> simulator worker: the 5 tokens of each episode of a request.

    Rows follow the request's ``episode_ids``. A failed request gets an error reply with
    empty token arrays (see :meth:`failure`).
    """

    request_id: str = id_field()
    policy_version: int = int_field(low=0)  # version of the weights that produced the tokens
    tokens: np.ndarray = array_field("int32", ("B", 5), low=-1)  # [B, 5] int32 token ids
    logprobs: np.ndarray = array_field("float32", ("B", 5), high=0)  # [B, 5] float32 nats
    error: str = str_field(default="")  # "" on success, else what went wrong
    run_id: str = str_field(pattern=_RUN_ID, default="")  # of the weights ("" a checkpoint's)
    epoch: int = int_field(low=0, default=0)  # of the weights, with run_id and policy_version

    @classmethod
    def failure(cls, request_id: str, error: str, policy_version: int = 0) -> "InferenceReply":
        """Returns an error reply (empty [0, 5] arrays) for ``request_id``."""
        return cls(
            request_id=request_id,
            policy_version=policy_version,
            tokens=np.zeros((0, 5), np.int32),
            logprobs=np.zeros((0, 5), np.float32),
            error=error,
        )

    @property
    def ok(self) -> bool:
        """True when the reply carries tokens, False for an error reply."""
        return not self.error

    def _check(self) -> None:
        rows = self.tokens.shape[0]
        if self.error and rows:
            raise MessageError("tokens.shape", f"expected 0 rows in an error reply, got {rows}")
        if not self.error and not rows:
            raise MessageError("tokens.shape", "expected B >= 1 rows in a success reply, got 0")
        _check_decisions(self.tokens, self.logprobs)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class WeightChunk(Message, kind="weight_chunk"):
    """Learner -> inference servers: one chunk of a versioned, signed weights payload.

    ``sha256`` is that of the whole payload, repeated in every chunk; ``signature`` is the
    chunk's own, made with the learner's Ed25519 key (see
    :func:`rl_service.net.weights.sign_chunk`), so each chunk is verified as it arrives;
    :class:`rl_service.net.weights.WeightAssembler` verifies and joins them.
    ``(run_id, epoch, version)`` names the weights: a server follows the learner's current
    run and epoch and refuses older epochs.
    """

    version: int = int_field(low=0)  # policy version of these weights
    chunk_index: int = int_field(low=0)
    num_chunks: int = int_field(low=1)
    total_bytes: int = int_field(low=0)  # length of the whole payload, bytes
    sha256: str = str_field(pattern=_HEX64)  # hex digest of the whole payload
    signature: str = str_field(pattern=_SIG_HEX)  # hex Ed25519 of the learner; "" = unsigned
    data: bytes = bytes_field()
    # the learner run these weights belong to and its epoch (one per start of the learner):
    # a version number means something only within one (run_id, epoch)
    run_id: str = str_field(pattern=_RUN_ID, default="")
    epoch: int = int_field(low=0, default=0)

    def _check(self) -> None:
        if self.chunk_index >= self.num_chunks:
            raise MessageError(
                "chunk_index", f"expected < num_chunks {self.num_chunks}, got {self.chunk_index}"
            )
        if len(self.data) > self.total_bytes:
            raise MessageError(
                "data", f"expected at most total_bytes {self.total_bytes}, got {len(self.data)}"
            )


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Announcement(Message, kind="announcement"):
    """Any process -> ``<ns>/announce/<role>/<id>``, every ``transport.announce_every_s``.

    Membership: a process is a member while its liveliness token is alive and its last
    announcement (sealed under the fleet key) is fresh; a token alone never makes one. The
    learner's announcement names the run, epoch and version it serves; an inference
    server's names those of the weights it serves (run "" for a checkpoint's own).
    """

    role: str = id_field()  # one of the ROLE_* of rl_service.net.keys
    process_id: str = id_field()
    run_id: str = str_field(pattern=_RUN_ID)
    epoch: int = int_field(low=0)
    policy_version: int = int_field(low=0)


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class StatusRecord(Message, kind="status_record"):
    """Any process -> status topic: a periodic flat record of metrics."""

    role: str = id_field()  # one of the ROLE_* of rl_service.net.keys
    process_id: str = id_field()
    seq: int = int_field(low=0)  # increases by one per record of the process
    time: float = float_field(low=0)  # unix time, seconds
    metrics: dict[str, bool | int | float | str] = map_field(ScalarSpec())  # flat

"""Zenoh key expressions of the navrl service, built in one place.

No process writes a key as a string literal: it asks a :class:`Keys` for it. Every key lives
under a namespace (default ``"navrl"``), so several runs can share one zenoh network.

Offers:
    ROLE_SIM_WORKER, ROLE_INFER, ROLE_LEARNER, ROLE_ROUTER, ROLE_DISPATCHER, ROLES: the
        process roles that appear in liveliness and status keys.
    Keys: the key expressions, one method per topic, documented with the message that
        travels on it (see :mod:`rl_service.net.messages`), and parsers for the keys that carry
        ids.
"""

import dataclasses
import re

ROLE_SIM_WORKER = "sim_worker"
ROLE_INFER = "infer_server"
ROLE_LEARNER = "learner"
ROLE_ROUTER = "router"
ROLE_DISPATCHER = "dispatcher"
ROLES = (ROLE_SIM_WORKER, ROLE_INFER, ROLE_LEARNER, ROLE_ROUTER, ROLE_DISPATCHER)

# Zenoh gives '*', '$', '#', '?' meaning; a leading '@' makes a verbatim chunk that no
# wildcard matches. Whitespace is legal in zenoh but never what we mean.
_BAD_CHARS = re.compile(r"[*$#?\s]")


def _chunk_problem(chunk: str) -> str | None:
    """Returns what a single plain key chunk should be, or None if ``chunk`` is one."""
    if not chunk:
        return "a non-empty key chunk"
    if "/" in chunk:
        return "a single key chunk without '/'"
    if _BAD_CHARS.search(chunk):
        return "no '*', '$', '#', '?' or whitespace"
    if chunk.startswith("@"):
        return "no leading '@' (a zenoh verbatim chunk)"
    return None


def _check_chunk(chunk: str, what: str) -> str:
    """Returns ``chunk`` if it is one plain key chunk, else raises ValueError naming ``what``."""
    if not isinstance(chunk, str):
        raise ValueError(f"{what}: expected a str, got {type(chunk).__name__}")
    problem = _chunk_problem(chunk)
    if problem:
        raise ValueError(f"{what}: expected {problem}, got {chunk!r}")
    return chunk


@dataclasses.dataclass(frozen=True)
class Keys:
    """The key expressions of one navrl deployment.

    Usage::

        keys = Keys("navrl/run7")
        session.liveliness().declare_token(keys.alive(ROLE_SIM_WORKER, "w0"))
        session.declare_subscriber(keys.jobs("w0"), on_job)

    Attributes:
        namespace: Prefix of every key: one or more '/'-separated chunks, no wildcards.
    """

    namespace: str = "navrl"

    def __post_init__(self) -> None:
        if not isinstance(self.namespace, str) or not self.namespace:
            raise ValueError(f"namespace: expected a non-empty str, got {self.namespace!r}")
        for chunk in self.namespace.split("/"):
            problem = (
                "'/'-separated non-empty chunks, no leading or trailing '/'"
                if not chunk
                else _chunk_problem(chunk)
            )
            if problem:
                raise ValueError(f"namespace: expected {problem}, got {self.namespace!r}")

    def _key(self, *chunks: str) -> str:
        return "/".join((self.namespace, *chunks))

    def _parse(self, key: str, topic: str) -> tuple[str, str]:
        prefix = self._key(topic) + "/"
        rest = key[len(prefix) :].split("/") if key.startswith(prefix) else []
        if len(rest) != 2 or not all(rest):
            raise ValueError(f"expected a key {prefix}<role>/<id>, got {key!r}")
        role, process_id = rest
        return _check_chunk(role, "role"), _check_chunk(process_id, "process_id")

    # Membership

    def alive(self, role: str, process_id: str) -> str:
        """Liveliness token of a process: ``<ns>/alive/<role>/<id>`` (no payload)."""
        return self._key("alive", _check_chunk(role, "role"), _check_chunk(process_id, "id"))

    def alive_all(self, role: str | None = None) -> str:
        """Liveliness of all processes (``<ns>/alive/**``) or of one role (``.../<role>/*``)."""
        if role is None:
            return self._key("alive", "**")
        return self._key("alive", _check_chunk(role, "role"), "*")

    def parse_alive(self, key: str) -> tuple[str, str]:
        """Returns (role, process_id) of a key from :meth:`alive`; ValueError otherwise."""
        return self._parse(str(key), "alive")

    def announce(self, role: str, process_id: str) -> str:
        """Signed announcements of a process: ``<ns>/announce/<role>/<id>`` (Announcement).

        A process is a member once its announcement arrives and while its token lives.
        """
        return self._key("announce", _check_chunk(role, "role"), _check_chunk(process_id, "id"))

    def announce_all(self, role: str | None = None) -> str:
        """Announcements of all processes (``<ns>/announce/**``) or of one role (``.../*``)."""
        if role is None:
            return self._key("announce", "**")
        return self._key("announce", _check_chunk(role, "role"), "*")

    def parse_announce(self, key: str) -> tuple[str, str]:
        """Returns (role, process_id) of a key from :meth:`announce`; ValueError otherwise."""
        return self._parse(str(key), "announce")

    # Status

    def status(self, role: str, process_id: str) -> str:
        """Status of a process: ``<ns>/status/<role>/<id>``, carrying StatusRecord."""
        return self._key("status", _check_chunk(role, "role"), _check_chunk(process_id, "id"))

    def status_all(self) -> str:
        """All status records: ``<ns>/status/**`` (StatusRecord)."""
        return self._key("status", "**")

    def parse_status(self, key: str) -> tuple[str, str]:
        """Returns (role, process_id) of a key from :meth:`status`; ValueError otherwise."""
        return self._parse(str(key), "status")

    # Rollouts

    def jobs(self, worker_id: str) -> str:
        """Jobs for one simulator worker: ``<ns>/jobs/<worker_id>``, carrying RolloutJob."""
        return self._key("jobs", _check_chunk(worker_id, "worker_id"))

    def results(self) -> str:
        """Finished episodes: ``<ns>/results``, carrying RolloutResult.

        One key for all workers: a run has one learner, which subscribes here; the result
        itself names its worker and job.
        """
        return self._key("results")

    def failures(self) -> str:
        """Jobs a worker could not run: ``<ns>/failures``, carrying JobFailure."""
        return self._key("failures")

    # Inference

    def infer(self, server_id: str) -> str:
        """Queryable of one inference server: ``<ns>/infer/<server_id>``.

        Queries carry an InferenceRequest and are answered with an InferenceReply.
        """
        return self._key("infer", _check_chunk(server_id, "server_id"))

    def infer_all(self) -> str:
        """All inference servers: ``<ns>/infer/*`` (to query any one of them)."""
        return self._key("infer", "*")

    # Weights

    def weights(self) -> str:
        """Policy weights published by the learner: ``<ns>/weights``, carrying WeightChunk."""
        return self._key("weights")

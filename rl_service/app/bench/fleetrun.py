"""The long-running benches' fleet: probe assets, a LocalFleet of roles, its status topic.

``navrl bench soak`` and ``navrl bench chaos`` run the real GRPO loop on the tiny preset
with the probe simulator (:mod:`sim_worker.probe_sim`, whose episodes are short, so an
iteration takes seconds on a CPU): routers, simulator workers, inference servers and the
learner, each its own ``navrl`` process on loopback (:class:`~rl_service.app.fleet.local.
LocalFleet`), every message sealed under a fresh fleet key, jobs and weights signed by the
learner's key pair in its run folder. :func:`set_up` is the start both share (root folder,
:func:`prepare`, router endpoints, an empty fleet); :class:`StatusTap` keeps every process's
latest status metrics.

Offers:
    SETTINGS, Roles, BenchFleet, StatusTap, MetricsTail, prepare, set_up, metrics_rows,
    wait_first_iteration.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rl_service.config import NavrlConfig, dump_config, load_config

__all__ = [
    "SETTINGS",
    "BenchFleet",
    "MetricsTail",
    "Roles",
    "StatusTap",
    "metrics_rows",
    "prepare",
    "set_up",
    "wait_first_iteration",
]

SETTINGS = (
    "sim.simulator=probe",
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "learner.grpo.lr=3.0e-3",
    "learner.grpo.batch_seeds=4",
    "learner.grpo.group_size=4",
    "learner.iterations=1000000",  # the bench stops it (SIGINT) when its time is up
    "learner.checkpoint_every=1",
    "inference.cache_timeout_s=10",
    "transport.announce_every_s=0.5",
    "transport.member_timeout_s=4",
    "learner.job_timeout_s=30",
    "learner.infra_backoff_s=0.5",
    "learner.infra_backoff_max_s=2",
    "learner.republish_every_s=1",
    "inference.request_timeout_s=5",
)
"""Over the defaults, under ``--set``: a tiny, quick GRPO fleet with short fault timeouts."""


@dataclass
class Roles:
    """What the processes of a bench fleet are started with."""

    cfg: NavrlConfig
    cfg_path: Path
    run: Path
    env: dict[str, str]
    assets: dict[str, Any]
    pub: list[str] = field(default_factory=list)  # the learner's public key setting


def prepare(root: Path, overrides: tuple[str, ...] = (), name: str = "bench") -> Roles:
    """Assets, config file, run folder (with the learner's key pair) and environment."""
    from rl_service.app.bench import learn
    from rl_service.net.signing import KEY_FILE, load_learner_key

    namespace = f"{name}{os.getpid()}{secrets.token_hex(3)}"
    settings = [*SETTINGS, f"transport.namespace={namespace}", *overrides]
    cfg = load_config(None, settings)
    assets = learn._assets(cfg, root / "assets", 0)
    run = root / "run"
    run.mkdir(parents=True, exist_ok=True)
    cfg_path = root / "config.yaml"
    cfg_path.write_text(f"# navrl bench {name} (written by the bench)\n" + dump_config(cfg))
    env = {
        **os.environ,
        cfg.transport.shared_key_env: secrets.token_hex(32),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PYTHONUNBUFFERED": "1",
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
    }
    pub = [f"transport.learner_public_key={load_learner_key(run / KEY_FILE).public_hex}"]
    return Roles(cfg, cfg_path, run, env, assets, pub)


@dataclass
class BenchFleet:
    """A bench run set up, nothing started yet (:func:`set_up`)."""

    root: Path  # assets, config, run folder and logs
    roles: Roles
    endpoints: list[str]  # a free loopback endpoint for each router
    fleet: Any  # the empty LocalFleet the bench spawns its processes into


def set_up(
    name: str,
    root: str | Path | None = None,
    overrides: tuple[str, ...] = (),
    routers: int = 1,
    env: dict[str, str] | None = None,
) -> BenchFleet:
    """The start of a bench run: root folder, :func:`prepare`, router endpoints, a fleet.

    Args:
        name: The bench's name (``soak``, ``chaos``): the default root
            ``runs/bench/<name>-<stamp>``, the namespace's and the config file's.
        root: Folder of the assets, the run and the logs (None: the default).
        overrides: ``KEY=VALUE`` settings over :data:`SETTINGS`.
        routers: Endpoints to draw (``tcp/127.0.0.1:<free port>`` each).
        env: Variables over the processes' environment (``Roles.env``).
    """
    from rl_service.app.fleet.local import LocalFleet
    from rl_service.net.transport import free_port

    stamp = time.strftime("%Y%m%d-%H%M%S")
    root = Path(root) if root is not None else Path("runs") / "bench" / f"{name}-{stamp}"
    roles = prepare(root, overrides, name)
    roles.env.update(env or {})
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(routers)]
    return BenchFleet(root, roles, endpoints, LocalFleet(roles.run, roles.env))


class StatusTap:
    """A client session on ``<ns>/status/**``: each process's latest metrics, by process id.

    ``session`` and ``auth`` (set while open) let a bench listen on other keys of the fleet.

    Args:
        roles: The fleet's.
        endpoint: A router of the fleet.
    """

    def __init__(self, roles: Roles, endpoint: str) -> None:
        self.roles, self.endpoint = roles, endpoint
        self.latest: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._session = None
        self.session = self.auth = None

    def __enter__(self) -> StatusTap:
        from rl_service.net.envelope import FleetAuth
        from rl_service.net.keys import Keys
        from rl_service.net.messages import StatusRecord, decode
        from rl_service.net.transport import open_session, subscribe

        t = self.roles.cfg.transport
        key = self.roles.env[t.shared_key_env].encode()
        auth = FleetAuth(key, t.run_id or t.namespace, "dispatcher/benchtap", t.replay_window_s)
        self._session = open_session(t, mode="client", connect=[self.endpoint], listen=[])
        session = self.session = self._session.__enter__()
        self.auth = auth

        def on(opened) -> None:
            rec = decode(opened.body, StatusRecord)
            with self._lock:
                self.latest[rec.process_id] = dict(rec.metrics)

        subscribe(session, Keys(t.namespace).status_all(), auth, on)
        return self

    def get(self, process_id: str) -> dict[str, Any]:
        """The latest metrics of a process ({} if none came)."""
        with self._lock:
            return dict(self.latest.get(process_id, {}))

    def __exit__(self, *exc) -> None:
        if self._session is not None:
            self._session.__exit__(None, None, None)


def metrics_rows(run: Path) -> list[dict]:
    """The rows of the run's ``metrics.jsonl`` (a half-written last line left out), at once."""
    return MetricsTail(run).read()


class MetricsTail:
    """The rows of a run's ``metrics.jsonl`` as they are appended, each row returned once.

    A sampler that read the whole file every time would do work that grows with the run
    (an hour's soak writes about 4,000 rows, 8 MB) on the machine it measures. :meth:`read`
    goes on from where it stopped, up to the last complete line. It goes on only where the
    file still ends, at that point, in the bytes it last read; otherwise the file was
    replaced (a resume trims it by an atomic rename; a freed inode may come back) or cut,
    and it reads it again from the start: ``count`` and ``totals`` are recounted, and of its
    rows those that open the file as they did before (the same bytes, row by row: rows a
    resume kept) are not returned again, those after them are (an iteration run again after
    a resume is a new row). A line that is not JSON (torn by a kill, then appended to) is
    skipped and counted in ``torn``. ``count`` is the file's rows as last read; ``totals``
    has their sums of the fields named in ``sums`` (a row without one counts 0).

    Args:
        run: The learner's run folder.
        sums: Fields of a row to total (``("decisions",)``).
    """

    MARK = 256  # bytes of the end of what was read that must still be there

    def __init__(self, run: Path, sums: tuple[str, ...] = ()) -> None:
        self.path = Path(run) / "metrics.jsonl"
        self.torn = 0  # lines skipped, not JSON
        self.totals = dict.fromkeys(sums, 0.0)
        self._offset, self._mark = 0, b""  # bytes read; the last MARK of them
        self._digests: list[bytes] = []  # one per row counted, in file order

    @property
    def count(self) -> int:
        """The file's rows as last read."""
        return len(self._digests)

    def read(self) -> list[dict]:
        """The rows completed since the last read (a half-written last line waits)."""
        try:
            f = self.path.open("rb")
        except FileNotFoundError:
            return []
        with f:
            f.seek(max(0, self._offset - len(self._mark)))
            before = None  # the digests of a first reading, when this one starts over
            if f.read(len(self._mark)) != self._mark:  # replaced or cut: from the start
                before, self._digests = self._digests, []
                self._offset, self._mark, self.torn = 0, b"", 0
                self.totals = dict.fromkeys(self.totals, 0.0)
            f.seek(self._offset)
            data = f.read()
        end = data.rfind(b"\n") + 1
        rows, new = [], []
        for line in data[:end].split(b"\n"):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError:
                self.torn += 1
                continue
            digest = hashlib.blake2b(line, digest_size=8).digest()
            i = len(self._digests)
            self._digests.append(digest)
            rows.append(row)
            if before is None or new or i >= len(before) or before[i] != digest:
                new.append(row)
        self._offset += end
        self._mark = (self._mark + data[:end])[-self.MARK :]
        for k in self.totals:
            self.totals[k] += sum(float(r.get(k) or 0.0) for r in rows)
        return new


def wait_first_iteration(fleet, run: Path, timeout_s: float = 300.0) -> None:
    """Wait for the learner's first iteration (the benches' clocks start there)."""
    deadline = time.time() + timeout_s
    while not metrics_rows(run):
        dead = [n for n, p in fleet.procs.items() if p.poll() is not None]
        if dead or time.time() > deadline:
            name = dead[0] if dead else "learner"
            raise RuntimeError(
                f"the bench fleet did not start ({name}, {timeout_s:g} s):\n{fleet.tail(name)}"
            )
        time.sleep(0.5)

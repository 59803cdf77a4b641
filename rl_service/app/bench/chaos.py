"""``navrl bench chaos``: a fleet under a seeded schedule of faults, then its invariants checked.

Two "hosts" on loopback, each with its own router (host B's connects to host A's), two
simulator workers (``per_host``) and an inference server (``servers`` 1: host A's alone);
the learner on host A (the
fleet of :mod:`rl_service.app.bench.fleetrun`: tiny preset, probe simulator, GRPO). A
schedule drawn from ``--seed`` (:func:`schedule`: the same seed, the same schedule) brings a
fault every 10-40 s: ``kill`` (SIGKILL of a random worker, server or the learner; the bench
restarts it a second later, as supervisord's autorestart would, and the learner resumes from
its run folder), ``stop`` (SIGSTOP, SIGCONT 1-5 s later), ``cut`` (host B's router stopped
for 2-5 s: the link between the hosts is down) and ``swap`` (a random inference server
SIGSTOPped the moment the learner's next new weights arrive, if they come before the quiet
end, SIGCONT 1-5 s later: a server slow to swap, which then serves the old version a while).
The last :data:`QUIET_S` seconds are quiet;
then the learner gets SIGINT and the fleet is stopped. The clock (``--minutes`` and the
schedule's times) starts when the learner has written its first iteration: the fleet's
start-up is not under faults.

Invariants checked from the run folder, the logs and the servers' status: every iteration
written exactly once in ``metrics.jsonl`` (1..K, in order); every row's epoch one of the
run's starts, never going back (``own_epoch``); its trained decisions' staleness within
``learner.max_staleness`` (``version_bound``: the staleness the learner computed from the
version each trained decision was served by; at 0 every trained decision is of the
iteration's version, a late swap included); no job
dropped (nothing lost) and no seed quarantined (every fault here is the infrastructure's);
the weights every server serves at the end are the learner's latest checkpoint (version,
run and the digest of its published tensors); the learner's state loads and names the last
iteration and a checkpoint that opens; no process left behind.

With ``slow_swap_s`` every server holds each new version that long before its swap, serving
the old weights meanwhile, so each publish meets a server slow to swap. With
``sample_every_s`` the soak's :class:`~rl_service.app.bench.soak.Sampler` samples every
process of the fleet meanwhile (the report's ``soak``): the default tests check both benches
on this one fleet.

Offers:
    run, schedule, check_invariants, KINDS, QUIET_S.
"""

from __future__ import annotations

import hashlib
import os
import queue
import random
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from rl_service.app.bench.fleetrun import StatusTap, metrics_rows, set_up, wait_first_iteration

__all__ = ["KINDS", "QUIET_S", "check_invariants", "run", "schedule"]

KINDS = ("kill", "stop", "cut", "swap")
QUIET_S = 20.0  # seconds without faults at the end (the servers catch up)
SERVERS = ("infer0", "infer1")


def workers(per_host: int = 2) -> tuple[str, ...]:
    """The workers' names: ``worker0..`` on host A, then as many on host B."""
    return tuple(f"worker{i}" for i in range(2 * per_host))


WORKERS = workers()
TARGETS = (*WORKERS, *SERVERS, "learner")


def schedule(
    seed: int, duration_s: float, gap_s: tuple[float, float] = (10.0, 40.0),
    quiet_s: float = QUIET_S, per_host: int = 2, servers: int = 2,
) -> list[dict[str, Any]]:  # fmt: skip
    """The faults of a run: ``[{"t", "kind", "target", "hold_s"}, ...]`` in time order.

    A fault every ``gap_s`` seconds (uniform), none in the last ``quiet_s``; the kind
    uniform over :data:`KINDS`, the target uniform over the fleet's workers (``per_host``
    on each host), its ``servers`` (the first of :data:`SERVERS`) and the learner (``cut``
    is host B's router, ``swap`` a server). Depends on ``seed`` and the fleet alone (its
    own ``random.Random``).
    """
    rng = random.Random(seed)
    hosts_servers = SERVERS[:servers]
    targets = (*workers(per_host), *hosts_servers, "learner")
    out, t = [], rng.uniform(*gap_s)
    while t < duration_s - quiet_s:
        kind = rng.choice(KINDS)
        if kind == "cut":
            target = "routerB"
        elif kind == "swap":
            target = rng.choice(hosts_servers)
        else:
            target = rng.choice(targets)
        hold = 1.0 if kind == "kill" else rng.uniform(2.0 if kind == "cut" else 1.0, 5.0)
        out.append({"t": round(t, 3), "kind": kind, "target": target, "hold_s": round(hold, 3)})
        t += rng.uniform(*gap_s)
    return out


def _respawn(fleet, name: str, argv: list[str]) -> None:
    """Start ``name`` again with its argv, its output appended to its log."""
    fleet.logs[name].close()
    fleet.logs[name] = open(fleet.run / "logs" / f"{name}.log", "a")  # noqa: SIM115
    fleet.procs[name] = subprocess.Popen(
        argv, env=fleet.env, stdout=fleet.logs[name], stderr=subprocess.STDOUT
    )


class _SwapStops:
    """``swap`` faults: a server SIGSTOPped the moment the learner's next new weights arrive.

    Listens on the weights key (the tap's session, under the fleet key); the first chunk of a
    newer (epoch, version) than seen stops every armed server at once, on the subscriber's
    thread, before its own swap between batches can come. ``fired`` gets
    ``(fault, version or None)`` for each (None: the target was not running).
    """

    def __init__(self, tap, fleet, roles) -> None:
        from rl_service.net.keys import Keys
        from rl_service.net.transport import subscribe

        self.fleet = fleet
        self.fired: queue.Queue = queue.Queue()
        self._armed: list[dict[str, Any]] = []
        self._newest: tuple[int, int] | None = None
        self._lock = threading.Lock()
        keys = Keys(roles.cfg.transport.namespace)
        self._sub = subscribe(tap.session, keys.weights(), tap.auth, self._on)

    def arm(self, fault: dict[str, Any]) -> None:
        with self._lock:
            self._armed.append(fault)

    def disarm(self) -> list[dict[str, Any]]:
        """The faults still waiting for a publish (no more fire)."""
        with self._lock:
            left, self._armed = self._armed, []
        return left

    def _on(self, opened) -> None:
        from rl_service.net.messages import MessageError, WeightChunk, decode

        try:
            chunk = decode(opened.body, WeightChunk)
        except MessageError:
            return
        with self._lock:
            if self._newest is not None and (chunk.epoch, chunk.version) <= self._newest:
                return  # a later chunk of the version, or a republish
            self._newest = (chunk.epoch, chunk.version)
            armed, self._armed = self._armed, []
        for fault in armed:
            p = self.fleet.procs[fault["target"]]
            if p.poll() is None:
                p.send_signal(signal.SIGSTOP)
                self.fired.put((fault, chunk.version))
            else:
                self.fired.put((fault, None))


def _final_status(tap, infers, run: Path, timeout_s: float) -> dict[str, dict]:
    """Each server's status once it reports the learner's last checkpoint (or after the timeout).

    The learner has exited: a status naming its last (run, version) is final; a server still
    behind is reported as it stands after ``timeout_s``.
    """
    from learner.grpo.runstate import load_state

    state = load_state(run) or {}
    want = (state.get("run_id"), state.get("policy_version"))
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        got = {s: tap.get(s) for s in infers}
        if all((m.get("run_id"), m.get("policy_version")) == want for m in got.values()):
            return got
        time.sleep(0.1)
    return {s: tap.get(s) for s in infers}


def _published_digest(policy_path: str) -> str:
    """BLAKE2b of what the learner publishes for the checkpoint at ``policy_path``."""
    from learner.grpo.fleet import weights_payload
    from rl_service.policy import load_any

    return hashlib.blake2b(weights_payload(load_any(policy_path)), digest_size=16).hexdigest()


def check_invariants(run: Path, cfg, servers: dict[str, dict], pids: list[int]) -> dict[str, Any]:
    """The invariants of a finished run: ``{name: {"ok": bool, "detail": str}}``.

    Args:
        run: The learner's run folder.
        cfg: The fleet's config.
        servers: Each server's last status metrics, by id.
        pids: Every process the bench started (all must be gone).
    """
    from learner.grpo.runstate import load_state

    rows = metrics_rows(run)
    its = [r["iteration"] for r in rows]
    inv: dict[str, Any] = {}

    def put(name: str, ok: bool, detail: str) -> None:
        inv[name] = {"ok": bool(ok), "detail": detail}

    put("iterations_once", its == list(range(1, len(its) + 1)) and bool(its),
        f"{len(its)} rows, iterations {its[:3]}...{its[-3:]}")  # fmt: skip
    epochs = [r.get("epoch", 0) for r in rows]
    eta = cfg.learner.max_staleness
    stale = [r.get("staleness_max", 0) for r in rows]
    final_epoch = _final_epoch(run)
    put(
        "own_epoch",
        epochs == sorted(epochs) and all(0 <= e <= final_epoch for e in epochs),
        f"row epochs {sorted(set(epochs))}, the run's starts 0..{final_epoch}",
    )
    over = [r["iteration"] for r in rows if r.get("staleness_max", eta + 1) > eta]
    older = [
        r["iteration"]
        for r in rows
        if any(
            int(k.split("/")[1]) > eta and n
            for k, n in r.items()
            if k.startswith("staleness_hist/")
        )
    ]
    put(
        "version_bound",
        bool(rows) and not over and not older,
        f"trained decisions at most {max(stale, default=0):g} versions old, bound "
        f"learner.max_staleness = {eta}; rows over it (or without staleness): {over[:5]}, "
        f"with decisions over it in the histogram: {older[:5]}; "
        f"{sum(r.get('stale_results_refused', 0) for r in rows)} results of older decisions "
        f"refused, {sum(r.get('swap_wait_s', 0.0) for r in rows):.1f} s waited for swaps",
    )
    lost = sum(r.get("dropped_jobs", 0) for r in rows)
    state = load_state(run)
    quarantined = (state or {}).get("quarantined", [])
    put("nothing_lost", lost == 0, f"{lost} jobs dropped")
    put("no_quarantine", not quarantined and all(r.get("quarantined", 0) == 0 for r in rows),
        f"quarantined {quarantined[:3]}")  # fmt: skip
    if state is None:
        put("resumable", False, "no state.json")
        put("served_is_latest", False, "no state.json")
    else:
        from safetensors import safe_open

        path = state["policy_path"]
        try:
            with safe_open(path, "pt") as f:
                n = len(list(f.keys()))
            opens = True
        except Exception as exc:  # noqa: BLE001 - reported as the invariant's detail
            opens, n = False, f"{type(exc).__name__}: {exc}"
        put(
            "resumable",
            opens and state["iteration"] == len(rows),
            f"state at iteration {state['iteration']} of {len(rows)}, checkpoint {n} tensors",
        )
        want = _published_digest(path) if opens else ""
        got = {
            s: (m.get("policy_version"), m.get("run_id"), m.get("weights_digest"))
            for s, m in servers.items()
        }
        put("served_is_latest",
            bool(got) and all(v == (state["policy_version"], state["run_id"], want)
                              for v in got.values()),
            f"latest v{state['policy_version']} {want[:12]}; served "
            + ", ".join(f"{s} v{v[0]} {str(v[2])[:12]}" for s, v in got.items()))  # fmt: skip
    alive = [p for p in pids if Path(f"/proc/{p}").exists() and _not_zombie(p)]
    put("no_process_left", not alive, f"alive: {alive}")
    return inv


def _final_epoch(run: Path) -> int:
    """The epoch of the learner's last start (``epoch.json``), -1 without one."""
    import json

    from learner.grpo.resume import EPOCH_FILE

    path = run / EPOCH_FILE
    return int(json.loads(path.read_text())["epoch"]) if path.is_file() else -1


def _not_zombie(pid: int) -> bool:
    try:
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


def run(
    duration_s: float = 1200.0,
    seed: int = 0,
    root: str | Path | None = None,
    overrides: tuple[str, ...] = (),
    gap_s: tuple[float, float] = (10.0, 40.0),
    quiet_s: float = QUIET_S,
    per_host: int = 2,
    servers: int = 2,
    sample_every_s: float | None = None,
    slow_swap_s: float = 0.0,
) -> dict[str, Any]:
    """Run the chaos bench; returns the schedule, what was done, the invariants.

    Args:
        duration_s: Seconds from the learner's first iteration to its SIGINT.
        seed: Seed of the schedule.
        root: Folder of the assets, the run and the logs (default ``runs/bench/chaos-<stamp>``).
        overrides: ``KEY=VALUE`` settings over the bench's.
        gap_s: Range of seconds between faults.
        quiet_s: Seconds without faults at the end.
        per_host: Simulator workers on each host.
        servers: Inference servers: 2 (one on each host) or 1 (on host A).
        sample_every_s: Seconds between the soak's samples of every process (the report's
            ``soak``); None: no sampling.
        slow_swap_s: Seconds every server holds new weights before its swap, serving the
            old ones meanwhile (``$NAVRL_INFER_SWAP_DELAY_S``): servers slow to swap at every
            publish, not only at a ``swap`` fault; 0: as fast as they can.
    """
    from inference_server.server import SWAP_DELAY_ENV
    from rl_service.app.bench.soak import Sampler
    from rl_service.app.fleet.programs import (
        infer_server_argv,
        learner_argv,
        router_argv,
        sim_worker_argv,
    )

    if servers not in (1, 2):
        raise ValueError(f"servers: expected 1 or 2 inference servers, got {servers}")
    names, infers = workers(per_host), SERVERS[:servers]
    env = {SWAP_DELAY_ENV: f"{slow_swap_s:g}"} if slow_swap_s else {}
    bench = set_up("chaos", root, overrides, routers=2, env=env)
    root, roles, fleet, (ep_a, ep_b) = bench.root, bench.roles, bench.fleet, bench.endpoints
    a, c, pub, run_dir = roles.assets, roles.cfg_path, roles.pub, roles.run
    plan = schedule(seed, duration_s, gap_s, quiet_s, per_host, servers)
    argvs: dict[str, list[str]] = {"routerB": router_argv(ep_b, [ep_a], c)}
    for i, s in enumerate(infers):
        floor = run_dir / "servers" / f"{s}.floor.json"
        argvs[s] = infer_server_argv(s, a["policy"], ep_a if i == 0 else ep_b, c, pub,
                                     floor_file=floor)  # fmt: skip
    for i, w in enumerate(names):
        argvs[w] = sim_worker_argv(w, a["tokenizer"], ep_a if i < per_host else ep_b, c, pub)
    argvs["learner"] = learner_argv(run_dir, a["policy"], a["pool"], ep_a, c, pub)
    done: list[dict[str, Any]] = []
    unexpected: list[str] = []
    pids: list[int] = []
    served: dict[str, dict] = {}
    soak: dict[str, Any] = {}
    try:
        fleet.spawn_router(router_argv(ep_a, config=c))
        for name in ("routerB", *infers, *names, "learner"):
            fleet.spawn(name, argvs[name])
        pids += [p.pid for p in fleet.procs.values()]
        with StatusTap(roles, ep_a) as tap:
            swaps = _SwapStops(tap, fleet, roles)
            sampler = Sampler(fleet, tap, run_dir, ("router", *argvs))
            wait_first_iteration(fleet, run_dir)  # the schedule's clock starts here
            t0 = time.time()
            next_sample = 0.0
            actions: list[tuple[float, str, str]] = []  # (when, what, target): cont / restart
            k = 0
            while time.time() - t0 < duration_s:
                now = time.time() - t0
                if sample_every_s is not None and now >= next_sample:
                    sampler.sample(now)
                    next_sample += sample_every_s
                while not swaps.fired.empty():  # stopped at a publish: SIGCONT after its hold
                    f, version = swaps.fired.get()
                    if version is None:
                        done.append({**f, "done": "skipped (not running at the publish)"})
                        continue
                    done.append({**f, "done": f"SIGSTOP at the publish of v{version}, {now:.1f} s"})
                    actions.append((now + f["hold_s"], "cont", f["target"]))
                if now >= duration_s - quiet_s:  # the quiet: a swap not fired yet never fires
                    for f in swaps.disarm():
                        done.append({**f, "done": "skipped (no new weights before the quiet)"})
                while k < len(plan) and plan[k]["t"] <= now:
                    f = plan[k]
                    k += 1
                    if f["kind"] == "swap":
                        swaps.arm(f)  # fires at the learner's next new weights
                        continue
                    p = fleet.procs[f["target"]]
                    if p.poll() is not None:
                        done.append({**f, "done": "skipped (not running)"})
                        continue
                    sig = signal.SIGKILL if f["kind"] == "kill" else signal.SIGSTOP
                    p.send_signal(sig)
                    done.append({**f, "done": f"{sig.name} at {now:.1f} s"})
                    what = "restart" if f["kind"] == "kill" else "cont"
                    actions.append((now + f["hold_s"], what, f["target"]))
                for when, what, target in sorted(actions):
                    if when > now:
                        continue
                    actions.remove((when, what, target))
                    if what == "cont":
                        fleet.procs[target].send_signal(signal.SIGCONT)
                    else:
                        fleet.procs[target].wait()
                        _respawn(fleet, target, argvs[target])
                        pids.append(fleet.procs[target].pid)
                for name, p in fleet.procs.items():  # exits nobody asked for: noted, restarted
                    pending = any(t == name for _, _, t in actions)
                    if name != "router" and p.poll() is not None and not pending:
                        unexpected.append(f"{name} exited with {p.returncode} at {now:.1f} s")
                        _respawn(fleet, name, argvs[name])
                        pids.append(fleet.procs[name].pid)
                time.sleep(0.2)
            while not swaps.fired.empty():
                f, version = swaps.fired.get()
                if version is not None:
                    done.append({**f, "done": f"SIGSTOP at the publish of v{version}, at the end"})
                    actions.append((0.0, "cont", f["target"]))
            for _, what, target in actions:  # the end came first
                if what == "cont":
                    fleet.procs[target].send_signal(signal.SIGCONT)
            learner = fleet.procs["learner"]
            learner.send_signal(signal.SIGINT)
            try:
                learner.wait(timeout=120)
            except subprocess.TimeoutExpired:
                unexpected.append("the learner still ran 120 s after SIGINT")
            last_s = 2 * roles.cfg.transport.announce_every_s + 2.5  # a fresh status each
            served = _final_status(tap, infers, run_dir, last_s)
            if sample_every_s is not None:
                soak = {"every_s": sample_every_s, **sampler.report()}
    finally:
        fleet.stop()
    invariants = check_invariants(run_dir, roles.cfg, served, pids)
    by_kind = {kind: sum(1 for f in plan if f["kind"] == kind) for kind in KINDS}
    return {
        "bench": "chaos",
        "seed": seed,
        "duration_s": duration_s,
        "slow_swap_s": slow_swap_s,
        "schedule": plan,
        "faults_by_kind": by_kind,
        "faults_done": done,
        "unexpected_exits": unexpected,
        "iterations": len(metrics_rows(run_dir)),
        "invariants": invariants,
        "all_invariants_hold": all(v["ok"] for v in invariants.values()),
        "exit_codes": fleet.exit_codes,
        "clean_shutdown": all(v == 0 for v in fleet.exit_codes.values()),
        **({"soak": soak} if soak else {}),
        "root": str(root),
        "machine": {"cpus": os.cpu_count(), "load_avg_1m_at_end": os.getloadavg()[0]},
    }

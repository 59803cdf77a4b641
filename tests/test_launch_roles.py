"""``navrl up`` by role: what each host runs, what it checks first, its run id, FATAL and logs.

Rendering (which programs a host's roles give, their names and ids with ``fleet.host``, the
router's ``--connect`` to other hosts) is checked on the programs and on the config a real
supervisord parses. The input checks run :func:`rl_service.app.fleet.launch.up` (and
``navrl up``) on
real files of each kind and must fail with their one line before anything is written or
started. The rest starts a real supervisord: a router alone (RUNNING, per-run logs, a second
``up`` refused, a new run with a new id and log folder), and workers with no router, which
exit within ``fleet.startsecs`` and must go FATAL with their last error shown by ``up`` and
``navrl status``.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import sys
import time
from pathlib import Path

import pytest

from rl_service.app.fleet.keys import RUN_ID_FILE, log_dir, resolve_run_id
from rl_service.app.fleet.launch import RESOLVED, learner_state, up
from rl_service.app.fleet.programs import Program, fleet_programs
from rl_service.app.fleet.supervisord import (
    FleetError,
    down,
    fleet_report,
    program_states,
    render_supervisord,
    start_programs,
    wait_running,
)
from rl_service.config import load_config
from rl_service.net.transport import free_port
from tests.fleet import KEY, up_cfg


def _arg(argv: list[str], flag: str) -> list[str]:
    """Every value of ``flag`` in ``argv``."""
    return [argv[i + 1] for i, a in enumerate(argv) if a == flag]


# --- rendering by role ---------------------------------------------------------------------


def test_all_roles_by_default_with_plain_names(assets, tmp_path):
    cfg = up_cfg(assets, tmp_path / "run", "fleet.num_sim_workers=2")
    progs = fleet_programs(cfg, tmp_path / "c.yaml")
    assert [(p.name, p.role) for p in progs] == [
        ("router", "router"),
        ("infer0", "infer"),
        ("worker0", "workers"),
        ("worker1", "workers"),
        ("learner", "learner"),
    ]
    by = {p.name: p.argv for p in progs}
    assert _arg(by["router"], "--connect") == []  # no other host's router
    for name in ("infer0", "worker0", "worker1", "learner"):
        assert _arg(by[name], "--connect") == [cfg.fleet.router]  # this host's router
        assert _arg(by[name], "--router-wait") == ["5"]  # half of startsecs 10
    assert _arg(by["worker1"], "--id") == ["worker1"] and _arg(by["learner"], "--id") == [
        "learner0"
    ]
    assert [p.startsecs for p in progs] == [None, None, None, None, 1]  # the learner's own


def test_a_host_runs_only_its_roles_with_prefixed_names_and_ids(assets, tmp_path):
    cfg = up_cfg(
        assets,
        tmp_path / "run",
        "fleet.roles=[router, workers]",
        "fleet.host=hostb",
        "fleet.num_sim_workers=3",
        "fleet.router_connect=[tcp/10.0.0.1:7447, tls/10.0.0.3:7447]",
        "fleet.sft_checkpoint=''",  # a workers host needs neither checkpoint nor pool
        "fleet.pool=''",
    )
    progs = fleet_programs(cfg, tmp_path / "c.yaml")
    assert [p.name for p in progs] == ["hostb-router", *(f"hostb-worker{i}" for i in range(3))]
    by = {p.name: p.argv for p in progs}
    assert _arg(by["hostb-router"], "--listen") == [cfg.fleet.router]
    assert _arg(by["hostb-router"], "--connect") == ["tcp/10.0.0.1:7447", "tls/10.0.0.3:7447"]
    assert _arg(by["hostb-worker2"], "--id") == ["hostb-worker2"]
    assert _arg(by["hostb-worker2"], "--connect") == [cfg.fleet.router]
    learner_host = up_cfg(assets, tmp_path / "run", "fleet.roles=[learner, infer]", "fleet.host=a")
    names = [(p.name, _arg(p.argv, "--id")) for p in fleet_programs(learner_host, "c.yaml")]
    assert names == [("a-infer0", ["a-infer0"]), ("a-learner", ["a-learner0"])]  # by priority


def test_supervisord_reads_names_startsecs_and_per_run_logs(assets, tmp_path):
    from supervisor.options import ServerOptions

    run = tmp_path / "run"
    cfg = up_cfg(
        assets, run, "fleet.roles=[router, infer]", "fleet.host=h1", "fleet.startsecs=7",
        "fleet.startretries=2", "transport.run_id=r123",
    )  # fmt: skip
    (run / "logs" / "r123").mkdir(parents=True)
    conf = run / "supervisord.conf"
    conf.write_text(render_supervisord(cfg, tmp_path / "c.yaml", run / "k"))
    opts = ServerOptions()
    opts.configfile = str(conf)
    opts.process_config(do_usage=False)
    got = {p.name: p for g in opts.process_group_configs for p in g.process_configs}
    assert sorted(got) == ["h1-infer0", "h1-router"]
    for name, p in got.items():
        assert (p.startsecs, p.startretries) == (7, 2)
        assert p.stdout_logfile == str(run / "logs" / "r123" / f"{name}.log")
    from supervisor.datatypes import RestartUnconditionally

    assert got["h1-infer0"].autorestart is RestartUnconditionally


def test_bad_roles_and_hosts_are_config_errors():
    from rl_service.config import ConfigError

    for sets, says in [
        (["fleet.roles=[]"], "fleet.roles: expected at least one"),
        (["fleet.roles=[router, gpu]"], "fleet.roles: expected a list of strings (router, infer"),
        (["fleet.roles=[workers, workers]"], "expected each role once, got 'workers' twice"),
        (["fleet.host=host/b"], "fleet.host: expected a string (up to 32 letters"),
        (["fleet.router_connect=[10.0.0.1:7447]"], "fleet.router_connect: expected a list"),
        (["fleet.startsecs=0"], "fleet.startsecs: expected an int >= 1"),
    ]:
        with pytest.raises(ConfigError, match=says.replace("(", r"\(").replace("[", r"\[")):
            load_config(None, sets)


def test_the_two_host_configs_split_the_roles():
    a = load_config(Path("deploy/configs/two_host_a.yaml"))
    b = load_config(Path("deploy/configs/two_host_b.yaml"), ["transport.run_id=runofa"])
    pa, pb = fleet_programs(a, "a.yaml"), fleet_programs(b, "b.yaml")
    assert [p.name for p in pa] == ["hosta-router", "hosta-infer0", "hosta-worker0",
                                    "hosta-worker1", "hosta-learner"]  # fmt: skip
    assert [p.name for p in pb] == ["hostb-router", *(f"hostb-worker{i}" for i in range(4))]
    assert _arg(pb[0].argv, "--connect") == [a.fleet.router]  # B's router joins A's
    assert _arg(pa[0].argv, "--connect") == []
    assert {x for p in pb[1:] for x in _arg(p.argv, "--connect")} == {b.fleet.router}
    assert a.transport.tls_certificate != b.transport.tls_certificate  # each host's own
    assert a.fleet.router.startswith("tls/") and b.fleet.router.startswith("tls/")


# --- input checks: one line each, nothing started ------------------------------------------


def _refused(cfg, says: str) -> str:
    run = Path(cfg.fleet.run_dir)
    with pytest.raises(ValueError) as info:
        up(cfg, "c.yaml")
    msg = str(info.value)
    assert says in msg and "\n" not in msg, msg
    assert not (run / "supervisord.conf").exists() and not (run / "supervisor.sock").exists()
    return msg


@pytest.mark.usefixtures("key_env")
def test_each_missing_or_wrong_input_is_named_before_anything_starts(assets, tmp_path):
    run = tmp_path / "run"
    cases = [
        (["fleet.sft_checkpoint=/nonexistent/sft.safetensors"], "fleet.sft_checkpoint "
         "/nonexistent/sft.safetensors: no such file"),
        ([f"fleet.tokenizer={assets / 'pool.json'}"], f"fleet.tokenizer {assets / 'pool.json'} "
         "is an episode pool, not a tokenizer"),
        ([f"fleet.pool={assets / 'sft.safetensors'}"], "is a policy checkpoint, not an episode "
         "pool"),
        ([f"fleet.sft_checkpoint={assets / 'rvq.safetensors'}"], "is a tokenizer, not a policy "
         "checkpoint"),
        ([f"fleet.tokenizer={assets / 'other_rvq.safetensors'}"], "RVQ codebook hash"),
        (["fleet.pool=''"], "fleet.pool: expected a file for role learner, got ''"),
        ([f"fleet.pool={assets / 'one_scene_pool.json'}"], "1 distinct scenes, fewer than the "
         "learner.grpo.batch_seeds (2)"),
        (["fleet.roles=[infer, learner]", "fleet.sft_checkpoint=''"], "fleet.sft_checkpoint: "
         "expected a file for role infer and learner"),
    ]  # fmt: skip
    for sets, says in cases:
        _refused(up_cfg(assets, run, *sets), says)
    damaged = run.parent / "damaged"
    damaged.mkdir()
    for name in ("sft.safetensors", "sft.json"):
        shutil.copy(assets / name, damaged / name)
    with (damaged / "sft.safetensors").open("r+b") as f:  # one bit of the last byte
        f.seek(-1, os.SEEK_END)
        last = f.read(1)[0]
        f.seek(-1, os.SEEK_END)
        f.write(bytes([last ^ 1]))
    _refused(
        up_cfg(assets, run, f"fleet.sft_checkpoint={damaged / 'sft.safetensors'}"),
        "is not the one sft.json names",
    )
    msg = _refused(up_cfg(assets, run, f"fleet.tokenizer={assets / 'other_rvq.safetensors'}"), "")
    assert "is not the one fleet.sft_checkpoint" in msg and "was trained with" in msg
    # a workers-only host checks only the tokenizer: no checkpoint, pool or codebook check
    workers = up_cfg(
        assets, run, "fleet.roles=[workers]", "fleet.sft_checkpoint=/nonexistent",
        "fleet.pool=''", "fleet.tokenizer=/nonexistent/rvq.safetensors", "transport.run_id=r1",
    )  # fmt: skip
    _refused(workers, "fleet.tokenizer /nonexistent/rvq.safetensors: no such file")


@pytest.mark.usefixtures("key_env")
def test_a_router_port_in_use_is_refused(assets, tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        cfg = up_cfg(assets, tmp_path / "run", f"fleet.router=tcp/127.0.0.1:{port}")
        _refused(cfg, f"fleet.router tcp/127.0.0.1:{port}: port {port} on 127.0.0.1 is in use")
    cfg = up_cfg(assets, tmp_path / "run", "fleet.router=tcp/192.0.2.7:7447")  # TEST-NET-1
    _refused(cfg, "cannot listen on 192.0.2.7:7447 here")


def test_a_host_without_the_learner_needs_the_run_id_and_the_key(assets, tmp_path, monkeypatch):
    run = tmp_path / "run"
    b = ["fleet.roles=[router, workers]", "fleet.host=hostb"]
    monkeypatch.setenv("NAVRL_FLEET_KEY", KEY)
    msg = _refused(up_cfg(assets, run, *b), "transport.run_id: a host without the learner")
    assert "--set transport.run_id=ID" in msg
    monkeypatch.delenv("NAVRL_FLEET_KEY")
    msg = _refused(up_cfg(assets, run, *b, "transport.run_id=abc"), "fleet key: $NAVRL_FLEET_KEY")
    assert "key of the learner's host" in msg and not (run / "fleet.key").exists()
    _refused(up_cfg(assets, run, "transport.run_id=a/b"), "transport.run_id: expected 1-64")


def test_navrl_up_prints_the_one_line_and_exits_2(assets, tmp_path, capsys, monkeypatch):
    from rl_service.app.cli.main import main

    monkeypatch.setenv("NAVRL_FLEET_KEY", KEY)
    conf = tmp_path / "c.yaml"
    conf.write_text(f"fleet:\n  run_dir: {tmp_path / 'run'}\n  pool: /nonexistent.json\n")
    assert main(["up", str(conf)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.strip().splitlines() == [
        "navrl: error: fleet.sft_checkpoint: expected a file for role infer and learner, got "
        "'' (set fleet.sft_checkpoint, or leave infer and learner out of fleet.roles)"
    ]


# --- the run id ----------------------------------------------------------------------------


def test_run_id_new_per_run_kept_on_resume_config_wins(assets, tmp_path):
    a, b = up_cfg(assets, tmp_path / "a"), up_cfg(assets, tmp_path / "b")
    ids = {resolve_run_id(a), resolve_run_id(a), resolve_run_id(b)}
    assert len(ids) == 3 and all(len(i) == 32 for i in ids)  # a new run never reuses an id
    run = tmp_path / "a"
    run.mkdir()
    (run / RUN_ID_FILE).write_text("oldrun\n")
    assert resolve_run_id(a) != "oldrun"  # an id file alone: a new run in an old folder
    (run / "learner_state.json").write_text("{}")
    assert resolve_run_id(a) == "oldrun"  # the folder's learner run resumes: the same run
    given = up_cfg(assets, run, "transport.run_id=from-host-a")
    assert resolve_run_id(given) == "from-host-a"


# --- real supervisord ----------------------------------------------------------------------


def _router_only(assets: Path, run: Path, *sets: str):
    return up_cfg(assets, run, "fleet.roles=[router]", "fleet.startsecs=1", *sets)


@pytest.mark.usefixtures("key_env")
def test_router_host_up_logs_per_run_refuses_a_second_up_and_gets_a_new_id(assets, short_dir):
    run = short_dir / "run"
    cfg = _router_only(assets, run)
    up(cfg, "c.yaml")  # returns once RUNNING
    first = (run / RUN_ID_FILE).read_text().strip()
    assert program_states(run)["router"]["statename"] == "RUNNING"
    resolved = load_config(run / RESOLVED)
    assert resolved.transport.run_id == first and resolved.fleet.roles == ("router",)
    with pytest.raises(ValueError, match=re.escape(f"stop it first with `navrl down {run}`")):
        up(cfg, "c.yaml")
    report = fleet_report(run)
    assert f"(run {first})" in report and "router   RUNNING" in report
    down(run)
    assert fleet_report(run) == ""
    up(cfg, "c.yaml")  # a new run in the same folder (no learner state): a new id, new logs
    second = (run / RUN_ID_FILE).read_text().strip()
    down(run)
    assert second != first
    for run_id in (first, second):
        log = (log_dir(run, run_id) / "router.log").read_text()
        assert log.count("--- navrl up ") == 1 and f"run {run_id}, program router" in log
        assert log.count("navrl router listening on") == 1  # not appended across runs


@pytest.mark.usefixtures("key_env")
def test_workers_without_a_router_go_fatal_and_up_shows_their_error(assets, short_dir, capsys):
    from rl_service.app.cli.main import main

    run = short_dir / "run"
    conf = short_dir / "b.yaml"
    port = free_port()  # nothing listens there
    conf.write_text(
        f"fleet:\n  roles: [workers]\n  host: hb\n  num_sim_workers: 1\n  run_dir: {run}\n"
        f"  router: tcp/127.0.0.1:{port}\n  tokenizer: {assets / 'rvq.safetensors'}\n"
        "  startsecs: 4\n  startretries: 1\ntransport:\n  run_id: fromhosta\n"
        f"  learner_public_key: {'ab' * 32}\n"
    )
    assert main(["up", str(conf)]) == 2
    err = capsys.readouterr().err
    # FATAL (supervisord gave up), or seen crashing before up waited that long: timing decides
    assert (
        "navrl: error: hb-worker0 went FATAL: it exited within startsecs (4 s) 2 times" in err
        or "navrl: error: hb-worker0 crashed 2 times before its start line" in err
    ), err
    assert f"no zenoh router at tcp/127.0.0.1:{port} after 2 s" in err  # its log's last lines
    assert not (run / "supervisor.sock").exists() or fleet_report(run) == ""  # stopped again
    log = (log_dir(run, "fromhosta") / "hb-worker0.log").read_text()
    assert log.count("no zenoh router") == 2  # both starts, in this run's log


@pytest.mark.usefixtures("key_env")  # set: navrl status would take the run folder's key
def test_status_shows_a_fatal_program_with_its_last_error(short_dir, capsys):
    from rl_service.app.cli.main import main

    run = short_dir / "run"
    crash = "import sys; print('loading...'); sys.exit('bad input: the answer is 41')"
    progs = [
        Program("ok", [sys.executable, "-c", "import time; time.sleep(600)"], 1, "true"),
        Program("crash", [sys.executable, "-c", crash], 2, "true"),
    ]
    start_programs(run, progs, "NAVRL_FLEET_KEY", KEY, startsecs=1, startretries=0)
    with pytest.raises(FleetError) as info:
        wait_running(run, ["ok", "crash"], startsecs=1, startretries=0)
    said = str(info.value)
    assert "crash went FATAL" in said and "bad input: the answer is 41" in said
    conf = short_dir / "s.yaml"
    conf.write_text(f"fleet:\n  run_dir: {run}\n")
    port = free_port()
    assert main(["status", "--config", str(conf), "--connect", f"tcp/127.0.0.1:{port}",
                 "--router-wait", "0"]) == 1  # fmt: skip
    out, err = capsys.readouterr()
    assert re.search(r"\n  crash +FATAL +Exited too quickly", out), out
    assert re.search(r"\n  ok +(STARTING|RUNNING)", out), out
    assert "crash is FATAL; the last lines of" in out and "bad input: the answer is 41" in out
    assert "no zenoh router" in err  # the table came first, then the router wait
    assert main(["down", str(conf)]) == 0  # down takes the config too
    assert not os.path.exists(run / "supervisor.sock") or fleet_report(run) == ""


def test_up_waits_for_start_lines_not_just_startsecs(short_dir):
    run = short_dir / "run"
    ready = "import time; print('navrl x w0: started (pid 1)', flush=True); time.sleep(600)"
    silent = "import time; time.sleep(600)"  # RUNNING after 1 s, but never says it started
    slow = "import sys, time; time.sleep(1.5); sys.exit('crashed while loading, after startsecs')"
    progs = [
        Program("ready", [sys.executable, "-c", ready], 1, "true"),
        Program("silent", [sys.executable, "-c", silent], 2, "true"),
        Program("slow", [sys.executable, "-c", slow], 3, "true"),
    ]
    start_programs(run, progs, "NAVRL_FLEET_KEY", KEY, startsecs=1, startretries=0)
    marks = {n: ": started (" for n in ("ready", "silent", "slow")}
    wait_running(run, ["ready"], startsecs=1, startretries=0, ready=marks, timeout_s=30)
    with pytest.raises(FleetError) as info:
        wait_running(
            run, ["ready", "silent"], startsecs=1, startretries=0, ready=marks, timeout_s=4
        )
    said = str(info.value)
    assert "not started after 4 s: silent RUNNING (no start line yet)" in said, said
    assert "ready RUNNING" not in said  # it wrote its start line
    sup_log, deadline = run / "logs" / "supervisord.log", time.monotonic() + 60
    while "exited: slow (exit status 1; not expected)" not in sup_log.read_text():
        assert time.monotonic() < deadline, sup_log.read_text()  # its first crash, on a slow host
        time.sleep(0.2)
    report = fleet_report(run)  # a crash loop that never goes FATAL is shown by navrl status
    assert re.search(r"\n  slow +\S+ .*\(\d+ unexpected exits since the fleet started\)", report)
    assert "slow is restarted after crashing; the last lines of" in report
    assert "crashed while loading, after startsecs" in report
    assert not re.search(r"\n  ready .*unexpected exits", report)
    down(run)


def test_a_learner_done_within_startsecs_exits_and_a_start_up_crash_loop_fails(short_dir):
    # a run shorter than fleet.startsecs (10 s): with the fleet's startsecs supervisord calls
    # its exit 0 a failed start (FATAL here, with no retry); with the learner's own 1 s, EXITED
    done = "import time; print('navrl learner l0: started (pid 1)', flush=True); time.sleep(1.5)"
    crash = "import sys, time; time.sleep(1.2); sys.exit('pool: 1 distinct scenes')"
    marks = {n: ": started (" for n in ("short", "learner", "crashy")}
    run = short_dir / "a"
    progs = [
        Program("short", [sys.executable, "-c", done], 1, "unexpected"),
        Program("learner", [sys.executable, "-c", done], 1, "unexpected", "learner", 1),
    ]
    start_programs(run, progs, "NAVRL_FLEET_KEY", KEY, startsecs=10, startretries=0)
    wait_running(run, ["learner"], startsecs=10, startretries=0, ready=marks, timeout_s=60)
    deadline = time.monotonic() + 30
    while learner_state(run) == "RUNNING" and time.monotonic() < deadline:
        time.sleep(0.1)
    assert learner_state(run) == "EXITED"  # done: not restarted
    with pytest.raises(FleetError, match="short went FATAL: it exited within startsecs"):
        wait_running(run, ["short"], startsecs=10, startretries=0, ready=marks, timeout_s=60)
    down(run)
    run = short_dir / "b"  # crashes after its 1 s, before any start line: restarted for ever
    crashy = Program("crashy", [sys.executable, "-c", crash], 1, "unexpected", "learner", 1)
    start_programs(run, [crashy], "NAVRL_FLEET_KEY", KEY, startsecs=10, startretries=1)
    with pytest.raises(FleetError) as info:
        wait_running(run, ["crashy"], startsecs=10, startretries=1, ready=marks, timeout_s=60)
    said = str(info.value)
    assert "crashy crashed 2 times before its start line" in said, said
    assert said.count("pool: 1 distinct scenes") >= 2
    down(run)

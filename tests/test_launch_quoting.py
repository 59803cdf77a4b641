"""The fleet key reaches supervised programs byte for byte, through a real supervisord.

``navrl up`` keeps the key out of supervisord.conf (whose ``environment=`` strips quotes at
the ends of values, cuts at ``;`` / ``#`` and expands ``%``): it writes the key to
``<run>/supervised.key`` and each program runs through ``python -m rl_service.app.fleet.launch``,
which sets the variable from that file and execs the program. Each test here starts a real
supervisord on the config :func:`rl_service.app.fleet.launch.start_programs` writes, with one
program
that sends its ``$NAVRL_FLEET_KEY`` back over a unix socket, and stops it with ``down``.
"""

import os
import shlex
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from rl_service.app.fleet.keys import KEY_FILE, check_fleet_key
from rl_service.app.fleet.programs import Program
from rl_service.app.fleet.supervisord import down, render_programs, start_programs

ENV = "NAVRL_FLEET_KEY"
KEYS = {
    # every character supervisord's config would mangle, in one key
    "everything": "%(ENV_HOME)s 50%% \"dq\" 'sq' a,b=c d  \\back\\slash\\ ;semi #hash\ttab",
    "quotes_at_the_ends": "\"'starts and ends with both quotes'\"",
    "unicode_and_newline": "ключ 鍵 🔑\nsecond line\n",
    "spaces_around": "  padded key  ",
}
# sends $NAVRL_FLEET_KEY to the socket argv[1], then waits for the test to hang up
ECHO = (
    "import os, socket, sys\n"
    "s = socket.socket(socket.AF_UNIX)\n"
    "s.connect(sys.argv[1])\n"
    "s.sendall(os.environb[b'NAVRL_FLEET_KEY'])\n"
    "s.shutdown(socket.SHUT_WR)\n"
    "s.recv(1)\n"
)


@pytest.fixture
def short_dir():
    """A short folder: unix socket paths are limited to 107 bytes."""
    d = Path(tempfile.mkdtemp(prefix="nk", dir="/tmp"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _received(run: Path, key: str) -> bytes:
    """Start supervisord with the echo program under ``key``; returns the bytes it sent."""
    odd = run.parent / "50% a;b"  # the program's own files: '%' and spaces in its command
    odd.mkdir()
    sock_path = str(odd / "s")
    with socket.socket(socket.AF_UNIX) as srv:
        srv.bind(sock_path)
        srv.listen(1)
        srv.settimeout(60)
        script = odd / "echo.py"
        script.write_text(ECHO)
        echo = Program("echo", [sys.executable, str(script), sock_path], 1, "false")
        start_programs(run, [echo], ENV, key)
        try:
            conn, _ = srv.accept()  # the program is up and has the key
            with conn:
                conn.settimeout(60)
                got = b""
                while chunk := conn.recv(65536):
                    got += chunk
        finally:
            down(run)
    return got


@pytest.mark.parametrize("name", sorted(KEYS))
def test_key_reaches_the_program_unchanged(short_dir, name):
    key = KEYS[name]
    run = short_dir / "run"
    assert _received(run, key) == key.encode("utf-8")
    conf = (run / "supervisord.conf").read_text()
    assert key.strip() not in conf  # the secret is not in the config
    assert (run / KEY_FILE).read_bytes() == key.encode("utf-8")
    assert (run / KEY_FILE).stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize(
    ("key", "says"),
    [
        ("", "non-empty"),
        ("a\x00b", "NUL"),
        ("bad \udcff bytes", "UTF-8"),  # what os.environ holds for non-UTF-8 bytes
    ],
)
def test_keys_that_cannot_be_passed_are_refused_before_anything_starts(short_dir, key, says):
    with pytest.raises(ValueError, match=says) as info:
        check_fleet_key(key)
    assert ENV in str(info.value)
    run = short_dir / "run"
    with pytest.raises(ValueError, match=says):
        start_programs(run, [Program("echo", [sys.executable, "-c", "pass"], 1, "false")], ENV, key)
    assert not (run / "supervisord.conf").exists() and not (run / KEY_FILE).exists()


def test_paths_supervisord_would_misread_are_refused(tmp_path):
    prog = Program("echo", [sys.executable, "-c", "pass"], 1, "false")
    with pytest.raises(ValueError, match="fleet.run_dir: expected a value supervisord"):
        render_programs(tmp_path / "a ;b", [prog], ENV, tmp_path / "k")
    with pytest.raises(ValueError, match="fleet.run_dir: expected no '%'"):
        render_programs(tmp_path / "50%", [prog], ENV, tmp_path / "k")
    bad = Program("echo", [sys.executable, "-c", "print(1)\nprint(2)"], 1, "false")
    with pytest.raises(ValueError, match="command of echo"):
        render_programs(tmp_path, [bad], ENV, tmp_path / "k")
    odd = Program("echo", [sys.executable, "-c", "print('50%')"], 1, "false")
    assert "print('\"'\"'50%%'\"'\"')" in render_programs(tmp_path, [odd], ENV, tmp_path / "k")


def test_supervisord_reads_the_fleet_commands_back_unchanged(tmp_path):
    from supervisor.options import ServerOptions

    from rl_service.app.fleet.programs import fleet_programs
    from rl_service.app.fleet.supervisord import render_supervisord
    from rl_service.config import load_config

    odd = tmp_path / "50% a b"  # '%' and spaces in every input path
    run = tmp_path / "run"
    cfg = load_config(
        None,
        [
            f"fleet.run_dir={run}",
            f"fleet.sft_checkpoint={odd}/sft.safetensors",
            f"fleet.tokenizer={odd}/rvq.safetensors",
            f"fleet.pool={odd}/pool.json",
        ],
    )
    (run / "logs").mkdir(parents=True)
    conf = run / "supervisord.conf"
    conf.write_text(render_supervisord(cfg, odd / "fleet.yaml", run / KEY_FILE, iterations=3))
    opts = ServerOptions()
    opts.configfile = str(conf)
    opts.process_config(do_usage=False)
    got = {p.name: p for g in opts.process_group_configs for p in g.process_configs}
    shim = [sys.executable, "-m", "rl_service.app.fleet.launch", ENV, str(run / KEY_FILE), "--"]
    for prog in fleet_programs(cfg, odd / "fleet.yaml", iterations=3):
        assert shlex.split(got[prog.name].command) == [*shim, *prog.argv]
        assert got[prog.name].stdout_logfile == str(run / "logs" / f"{prog.name}.log")


def test_the_exec_shim_refuses_a_malformed_command_line():
    done = subprocess.run(
        [sys.executable, "-m", "rl_service.app.fleet.launch", ENV, "/nonexistent"],
        capture_output=True,
        text=True,
        env={**os.environ},
        timeout=60,
    )
    assert done.returncode == 2 and "usage" in done.stderr

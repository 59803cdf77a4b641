"""Wrong CLI arguments, misplaced input files and a missing router: one line each, no traceback.

The input files here are stand-ins that carry only the ``format`` each real navrl file names
(checked before any file is loaded), so no model, tokenizer or simulator is built.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save_file

from rl_service.app.cli import checks as cli_checks
from rl_service.app.cli import main as cli
from rl_service.app.cli import offline as cli_offline
from rl_service.app.cli.main import main
from rl_service.app.fleet.programs import router_argv
from rl_service.net.transport import free_port


def _safetensors(path: Path, fmt: str) -> Path:
    save_file({"x": np.zeros(1, np.float32)}, str(path), metadata={"format": fmt})
    return path


@pytest.fixture()
def files(tmp_path) -> dict[str, Path]:
    """A stand-in of every kind of input file, by name."""
    policy = _safetensors(tmp_path / "sft.safetensors", "navrl-policy-v1")
    (tmp_path / "sft.json").write_text(json.dumps({"format": "navrl-policy-v1"}))
    data = tmp_path / "data"
    data.mkdir()
    pool = tmp_path / "pool.json"
    pool.write_text(json.dumps({"format": "navrl-pool-v1", "entries": []}))
    report = tmp_path / "eval.json"
    report.write_text(json.dumps({"tables": {}, "records": {}}))
    return {
        "policy": policy,
        "sidecar": tmp_path / "sft.json",
        "tokenizer": _safetensors(data / "rvq.safetensors", "navrl-rvq-v1"),
        "shard": _safetensors(data / "shard_vln_0.safetensors", "navrl-shard-v1"),
        "data": data,
        "pool": pool,
        "report": report,
        "missing": tmp_path / "nope.safetensors",
    }


def _error(capsys, argv: list[str], status: int = 2) -> str:
    """Run ``navrl argv``; check its exit status, that stdout is empty, return stderr's line."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's own errors (usage line + one error line)
        rc = exc.code
    out, err = capsys.readouterr()
    assert rc == status and out == "", (rc, out, err)
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


def _eval(files, *more) -> list:
    return ["eval", "--tokenizer", files["tokenizer"], "--out", files["data"].parent, *more]


def test_eval_needs_exactly_one_of_checkpoint_and_random(capsys, files):
    err = _error(capsys, _eval(files))
    assert err == (
        "navrl: error: eval: give one of --checkpoint FILE (a policy) or --random "
        "(the uniform baseline)"
    )
    err = _error(capsys, _eval(files, "--random", "--checkpoint", files["policy"]))
    assert err.endswith(", not both")


def test_a_tokenizer_given_as_checkpoint_is_named_as_one(capsys, files):
    err = _error(capsys, _eval(files, "--checkpoint", files["tokenizer"]))
    assert err == (
        f"navrl: error: eval: --checkpoint {files['tokenizer']} is a tokenizer, "
        "not a policy checkpoint"
    )
    # and the other way round, by either file of the checkpoint's pair
    for given in (files["policy"], files["sidecar"]):
        err = _error(capsys, ["eval", "--tokenizer", given, "--random", "--out", "o"])
        assert err.endswith(f"--tokenizer {given} is a policy checkpoint, not a tokenizer")


def test_missing_files_are_named(capsys, files):
    err = _error(capsys, _eval(files, "--checkpoint", files["missing"]))
    assert err == f"navrl: error: eval: --checkpoint {files['missing']}: no such file"
    files["sidecar"].unlink()  # a checkpoint is a pair: the half that is missing is named
    err = _error(capsys, _eval(files, "--checkpoint", files["policy"]))
    assert err.endswith(
        f"no such file {files['sidecar']} (a checkpoint is NAME.safetensors + NAME.json)"
    )
    err = _error(capsys, ["sft", "--data", files["missing"], "--tokenizer", files["tokenizer"],
                          "--out", "o"])  # fmt: skip
    assert err.endswith(
        f"--data {files['missing']}: no such folder (the --out folder of navrl collect)"
    )


def test_a_pool_of_the_wrong_kind_is_named_as_that(capsys, files):
    learner = ["learner", "--run-dir", files["data"].parent, "--checkpoint", files["policy"]]
    err = _error(capsys, [*learner, "--pool", files["sidecar"]])
    assert err.endswith(f"--pool {files['sidecar']} is a policy checkpoint, not an episode pool")
    err = _error(capsys, [*learner, "--pool", files["report"]])
    assert err.endswith(
        f"--pool {files['report']} is not an episode pool "
        "(expected format 'navrl-pool-v1', got format None)"
    )
    err = _error(capsys, [*learner, "--pool", files["shard"]])
    assert err.endswith("is an expert data shard, not an episode pool")


def test_a_hugging_face_checkpoint_folder_is_a_policy_and_other_folders_are_not(capsys, files):
    hf = files["data"].parent / "hf"
    hf.mkdir()
    (hf / "navrl.json").write_text(json.dumps({"format": "navrl-hf-policy-v1"}))
    # accepted: the HF backend loads it
    cli_checks.check_input("--checkpoint", hf, cli_checks.POLICY)
    err = _error(capsys, _eval(files, "--checkpoint", files["data"]))
    assert err.endswith(
        f"--checkpoint {files['data']} is a folder without a Hugging Face policy's navrl.json, "
        "not a policy checkpoint"
    )
    err = _error(capsys, ["eval", "--tokenizer", files["data"], "--random", "--out", "o"])
    assert err.endswith(f"--tokenizer {files['data']} is a folder, not a tokenizer")


def test_a_file_given_as_a_data_folder_is_named(capsys, files):
    argv = ["sft", "--data", files["tokenizer"], "--tokenizer", files["tokenizer"], "--out", "o"]
    err = _error(capsys, argv)
    assert err.endswith(
        f"--data {files['tokenizer']} is a tokenizer, not a data folder "
        "(the --out folder of navrl collect)"
    )


def test_collect_policy_and_tokenizer_go_together(capsys, files):
    err = _error(capsys, ["collect", "--out", files["data"], "--policy", files["policy"]])
    assert err == "navrl: error: collect: --policy and --tokenizer go together (DAgger)"


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--tasks", "vln,walk"], "argument --tasks: expected task families from vln, objectnav, "
         "tracking (comma-separated), got 'vln,walk'"),
        (["--episodes", "0"], "argument --episodes: expected a positive integer, got '0'"),
        (["--workers", "two"], "argument --workers: expected a positive integer, got 'two'"),
    ],
)  # fmt: skip
def test_bad_values_are_argparse_errors_naming_the_option(capsys, files, argv, says):
    assert _error(capsys, _eval(files, "--random", *argv)) == f"navrl eval: error: {says}"


def test_a_bad_endpoint_is_named(capsys):
    err = _error(capsys, ["status", "--connect", "127.0.0.1:7447"])
    assert err == (
        "navrl status: error: argument --connect: expected a zenoh endpoint like "
        "tcp/127.0.0.1:7447, got '127.0.0.1:7447'"
    )


def test_file_kinds_are_the_formats_the_loaders_check():
    from learner.grpo.pool import FORMAT as POOL
    from learner.sft.data import FORMAT as SHARD
    from rl_service.policy.navvlm.checkpoint import FORMAT as POLICY
    from rl_service.tokens.rvq import FORMAT as RVQ

    assert set(cli_checks.FILE_KINDS) == {SHARD, POOL, POLICY, RVQ}
    assert (cli_checks.POLICY, cli_checks.TOKENIZER, cli_checks.POOL) == (POLICY, RVQ, POOL)


# --- no router -------------------------------------------------------------------------------


def test_status_with_no_router_says_so_naming_the_endpoint(capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    err = _error(capsys, ["status", "--connect", ep, "--router-wait", "1"], status=1)
    assert time.monotonic() - t0 < 4  # 1 s of waiting, not zenoh's 60
    assert err.startswith(f"navrl status: error: no zenoh router at {ep} after 1 s (")
    assert f"`navrl router --listen {ep}`" in err and "navrl up CONFIG" in err


def test_a_worker_with_no_router_says_so_before_loading_anything(capsys, files):
    ep = f"tcp/127.0.0.1:{free_port()}"
    argv = ["sim-worker", "--id", "w0", "--tokenizer", files["tokenizer"], "--connect", ep]
    err = _error(capsys, [*argv, "--router-wait", "0"], status=1)
    assert err.startswith(f"navrl sim-worker: error: no zenoh router at {ep} after 0 s")


def test_router_wait_defaults_to_seconds_at_a_terminal_and_a_minute_supervised(monkeypatch):
    args = cli.build_parser().parse_args(["status"])
    monkeypatch.delenv("SUPERVISOR_ENABLED", raising=False)
    assert cli_checks.router_wait_s(args) == cli_checks.ROUTER_WAIT_S <= 5
    monkeypatch.setenv("SUPERVISOR_ENABLED", "1")  # supervisord's router starts beside it
    assert cli_checks.router_wait_s(args) == cli_checks.SUPERVISED_ROUTER_WAIT_S
    args = cli.build_parser().parse_args(["status", "--router-wait", "2.5"])
    assert cli_checks.router_wait_s(args) == 2.5


def test_wait_for_router_returns_once_something_listens():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        t0 = time.monotonic()
        cli_checks.wait_for_router([f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{port}"], 10.0)
        assert time.monotonic() - t0 < 2
    cli_checks.wait_for_router(["udp/127.0.0.1:1"], 0.0)  # not probed: zenoh's to wait on


def _start_with_sigint(disposition):
    """For the child, before exec: SIGINT as a foreground start leaves it, or ignored.

    A program started with ``cmd &`` from a script or a CI job (a non-interactive shell)
    inherits SIGINT ignored; so did this suite's children whenever pytest was started that
    way (``./setup.sh test &``), which is why this test once failed only in such full runs.
    """
    return lambda: signal.signal(signal.SIGINT, disposition)


@pytest.mark.parametrize(
    ("sig", "inherited"),
    [
        (signal.SIGINT, signal.SIG_DFL),
        (signal.SIGINT, signal.SIG_IGN),  # a background start: navrl hears Ctrl-C anyway
        (signal.SIGTERM, signal.SIG_DFL),
    ],
    ids=["sigint", "sigint-started-ignored", "sigterm"],
)
def test_waiting_for_a_router_stops_on_ctrl_c_and_sigterm(sig, inherited):
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if k != "SUPERVISOR_ENABLED"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "rl_service.app.cli", "status", "--connect", ep,
         "--router-wait", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        preexec_fn=_start_with_sigint(inherited),
    )  # fmt: skip
    try:
        assert proc.stderr.readline().startswith(
            f"navrl: waiting up to 60 s for a zenoh router at {ep}"
        )
        t0 = time.monotonic()
        proc.send_signal(sig)
        # "at once" against the 60 s the wait would otherwise last (zenoh's own connect blocks
        # Ctrl-C until its timeout): on a loaded 2-core machine the exit took over 10 s in 3
        # full-suite runs of one day (it takes 0.04 s on a quiet one), so the bound is 30 s
        # communicate, not wait: the child's stderr is read meanwhile, so a child that writes
        # more than a pipe holds (a log level left in the environment) cannot block on it
        _, rest = proc.communicate(timeout=40)
        rc = proc.returncode
        assert time.monotonic() - t0 < 30
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in rest
    if sig == signal.SIGINT:
        assert rc == 130 and rest.strip().splitlines()[-1] == "navrl status: interrupted", rest
    else:
        assert rc == -signal.SIGTERM


def test_main_hears_ctrl_c_when_sigint_arrived_ignored_and_keeps_a_callers_handler():
    previous = signal.getsignal(signal.SIGINT)
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        cli.hear_ctrl_c()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler

        def mine(*_):
            pass

        signal.signal(signal.SIGINT, mine)
        cli.hear_ctrl_c()
        assert signal.getsignal(signal.SIGINT) is mine
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_zenoh_error_is_one_line_without_the_rust_location(capsys, monkeypatch, tmp_path):
    import zenoh

    def fail(args):
        raise zenoh.ZError(
            "Unable to connect to any of [Single(tls/hostb:7447)]. Timeout! at "
            "/root/.cargo/git/checkouts/zenoh/src/net/runtime/orchestrator.rs:388."
        )

    monkeypatch.setattr(cli_offline, "_cmd_plot", fail)  # the handler the parser binds
    err = _error(capsys, ["plot", tmp_path], status=1)
    assert err == (
        "navrl plot: error: zenoh: Unable to connect to any of [Single(tls/hostb:7447)]. Timeout!"
    )


def test_a_router_on_a_port_in_use_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        proc = subprocess.run(
            router_argv(ep),
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("navrl router: error: zenoh: ") and ep in line
    assert "Address already in use" in line and ".rs:" not in line

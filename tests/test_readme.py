"""The READMEs' commands work as written.

Every ``navrl`` command in a fenced bash block of README.md and deploy/README.md parses with
the real parser (each flag spelled as the subcommand defines it, no abbreviations); every
``navrl`` command quoted inline names a real subcommand and real flags; every config file
they name exists and checks; the input files README.md's examples read are written by the
quickstart or by an earlier example; the cheap commands (``navrl config ...``, ``--help``,
the Python snippets) run; ``./setup.sh`` verbs exist and CI runs ``setup.sh test``.
"""

import argparse
import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from rl_service.app.cli.main import build_parser, main
from rl_service.config import load_config

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = (README, ROOT / "deploy" / "README.md")
NAVRL = Path(sys.executable).with_name("navrl")
# Options whose value is a file or folder a command reads (not one it writes).
INPUT_FLAGS = ("--checkpoint", "--tokenizer", "--pool", "--data", "--init", "--policy")
# Shell words that can stand before a command in a block (for / do / ... loops).
SHELL_WORDS = {"do", "then", "else", "done", "fi", "time", "exec"}


def fenced(path: Path, lang: str) -> list[str]:
    """The fenced ```lang blocks of a markdown file."""
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), re.S | re.M)


def shell_commands(block: str) -> list[list[str]]:
    """The simple commands of a bash block: words, env assignments and keywords dropped.

    Continuation lines are joined; ``$(...)`` becomes one placeholder word; ``;``, ``&``,
    ``&&``, ``||`` and ``|`` separate commands; comments are dropped.
    """
    text = block.replace("\\\n", " ")
    text = re.sub(r"\$\([^)]*\)", "SUBST", text)
    commands = []
    for line in text.splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|")
        lexer.whitespace_split = True
        lexer.commenters = "#"
        current: list[str] = []
        for token in [*lexer, ";"]:
            if token and set(token) <= set(";&|"):
                if current:
                    commands.append(current)
                current = []
            elif not current and (re.fullmatch(r"\w+=.*", token) or token in SHELL_WORDS):
                continue
            else:
                current.append(token)
    return commands


def navrl_commands(path: Path) -> list[list[str]]:
    """The argument lists of the ``navrl`` commands in a file's bash blocks, in order."""
    cmds = [c for b in fenced(path, "bash") for c in shell_commands(b)]
    return [c[1:] for c in cmds if c[0] == "navrl"]


def inline_navrl(path: Path) -> list[list[str]]:
    """``navrl ...`` commands quoted in backticks in a file's prose (outside code blocks)."""
    prose = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    spans = re.findall(r"`(navrl [^`]+)`", prose)
    return [shlex.split(s.replace("\n", " "))[1:] for s in spans]


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def flag_problems(argv: list[str]) -> str | None:
    """What is wrong with the subcommand and flag names of ``navrl argv`` (None: nothing)."""
    subs = subparsers()
    if not argv or argv[0] not in subs:
        return f"no subcommand {argv[0] if argv else '(none)'!r}"
    known = {s for a in subs[argv[0]]._actions for s in a.option_strings}
    bad = [t.split("=")[0] for t in argv[1:] if t.startswith("-") and t.split("=")[0] not in known]
    return f"{argv[0]} has no option {', '.join(bad)}" if bad else None


def parse_error(argv: list[str]) -> str | None:
    """argparse's error for ``navrl argv``, or None where it parses."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(argv)
    except SystemExit as exc:
        if exc.code:
            return err.getvalue().strip().splitlines()[-1]
    return None


def run(argv: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(
        argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
    )  # fmt: skip


def test_the_extraction_sees_what_a_shell_would():
    block = (
        "NAVRL_FLEET_KEY=$(cat k) navrl status --connect tcp/127.0.0.1:7447  # live\n"
        "for i in 0 1; do\n  navrl sim-worker --id w$i --tokenizer t \\\n"
        "        --config c.yaml &\ndone\n"
        "navrl bench learn --json --out a.json && navrl plot runs/rl | head\n"
    )
    assert shell_commands(block) == [
        ["navrl", "status", "--connect", "tcp/127.0.0.1:7447"],
        ["for", "i", "in", "0", "1"],
        ["navrl", "sim-worker", "--id", "w$i", "--tokenizer", "t", "--config", "c.yaml"],
        ["navrl", "bench", "learn", "--json", "--out", "a.json"],
        ["navrl", "plot", "runs/rl"],
        ["head"],
    ]
    assert flag_problems(["eval", "--checkpoint", "c", "--random"]) is None
    assert flag_problems(["eval", "--check", "c"]) == "eval has no option --check"
    assert flag_problems(["evaluate"]) == "no subcommand 'evaluate'"
    assert parse_error(["eval", "--tokenizer", "t", "--out", "o"]) is None
    assert "--out" in parse_error(["eval", "--tokenizer", "t"])


def test_the_readmes_have_navrl_commands():
    # the checks below are not vacuous: both READMEs show commands
    assert len(navrl_commands(README)) >= 20
    assert navrl_commands(DOCS[1])


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_navrl_command_in_a_code_block_parses_with_the_real_parser(doc):
    problems = []
    for argv in navrl_commands(doc):
        problem = flag_problems(argv) or parse_error(argv)
        if problem:
            problems.append(f"`navrl {shlex.join(argv)}`: {problem}")
    assert not problems, f"{doc.name}: " + "; ".join(problems)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_inline_navrl_command_names_a_real_subcommand_and_flags(doc):
    spans = inline_navrl(doc)
    problems = [f"`navrl {' '.join(a)}`: {p}" for a in spans if (p := flag_problems(a))]
    assert not problems, f"{doc.name}: " + "; ".join(problems)


def test_every_mentioned_subcommand_has_help(capsys):
    mentioned = {a[0] for doc in DOCS for a in navrl_commands(doc) + inline_navrl(doc)}
    assert {"quickstart", "config", "up", "eval"} <= mentioned
    for name in sorted(mentioned):
        with pytest.raises(SystemExit) as exit_:
            main([name, "--help"])
        assert exit_.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: navrl {name}"), name


def test_every_config_file_named_exists_and_checks(capsys):
    named = sorted(
        {m for doc in DOCS for m in re.findall(r"deploy/configs/[\w.-]+\.ya?ml", doc.read_text())}
    )
    assert "deploy/configs/quickstart_tiny.yaml" in named
    for rel in named:
        assert (ROOT / rel).is_file(), f"a README names {rel}, which does not exist"
        assert main(["config", "check", str(ROOT / rel)]) == 0, rel
        assert capsys.readouterr().out.strip().endswith(": ok")


def test_readme_inputs_are_written_by_the_quickstart_or_an_earlier_example():
    written: set[str] = set()
    for preset in ("quickstart.yaml", "quickstart_tiny.yaml"):
        run_dir = load_config(ROOT / "deploy" / "configs" / preset).fleet.run_dir
        for name in ("data", "data/rvq.safetensors", "sft.safetensors", "pool.json"):
            written.add(f"{run_dir}/{name}")
        written.add(f"{run_dir}/policy_latest.safetensors")
    problems = []
    for argv in navrl_commands(README):
        reads = [v for f, v in zip(argv, argv[1:], strict=False) if f in INPUT_FLAGS]
        if argv[0] == "up":  # a fleet config names its inputs; the fleet writes its run folder
            fleet = load_config(ROOT / argv[1]).fleet
            reads += [fleet.sft_checkpoint, fleet.tokenizer, fleet.pool]
            written.add(fleet.run_dir)
        if argv[0] in ("plot", "down"):  # a run folder
            reads.append(argv[1])
        for value in reads:
            if value.startswith("runs/") and value not in written:
                problems.append(f"`navrl {shlex.join(argv)}` reads {value}")
        for flag in ("--out", "--run-dir"):
            if flag in argv[:-1]:
                out = argv[argv.index(flag) + 1]
                written |= {out, f"{out}/policy_latest.safetensors"}
    assert not problems, (
        "README.md examples read files that neither the quickstart nor an earlier example "
        "writes: " + "; ".join(problems)
    )


def test_cheap_readme_commands_run_as_written():
    cheap = [a for a in navrl_commands(README) if a[0] == "config" or "--help" in a]
    assert ["config", "show"] in cheap and any(a[:2] == ["config", "check"] for a in cheap)
    for argv in cheap:
        proc = run([str(NAVRL), *argv])
        assert proc.returncode == 0, f"navrl {shlex.join(argv)}: {proc.stderr[-500:]}"
        assert proc.stdout.strip(), f"navrl {shlex.join(argv)} printed nothing"
    shown = run([str(NAVRL), "config", "show"]).stdout
    assert "learner.grpo.lr" in shown and "fleet.run_dir" in shown


def test_the_readme_python_snippets_run(tmp_path):
    blocks = fenced(README, "python")
    assert blocks
    for i, block in enumerate(blocks):
        script = tmp_path / f"snippet_{i}.py"
        script.write_text(block)
        proc = run([sys.executable, str(script)])
        assert proc.returncode == 0, f"README python block {i}: {proc.stderr[-800:]}"


def test_setup_commands_exist_and_ci_runs_the_test_command():
    text = (ROOT / "setup.sh").read_text()
    verbs = set(re.findall(r"^    ([a-z-]+)\)$", text, re.M))
    assert {"quickstart", "test", "test-all", "install", "system", "check"} <= verbs
    used = [c for b in fenced(README, "bash") for c in shell_commands(b) if c[0] == "./setup.sh"]
    assert {"quickstart", "test"} <= {c[1] for c in used}
    for c in used:
        assert c[1] in verbs, f"README runs ./setup.sh {c[1]}, which setup.sh does not have"
    assert run(["bash", "-n", "setup.sh"]).returncode == 0
    ci = [c for c in shell_commands((ROOT / ".ci" / "run").read_text()) if c[0] != "set"]
    assert ["bash", "setup.sh", "test"] in [c[-3:] for c in ci], ".ci/run must run setup.sh test"
    assert all("test-all" not in c for c in ci), "CI runs the default run, not test-all"


def test_setup_check_names_the_packages_of_missing_libraries(tmp_path):
    fake = tmp_path / "ldconfig"  # a system where ldconfig finds none of the libraries
    fake.write_text("#!/bin/sh\necho '0 libs found in cache'\n")
    fake.chmod(0o755)
    env = {**os.environ, "PATH": f"{tmp_path}:{os.environ['PATH']}", "MUJOCO_GL": "egl"}
    proc = subprocess.run(
        ["bash", "setup.sh", "check"], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert proc.returncode == 1
    assert "libEGL.so.1" in proc.stderr
    assert "apt-get install -y libegl1 libgl1 libegl-mesa0" in proc.stderr
    ok = run(["bash", "setup.sh", "check"])  # this machine has them
    assert ok.returncode == 0, ok.stderr


def test_the_readme_slow_marker_selects_tests():
    if "pytest -m slow" not in README.read_text():
        return
    marked = [p for p in (ROOT / "tests").glob("test_*.py") if "mark.slow" in p.read_text()]
    assert marked, "README says `pytest -m slow` runs the heavy tests, but none is marked slow"

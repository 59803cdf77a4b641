"""Building the pool resumably: part files, resume after a kill, torn lines, mismatched
candidates, the lock, and the parent's live progress lines of per-family processes."""

import fcntl
import json
import os
import subprocess
import sys
import zlib

import pytest

from learner.eval.poolparts import (
    FIRST_SEED,
    fill_part,
    join_parts,
    part_header,
    part_path,
    read_part,
)
from learner.grpo.pool import load_pool
from rl_service.interfaces import EpisodeSamplingError

FAMILIES = ("vln", "tracking")
N, K = 12, 3


def _headers(n: int = N, k: int = K) -> dict:
    return {t: part_header(t, n, k, policy="sha-of-the-weights") for t in FAMILIES}


def _fake_episode(calls: list | None = None):
    """Deterministic in (task, seed, rollout); every fifth seed makes no episode."""

    def run_episode(task, seed, r):
        if calls is not None:
            calls.append((task, seed, r))
        i = seed - FIRST_SEED
        if i % 5 == 3:
            raise EpisodeSamplingError(f"scene-{i % 4}: no route")
        ok = zlib.crc32(f"{task}/{seed}/{r}".encode()) % 3 == 0
        return f"{task}-scene-{i % 4}", f"h{i % 4}", ok

    return run_episode


def _build(out, run_episode, headers=None):
    headers = headers or _headers()
    for t, h in headers.items():
        fill_part(run_episode, h, part_path(out, t), progress=False)
    return join_parts(out, headers, progress=False)


class _Killed(BaseException):
    """Stands for a SIGKILL / Ctrl-C in the middle of a candidate's rollouts."""


def test_a_resumed_build_gives_the_pool_of_an_uninterrupted_one(tmp_path, capsys):
    whole, whole_skipped = _build(tmp_path / "a" / "pool.json", _fake_episode())
    assert len(whole) + len(whole_skipped) == 2 * N and len(whole_skipped) == 2 * 2

    out, calls = tmp_path / "b" / "pool.json", []
    fake = _fake_episode(calls)

    def dies_on_call_20(task, seed, r):
        if len(calls) == 19:
            raise _Killed
        return fake(task, seed, r)

    with pytest.raises(_Killed):
        _build(out, dies_on_call_20)
    done = read_part(part_path(out, "vln"), _headers()["vln"])
    assert 0 < len(done) < N and not out.exists() and not part_path(out, "tracking").exists()

    calls.clear()
    headers = _headers()
    for t, h in headers.items():
        fill_part(fake, h, part_path(out, t), progress=True)
    pool, skipped = join_parts(out, headers, progress=False)
    assert {s for t, s, _ in calls if t == "vln"} == set(range(FIRST_SEED, FIRST_SEED + N)) - set(
        done
    )  # only what the part file did not hold
    assert pool == whole and skipped == whole_skipped and load_pool(out) == whole
    assert sorted(p.name for p in out.parent.iterdir()) == ["pool.json"]  # parts removed
    err = capsys.readouterr().err
    assert f"pool vln: {len(done)} candidates already in" in err
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("pool tracking: 12/12 candidates, always ") and "ETA 0s" in last
    assert "unsampleable 2" in last and "/min" in last


def test_a_torn_last_line_is_redone_and_a_bad_middle_line_is_an_error(tmp_path):
    header, path = _headers()["vln"], part_path(tmp_path / "pool.json", "vln")
    fill_part(_fake_episode(), header, path, progress=False)
    whole = read_part(path, header)
    raw = path.read_bytes()
    path.write_bytes(raw[:-15])  # killed in the middle of writing the last result
    assert len(read_part(path, header)) == N - 1
    calls = []
    assert fill_part(_fake_episode(calls), header, path, progress=False) == whole
    assert {s for _, s, _ in calls} == {FIRST_SEED + N - 1}  # that candidate only, again
    assert path.read_bytes() == raw  # the torn bytes went; the file is as if never torn

    with open(path, "ab") as f:  # a whole line of garbage last (the machine went down)
        f.write(b"\x00\x00\x00\x00\n")
    assert read_part(path, header) == whole
    assert fill_part(_fake_episode(calls := []), header, path, progress=False) == whole
    assert not calls and path.read_bytes() == raw

    lines = raw.split(b"\n")
    path.write_bytes(b"\n".join([*lines[:2], b'{"seed": "x"', *lines[2:]]))
    with pytest.raises(ValueError, match=r"line 3 is not a candidate's result"):
        read_part(path, header)

    path.write_bytes(raw[:20])  # killed while writing the header: an empty part
    assert read_part(path, header) == {}


def test_a_rerun_with_other_k_or_candidates_is_an_error_that_names_it(tmp_path):
    out = tmp_path / "pool.json"
    headers = _headers()
    fill_part(_fake_episode(), headers["vln"], part_path(out, "vln"), progress=False)
    other_k = _headers(k=4)["vln"]
    with pytest.raises(
        ValueError,
        match=r"recorded rollouts per candidate \(--k\) = 3, this run "
        r"asks 4; rerun with the recorded value, or delete the part file",
    ):
        fill_part(_fake_episode(), other_k, part_path(out, "vln"), progress=False)
    with pytest.raises(ValueError, match=r"pool\.vln\.part\.jsonl: recorded candidates per family"):
        read_part(part_path(out, "vln"), _headers(n=20)["vln"])
    other_policy = part_header("vln", N, K, policy="another")
    with pytest.raises(ValueError, match="recorded the checkpoint's weights sha256"):
        read_part(part_path(out, "vln"), other_policy)
    with pytest.raises(
        ValueError,
        match=r"pool\.tracking\.part\.jsonl: 12 of 12 candidates not "
        "scored yet",
    ):
        join_parts(out, headers, progress=False)
    assert not out.exists() and part_path(out, "vln").exists()  # nothing written or removed


def test_a_part_being_filled_is_refused_to_a_second_build(tmp_path):
    header, path = _headers()["vln"], part_path(tmp_path / "pool.json", "vln")
    with open(path, "a+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        with pytest.raises(ValueError, match="another navrl pool is filling"):
            fill_part(_fake_episode(), header, path, progress=False)
    assert len(fill_part(_fake_episode(), header, path, progress=False)) == N  # lock released


CHILD = """
import os, sys, time
sys.stderr.write("\\rpool vln: 1/2 candidates"); sys.stderr.flush()
t = time.monotonic()
while not os.path.exists(sys.argv[1]) and time.monotonic() - t < 20:
    time.sleep(0.01)  # a candidate's rollouts, until the parent has shown the line above
sys.stderr.write("\\rpool vln: 2/2 candidates\\n"); sys.stderr.flush()
"""


def test_the_parent_shows_each_family_process_progress_line_while_it_runs(tmp_path, monkeypatch):
    from rl_service.config import load_config
    from rl_service.runtime import parallel
    from rl_service.runtime.child import FunctionSpec

    flag, real_popen = tmp_path / "shown", subprocess.Popen

    def child(argv, **kw):  # the family's process: progress lines on stderr
        return real_popen([sys.executable, "-c", CHILD, str(flag)], **kw)

    class Stderr:  # the parent's stderr; releases the child once its first line is shown
        text = ""

        def write(self, s):
            self.text += s
            if "pool vln: 1/2" in s:
                flag.touch()

        def flush(self):
            pass

    err = Stderr()
    monkeypatch.setattr(parallel.subprocess, "Popen", child)
    monkeypatch.setattr(sys, "stderr", err)
    cfg = load_config(None)
    spec = FunctionSpec("learner.entrypoints.pool_part", {})  # not run: Popen is the child above
    parallel.run_per_task(cfg, tmp_path, ["vln"], lambda t, c: spec, 1, "pool", status_every_s=0.05)
    lines = err.text.splitlines()
    assert lines[0].startswith("pool vln: started")
    assert lines[1:] == ["pool vln: 1/2 candidates", "pool vln: 2/2 candidates", "pool vln: done"]
    assert flag.exists() and not [p for p in os.listdir(tmp_path) if p.endswith(".yaml")]


def test_part_lines_are_one_json_object_per_candidate(tmp_path):
    header, path = _headers()["vln"], part_path(tmp_path / "pool.json", "vln")
    fill_part(_fake_episode(), header, path, progress=False)
    recs = [json.loads(line) for line in path.read_text().splitlines()]
    assert recs[0] == header and [r["seed"] for r in recs[1:]] == list(
        range(FIRST_SEED, FIRST_SEED + N)
    )
    assert recs[4] == {"seed": FIRST_SEED + 3, "unsampleable": "scene-3: no route"}
    assert set(recs[1]) == {"task", "scene_id", "scene_hash", "seed", "successes", "rollouts"}


def test_mixed_chance_at_fewer_rollouts_by_hand():
    from learner.eval.poolbuild import mixed_chance

    # 2 successes of 4, two rollouts drawn: all-success C(2,2)/C(4,2) = 1/6, all-fail 1/6.
    assert mixed_chance(2, 4, 2) == pytest.approx(1 - 2 / 6)
    # 1 of 4: all-success C(1,2) = 0, all-fail C(3,2)/C(4,2) = 3/6.
    assert mixed_chance(1, 4, 2) == pytest.approx(0.5)
    assert mixed_chance(1, 4, 4) == 1.0 and mixed_chance(4, 4, 3) == 0.0
    with pytest.raises(ValueError, match="k_sub"):
        mixed_chance(1, 4, 5)


def test_the_report_has_bin_shares_and_the_mixed_share_per_family():
    from learner.eval.poolbuild import bin_report
    from learner.grpo.pool import PoolEntry

    def entry(task, seed, wins):
        return PoolEntry(task, "s", "h", seed, wins, 4)

    pool = [entry("vln", 0, 0), entry("vln", 1, 1), entry("vln", 2, 2), entry("vln", 3, 4)]
    pool += [entry("tracking", 0, 0), entry("tracking", 1, 0)]
    got = bin_report(pool, 4)
    vln = got["families"]["vln"]
    assert vln["bins"] == {"always": 1, "mixed": 2, "never": 1} and vln["mixed_share"] == 0.5
    assert vln["successes"] == [1, 1, 1, 0, 1]
    # at K' 2: the 1-of-4 entry is mixed with chance 1/2, the 2-of-4 one 2/3 (above):
    # (0 + 1/2 + 2/3 + 0) / 4 = 7/24; at K' 4 the observed share
    assert vln["mixed_share_at_k"]["2"] == pytest.approx(7 / 24)
    assert vln["mixed_share_at_k"]["4"] == pytest.approx(0.5)
    assert got["families"]["tracking"]["mixed_share"] == 0.0
    assert got["mixed_share"] == pytest.approx(2 / 6) and got["shares"]["never"] == 0.5

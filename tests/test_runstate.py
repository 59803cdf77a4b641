"""The learner's run folder survives a kill at any write: checkpoint, state and metrics."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from learner.grpo.runstate import load_state, save_checkpoint, trim_metrics
from rl_service.policy import load_policy
from tests.fleet import tiny_trainer


def test_checkpoint_round_trip_and_older_folders_pruned(tmp_path):
    t = tiny_trainer()
    for it in (1, 2, 3):
        save_checkpoint(tmp_path, t, {"iteration": it, "policy_version": it})
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["it000002", "it000003"]
    fresh = tiny_trainer(seed=1)
    state = load_state(tmp_path, fresh)
    assert state["iteration"] == 3 and state["checkpoint"] == "ckpt/it000003"
    restored = load_policy(state["policy_path"])
    for a, b in zip(restored.model.parameters(), t.policy.model.parameters(), strict=True):
        assert torch.equal(a, b)
    p0 = next(t.policy.model.parameters())
    q0 = next(fresh.policy.model.parameters())
    assert torch.equal(fresh.opt.state[q0]["exp_avg"], t.opt.state[p0]["exp_avg"])
    assert load_policy(tmp_path / "policy_latest.safetensors") is not None  # the export
    assert load_state(tmp_path / "nothing") is None


def test_non_finite_weights_are_never_checkpointed(tmp_path):
    t = tiny_trainer()
    with torch.no_grad():
        next(t.policy.model.parameters())[0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        save_checkpoint(tmp_path, t, {"iteration": 1, "policy_version": 1})
    assert not (tmp_path / "learner_state.json").exists()


def test_trim_metrics_cuts_rows_past_the_checkpoint_and_a_torn_line(tmp_path):
    rows = [json.dumps({"iteration": i, "reward_mean": 0.1 * i}) for i in (1, 2, 3, 4)]
    (tmp_path / "metrics.jsonl").write_text("\n".join(rows) + '\n{"iteration": 5, "rew')
    assert trim_metrics(tmp_path, 2) == 3  # rows 3, 4 and the torn 5
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [1, 2]
    assert trim_metrics(tmp_path, 2) == 0 and trim_metrics(tmp_path / "none", 0) == 0


CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {root!r})
    from pathlib import Path
    from tests.fleet import tiny_trainer
    from learner.grpo.runstate import save_checkpoint
    run = Path({run!r})
    t = tiny_trainer()
    save_checkpoint(run, t, {{"iteration": 1, "policy_version": 1}})
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{{"iteration": 1}}\\n{{"iteration": 2}}\\n')  # iteration 2 ran, then...
    print("ready", flush=True)
    sys.stdin.readline()
    with __import__("torch").no_grad():
        for p in t.policy.model.parameters():
            p.add_(1.0)
    save_checkpoint(run, t, {{"iteration": 2, "policy_version": 2}})
    print("saved", flush=True)
    """
)


def _kill_at(tmp_path: Path, syscall: str, when: int) -> bool:
    """Run the child, SIGKILL it at the ``when``-th ``syscall`` of checkpoint 2; True if hit."""
    run = tmp_path / f"{syscall}{when}"
    shutil.rmtree(run, ignore_errors=True)
    run.mkdir()
    code = CHILD.format(root=str(Path(__file__).parents[1]), run=str(run))
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert child.stdout.readline().strip() == "ready"
    tracer = subprocess.Popen(
        ["strace", "-qq", "-f", "-p", str(child.pid), "-e", f"trace={syscall}",
         "-e", f"inject={syscall}:signal=SIGKILL:when={when}", "-o", "/dev/null"],
    )  # fmt: skip
    import time

    deadline = time.monotonic() + 10  # strace says nothing when attached: wait on /proc
    while time.monotonic() < deadline:
        status = Path(f"/proc/{child.pid}/status").read_text()
        if "TracerPid:\t0" not in status:
            break
    child.stdin.write("go\n")
    child.stdin.flush()
    out = child.stdout.read()
    code = child.wait(timeout=60)
    tracer.wait(timeout=10)
    killed = code == -9
    assert killed or "saved" in out
    # whatever instant the kill hit: the state loads, names a complete checkpoint whose policy
    # passes its sha256 check, and the metrics are cut back to the state's iteration
    state = load_state(run)
    assert state["iteration"] in (1, 2)
    policy = load_policy(state["policy_path"])
    first = float(next(policy.model.parameters()).detach().flatten()[0])
    ref = float(next(tiny_trainer().policy.model.parameters()).detach().flatten()[0])
    assert first == pytest.approx(ref + (state["iteration"] - 1), abs=1e-5)
    trim_metrics(run, state["iteration"])
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == list(range(1, state["iteration"] + 1))
    return killed


def _strace_works() -> bool:
    if shutil.which("strace") is None:
        return False
    probe = subprocess.run(["strace", "-qq", "-e", "trace=none", "true"], capture_output=True)
    return probe.returncode == 0


needs_strace = pytest.mark.skipif(not _strace_works(), reason="strace missing or not permitted")


@needs_strace
def test_kill_at_each_rename_of_a_checkpoint_leaves_it_resumable(tmp_path):
    hits = [_kill_at(tmp_path, "rename", k) for k in range(1, 6)]
    # the checkpoint folder, the state, the two exports: four renames, then none to hit
    assert hits == [True, True, True, True, False]


@pytest.mark.slow
@needs_strace
def test_kill_at_each_fsync_and_write_of_a_checkpoint_leaves_it_resumable(tmp_path):
    for syscall in ("fsync", "write"):
        k = 1
        while _kill_at(tmp_path, syscall, k):
            k += 1
        assert k > 3, syscall  # several points of each kind were hit


def _iteration_draws(rng, it: int) -> None:
    """What an iteration draws: a mix of 64-bit and an odd number of 32-bit draws."""
    rng.random(3 + it)
    rng.integers(0, 7, size=it + 1)  # bounded below 2**32: buffered 32-bit draws
    rng.integers(0, 2**32, size=2 * it + 1, dtype=np.uint32)  # odd: leaves a half buffered
    rng.permutation(5)


def test_resume_restores_the_whole_generator_state_buffered_half_included(tmp_path):
    """A 6-iteration run stopped after iteration 3 and resumed from its checkpoint draws what
    an uninterrupted run draws: the trainer's and the sampler's generators come back with the
    whole bit-generator state (has_uint32 and uinteger too), compared as dicts exactly and by
    the next random(), integers() and 32-bit draws."""
    from learner.grpo.pool import PoolEntry, PoolSampler
    from learner.grpo.runstate import restore_rng, rng_state

    pool = [PoolEntry("vln", f"s{i}", f"h{i}", i, 1, 2) for i in range(12)]
    shares = {"mixed": 0.8, "always": 0.1, "never": 0.1}

    def run(iterations: int, resume: bool) -> tuple[np.random.Generator, PoolSampler]:
        t = tiny_trainer()
        t.rng = np.random.default_rng(5)
        sampler = PoolSampler(pool, shares, 5)
        start = 0
        if resume:
            state = load_state(tmp_path)
            restore_rng(t.rng, state["trainer_rng"], "trainer_rng")
            sampler = PoolSampler.from_state(pool, shares, state["sampler"])
            start = state["iteration"]
        for it in range(start, iterations):
            sampler.draw(2)
            _iteration_draws(t.rng, it)
            state = {"iteration": it + 1, "policy_version": it + 1}
            state |= {"trainer_rng": rng_state(t.rng), "sampler": sampler.state()}
            save_checkpoint(tmp_path, t, state)
        return t.rng, sampler

    killed, _ = run(3, resume=False)
    assert killed.bit_generator.state["has_uint32"] == 1  # the case the issue found
    resumed, resumed_sampler = run(6, resume=True)
    shutil.rmtree(tmp_path / "ckpt")
    (tmp_path / "learner_state.json").unlink()
    whole, whole_sampler = run(6, resume=False)
    assert resumed.bit_generator.state == whole.bit_generator.state  # dicts, exactly
    assert resumed_sampler.state() == whole_sampler.state()
    assert resumed.random() == whole.random()
    assert resumed.integers(0, 1000) == whole.integers(0, 1000)
    assert resumed.integers(0, 2**32, dtype=np.uint32) == whole.integers(0, 2**32, dtype=np.uint32)
    assert resumed.bit_generator.random_raw() == whole.bit_generator.random_raw()


def test_a_generator_state_without_its_buffered_half_is_refused():
    from learner.grpo.runstate import restore_rng, rng_state

    rng = np.random.default_rng(1)
    rng.integers(0, 2**32, dtype=np.uint32)
    saved = rng_state(rng)
    assert json.loads(json.dumps(saved)) == rng.bit_generator.state
    partial = {k: v for k, v in saved.items() if k != "has_uint32"}
    with pytest.raises(ValueError, match="has_uint32"):
        restore_rng(np.random.default_rng(0), partial, "trainer_rng")

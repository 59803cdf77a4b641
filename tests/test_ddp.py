"""Data-parallel learner ranks (learner.distributed): 2 CPU ranks give the 1-rank update.

The rank program (tests/ddp_ranks.py) runs the same phases on one rank (here, in this
process) and on two ranks (a real launch: two processes over gloo): a GRPO update, a placebo
update of a trainer resumed from the first update's checkpoint, and an SFT step. Each rank
writes its parameters and gradients; two ranks must agree with each other exactly (the same
summed gradient, the same optimiser step) and with one rank to float tolerance: the ranks
score disjoint groups against the global token count, so their gradients sum to the 1-rank
gradient (only the order of the float additions differs).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from learner.distributed import Ranks, pack_results, unpack_results
from rl_service.net.messages import MessageError
from tests.ddp_ranks import config, run, sampled_rollouts, synthetic_dataset, tiny_policy
from tests.fleet import Fleet

ROOT = Path(__file__).resolve().parents[1]
ATOL = 1e-6  # fp32: parameters of one rank and of two


@pytest.fixture(scope="module", params=["navvlm", pytest.param("hf", marks=pytest.mark.slow)])
def phases(request, tmp_path_factory) -> tuple[Path, str]:
    """Both runs' outputs (``<phase><world><hf>_rank<r>.safetensors``, stats) and the tag."""
    from rl_service.tokens.rvq import RVQTokenizer

    backend = request.param
    if backend == "hf":
        pytest.importorskip("transformers")
    hf = "_hf" if backend == "hf" else ""
    out = tmp_path_factory.mktemp("ddp")
    cfg = config()
    policy = tiny_policy(cfg, backend)
    # 3 groups: rank 0 scores groups 0 and 2, rank 1 group 1 (unequal shares)
    a, b = sampled_rollouts(policy, (0, 1, 2)), sampled_rollouts(policy, (3, 4, 5), first=1)
    (out / f"rollouts_a{hf}.bin").write_bytes(pack_results(a))
    (out / f"rollouts_b{hf}.bin").write_bytes(pack_results(b))
    z = synthetic_dataset(cfg).z.astype(np.float64)
    RVQTokenizer.fit(z, codebook_size=16, iters=3, refine_rounds=0).save(
        out / "tokenizer.safetensors"
    )
    cmd = [sys.executable, "-m", "tests.ddp_ranks", str(out), "--nproc", "2", "--backend"]
    two = subprocess.Popen([*cmd, backend], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        run(Ranks(), out, backend)  # one rank, meanwhile
        _, err = two.communicate(timeout=240)
    finally:
        if two.poll() is None:
            two.kill()  # its own rank 1 dies with it
            two.wait()
    assert two.returncode == 0, err[-3000:]
    return out, backend


def _tensors(phases, phase: str, world: int, rank: int) -> dict[str, torch.Tensor]:
    out, backend = phases
    hf = "_hf" if backend == "hf" else ""
    return load_file(str(out / f"{phase}{world}{hf}_rank{rank}.safetensors"))


@pytest.mark.parametrize("phase", ["a", "b", "sft"])
def test_two_ranks_update_equals_one_rank(phases, phase: str) -> None:
    one = _tensors(phases, phase, 1, 0)
    r0, r1 = _tensors(phases, phase, 2, 0), _tensors(phases, phase, 2, 1)
    assert set(one) == set(r0) == set(r1)
    assert any(k.startswith("grad/") for k in one)
    for k in one:  # the ranks hold the very same bits: one summed gradient, one step
        assert torch.equal(r0[k], r1[k]), k
    for k in (k for k in one if k.startswith("grad/")):  # scale errors hide in Adam's step
        torch.testing.assert_close(r0[k], one[k], rtol=1e-4, atol=1e-7, msg=k)
    # |g| < 1e-7: float noise of a gradient that is 0 in exact arithmetic (the key biases:
    # softmax ignores them), which Adam normalises into a full step either way; elsewhere
    # the parameters agree to ATOL
    diff, small, total = 0.0, 0, 0
    for k in (k for k in one if k.startswith("param/")):
        g = one[k.replace("param/", "grad/", 1)]
        real = g.abs() >= 1e-7
        small += int((~real & (g != 0)).sum())
        total += g.numel()
        gap = (one[k] - r0[k]).abs()[real]
        diff = max(diff, float(gap.max()) if gap.numel() else 0.0)
    assert diff <= ATOL, f"max |param(1 rank) - param(2 ranks)| = {diff:.3g}"
    assert small < 0.05 * total  # the comparison leaves out few coordinates
    start = tiny_policy(config(), phases[1]).model.named_parameters()
    moved = max(float((one[f"param/{k}"] - v.detach()).abs().max()) for k, v in start)
    assert moved > 100 * ATOL  # the update moved the weights well above the tolerance


@pytest.mark.parametrize("phase", ["a", "b", "sft"])
def test_two_ranks_report_the_one_rank_statistics(phases, phase: str) -> None:
    out, backend = phases
    hf = "_hf" if backend == "hf" else ""
    one = json.loads((out / f"{phase}_stats1{hf}.json").read_text())
    two = json.loads((out / f"{phase}_stats2{hf}.json").read_text())
    assert set(one) == set(two)
    for k, v in one.items():  # losses, KL, clip fractions, gradient signal and noise
        assert two[k] == pytest.approx(v, rel=1e-4, abs=1e-7), k
    if phase == "a":
        assert one["grad_groups"] == 3.0 and one["grad_noise"] > 0


def test_a_non_finite_loss_on_one_rank_skips_the_step_on_every_rank(phases) -> None:
    out, backend = phases
    hf = "_hf" if backend == "hf" else ""
    for world in (1, 2):
        stats = json.loads((out / f"skip_stats{world}{hf}.json").read_text())
        assert stats == {"update_skipped": 1.0, "skip_reason": "non-finite loss"}
    before = _tensors(phases, "b", 2, 0)  # the weights the skipped update started from
    for rank in (0, 1):
        after = _tensors(phases, "skip", 2, rank)
        assert not any(k.startswith("grad/") for k in after)  # gradients dropped
        for k, v in after.items():
            assert torch.equal(v, before[k]), k


def test_rollouts_cross_as_messages_not_pickles() -> None:
    cfg = config()
    results = sampled_rollouts(tiny_policy(cfg), (0,), t=3)
    rng = np.random.default_rng(7).bit_generator.state  # 128-bit integers: JSON, not msgpack
    data = pack_results(results, rng)
    assert b"\x80\x04" not in data[:2]  # no pickle protocol header
    back, rng_back = unpack_results(data)
    assert rng_back == rng
    for a, b in zip(results, back, strict=True):
        assert a.job_id == b.job_id and a.reward == b.reward
        assert np.array_equal(a.frames, b.frames) and np.array_equal(a.logprobs, b.logprobs)
    with pytest.raises(MessageError, match="schema"):
        unpack_results(pack_results(results)[:0] + b"\x81\xa6schema\x02")
    with pytest.raises(MessageError):
        unpack_results(b"\xc1 not msgpack")


def test_one_rank_collectives_are_identities() -> None:
    ranks = Ranks()
    assert ranks.leader and ranks.mine(5) == [0, 1, 2, 3, 4]
    assert ranks.sum([1.5, 2.0]).tolist() == [1.5, 2.0] and ranks.clock(3.0) == 3.0
    assert ranks.share(b"x") == b"x"
    assert Ranks(1, 3).mine(7) == [1, 4]  # every world-th item from the rank


def test_a_rank_that_dies_stops_the_group_with_its_name(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "tests.ddp_ranks", str(tmp_path), "--nproc", "2", "--die"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode != 0
    assert "learner rank 1 exited with status 3" in proc.stderr, proc.stderr[-2000:]


@pytest.mark.slow
def test_two_rank_learner_over_the_fleet_resumes_and_stops_on_sigterm(
    assets: Path,
    tmp_path: Path,
) -> None:
    """``navrl learner`` with ``learner.distributed.nproc=2`` over real processes: one
    iteration, a restart that resumes from its checkpoint, and SIGTERM to rank 0 mid-run
    stopping both ranks cleanly."""
    import os
    import signal
    import time

    fleet = Fleet(assets, tmp_path)
    two = ["learner.distributed.nproc=2"]
    try:
        run = tmp_path / "run"
        assert fleet.learner(run, 1, sets=two).wait(timeout=200) == 0, fleet.log("learner")
        assert json.loads((run / "learner_state.json").read_text())["iteration"] == 1
        leader = fleet.learner(run, 50, sets=two)  # resumes at iteration 1
        metrics = run / "metrics.jsonl"
        deadline = time.monotonic() + 200
        while len(metrics.read_text().splitlines()) < 2:  # iteration 2 trained on 2 ranks
            assert leader.poll() is None and time.monotonic() < deadline, fleet.log("learner")
            time.sleep(0.5)
        ranks = _children(leader.pid)
        assert len(ranks) == 1  # rank 1, started by rank 0
        leader.send_signal(signal.SIGTERM)
        assert leader.wait(timeout=120) == 0, fleet.log("learner")
        for pid in ranks:  # rank 1 left with rank 0 (and was reaped by it)
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
        rows = [json.loads(x) for x in metrics.read_text().splitlines()]
        assert [r["iteration"] for r in rows[:2]] == [1, 2]
        assert rows[1]["policy_version"] == 2 and "update_skipped" not in rows[1]
    finally:
        fleet.stop()


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out

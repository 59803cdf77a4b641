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
from rl_service.messages import MessageError, RolloutResult
from tests.ddp_ranks import config, run, synthetic_dataset, tiny_policy

ROOT = Path(__file__).resolve().parents[1]
ATOL = 1e-6  # fp32: parameters of one rank and of two


def _rollouts(policy, seeds, g: int = 2, t: int = 6, first: int = 0) -> list[RolloutResult]:
    """Episodes sampled from ``policy`` (the trainer's context assembly), rewards spread."""
    from rl_service.policy import EpisodeInput

    gen = torch.Generator().manual_seed(first)
    out = []
    for seed in seeds:
        for k in range(g):
            frames = torch.randint(0, 256, (t, 96, 96, 3), dtype=torch.uint8, generator=gen)
            with torch.no_grad():
                feats = policy.encode_frames(frames)
            inputs = [
                EpisodeInput("go", {s: feats[s] for s in policy.needed_steps(i)}, i)
                for i in range(t)
            ]
            tokens, lp = policy.sample(policy.context(inputs), 5, False, gen, 1.0)
            events = np.zeros(t, np.uint8)
            events[k + 1] = 2  # a stuck decision: the stratified subset draws around it
            out.append(
                RolloutResult(
                    job_id=f"j{seed}", iteration=0, seed=seed, group_index=k, worker_id="w",
                    task="vln", scene_hash="h", instruction="go",
                    tokens=tokens.numpy().astype(np.int32), logprobs=lp.numpy(),
                    policy_versions=np.zeros(t, np.int64), events=events,
                    frames=frames.numpy(), metrics={}, reward=float((k + 1) * (seed % 3 + 1)),
                    reward_terms={}, success=bool(k),
                )
            )  # fmt: skip
    return out


@pytest.fixture(scope="module")
def phases(tmp_path_factory) -> Path:
    """Both runs' outputs: ``<phase><world>_rank<r>.safetensors`` and the stats files."""
    from rl_service.rvq import RVQTokenizer

    out = tmp_path_factory.mktemp("ddp")
    cfg = config()
    policy = tiny_policy(cfg)
    # 3 groups: rank 0 scores groups 0 and 2, rank 1 group 1 (unequal shares)
    (out / "rollouts_a.bin").write_bytes(pack_results(_rollouts(policy, (0, 1, 2))))
    (out / "rollouts_b.bin").write_bytes(pack_results(_rollouts(policy, (3, 4, 5), first=1)))
    z = synthetic_dataset(cfg).z.astype(np.float64)
    RVQTokenizer.fit(z, codebook_size=16, iters=3, refine_rounds=0).save(
        out / "tokenizer.safetensors"
    )
    two = subprocess.Popen(
        [sys.executable, "-m", "tests.ddp_ranks", str(out), "--nproc", "2"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        run(Ranks(), out)  # one rank, meanwhile
        _, err = two.communicate(timeout=240)
    finally:
        if two.poll() is None:
            two.kill()  # its own rank 1 dies with it
            two.wait()
    assert two.returncode == 0, err[-3000:]
    return out


def _tensors(out: Path, phase: str, world: int, rank: int) -> dict[str, torch.Tensor]:
    return load_file(str(out / f"{phase}{world}_rank{rank}.safetensors"))


@pytest.mark.parametrize("phase", ["a", "b", "sft"])
def test_two_ranks_update_equals_one_rank(phases: Path, phase: str) -> None:
    one = _tensors(phases, phase, 1, 0)
    r0, r1 = _tensors(phases, phase, 2, 0), _tensors(phases, phase, 2, 1)
    assert set(one) == set(r0) == set(r1)
    assert any(k.startswith("grad/") for k in one)
    for k in one:  # the ranks hold the very same bits: one summed gradient, one step
        assert torch.equal(r0[k], r1[k]), k
    # |g| < 1e-7: float noise of a gradient that is 0 in exact arithmetic (the key biases:
    # softmax ignores them), which Adam normalises into a full step either way; elsewhere
    # the parameters agree to ATOL
    diff, noise, total = 0.0, 0, 0
    for k in (k for k in one if k.startswith("param/")):
        g = one[k.replace("param/", "grad/", 1)]
        real = g.abs() >= 1e-7
        noise += int((~real & (g != 0)).sum())
        total += g.numel()
        gap = (one[k] - r0[k]).abs()[real]
        diff = max(diff, float(gap.max()) if gap.numel() else 0.0)
    assert diff <= ATOL, f"max |param(1 rank) - param(2 ranks)| = {diff:.3g}"
    assert noise < 0.005 * total
    for k in (k for k in one if k.startswith("grad/")):  # scale errors hide in Adam's step
        torch.testing.assert_close(r0[k], one[k], rtol=1e-4, atol=1e-7, msg=k)
    start = tiny_policy(config()).model.state_dict()
    moved = max(float((one[f"param/{k}"] - v).abs().max()) for k, v in start.items())
    assert moved > 100 * ATOL  # the update moved the weights well above the tolerance


@pytest.mark.parametrize("phase", ["a", "b", "sft"])
def test_two_ranks_report_the_one_rank_statistics(phases: Path, phase: str) -> None:
    one = json.loads((phases / f"{phase}_stats1.json").read_text())
    two = json.loads((phases / f"{phase}_stats2.json").read_text())
    assert set(one) == set(two)
    for k, v in one.items():  # losses, KL, clip fractions, gradient signal and noise
        assert two[k] == pytest.approx(v, rel=1e-4, abs=1e-7), k
    if phase == "a":
        assert one["grad_groups"] == 3.0 and one["grad_noise"] > 0


def test_rollouts_cross_as_messages_not_pickles() -> None:
    cfg = config()
    results = _rollouts(tiny_policy(cfg), (0,), t=3)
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

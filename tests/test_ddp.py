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
U = 2.0**-24  # float32 unit roundoff
# A gradient coordinate is a float32 sum whose order differs between one rank and two (the
# groups' split, each rank's thread count blocking the matmul reductions, the all-reduce).
# Two orders of an n-term sum differ by at most 2 (n - 1) u sum|t| (Higham, Accuracy and
# Stability, 4.2), and sum|t| is not recorded; its scale is the tensor's: a coordinate's
# terms are products of the same activations and output gradients as the tensor's largest
# coordinate. With reduction depths of hundreds of terms (tokens x width) and sum|t| a few
# times max|g|, 2 n u sum|t| ~ 1e-4 max|g|: the tolerance of every gradient coordinate is
# GRAD_RTOL of its tensor's largest |g|. (Measured on AMD EPYC: 2.6e-6.) A scale error, the
# defect the gradients are compared for (Adam's step hides it), is of order max|g| itself.
GRAD_RTOL = 1e-4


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


# The optimiser steps that made each phase's parameters, from the gradients of those phases
# (phase b resumed phase a's optimiser), and the learning rate and weight decay of the step:
# the trainer's AdamW (torch's betas and eps) at learner.grpo.lr, and SFT's first step (its
# warm-up's first lr, learner.sft.lr / 50) with weight decay 0.01.
STEPS = {"a": ("a",), "b": ("a", "b"), "sft": ("sft",)}


def _step_lr(phase: str) -> tuple[float, float]:
    from learner.sft.train import _lr

    cfg = config().learner
    return (_lr(0, 0.0, cfg.sft.lr), 0.01) if phase == "sft" else (cfg.grpo.lr, 0.0)


def _adamw_from_zero(grads: list[torch.Tensor], lr: float, wd: float) -> torch.Tensor:
    """The parameter change of AdamW's steps on ``grads`` from zero, in float64."""
    p = torch.zeros_like(grads[0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.AdamW([p], lr=lr, weight_decay=wd)
    for g in grads:
        p.grad = g.to(torch.float64)
        opt.step()
    return p.detach()


def _ulp(x: torch.Tensor) -> torch.Tensor:
    return (torch.nextafter(x.abs(), torch.tensor(float("inf"))) - x.abs()).to(torch.float64)


@pytest.mark.parametrize("phase", ["a", "b", "sft"])
def test_two_ranks_update_equals_one_rank(phases, phase: str) -> None:
    """Two ranks' update equals one rank's up to what their gradients' float differences
    imply through the optimiser's steps.

    The ranks of one run all-reduce one gradient and take one step: bit-identical. Against
    one rank, the gradients differ by the summation order (GRAD_RTOL above), and Adam turns
    a gradient difference into a parameter difference that is not small where the
    gradient is tiny: the first step is lr g / (|g| + eps), whose slope lr eps / (|g| +
    eps)^2 is ~1000 at |g| ~ 1e-7 (a float-noise gradient, 0 in exact arithmetic, e.g. the
    key biases, which softmax ignores); phase b inherits phase a's. So the bound is per
    coordinate: D = |AdamW(one rank's gradients) - AdamW(two ranks' gradients)|, the
    exact (float64) difference the steps make of the recorded gradients, plus the float32
    rounding of the steps themselves: each step rounds p - update to half an ulp of p in
    each of the two runs (1 ulp per step; one more for SFT's stop-logit shift, added after
    its step), and computes the update, |update| <= ~lr (Adam's m_hat / sqrt(v_hat) is at
    most 1.0013 over two steps, by Cauchy-Schwarz), to a few roundings (16 u lr a step)."""
    one = _tensors(phases, phase, 1, 0)
    r0, r1 = _tensors(phases, phase, 2, 0), _tensors(phases, phase, 2, 1)
    assert set(one) == set(r0) == set(r1)
    assert any(k.startswith("grad/") for k in one)
    for k in one:  # the ranks hold the very same bits: one summed gradient, one step
        assert torch.equal(r0[k], r1[k]), k
    for k in (k for k in one if k.startswith("grad/")):  # scale errors hide in Adam's step
        scale = float(one[k].abs().max())
        torch.testing.assert_close(r0[k], one[k], rtol=0.0, atol=GRAD_RTOL * scale, msg=k)
    lr, wd = _step_lr(phase)
    steps = [(_tensors(phases, s, 1, 0), _tensors(phases, s, 2, 0)) for s in STEPS[phase]]
    n = len(steps)
    worst, name = 0.0, ""
    for k in (k for k in one if k.startswith("param/")):
        g = k.replace("param/", "grad/", 1)
        if g in one:
            implied = _adamw_from_zero([a[g] for a, _ in steps], lr, wd)
            implied = (implied - _adamw_from_zero([b[g] for _, b in steps], lr, wd)).abs()
        else:  # frozen: no step
            implied = torch.zeros(one[k].shape, dtype=torch.float64)
        rounding = (n + 1) * _ulp(torch.maximum(one[k].abs(), r0[k].abs())) + n * 16 * U * lr
        gap = (one[k].to(torch.float64) - r0[k].to(torch.float64)).abs()
        used = float(((gap - implied) / rounding).max())
        if used > worst:
            worst, name = used, k
    assert worst <= 1.0, f"{name}: |param(1 rank) - param(2 ranks)| exceeds its bound {worst:.3g}x"
    start = tiny_policy(config(), phases[1]).model.named_parameters()
    moved = max(float((one[f"param/{k}"] - v.detach()).abs().max()) for k, v in start)
    assert moved > 0.5 * lr  # the update moved the weights (Adam: ~lr per step)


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


def test_a_hand_off_with_a_bad_mac_is_refused() -> None:
    from learner.handoff import open_handoff, seal_handoff

    secret = bytes(range(32))
    data = pack_results(sampled_rollouts(tiny_policy(config()), (0,), t=3))
    sealed = seal_handoff(secret, 3, data)
    assert open_handoff(secret, 3, sealed) == data
    flipped = sealed[:10] + bytes([sealed[10] ^ 1]) + sealed[11:]
    for secret_, seq, payload, why in (
        (b"another local user" * 2, 3, sealed, "another secret"),
        (secret, 4, sealed, "a replay as the next hand-off"),
        (secret, 3, flipped, "a changed byte"),
        (secret, 3, data, "no MAC at all"),
    ):
        with pytest.raises(MessageError, match="sealed under this launch's secret"):
            open_handoff(secret_, seq, payload)
            pytest.fail(why)
    with pytest.raises(MessageError, match="expected >= 32 bytes"):
        open_handoff(secret, 1, b"short")


def test_a_rank_without_the_launch_secret_is_not_let_in(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "tests.ddp_ranks", str(tmp_path), "--nproc", "2", "--stranger"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode != 0
    assert "rank 1 joined without this launch's secret" in proc.stderr, proc.stderr[-2000:]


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

"""The built-in policy: history compression, constrained decoding, ratio 1, checkpoints."""

import math

import numpy as np
import pytest
import torch

from rl_service.config import HistoryConfig, load_config
from rl_service.policy import (
    EpisodeInput,
    NavVLM,
    PolicyBackend,
    TorchPolicy,
    load_policy,
    save_policy,
)
from rl_service.policy.history import grid_pool, pooling_stride, sampling_rate, select_history
from rl_service.policy.meta import CheckpointError
from rl_service.tokens.vocab import DECISION_FAMILIES, Vocabulary


def test_sampling_rate_and_stride_formulas():
    # f_s = f_max exp(-dT / tau_s); s = max(1, floor(exp(dT / tau_p)))
    assert sampling_rate(0, 1.0, 8.0) == 1.0
    assert sampling_rate(8, 0.5, 8.0) == pytest.approx(0.5 / math.e)
    assert pooling_stride(0, 2.0) == 1
    assert pooling_stride(1, 2.0) == 1  # exp(0.5) = 1.65 -> 1
    assert pooling_stride(2, 2.0) == 2  # exp(1) = 2.72 -> 2
    assert pooling_stride(3, 2.0) == 4  # exp(1.5) = 4.48 -> 4
    assert pooling_stride(13, 2.0) == 665  # exp(6.5) = 665.1


def test_history_selection_hand_computed():
    # f_max 1, tau_s 8: cumulative rates 0.88 (age 1), 1.66 (2), 2.35 (3), 2.96 (4), 3.49 (5),
    # 3.96 (6), 4.38 (7), 4.75 (8), 5.07 (9), 5.36, 5.61, 5.84, 6.03 (13): an integer is crossed
    # at ages 2, 3, 5, 7, 9 and 13.
    plan = select_history(19, 8, 1.0, 8.0, 2.0, max_frames=8, budget=1000)
    assert plan.ages == (13, 9, 7, 5, 3, 2, 0)
    # strides exp(age / 2): 665, 90, 33, 12, 4, 2 and 1 for the current view; an 8 x 8 grid
    # pools to ceil(8 / s)^2 tokens: 1, 1, 1, 1, 4, 16, 64.
    assert plan.strides == (665, 90, 33, 12, 4, 2, 1)
    assert plan.tokens == (1, 1, 1, 1, 4, 16, 64)
    # a budget of 80 tokens drops the oldest frames until 64 + 16 remain
    assert select_history(19, 8, 1.0, 8.0, 2.0, 8, budget=80).ages == (2, 0)
    # max_frames keeps the first three found walking back: ages 2, 3, 5
    assert select_history(19, 8, 1.0, 8.0, 2.0, max_frames=3, budget=1000).ages == (5, 3, 2, 0)
    assert select_history(0, 8, 1.0, 8.0, 2.0, 8, 1000).ages == (0,)


def test_grid_pool_hand_computed():
    feats = torch.arange(16.0).reshape(1, 16, 1)  # 4 x 4 grid, value = row * 4 + col
    pooled = grid_pool(feats, 4, 2)[0, :, 0]
    # 2 x 2 blocks: mean(0,1,4,5) = 2.5, mean(2,3,6,7) = 4.5, mean(8,9,12,13) = 10.5, 12.5
    assert pooled.tolist() == [2.5, 4.5, 10.5, 12.5]
    pooled3 = grid_pool(feats, 4, 3)[0, :, 0]
    # stride 3 with ceil mode: a 3 x 3 block, a 3 x 1 column, a 1 x 3 row, the corner
    assert pooled3.tolist() == pytest.approx([5.0, 7.0, 13.0, 15.0])
    assert torch.equal(grid_pool(feats, 4, 1), feats)


@pytest.fixture(scope="module")
def policy():
    cfg = load_config()
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    return TorchPolicy(NavVLM.from_preset("tiny", vocab.size).eval(), vocab, cfg.history)


def _inputs(policy, steps=(0, 2, 9)):
    frames = torch.randint(0, 256, (max(steps) + 1, 96, 96, 3), dtype=torch.uint8)
    with torch.no_grad():
        feats = policy.encode_frames(frames)
    return [EpisodeInput(f"go to the chair number {t}", feats[: t + 1]) for t in steps]


def test_constrained_decoding_stays_in_family(policy):
    assert isinstance(policy, PolicyBackend)
    ctx = policy.context(_inputs(policy))
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        tokens, lp = policy.sample(ctx, 5, generator=gen)
        for row in tokens.tolist():
            assert [policy.vocab.family_of(t)[0] for t in row] == list(DECISION_FAMILIES)
        assert (lp <= 0).all()
    tokens3, _ = policy.sample(ctx, 3, greedy=True)
    assert tokens3.shape == (3, 3)


def test_importance_ratio_is_one_for_an_unchanged_policy(policy):
    inputs = _inputs(policy)
    ctx = policy.context(inputs)
    tokens, behaviour = policy.sample(ctx, 5, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        teacher = policy.logprobs(ctx, tokens)
        seqs = [policy._sequence(i) for i in inputs]
        packed = policy.packed_logprobs(seqs, tokens, pack_len=256)
        one_per_row = policy.packed_logprobs(seqs, tokens, pack_len=1)  # padded rows, one batch
    assert len({s.shape[0] for s in seqs}) > 1  # rows of different lengths get end padding
    assert torch.exp(teacher - behaviour).sub(1).abs().max() < 1e-5
    assert (packed - teacher).abs().max() < 1e-5
    assert (one_per_row - teacher).abs().max() < 1e-5
    # a sample's numbers do not depend on its batch mates (left padding is masked)
    alone = policy.logprobs(policy.context(inputs[:1]), tokens[:1])
    assert (alone - teacher[:1]).abs().max() < 1e-5


def test_sampling_temperature_is_the_tempered_softmax_and_keeps_ratio_one(policy):
    ctx = policy.context(_inputs(policy))
    gen = torch.Generator().manual_seed(3)
    tokens, behaviour = policy.sample(ctx, 5, generator=gen, temperature=0.5)
    with torch.no_grad():
        assert torch.exp(policy.logprobs(ctx, tokens, 0.5) - behaviour).sub(1).abs().max() < 1e-5
        # log softmax(z / T)_a - log softmax(z)_a / T = LSE(z) / T - LSE(z / T): the same for
        # every token a of a position, so two tokens of the first position give one number
        other = tokens.clone()
        other[:, 0] = policy.sample(ctx, 5, greedy=True)[0][:, 0]
        other[:, 0] = torch.where(other[:, 0] == tokens[:, 0], other[:, 0] + 1, other[:, 0])
        assert [policy.vocab.family_of(t)[0] for t in other[:, 0].tolist()] == ["apos"] * 3
        gap = [
            policy.logprobs(ctx, t, 0.5)[:, 0] - policy.logprobs(ctx, t)[:, 0] / 0.5
            for t in (tokens, other)
        ]
        assert (gap[0] - gap[1]).abs().max() < 1e-4
        assert (policy.logprobs(ctx, other, 0.5)[:, 0] != policy.logprobs(ctx, other)[:, 0]).all()
    greedy, _ = policy.sample(ctx, 5, greedy=True)
    assert torch.equal(policy.sample(ctx, 5, temperature=0.0)[0], greedy)  # T 0: greedy
    with pytest.raises(ValueError, match="temperature"):
        policy.sample(ctx, 5, temperature=-1.0)
    with pytest.raises(ValueError, match="temperature"):
        policy.logprobs(ctx, tokens, 0.0)


def test_checkpoint_round_trip_and_integrity(policy, tmp_path):
    path = save_policy(policy, tmp_path / "p.safetensors", rvq_hash="abc")
    loaded = load_policy(path)
    assert loaded.meta["rvq_codebook_hash"] == "abc"
    ctx = policy.context(_inputs(policy))
    tokens, _ = policy.sample(ctx, 5, greedy=True)
    with torch.no_grad():
        assert torch.allclose(loaded.logprobs(ctx, tokens), policy.logprobs(ctx, tokens))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_policy(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_policy(tmp_path / "missing.safetensors")


def test_history_config_defaults_keep_contexts_short():
    h = HistoryConfig()
    plan = select_history(100, 8, h.f_max, h.tau_s, h.tau_p, h.max_frames, h.visual_token_budget)
    assert plan.total_tokens <= h.visual_token_budget and plan.ages[-1] == 0
    assert np.all(np.diff(plan.ages) < 0)


def test_positions_are_anchored_at_the_end_of_the_context(policy):
    short, long = _inputs(policy, steps=(0, 9))
    long.instruction = "walk " * 12 + "to the chair"
    ctx = policy.context([short, long])
    anchor = policy.model.spec.max_len - 5
    assert ctx.pos[:, -1].tolist() == [anchor, anchor]  # <act> at the same position
    n_short = policy._sequence(short).shape[0]
    first = ctx.pos.shape[1] - n_short  # the short row's first real token
    assert ctx.pos[0, first].item() == anchor - n_short + 1
    assert not ctx.valid[0, :first].any() and ctx.valid[1].all()


@pytest.mark.parametrize("preset", ["compact", "small"])
def test_presets_and_conv_stem_encode_to_the_patch_grid(preset):
    from rl_service.policy.navvlm.model import flops_per_decision

    vocab = Vocabulary()
    frames = torch.randint(0, 256, (2, 96, 96, 3), dtype=torch.uint8)
    plain = NavVLM.from_preset(preset, vocab.size)
    stem = NavVLM.from_preset(preset, vocab.size, stem=16)
    for model in (plain, stem):
        assert model.encode_frames(frames).shape == (2, 64, model.spec.d_model)
    extra = flops_per_decision(stem.spec, 160) - flops_per_decision(plain.spec, 160)
    # the stem's three convolutions minus the plain 12x12 projection, by hand
    dv = plain.spec.vit_dim
    hand = 2 * (48**2 * 27 * 16 + 24**2 * 9 * 16 * 32 + 64 * 9 * 32 * dv) - 2 * 64 * 432 * dv
    assert extra == pytest.approx(hand)
    with pytest.raises(ValueError, match="divisible by 4"):
        NavVLM.from_preset(preset, vocab.size, stem=16, patch=6, image=96)


def test_minimum_bayes_risk_l0_decoding_hand_computed():
    """The L0 distribution: 0.3 on code 0 (stand still), 0.1 on each of the near-duplicate
    codes 1..7, ~0 (e^-30 relative) elsewhere. Codes 1..7 lie on a line 0.1 apart
    (C[i, j] = 0.1 |i - j|), each 1 from code 0, and 5 from everything else.

    Argmax takes code 0. The expected cost R(c) = sum_j p_j C[c, j]:
      R(0) = 7 x 0.1 x 1 = 0.7;
      R(c), c in 1..7: 0.3 x 1 + 0.1 x 0.1 x S(c), S(c) = sum_{j=1..7} |c - j|, and
      S = 21, 16, 13, 12, 13, 16, 21 for c = 1..7, so R = 0.51, 0.46, 0.43, 0.42, 0.43,
      0.46, 0.51;
      R(c), c >= 8: ~0.3 x 5 + 0.7 x 5 = 5.
    MBR takes code 4, the median of the line, uniquely: the runner-up (codes 3 and 5) is
    0.01 above it, and float32 rounding of a K-term sum of non-negative terms is at most
    K x 6e-8 x the sum (K = 256: < 1e-5 x 0.5), so no summation order can reorder them.
    (Before, codes 1..7 all had R = 0.36 and float rounding picked among them.)"""
    cfg = load_config()
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    pol = TorchPolicy(NavVLM.from_preset("tiny", vocab.size).eval(), vocab, cfg.history)
    start, k = vocab.offsets["act_L0"]
    with torch.no_grad():  # logits independent of the context: the head's bias alone
        pol.model.head.weight.zero_()
        pol.model.head.bias.fill_(0.0)
        bias = torch.full((k,), -30.0)
        bias[0], bias[1:8] = math.log(0.3), math.log(0.1)
        pol.model.head.bias[start : start + k] = bias
    cost = torch.full((k, k), 5.0)
    cost[0, 1:8] = cost[1:8, 0] = 1.0
    line = torch.arange(1, 8, dtype=torch.float32)
    cost[1:8, 1:8] = 0.1 * (line[:, None] - line[None, :]).abs()  # zero diagonal
    cost.fill_diagonal_(0.0)
    p = torch.full((k,), 0.0)
    p[0], p[1:8] = 0.3, 0.1
    risk = cost @ p  # the hand values above (float32 sums of <= 8 non-zero terms: abs 1e-6)
    want = [0.7, 0.51, 0.46, 0.43, 0.42, 0.43, 0.46, 0.51]
    assert risk[:8].tolist() == pytest.approx(want, abs=1e-6)
    ctx = pol.context(_inputs(pol, steps=(0, 3)))
    arg, _ = pol.sample(ctx, 5, greedy=True)
    mbr, lp = pol.sample(ctx, 5, greedy=True, l0_cost=cost)
    assert (arg[:, 2] == start).all() and (mbr[:, 2] == start + 4).all()
    assert lp[:, 2] == pytest.approx(math.log(0.1), abs=1e-4)  # the policy's log-prob of it
    assert torch.equal(arg[:, :2], mbr[:, :2])  # the pointing tokens stay argmax
    with pytest.raises(ValueError, match="l0_cost"):
        pol.sample(ctx, 5, greedy=True, l0_cost=cost[:3, :3])


def test_agent_mbr_cost_is_the_tokenizers_trajectory_distance():
    from learner.eval.agent import PolicyAgent, l0_cost
    from rl_service.tokens.motion import synthetic_chunks
    from rl_service.tokens.rvq import RVQTokenizer, traj_distance

    z = synthetic_chunks(400, np.random.default_rng(0))
    tok = RVQTokenizer.fit(z, codebook_size=8, iters=2, refine_rounds=0)
    cost = l0_cost(tok).numpy()
    assert cost.shape == (8, 8) and np.allclose(np.diag(cost), 0) and np.allclose(cost, cost.T)
    book = tok.codebooks[0]
    assert cost[2, 5] == pytest.approx(float(traj_distance(book[2], book[5], tok.lam)), rel=1e-5)
    cfg = load_config(None, ["tokens.codebook_size=8", "rvq.codebook_size=8"])
    vocab = Vocabulary.from_config(cfg.tokens)
    pol = TorchPolicy(NavVLM.from_preset("tiny", vocab.size).eval(), vocab, cfg.history)
    assert torch.equal(PolicyAgent(pol, tok, greedy_l0="mbr").l0_cost, l0_cost(tok))
    assert PolicyAgent(pol, tok).l0_cost is None  # argmax: no cost
    with pytest.raises(ValueError, match="greedy_l0"):
        PolicyAgent(pol, tok, greedy_l0="median")

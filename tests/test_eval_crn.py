"""Common random numbers of sampled evaluation: keyed Gumbel-max draws, in the decoding
functions, the built-in backend, the evaluation agent and ``run_episodes``' rows."""

import copy
import math

import numpy as np
import pytest
import torch

from learner.eval.agent import PolicyAgent
from rl_service.config import load_config
from rl_service.policy import EpisodeInput, NavVLM, TorchPolicy
from rl_service.policy.decoding import choose_token, family_log_softmax, keyed_gumbel
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import DECISION_FAMILIES, Vocabulary

SETS = ["policy.preset=tiny", "rvq.codebook_size=16", "tokens.codebook_size=16"]


def test_gumbel_max_by_hand_and_temperature_still_applies():
    # p = (0.5, 0.3, 0.2), noise g = (0, 0.45, 0): argmax_i log p_i + g_i.
    # T 1: log p = (-0.693, -1.204, -1.609); + g = (-0.693, -0.754, -1.609) -> token 0.
    # T 2: softmax(log p / 2) = sqrt(p) / sum sqrt(p) = (0.7071, 0.5477, 0.4472) / 1.7020
    #      = (0.4155, 0.3218, 0.2628); log = (-0.878, -1.134, -1.336); + g =
    #      (-0.878, -0.684, -1.336) -> token 1: the flatter distribution lets the noise win.
    logits = torch.tensor([[0.5, 0.3, 0.2]]).log()
    g = torch.tensor([[0.0, 0.45, 0.0]], dtype=torch.float64)
    t1 = family_log_softmax(logits, 1.0)
    t2 = family_log_softmax(logits, 2.0)
    assert t2[0].exp().tolist() == pytest.approx([0.4155, 0.3218, 0.2628], abs=1e-4)
    assert choose_token(t1, "apos", False, gumbel=g).tolist() == [0]
    assert choose_token(t2, "apos", False, gumbel=g).tolist() == [1]
    assert choose_token(t2, "apos", True, gumbel=g).tolist() == [0]  # greedy ignores noise
    with pytest.raises(ValueError, match="gumbel"):
        choose_token(t1, "apos", False, gumbel=g[:, :2])


def test_keyed_noise_is_a_function_of_its_key_alone():
    keys = [(0, 7, 3, 0, 5), (0, 7, 3, 1, 5), (0, 7, 4, 0, 5)]
    batch = keyed_gumbel(keys, 2, 6)
    for b, key in enumerate(keys):  # a row does not depend on its batch mates or earlier calls
        keyed_gumbel([(9, 9, 9)], 0, 50)
        assert torch.equal(keyed_gumbel([key], 2, 6)[0], batch[b])
    assert not torch.equal(batch[0], batch[2])  # another sample index k: another draw
    assert not torch.equal(batch[0], keyed_gumbel(keys[:1], 3, 6)[0])  # another position
    # the value is numpy's Gumbel of Philox keyed by SeedSequence(key + position)
    gen = np.random.Generator(np.random.Philox(np.random.SeedSequence([0, 7, 3, 0, 5, 2])))
    assert batch[0].tolist() == gen.gumbel(size=6).tolist()
    # a family at columns 4..9 of a 12-wide row: its noise there, 0 elsewhere
    placed = keyed_gumbel(keys[:1], 2, 6, offset=4, size=12)[0]
    assert torch.equal(placed[4:10], batch[0]) and not placed[:4].any() and not placed[10:].any()
    with pytest.raises(ValueError, match="non-negative"):
        keyed_gumbel([(0, -1)], 0, 3)


def test_keyed_gumbel_max_draws_follow_the_tempered_distribution():
    # 4000 keys: each token's frequency within 4 binomial SE of softmax(log p / T).
    logits = torch.tensor([0.5, 0.3, 0.15, 0.05]).log().expand(4000, 4)
    keys = [(1, i) for i in range(4000)]
    for temperature in (1.0, 0.5):
        lp = family_log_softmax(logits, temperature)
        tokens = choose_token(lp, "apos", False, gumbel=keyed_gumbel(keys, 0, 4))
        freq = np.bincount(tokens.numpy(), minlength=4) / 4000
        p = lp[0].exp().numpy()
        assert np.all(np.abs(freq - p) < 4 * np.sqrt(p * (1 - p) / 4000)), (temperature, freq, p)


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config(None, SETS)
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    policy = TorchPolicy(NavVLM.from_preset("tiny", vocab.size).eval(), vocab, cfg.history)
    z = np.random.default_rng(0).normal(0, 0.1, (64, cfg.rvq.horizon, 3))
    tok = RVQTokenizer.fit(z, codebook_size=16, iters=2, refine_rounds=0)
    return cfg, policy, tok


def _other_l2_head(policy: TorchPolicy) -> TorchPolicy:
    """Another policy: the LM-head rows of the act_L2 family changed, everything else equal.

    Its distributions at positions 0..3 (apos, opos, L0, L1) are exactly the first one's
    (the family mask leaves out the other rows; the L2 token is fed back after the last
    position); at position 4 (L2) they differ.
    """
    model = copy.deepcopy(policy.model)
    start, width = policy.vocab.offsets["act_L2"]
    with torch.no_grad():
        model.head.weight[start : start + width] += torch.randn(width, model.head.weight.shape[1])
        model.head.bias[start : start + width] += 3.0 * torch.randn(width)
    return TorchPolicy(model, policy.vocab, policy.history)


def _ctx(policy, seed: int, rows: int = 3):
    gen = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (rows, 96, 96, 3), dtype=torch.uint8, generator=gen)
    with torch.no_grad():
        feats = policy.encode_frames(frames)
    return policy.context([EpisodeInput(f"find chair {i}", feats[i : i + 1]) for i in range(rows)])


def test_two_policies_that_agree_at_a_position_draw_the_same_token(tiny):
    _, a, _ = tiny
    b = _other_l2_head(a)
    ctx = _ctx(a, 0)
    keys = [(0, 11, s, 2) for s in range(3)]
    ta, _ = a.sample(ctx, 5, noise_keys=keys)
    b.sample(_ctx(b, 1), 5, noise_keys=[(5, 5, 5, 5)] * 3)  # other draws in between: no effect
    tb, _ = b.sample(ctx, 5, noise_keys=keys)
    assert torch.equal(ta[:, :4], tb[:, :4])  # equal distributions: equal draws
    with torch.no_grad():  # positions 0..3: the two policies' log-probs are bit-identical
        assert torch.equal(a.logprobs(ctx, ta)[:, :4], b.logprobs(ctx, ta)[:, :4])
    # the same keys again: the same tokens; with a generator they would be a fresh draw
    assert torch.equal(a.sample(ctx, 5, noise_keys=keys)[0], ta)
    # another sample index changes the draw (the tiny model is near-uniform over 16 codes)
    other, _ = a.sample(ctx, 5, noise_keys=[(0, 11, s, 3) for s in range(3)])
    assert not torch.equal(other, ta)
    for row in ta.tolist():
        assert [a.vocab.family_of(t)[0] for t in row] == list(DECISION_FAMILIES)
    with pytest.raises(ValueError, match="noise_keys"):
        a.sample(ctx, 5, noise_keys=keys[:2])


def _frames(seed: int, n: int):
    rng = np.random.default_rng(seed)
    return [{"rgb": rng.integers(0, 256, (96, 96, 3), dtype=np.uint8), "instruction": "go"}] * n


def _episode(agent, key, frames):
    agent.reset("go", key)
    return [agent.act(obs)[1].tolist() for obs in frames]


def test_the_agents_streams_stay_in_step_across_episodes_of_other_lengths(tiny):
    cfg, policy, tok = tiny
    frames = _frames(0, 3)
    a = PolicyAgent(policy, tok, greedy=False, seed=3)
    b = PolicyAgent(policy, tok, greedy=False, seed=3)
    _episode(b, (1, 0, 0), _frames(1, 5))  # b ran a 5-decision episode first, a did not
    assert _episode(a, (1, 5, 0), frames) == _episode(b, (1, 5, 0), frames)
    assert _episode(a, (1, 5, 1), frames) != _episode(a, (1, 5, 0), frames)  # k changes it
    # unkeyed (the generator): b's extra episode moved its stream, the draws differ
    a2 = PolicyAgent(policy, tok, greedy=False, seed=3)
    b2 = PolicyAgent(policy, tok, greedy=False, seed=3)
    _episode(b2, None, _frames(1, 5))
    assert _episode(a2, None, frames) != _episode(b2, None, frames)
    with pytest.raises(ValueError, match="non-negative"):
        PolicyAgent(policy, tok, greedy=False, seed=-1).reset("go", (1, 2, 3))


def test_a_different_policy_agrees_on_the_decisions_whose_distributions_it_shares(tiny):
    _, a, tok = tiny
    b = _other_l2_head(a)
    frames = _frames(2, 4)
    da = _episode(PolicyAgent(a, tok, greedy=False, seed=0), (9, 1, 0), frames)
    db = _episode(PolicyAgent(b, tok, greedy=False, seed=0), (9, 1, 0), frames)
    assert [d[:4] for d in da] == [d[:4] for d in db]  # the frames do not follow the actions
    assert da != db  # the L2 tokens differ somewhere: they are different policies


def test_eval_rows_per_episode_and_sample_pair_across_runs(tiny):
    from learner.eval.evaluate import episode_key, run_agent

    cfg, policy, tok = tiny
    cfg = load_config(None, [*SETS, "sim.max_steps=4", "rewards.vln.t0=4"])
    agent = PolicyAgent(policy, tok, greedy=False, seed=0)
    one = run_agent(agent, cfg, ("vln",), "val_unseen", 2, 2, progress=False, samples=2)["vln"]
    assert [(r["seed"], r["sample"]) for r in one] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert {r["family"] for r in one} == {"vln"}
    assert all({"scene_id", "success", "reward", "steps"} <= set(r) for r in one)
    assert {r["scene_id"] for r in one[:2]} == {one[0]["scene_id"]}  # a seed's samples: 1 scene
    # the same agent, after other episodes: the same rows (keyed draws, not a running stream)
    run_agent(agent, cfg, ("objectnav",), "val_unseen", 1, 2, progress=False)
    again = run_agent(agent, cfg, ("vln",), "val_unseen", 2, 2, progress=False, samples=2)
    assert again["vln"] == one
    assert episode_key("vln", 3, 1)[1:] == (3, 1)
    assert math.isfinite(sum(r["reward"] for r in one))

"""GRPO advantages, event-stratified sampling and the clipped surrogate, against hand values."""

import math

import numpy as np
import pytest
import torch

from learner.grpo.loss import group_advantages, grpo_loss, stratified_decisions
from tests.rollouts import rollouts, tiny_policy


def test_group_advantages_hand_computed():
    # group [1, 0, 0, 1]: mean 0.5, population std 0.5 -> A = +-0.5 / (0.5 + 1e-6)
    a = group_advantages(np.array([[1.0, 0.0, 0.0, 1.0], [2.0, 2.0, 2.0, 2.0]]))
    assert a[0] == pytest.approx([1.0, -1.0, -1.0, 1.0], abs=1e-5)
    assert a[0, 0] == pytest.approx(0.5 / (0.5 + 1e-6))
    assert np.all(a[1] == 0.0)  # no variance, no gradient
    # [0, 3]: mean 1.5, std 1.5 -> (-1, +1) up to the 1e-6
    assert group_advantages(np.array([[0.0, 3.0]]))[0] == pytest.approx([-1, 1], abs=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        group_advantages(np.array([[np.nan, 1.0]]))


def test_stratified_keeps_first_last_events_and_neighbours():
    rng = np.random.default_rng(0)
    events = np.zeros(40, dtype=np.uint8)
    events[[10, 25]] = 4  # two collisions
    kept, w = stratified_decisions(events, cap=12, rng=rng)
    assert len(kept) == 12 and list(kept) == sorted(set(kept))
    must = {0, 39, 9, 10, 11, 24, 25, 26}
    assert must <= set(kept.tolist())
    # the 4 remaining picks spread over the timeline, not bunched; each stands for 32 / 4
    rest = sorted(set(kept.tolist()) - must)
    assert len(rest) == 4 and np.diff(rest).min() >= 4
    assert all(w[list(kept).index(j)] == 1.0 for j in must)
    assert all(w[list(kept).index(j)] == pytest.approx(32 / 4) for j in rest)
    idx, w = stratified_decisions(events[:5], cap=12, rng=rng)
    assert list(idx) == [0, 1, 2, 3, 4] and list(w) == [1.0] * 5
    # too many events for the cap: first and last stay, events thinned, one slot for the rest
    busy = np.ones(30, dtype=np.uint8)
    kept, w = stratified_decisions(busy, cap=6, rng=rng)
    assert len(kept) == 6 and kept[0] == 0 and kept[-1] == 29
    assert w[0] == w[-1] == 1.0 and w[1:-1] == pytest.approx([28 / 4] * 4)
    with pytest.raises(ValueError, match="cap"):
        stratified_decisions(busy, cap=3, rng=rng)


@pytest.mark.parametrize(
    "hits",
    [[], [10, 25], [3, 4, 5, 6, 7, 8, 9, 12, 15, 18, 21], list(range(1, 29))],
    ids=["no-events", "two-events", "around-overflows", "all-events"],
)
def test_stratified_weights_are_unbiased_per_decision(hits):
    # Horvitz-Thompson: E[1{t kept} / P(t kept)] = 1 for every decision t, so the weighted
    # sum over kept decisions is unbiased for the sum over all of them. Monte Carlo over
    # 20000 draws; the per-decision mean has a standard error of sd / sqrt(20000).
    t, cap, n = 30, 8, 20_000
    events = np.zeros(t, dtype=np.uint8)
    events[hits] = 1
    rng = np.random.default_rng(1)
    total = np.zeros(t)
    sq = np.zeros(t)
    for _ in range(n):
        idx, w = stratified_decisions(events, cap, rng)
        assert len(idx) == cap and len(set(idx.tolist())) == cap
        total[idx] += w
        sq[idx] += w**2
    mean = total / n
    se = np.sqrt(np.maximum(sq / n - mean**2, 0) / n)
    assert (total > 0).all(), "every decision must have a non-zero chance to be kept"
    assert np.all(np.abs(mean - 1.0) <= 4 * se + 1e-9), (mean, se)
    # and the sum estimate of a per-decision quantity (here t itself) is unbiased
    f = np.arange(t, dtype=float)
    est = [
        float((f[i] * w).sum())
        for i, w in (stratified_decisions(events, cap, rng) for _ in range(4000))
    ]
    assert np.mean(est) == pytest.approx(f.sum(), abs=4 * np.std(est) / np.sqrt(4000))


def test_capped_subset_without_weights_is_biased_toward_long_episodes():
    # the paper's plain subset: an episode of T > cap decisions contributes cap / T of its
    # sum, which is what decision_weights=inverse_inclusion corrects (weights sum to T)
    rng = np.random.default_rng(0)
    for t in (9, 20, 60):
        idx, w = stratified_decisions(np.zeros(t, np.uint8), 8, rng)
        assert len(idx) == 8 and w.sum() == pytest.approx(t)


def test_grpo_loss_hand_computed():
    # two decisions, one token each emitted (mask), eps 0.2, beta 0.01
    old = torch.log(torch.tensor([[0.5], [0.5]]))
    new = torch.log(torch.tensor([[0.75], [0.25]])).requires_grad_()
    ref = torch.log(torch.tensor([[0.5], [0.5]]))
    adv = torch.tensor([1.0, 1.0])
    pad = torch.zeros(2, 4)
    loss, stats = grpo_loss(
        torch.cat([new, pad], 1),
        torch.cat([old, pad], 1),
        torch.cat([ref, pad], 1),
        adv,
        torch.tensor([[1.0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0]]),
    )
    # ratios 1.5 and 0.5; clipped to 1.2 and 0.8; with A = 1: min(1.5, 1.2) = 1.2,
    # min(0.5, 0.8) = 0.5 -> surrogate mean 0.85
    assert stats.surrogate == pytest.approx(0.85)
    # KL estimator exp(d) - d - 1 with d = ref - new: d1 = log(0.5/0.75), d2 = log(2)
    d1, d2 = math.log(0.5 / 0.75), math.log(2.0)
    kl = ((math.exp(d1) - d1 - 1) + (math.exp(d2) - d2 - 1)) / 2
    assert stats.kl == pytest.approx(kl)
    assert stats.loss == pytest.approx(-0.85 + 0.01 * kl)
    assert stats.clip_fraction == pytest.approx(1.0)
    loss.backward()
    # d loss / d new_lp by hand: loss = (1/2) sum_d (-s_d + beta kl_d) (2 credited tokens),
    # and d kl / d new = 1 - exp(ref - new) = 1 - p_ref / p_new.
    # Token 1 is clipped (s = 1.2 A, a constant): only the KL's, (1/2) 0.01 (1 - 0.5/0.75)
    #   = 0.01 / 6 = 0.0016667.
    # Token 2 is not (s = rho A, d s / d new = rho = 0.5): (1/2) (-0.5 + 0.01 (1 - 0.5/0.25))
    #   = (1/2) (-0.5 - 0.01) = -0.255.
    assert new.grad[:, 0].tolist() == pytest.approx([0.01 / 6, -0.255], rel=1e-5)


def test_unchanged_policy_has_ratio_one_and_zero_kl():
    lp = torch.log(torch.rand(6, 5)).requires_grad_()
    loss, stats = grpo_loss(lp, lp.detach(), lp.detach(), torch.randn(6), torch.ones(6, 5))
    assert stats.ratio_mean == pytest.approx(1.0) and stats.kl == pytest.approx(0.0)
    assert stats.clip_fraction == 0.0 and set(stats.by_group) == {"pointing", "L0", "L1", "L2"}


def test_behaviour_entropy_is_the_mean_negative_logprob_per_group():
    from types import SimpleNamespace

    from learner.grpo.trainer import behaviour_entropy

    a = SimpleNamespace(
        tokens=np.array([[1, 2, 3, 4, 5], [1, 2, 3, -1, -1]]),  # second decision: prefix L=1
        logprobs=np.array([[-1.0, -2.0, -0.5, -3.0, -4.0], [-3.0, -1.0, -1.5, 0.0, 0.0]]),
    )
    b = SimpleNamespace(tokens=np.array([[1, 2, 3, 4, 5]]), logprobs=np.full((1, 5), -0.2))
    out = behaviour_entropy([a, b])
    # by hand: 13 emitted tokens (5 + 3 + 5) summing to -(10.5 + 5.5 + 1.0) = -17.0
    assert out["entropy"] == pytest.approx(17.0 / 13)
    assert out["entropy/pointing"] == pytest.approx((1 + 2 + 3 + 1 + 0.4) / 6)
    assert out["entropy/L0"] == pytest.approx((0.5 + 1.5 + 0.2) / 3)
    assert out["entropy/L1"] == pytest.approx((3.0 + 0.2) / 2)  # the padded token is skipped
    assert out["entropy/L2"] == pytest.approx((4.0 + 0.2) / 2)


def test_trainer_scores_rollouts_at_the_servers_temperature():
    from learner.grpo.trainer import GRPOTrainer
    from rl_service.config import load_config
    from rl_service.policy import NavVLM, TorchPolicy
    from rl_service.tokens.vocab import Vocabulary

    cfg = load_config(None, ["learner.grpo.decisions_per_episode=3"])
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)

    def tiny():
        torch.manual_seed(0)
        model = NavVLM.from_preset("tiny", vocab.size).eval()
        with torch.no_grad():
            model.head.weight.mul_(20.0)  # peaked, as a trained policy: T matters
        return TorchPolicy(model, vocab, cfg.history)

    policy = tiny()
    results = rollouts(policy, 0.5)
    stats = GRPOTrainer(tiny(), tiny(), cfg.learner.grpo, temperature=0.5).update(results)
    assert stats["ratio_mean"] == pytest.approx(1.0, abs=1e-4) and stats["kl"] < 1e-6
    wrong = GRPOTrainer(tiny(), tiny(), cfg.learner.grpo, temperature=1.0).update(results)
    assert abs(wrong["ratio_mean"] - 1.0) > 1e-2  # scored at another temperature: not 1
    with pytest.raises(ValueError, match="inference.temperature"):
        GRPOTrainer(tiny(), tiny(), cfg.learner.grpo, temperature=0.0)


def test_gradient_noise_hand_computed():
    from learner.grpo.trainer import GradientNoise, noise_scale

    acc = GradientNoise()
    assert acc.result() == {}
    for g in ([1.0, 2.0], [3.0, 0.0], [2.0, 1.0]):
        acc.add(torch.tensor(g, dtype=torch.float64))
    # S = [6, 3], |S|^2 = 45, Q = 5 + 9 + 5 = 19; signal (45 - 19) / 6, noise (19 - 15) / 2:
    # the mean [2, 1] has |mean|^2 = 5 = signal + noise / n
    got = acc.result()
    assert got["grad_signal"] == pytest.approx(26 / 6)
    assert got["grad_noise"] == pytest.approx(2.0)
    assert got["grad_snr"] == pytest.approx(3 * (26 / 6) / 2.0)
    rows = [{"grad_signal": 1.0, "grad_noise": 4.0}, {"grad_signal": 3.0, "grad_noise": 8.0}, {}]
    got = noise_scale(rows)
    assert got["groups"] == pytest.approx(6.0 / 2.0)  # ratio of the means, not of rows
    assert got["iterations"] == 2 and got["signal_mean"] == 2.0 and got["noise_mean"] == 6.0
    assert noise_scale([{"grad_signal": -1.0, "grad_noise": 4.0}])["groups"] is None
    empty = noise_scale([{"kl": 0.1}])
    assert empty["iterations"] == 0 and empty["groups"] is None and empty["signal_mean"] is None


def test_trainer_measures_each_groups_gradient():
    import dataclasses

    from learner.grpo.trainer import GRPOTrainer
    from rl_service.config import load_config

    cfg = load_config(None, ["learner.grpo.decisions_per_episode=3"])
    same = rollouts(tiny_policy(cfg), 1.0, seeds=(0,))
    twins = same + [dataclasses.replace(r, seed=1, job_id="j1") for r in same]  # group again
    st = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo).update(twins)
    assert st["grad_noise"] == pytest.approx(0.0, abs=1e-6 * st["grad_signal"])  # no spread (fp32)
    assert st["grad_signal"] > 0 and st.get("grad_snr", float("inf")) > 1e6
    # each group's gradient alone: the signal of the pair is their dot product
    one = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo)
    other = rollouts(tiny_policy(cfg), 1.0, seeds=(0, 1))
    st = one.update(other)
    grads = []
    for seed in (0, 1):
        t = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo)
        t.opt.step = lambda: None  # keep the gradient, skip the step
        t.cfg = dataclasses.replace(cfg.learner.grpo, max_grad_norm=1e12)
        t.update([r for r in other if r.seed == seed])
        grads.append(torch.cat([p.grad.reshape(-1) for p in t.policy.model.parameters()]))
    # the update weights a group by its share of the batch's credited tokens: g_i = n c_i
    # with c_i = (its own token-mean gradient) x N_i / N, N_i its credited tokens
    from learner.grpo.loss import token_credit

    n_tok = [
        sum(int(token_credit(r.tokens, one.stop_tokens).sum()) for r in other if r.seed == s)
        for s in (0, 1)
    ]
    g = [2 * grads[k].double() * n_tok[k] / sum(n_tok) for k in (0, 1)]
    assert st["grad_signal"] == pytest.approx(float(g[0] @ g[1]), rel=1e-4)
    assert st["grad_noise"] == pytest.approx(float((g[0] - g[1]).square().sum()) / 2, rel=1e-4)
    alone = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo).update(same)
    assert "grad_signal" not in alone  # one group: no spread to measure


def test_learner_warns_when_rollouts_of_the_current_policy_score_another_ratio(capsys):
    from learner.grpo.process import _check_ratio

    _check_ratio({"ratio_mean": 1.01, "version_lag": 0.0}, 1, 3)
    _check_ratio({"ratio_mean": 1.4, "version_lag": 2.0}, 1, 3)  # stale rollouts may differ
    _check_ratio({"ratio_mean": 1.4, "version_lag": 0.0}, 2, 3)  # later epochs moved it
    assert capsys.readouterr().err == ""
    _check_ratio({"ratio_mean": 1.4, "version_lag": 0.0}, 1, 3)
    assert "iteration 3: mean importance ratio 1.400" in capsys.readouterr().err


def test_noise_scale_jackknife_hand_computed():
    from learner.grpo.trainer import noise_scale

    rows = [{"grad_signal": s, "grad_noise": 4.0} for s in (1.0, 2.0, 3.0)]
    got = noise_scale(rows)
    # the jackknife SE of a mean is the usual s / sqrt(n): s = 1 (sample sd of 1, 2, 3)
    assert got["signal_mean"] == 2.0 and got["signal_se"] == pytest.approx(1 / math.sqrt(3))
    assert got["noise_se"] == pytest.approx(0.0)
    # ratio 4 / 2; leave-one-out ratios 4 / 2.5, 4 / 2, 4 / 1.5 around their mean m:
    loo = np.array([4 / 2.5, 4 / 2.0, 4 / 1.5])
    se = math.sqrt(2 / 3 * float(((loo - loo.mean()) ** 2).sum()))
    assert got["groups"] == pytest.approx(2.0) and got["groups_se"] == pytest.approx(se)
    assert got["groups_low"] == pytest.approx(4.0 / (2.0 + 2 / math.sqrt(3)))
    # a signal not above 0: no noise scale, but a lower bound from signal + 2 SE
    flat = noise_scale([{"grad_signal": s, "grad_noise": 10.0} for s in (-1.0, 0.0, 1.0)])
    assert flat["groups"] is None
    assert flat["groups_low"] == pytest.approx(10.0 / (2 / math.sqrt(3)))


def test_loss_weights_decisions_and_token_groups_by_hand():
    # two decisions, all tokens credited, ratio 1 (new == old), no KL (ref == new), A = 1:
    # the surrogate of a token is 1, so L = -sum_d w_d sum_k c_k / normalizer
    lp = torch.log(torch.full((2, 5), 0.5)).requires_grad_()
    c = torch.tensor([1.0, 1.0, 2.0, 0.5, 0.0])  # pointing 1, L0 2, L1 0.5, L2 0
    loss, stats = grpo_loss(
        lp, lp.detach(), lp.detach(), torch.ones(2), torch.ones(2, 5),
        weights=torch.tensor([1.0, 3.0]), token_weights=c, normalizer=20.0,
    )  # fmt: skip
    # sum_k c_k = 4.5; (1 + 3) * 4.5 / 20 = 0.9
    assert float(loss.detach()) == pytest.approx(-0.9)
    loss.backward()
    # d(ratio)/d(lp) = 1 at ratio 1: the gradient of token (d, k) is -w_d c_k / 20
    assert lp.grad[1, 2] == pytest.approx(-3 * 2.0 / 20) and lp.grad[0, 4] == 0.0
    # the default normalizer is the weighted token count (here 4 x 5 = 20: the same loss)
    again, _ = grpo_loss(
        lp.detach(), lp.detach(), lp.detach(), torch.ones(2), torch.ones(2, 5),
        weights=torch.tensor([1.0, 3.0]), token_weights=c,
    )  # fmt: skip
    assert float(again) == pytest.approx(-0.9)
    assert stats.surrogate == pytest.approx(1.0) and stats.ratio_mean == pytest.approx(1.0)


def test_stop_decisions_rvq_tokens_get_no_gradient():
    from learner.grpo.loss import token_credit

    stop = (7, 70)  # the <apos_stop> and <opos_stop> ids
    tokens = np.array(
        [[7, 50, 100, 200, 300], [8, 70, 101, 201, 301], [9, 60, 102, 202, 302], [1, 2, 3, -1, -1]]
    )
    credit = token_credit(tokens, stop)
    assert credit.tolist() == [
        [True, True, False, False, False],  # apos says stop: its trajectory is ignored
        [True, True, False, False, False],  # opos says stop
        [True] * 5,
        [True, True, True, False, False],  # prefix L = 1: trailing slots not emitted
    ]
    assert token_credit(tokens, stop, stop_mask=False)[:3].all()
    lp = torch.log(torch.full((4, 5), 0.3)).requires_grad_()
    loss, _ = grpo_loss(
        lp, lp.detach() - 0.1, lp.detach(), torch.tensor([1.0, -2.0, 0.5, 1.0]),
        torch.from_numpy(credit),
    )  # fmt: skip
    loss.backward()
    assert torch.all(lp.grad[:2, 2:] == 0) and torch.all(lp.grad[2] != 0)
    assert torch.all(lp.grad[:2, :2] != 0)  # the stop itself is credited


def test_advantage_norm_and_placebo_permute_within_groups():
    import dataclasses
    from types import SimpleNamespace

    from learner.grpo.trainer import GRPOTrainer
    from rl_service.config import load_config

    cfg = load_config(None, [])
    groups = [
        [SimpleNamespace(reward=r) for r in (1.0, 0.0, 0.0, 1.0)],
        [SimpleNamespace(reward=r) for r in (0.2, 0.4, 0.9, 0.5)],
    ]
    t = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo)
    a = t.advantages(groups)
    assert a[0] == pytest.approx([1, -1, -1, 1], abs=1e-5)
    t.cfg = dataclasses.replace(cfg.learner.grpo, advantage_norm="none")
    assert t.advantages(groups)[1] == pytest.approx([-0.3, -0.1, 0.4, 0.0])
    t.cfg = dataclasses.replace(cfg.learner.grpo, placebo=True)
    seen = set()
    for _ in range(20):
        p = t.advantages(groups)
        for got, want in zip(p, a, strict=True):  # the same values, shuffled within the group
            assert sorted(got) == pytest.approx(sorted(want))
        seen.add(tuple(np.round(p[1], 6)))
    assert len(seen) > 5  # permuted at random, not one fixed pattern


def test_mean_statistics_are_normalised_by_the_kept_decisions_shares(monkeypatch):
    """With inverse-inclusion weights the kept decisions' shares sum to ~1, not 1, when
    decisions carry different numbers of credited tokens (stops): a policy that did not
    change still reports a mean ratio of 1 and no clipping (it read 0.926 before)."""
    from learner.grpo.trainer import GRPOTrainer
    from rl_service.config import load_config
    from rl_service.policy import NavVLM, TorchPolicy
    from rl_service.tokens.vocab import Vocabulary

    cfg = load_config(None, ["learner.grpo.decisions_per_episode=4"])
    vocab = Vocabulary.from_config(cfg.tokens)

    def tiny():
        torch.manual_seed(0)
        return TorchPolicy(NavVLM.from_preset("tiny", vocab.size).eval(), vocab, cfg.history)

    results = rollouts(tiny(), 1.0, seeds=(0, 1, 2), t=10)  # 10 steps, 4 kept: weights > 1
    import learner.grpo.trainer as trainer_mod

    credit_of = trainer_mod.token_credit

    def uneven(tokens, stop_tokens, stop_mask):  # as if decisions 1, 4, 5 were stops
        credit = credit_of(tokens, stop_tokens, stop_mask).copy()
        credit[[1, 4, 5], 2:] = 0
        return credit

    monkeypatch.setattr(trainer_mod, "token_credit", uneven)
    stats = GRPOTrainer(tiny(), tiny(), cfg.learner.grpo).update(results)
    assert stats["ratio_mean"] == pytest.approx(1.0, abs=1e-5)
    assert stats["clip_fraction"] == pytest.approx(0.0, abs=1e-9)
    assert "share" not in stats

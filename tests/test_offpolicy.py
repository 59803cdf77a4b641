"""Off-policy-corrected GRPO losses against hand values, and their reduction at eta = 0.

Every hand case below uses the same three stale tokens (cap C = 2, eps = 0.2, beta = 0, one
token each counted in the token mean, so the loss is minus the surrogate sum over 3):

    token  decision  A    pi_behaviour  pi_prox  pi_theta   rho_b = prox/behav  r = theta/prox
    t1     0         +1   0.4           0.5      0.5        1.25                1.0
    t2     0         +1   0.2           0.6      0.54       3.0 (> C)           0.9
    t3     1         -1   0.5           0.5      0.7        1.0                 1.4

d/d(log pi_theta) of ``w min(r A, clip(r) A)`` is ``w r A`` where the unclipped term is the
min, 0 where the clipped one is (``dr / dlog pi = r``).

Its data-parallel test runs the rank program ``python -m tests.offpolicy_ranks DIR --nproc 2``.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from learner.grpo.loss import behaviour_weights, grpo_loss
from rl_service.config.learner import resolve_off_policy
from tests.offpolicy_ranks import config, rank_run, rollouts, stale, tiny_policy

ROOT = Path(__file__).resolve().parents[1]


def _case(variant: str):
    """Loss, stats and the gradient w.r.t. the new log-probs of the three tokens above."""
    p = torch.tensor
    mask = p([[1.0, 1, 0, 0, 0], [1.0, 0, 0, 0, 0]])  # t1, t2 in decision 0; t3 in decision 1
    behav = torch.log(p([[0.4, 0.2, 1, 1, 1], [0.5, 1, 1, 1, 1]], dtype=torch.float64))
    prox = torch.log(p([[0.5, 0.6, 1, 1, 1], [0.5, 1, 1, 1, 1]], dtype=torch.float64))
    new = torch.log(p([[0.5, 0.54, 1, 1, 1], [0.7, 1, 1, 1, 1]], dtype=torch.float64))
    new.requires_grad_()
    loss, st = grpo_loss(
        new, behav, new.detach(), p([1.0, -1.0]), mask, 0.2, 0.0,
        prox_lp=prox, off_policy=variant, behaviour_cap=2.0,
    )  # fmt: skip
    loss.backward()
    grad = new.grad
    return float(loss.detach()), st, [float(grad[0, 0]), float(grad[0, 1]), float(grad[1, 0])]


def test_decoupled_hand_computed():
    # decoupled (AReaL): w = rho_b, 0 above the cap; clip of r around 1 +- 0.2
    #   t1: w 1.25, r 1   : min(1, 1) = 1       -> 1.25 x 1 = 1.25;   grad w r A = 1.25
    #   t2: w 0 (3 > 2)   : left out            -> 0;                 grad 0
    #   t3: w 1, r 1.4, A -1: min(-1.4, -1.2) = -1.4 (unclipped) -> -1.4; grad r A = -1.4
    # loss = -(1.25 + 0 - 1.4) / 3 = 0.05; d loss / d new = -(1.25, 0, -1.4) / 3
    loss, st, grad = _case("decoupled")
    assert loss == pytest.approx(0.05)
    assert grad == pytest.approx([-1.25 / 3, 0.0, 1.4 / 3])
    assert st.surrogate == pytest.approx(-0.15 / 3)
    assert st.ratio_mean == pytest.approx((1.0 + 0.9 + 1.4) / 3)  # of r
    assert st.clip_fraction == pytest.approx(1 / 3)  # t3 only: |1.4 - 1| > 0.2
    # weights applied (1.25, 0, 1) -> mean 0.75; largest before the cap 3; 1 of 3 capped
    assert st.behaviour_weight_mean == pytest.approx(0.75)
    assert st.behaviour_weight_max == pytest.approx(3.0)
    assert st.behaviour_capped_fraction == pytest.approx(1 / 3)


def test_truncated_is_hand_computed():
    # truncated_is (verl TIS): w = min(rho_b, 2); the same clip of r
    #   t1: 1.25 x 1 = 1.25, grad 1.25;  t2: w 2, r 0.9 unclipped: 2 x 0.9 = 1.8, grad 1.8
    #   t3: -1.4, grad -1.4
    # loss = -(1.25 + 1.8 - 1.4) / 3 = -0.55
    loss, st, grad = _case("truncated_is")
    assert loss == pytest.approx(-0.55)
    assert grad == pytest.approx([-1.25 / 3, -1.8 / 3, 1.4 / 3])
    assert st.behaviour_weight_mean == pytest.approx((1.25 + 2.0 + 1.0) / 3)
    assert st.behaviour_weight_max == pytest.approx(3.0)
    assert st.behaviour_capped_fraction == pytest.approx(1 / 3)


def test_none_on_stale_tokens_clips_around_the_behaviour_policy():
    # none (today): rho = theta / behaviour = 1.25, 2.7, 1.4
    #   t1, t2 (A +1): clipped to 1.2 each, no gradient; t3 (A -1): min(-1.4, -1.2) = -1.4
    # loss = -(1.2 + 1.2 - 1.4) / 3 = -1/3; grad (0, 0, 1.4 / 3): the stale positive tokens
    # give no gradient at all, which is why a stale batch needs the proximal clip
    loss, st, grad = _case("none")
    assert loss == pytest.approx(-1 / 3)
    assert grad == pytest.approx([0.0, 0.0, 1.4 / 3])
    assert st.clip_fraction == pytest.approx(1.0)
    assert (st.behaviour_weight_mean, st.behaviour_weight_max) == (1.0, 1.0)
    assert st.behaviour_capped_fraction == 0.0


def test_the_weight_at_the_cap():
    prox = torch.log(torch.tensor([[1.5, 5.0, 0.5, 1, 1]]))
    old = torch.zeros(1, 5)
    w, rho, capped = behaviour_weights(prox, old, "decoupled", 2.0)
    assert torch.allclose(rho[0, :3], torch.tensor([1.5, 5.0, 0.5]))
    assert capped[0].tolist() == [False, True, False, False, False]
    assert torch.allclose(w[0, :3], torch.tensor([1.5, 0.0, 0.5]))  # dropped above the cap
    w, _, _ = behaviour_weights(prox, old, "truncated_is", 2.0)
    assert torch.allclose(w[0, :3], torch.tensor([1.5, 2.0, 0.5]))  # truncated at the cap
    assert not w.requires_grad
    with pytest.raises(ValueError, match="behaviour_cap"):
        behaviour_weights(prox, old, "decoupled", 1.0)
    with pytest.raises(ValueError, match="off_policy"):
        behaviour_weights(prox, old, "none", 2.0)
    with pytest.raises(ValueError, match="prox_lp"):
        grpo_loss(old, old, old, torch.ones(1), torch.ones(1, 5), off_policy="decoupled")


@pytest.mark.parametrize("variant", ["decoupled", "truncated_is"])
def test_with_fresh_rollouts_every_variant_is_todays_loss_exactly(variant: str):
    # eta = 0: the behaviour policy is the proximal one (old_lp == prox_lp). Exact by
    # construction, so torch.equal: rho_b = exp(prox - old) = exp(0) = 1.0 exactly (<= C, so
    # neither dropped nor truncated), r = exp(new - prox) is rho = exp(new - old) on the same
    # bits, and w_b x s = 1.0 x s = s; backward multiplies the surrogate's gradient by 1.0.
    # new != old (a second epoch, the KL on, decision and token weights, masked tokens), so
    # clipped and unclipped tokens both occur.
    g = torch.Generator().manual_seed(0)
    n = 7
    old = torch.log(torch.rand(n, 5, generator=g))
    ref = torch.log(torch.rand(n, 5, generator=g))
    base = old + 0.4 * torch.randn(n, 5, generator=g)
    adv = torch.randn(n, generator=g)
    mask = (torch.rand(n, 5, generator=g) > 0.2).float()
    kw = dict(
        clip_eps=0.2, kl_beta=0.01, weights=torch.rand(n, generator=g) * 3,
        token_weights=torch.tensor([1.0, 1.0, 0.5, 2.0, 1.0]), normalizer=40.0,
    )  # fmt: skip
    out = {}
    for v in ("none", variant):
        new = base.clone().requires_grad_()
        loss, st = grpo_loss(new, old, ref, adv, mask, prox_lp=old.clone(), off_policy=v, **kw)
        loss.backward()
        out[v] = (loss.detach(), new.grad, st)
    (l0, g0, s0), (l1, g1, s1) = out["none"], out[variant]
    assert torch.equal(l0, l1) and torch.equal(g0, g1)
    assert (s0.surrogate, s0.kl, s0.clip_fraction, s0.ratio_mean, s0.by_group) == (
        s1.surrogate, s1.kl, s1.clip_fraction, s1.ratio_mean, s1.by_group,
    )  # fmt: skip
    assert 0 < s0.clip_fraction < 1  # both branches of the min were exercised
    assert s1.behaviour_weight_mean == 1.0 and s1.behaviour_capped_fraction == 0.0


def test_auto_resolves_by_the_staleness():
    assert resolve_off_policy("auto", 0) == "none"
    assert resolve_off_policy("auto", 1) == "decoupled"
    assert resolve_off_policy("auto", 4) == "decoupled"
    assert resolve_off_policy("truncated_is", 0) == "truncated_is"
    assert resolve_off_policy("none", 2) == "none"
    with pytest.raises(ValueError, match="off_policy"):
        resolve_off_policy("ppo", 1)
    with pytest.raises(ValueError, match="max_staleness"):
        resolve_off_policy("auto", -1)


def test_config_keys_are_validated_and_named():
    from rl_service.config import ConfigError, load_config

    cfg = load_config(None, ["learner.max_staleness=2", "learner.grpo.off_policy=truncated_is"])
    assert cfg.learner.max_staleness == 2 and cfg.learner.grpo.off_policy == "truncated_is"
    default = load_config(None, [])
    assert (default.learner.max_staleness, default.learner.grpo.off_policy) == (0, "auto")
    assert default.learner.grpo.behaviour_cap == 2.0
    for bad, key in (
        ("learner.max_staleness=-1", "learner.max_staleness"),
        ("learner.grpo.off_policy=ppo", "learner.grpo.off_policy"),
        ("learner.grpo.behaviour_cap=1.0", "learner.grpo.behaviour_cap"),
    ):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config(None, [bad])


# --- the trainer ------------------------------------------------------------------------


def _grads(trainer, results):
    """The update's statistics and its (clipped-norm-free) gradient, without the step."""
    trainer.opt.step = lambda: None
    trainer.cfg = dataclasses.replace(trainer.cfg, max_grad_norm=1e12)
    stats = trainer.update(results)
    grad = torch.cat([p.grad.reshape(-1) for p in trainer.policy.model.parameters()])
    return stats, grad


def test_trainer_with_none_scores_no_proximal_policy():
    from learner.grpo.trainer import GRPOTrainer

    cfg = config()
    trainer = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo)
    assert trainer.off_policy == "none"

    def fail(*_):
        raise AssertionError("off_policy none must not score the proximal policy")

    trainer._proximal = fail
    stats = trainer.update(rollouts(tiny_policy(cfg)))
    assert "loss" in stats and not any(k.startswith("behaviour_") for k in stats)


def test_trainer_decoupled_on_fresh_rollouts_matches_none():
    # the rollouts are the policy's own: the proximal log-probs (the learner's eval-mode
    # scoring) equal the rollout's up to float32 rounding of two forward passes (~1e-6
    # relative), so w_b = 1 and r = rho to that precision: the same gradient to 1e-4
    from learner.grpo.trainer import GRPOTrainer

    cfg = config()
    results = rollouts(tiny_policy(cfg))
    none, g_none = _grads(
        GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo), results
    )
    dec = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), cfg.learner.grpo, max_staleness=1)
    assert dec.off_policy == "decoupled"
    st, g_dec = _grads(dec, results)
    assert torch.allclose(g_dec, g_none, rtol=1e-4, atol=1e-7)
    assert st["loss"] == pytest.approx(none["loss"], rel=1e-4, abs=1e-7)
    assert st["behaviour_weight_mean"] == pytest.approx(1.0, abs=1e-4)
    assert st["behaviour_weight_max"] == pytest.approx(1.0, abs=1e-4)
    assert st["behaviour_capped_fraction"] == 0.0


@pytest.mark.parametrize("variant", ["decoupled", "truncated_is"])
def test_trainer_weights_stale_tokens(variant: str):
    # column 0 of every decision sampled by a policy 3x less likely there: rho_b = 3 > C = 2
    from learner.grpo.loss import token_credit
    from learner.grpo.trainer import GRPOTrainer

    cfg = config()
    g = dataclasses.replace(cfg.learner.grpo, off_policy=variant)
    trainer = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), g, max_staleness=1)
    results = stale(rollouts(tiny_policy(cfg)))
    st = trainer.update(results)
    # the capped share is column 0's share of the credited tokens (every decision is kept:
    # T = 3 = decisions_per_episode, so the weights are 1)
    credit = np.concatenate([token_credit(r.tokens, trainer.stop_tokens) for r in results])
    share0 = credit[:, 0].sum() / credit.sum()
    assert st["behaviour_capped_fraction"] == pytest.approx(share0, rel=1e-6)
    assert st["behaviour_weight_max"] == pytest.approx(3.0, rel=1e-4)
    w0 = 0.0 if variant == "decoupled" else 2.0  # dropped, or truncated to C
    assert st["behaviour_weight_mean"] == pytest.approx(w0 * share0 + (1 - share0), abs=1e-4)


# --- data-parallel ranks ------------------------------------------------------------------


def test_two_ranks_compute_their_own_proximal_policy(tmp_path: Path):
    # each rank scores its own groups under the proximal policy; the summed gradient and the
    # behaviour statistics are those of one rank (float32 sums in another order: the
    # tolerances of tests/test_ddp.py)
    from learner.distributed import Ranks

    rank_run(Ranks(), tmp_path)
    cmd = [sys.executable, "-m", "tests.offpolicy_ranks", str(tmp_path), "--nproc", "2"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    one, two = (json.loads((tmp_path / f"stats{n}.json").read_text()) for n in (1, 2))
    for k in ("loss", "behaviour_weight_mean", "behaviour_capped_fraction", "ratio_mean"):
        assert two[k] == pytest.approx(one[k], rel=1e-5, abs=1e-7), k
    assert two["behaviour_weight_max"] == pytest.approx(one["behaviour_weight_max"], rel=1e-6)
    assert one["behaviour_capped_fraction"] > 0
    g1, g2 = (torch.from_numpy(np.load(tmp_path / f"grad{n}.npy")) for n in (1, 2))
    torch.testing.assert_close(g2, g1, rtol=1e-4, atol=1e-7)


def test_two_ranks_at_staleness_one_stay_bit_identical_and_train(tmp_path: Path):
    # issue 26: data-parallel ranks at eta = 1 (decoupled): 4 updates, each on rollouts the
    # weights one version older sampled; the ranks apply one all-reduced step, so their
    # weights are bit-identical after every update (exact by construction, not a tolerance)
    steps = 4
    cmd = [sys.executable, "-m", "tests.offpolicy_ranks", str(tmp_path), "--nproc", "2",
           "--train", str(steps)]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    d0, d1 = (json.loads((tmp_path / f"digests_rank{r}.json").read_text()) for r in (0, 1))
    assert len(d0) == steps + 1 and d0 == d1  # the start and every update, on both ranks
    assert len(set(d0)) == steps + 1  # every update moved the weights
    stats = json.loads((tmp_path / "train_stats.json").read_text())
    assert not any(s.get("update_skipped") for s in stats)
    assert all(np.isfinite(s["loss"]) for s in stats)
    # the first batch is on-policy (behaviour = proximal: weight 1); from the second on the
    # behaviour policy is one update old, and the decoupled weight pi_prox / pi_behav moves
    assert stats[0]["behaviour_weight_mean"] == pytest.approx(1.0, abs=1e-5)
    assert all(abs(s["behaviour_weight_max"] - 1.0) > 1e-4 for s in stats[1:])

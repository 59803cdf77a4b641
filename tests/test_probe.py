"""``navrl probe-grad``: the GRPO gradient's signal and noise on fixed seeds, in one process."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from learner.grpo.pool import PoolEntry, save_pool
from rl_service.app.cli.main import main
from rl_service.config import load_config
from rl_service.policy import NavVLM, TorchPolicy, save_policy
from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary

SETS = [
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "sim.max_steps=4",
    "rewards.vln.t0=4",
    "learner.grpo.group_size=2",
    "learner.grpo.batch_seeds=2",
    "learner.grpo.decisions_per_episode=4",
]


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("probe")
    cfg = load_config(None, SETS)
    tok = RVQTokenizer.fit(synthetic_chunks(500), codebook_size=16, iters=2, refine_rounds=0)
    tok.save(d / "rvq.safetensors")
    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    policy = TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)
    save_policy(policy, d / "sft.safetensors", tok.codebook_hash)
    scenes = ["apartment-train-0000", "house-train-0000", "commercial-train-0000"]
    entries = [
        PoolEntry("objectnav", s, hashlib.sha256(s.encode()).hexdigest()[:16], 7 + i, won, 2)
        for i, (s, won) in enumerate(zip(scenes, (1, 1, 0), strict=True))
    ]  # two mixed entries, one never-solved
    save_pool(entries, d / "pool.json")
    other = RVQTokenizer.fit(synthetic_chunks(500, seed=1), codebook_size=16, iters=2)
    other.save(d / "other.safetensors")
    return d


def _args(d, *extra):
    argv = [
        "probe-grad",
        "--checkpoint",
        str(d / "sft.safetensors"),
        "--pool",
        str(d / "pool.json"),
    ]
    for s in SETS:
        argv += ["--set", s]
    return argv + list(extra)


def test_probe_measures_each_iteration_without_changing_the_policy(assets, tmp_path, capsys):
    out = tmp_path / "probe.json"
    argv = _args(assets, "--tokenizer", str(assets / "rvq.safetensors"), "--iterations", "2")
    assert main([*argv, "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == report["summary"]
    # fresh seeds: each iteration draws the 2 mixed entries without replacement (all of them)
    assert [sorted(s["seed"] for s in draw) for draw in report["seeds"]] == [[7, 8], [7, 8]]
    rows = report["rows"]
    assert [r["iteration"] for r in rows] == [1, 2]
    for r in rows:
        assert r["kl"] == pytest.approx(0.0, abs=1e-9)  # lr 0: still the reference policy
        assert r["ratio_mean"] == pytest.approx(1.0, abs=1e-4)
        assert r["grad_noise"] > 0 and "grad_signal" in r and r["decisions"] >= 4  # 2 x 2 eps
    summary = report["summary"]
    assert summary["iterations"] == 2 and summary["batch_seeds"] == 2 and summary["lr"] == 0.0
    mean = sum(r["grad_signal"] for r in rows) / 2
    assert summary["signal_mean"] == pytest.approx(mean)


def test_probe_refuses_an_unknown_bin_and_another_tokenizer(assets, capsys):
    tok = ["--tokenizer", str(assets / "rvq.safetensors"), "--iterations", "1"]
    assert main(_args(assets, *tok, "--bins", "mixed,sometimes")) == 2
    assert "unknown bins ['sometimes']" in capsys.readouterr().err
    other = ["--tokenizer", str(assets / "other.safetensors"), "--iterations", "1"]
    assert main(_args(assets, *other)) == 2
    assert "other.safetensors" in capsys.readouterr().err


def test_probe_scores_loss_variants_on_the_same_rollouts(assets, tmp_path):
    out = tmp_path / "probe.json"
    argv = _args(assets, "--tokenizer", str(assets / "rvq.safetensors"), "--iterations", "2")
    argv += ["--variant", "l0 learner.grpo.token_weights=[0,1,0,0]", "--out", str(out)]
    argv += ["--variant", "paper learner.grpo.stop_mask=false learner.grpo.decision_weights=none"]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    v = report["variants"]
    assert set(v) == {"base", "l0", "paper"} and v["base"]["rows"] == report["rows"]
    for name in ("l0", "paper"):  # the same rollouts: the same rewards, another gradient
        for a, b in zip(v[name]["rows"], v["base"]["rows"], strict=True):
            assert a["reward_mean"] == b["reward_mean"] and a["decisions"] == b["decisions"]
    assert v["l0"]["rows"][0]["grad_noise"] != v["base"]["rows"][0]["grad_noise"]
    assert v["l0"]["summary"]["iterations"] == 2


def test_probe_refuses_variants_when_training(assets, capsys):
    argv = _args(assets, "--tokenizer", str(assets / "rvq.safetensors"), "--iterations", "1")
    assert (
        main([*argv, "--lr", "1e-3", "--variant", "l0 learner.grpo.token_weights=[0,1,0,0]"]) == 2
    )
    assert "lr 0" in capsys.readouterr().err


def test_probe_reports_the_cross_iteration_signal_beside_the_in_iteration_one(assets, tmp_path):
    out = tmp_path / "probe.json"
    argv = _args(assets, "--tokenizer", str(assets / "rvq.safetensors"), "--iterations", "3")
    assert main([*argv, "--bins", "mixed,never", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    gram, rows = np.array(report["gram"]), report["rows"]
    assert gram.shape == (3, 3) and np.allclose(gram, gram.T)
    # |m_t|^2 of an update of n groups is signal + noise / n (the update's gradient is the
    # mean of its groups' estimates): the kept gradient is the measured one
    for t, r in enumerate(rows):
        n = r["grad_groups"]
        assert gram[t, t] == pytest.approx(r["grad_signal"] + r["grad_noise"] / n, rel=1e-3)
    cross = report["summary"]["cross_iteration"]
    off = gram[~np.eye(3, dtype=bool)]
    assert cross["iterations"] == 3 and cross["signal_mean"] == pytest.approx(off.mean())
    assert cross["signal_se"] is not None and cross["noise_mean"] == pytest.approx(
        report["summary"]["noise_mean"]
    )
    assert cross["in_minus_cross"] == pytest.approx(
        report["summary"]["signal_mean"] - cross["signal_mean"]
    )
    assert report["variants"]["base"]["gram"] == report["gram"]

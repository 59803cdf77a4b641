"""SFT on a tiny model: the no-pointing ablation labels, the stop prior, DAgger rounds and
a killed run's resume (the evaluation harness on the same model: tests/test_eval_harness.py)."""

import json

import numpy as np
import pytest
import torch

from learner.sft.data import ExpertDataset
from learner.sft.train import decision_tokens, shift_stop_logit, stop_logit_shift, train_sft
from rl_service.config import load_config
from rl_service.policy import load_policy
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Decision, Vocabulary
from tests.sft_tiny import OVERRIDES, SETS


def test_decision_tokens_and_the_no_pointing_ablation():
    vocab = Vocabulary()
    apos, opos = np.array([5, 64, 9]), np.array([12, 66, 3])
    stop = np.array([0, 0, 1])
    codes = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    full = decision_tokens(vocab, apos, opos, stop, codes)
    assert vocab.decode_decision(full[0]).apos == 5 and vocab.decode_decision(full[0]).opos == 12
    assert vocab.decode_decision(full[2]).apos == vocab.reserved("stop")  # a stop is <apos_stop>
    ablated = decision_tokens(vocab, apos, opos, stop, codes, pointing=False)
    decoded = [vocab.decode_decision(t) for t in ablated]
    assert [d.apos for d in decoded] == [vocab.reserved("turn")] * 2 + [vocab.reserved("stop")]
    assert {d.opos for d in decoded} == {vocab.reserved("nv")}
    assert decoded[1].codes == (4, 5, 6)


def test_sft_lowers_the_loss_and_writes_a_loadable_checkpoint(tiny):
    cfg, ds, tok, out = tiny
    codes = tok.encode(ds.z.astype(np.float64))
    targets = torch.from_numpy(
        decision_tokens(Vocabulary.from_config(cfg.tokens), ds.apos, ds.opos, ds.stop, codes)
    )
    # a fixed small batch, so the loss of the same samples can be compared before and after
    idx = np.flatnonzero(ds.keep)[:8]
    weights = np.zeros(len(ds.z))
    weights[idx] = 1.0 / len(idx)
    quick = load_config(None, [*SETS, "learner.sft.max_steps=1"])
    policy, _ = train_sft(quick, ds, tok, out / "p0.safetensors", weights=weights, progress=False)
    from learner.sft.train import _batch_inputs

    def loss_of(p):
        with torch.no_grad():
            inputs = _batch_inputs(p, ds, idx)
            return float(-p.logprobs(p.context(inputs), targets[idx]).sum(1).mean())

    before = loss_of(policy)
    cfg40 = load_config(None, [*SETS, "learner.sft.max_steps=40"])
    policy, result = train_sft(
        cfg40, ds, tok, out / "p.safetensors", init=policy, weights=weights, progress=False
    )
    assert result.steps == 40
    assert loss_of(policy) < 0.7 * before
    loaded = load_policy(result.checkpoint)
    assert loaded.meta["rvq_codebook_hash"] == tok.codebook_hash
    assert loaded.meta["pointing"] is True and loaded.meta["sft_steps"] == 40


def test_stop_logit_shift_by_hand():
    # logit(0.04) - logit(0.02) = log(0.04/0.96) - log(0.02/0.98) = -3.178054 + 3.891820
    assert stop_logit_shift(0.04, 0.02) == pytest.approx(0.713766, abs=1e-6)
    assert stop_logit_shift(0.02, 0.02) == 0.0
    assert stop_logit_shift(0.05, 0.0) == 0.0  # nothing trained on stops: nothing to shift


def test_sft_saves_the_natural_stop_prior(tiny):
    cfg, ds, tok, out = tiny
    one = load_config(None, [*SETS, "learner.sft.max_steps=1", "learner.sft.stop_cap=0.02"])
    policy, result = train_sft(one, ds, tok, out / "stop.safetensors", progress=False)
    prior = load_policy(result.checkpoint).meta["stop_prior"]
    # the tiny data ends an episode every ~10 decisions: far above the 2% cap
    assert prior["trained"] == pytest.approx(0.02)
    assert prior["natural"] > 0.05
    assert prior["logit_shift"] == pytest.approx(
        stop_logit_shift(prior["natural"], prior["trained"])
    )
    assert result.stop_shift == pytest.approx(prior["logit_shift"])
    capped = load_config(None, [*SETS, "learner.sft.max_steps=1", "learner.sft.stop_prior=capped"])
    _, kept = train_sft(capped, ds, tok, out / "capped.safetensors", progress=False)
    assert kept.stop_shift == 0.0
    # the shift multiplies the odds of <apos_stop> against any other apos token by exp(shift)
    from learner.sft.train import _batch_inputs

    vocab = policy.vocab
    i = int(np.flatnonzero(ds.keep)[0])
    inputs = _batch_inputs(policy, ds, np.array([i, i]))
    rows = np.zeros((2, 5), dtype=np.int64)
    rows[0] = vocab.encode_decision(Decision(vocab.reserved("stop"), 3, (1, 2, 3)))
    rows[1] = vocab.encode_decision(Decision(5, 3, (1, 2, 3)))

    def log_odds() -> float:
        with torch.no_grad():
            lp = policy.logprobs(policy.context(inputs), torch.from_numpy(rows))
        return float(lp[0, 0] - lp[1, 0])

    before = log_odds()
    shift_stop_logit(policy, 1.5)
    assert log_odds() - before == pytest.approx(1.5, abs=1e-4)


def test_stop_prior_cli_rewrites_a_checkpoint_once(tiny, tmp_path):
    from rl_service.app.cli.main import main

    cfg, ds, tok, out = tiny
    capped = load_config(None, [*SETS, "learner.sft.max_steps=1", "learner.sft.stop_prior=capped"])
    _, result = train_sft(capped, ds, tok, tmp_path / "c.safetensors", progress=False)
    tok.save(tmp_path / "rvq.safetensors")
    data = ds.shards[0].parent
    vocab = Vocabulary.from_config(cfg.tokens)
    stop = vocab.token("apos", 65)  # <apos_stop> of the 8 x 8 grid: cells 0..63, turn, stop
    assert vocab.reserved("stop") == 65

    def run(src, dst) -> float:
        args = ["stop-prior", "--checkpoint", str(src), "--data", str(data)]
        args += ["--tokenizer", str(tmp_path / "rvq.safetensors"), "--out", str(dst)]
        assert main([*args, *OVERRIDES]) == 0
        return float(load_policy(dst).model.head.bias[stop])

    base = float(load_policy(result.checkpoint).model.head.bias[stop])
    once = run(result.checkpoint, tmp_path / "n1.safetensors")
    twice = run(tmp_path / "n1.safetensors", tmp_path / "n2.safetensors")
    prior = load_policy(tmp_path / "n2.safetensors").meta["stop_prior"]
    assert once - base == pytest.approx(prior["logit_shift"], abs=1e-5)
    assert prior["logit_shift"] > 0.5 and twice == pytest.approx(once, abs=1e-6)
    other = RVQTokenizer.fit(ds.z.astype(np.float64), codebook_size=16, iters=1, refine_rounds=0)
    other.save(tmp_path / "rvq.safetensors")
    args = ["stop-prior", "--checkpoint", str(result.checkpoint), "--data", str(data)]
    args += ["--tokenizer", str(tmp_path / "rvq.safetensors"), "--out", str(tmp_path / "x")]
    assert main([*args, *OVERRIDES]) != 0  # another codebook: refused


def test_run_sft_with_a_dagger_round(tiny, tmp_path):
    import shutil

    from learner.sft.dagger import run_sft

    cfg, ds, tok, _ = tiny
    data = tmp_path / "data"
    shutil.copytree(ds.shards[0].parent, data)  # DAgger appends shards: work on a copy
    tok.save(tmp_path / "rvq.safetensors")
    sets = ["learner.sft.max_steps=2", "learner.sft.dagger_rounds=1"]
    dagger = load_config(None, [*SETS, *sets, "learner.sft.dagger_episodes=1"])
    out = run_sft(dagger, data, tmp_path / "rvq.safetensors", tmp_path / "p.safetensors", False)
    first, second = out["rounds"]
    assert (first["round"], second["round"]) == (0, 1)
    assert second["samples"] > first["samples"]  # the policy's labelled states were added
    assert (tmp_path / "p_r0.safetensors").is_file() and out["checkpoint"].endswith("p.safetensors")
    prior = load_policy(out["checkpoint"]).meta["stop_prior"]
    assert second["stop_logit_shift"] == pytest.approx(prior["logit_shift"])


def test_dagger_rounds_from_a_checkpoint(tiny, one_step, tmp_path):
    import shutil

    from learner.sft.dagger import run_sft
    from rl_service.app.cli.main import main

    cfg, ds, tok, _ = tiny
    data = tmp_path / "data"
    shutil.copytree(ds.shards[0].parent, data)
    tok.save(tmp_path / "rvq.safetensors")
    rvq, out = tmp_path / "rvq.safetensors", tmp_path / "d.safetensors"
    with pytest.raises(ValueError, match="dagger_rounds"):  # nothing to do from a checkpoint
        run_sft(load_config(None, SETS), data, rvq, out, False, init=one_step)
    sets = [*SETS, "learner.sft.max_steps=3", "learner.sft.dagger_rounds=1"]
    sets += ["learner.sft.dagger_episodes=1", "learner.sft.dagger_greedy=false"]
    summary = run_sft(load_config(None, sets), data, rvq, out, False, init=one_step)
    first, second = summary["rounds"]
    assert first["steps"] == 1 and first["seconds"] == 0.0  # the checkpoint's, not retrained
    assert second["steps"] == 3 and second["samples"] > first["samples"]
    assert not (tmp_path / "d_r0.safetensors").exists()
    start, after = load_policy(one_step).model, load_policy(out).model
    moved = [
        not torch.equal(a, b) for a, b in zip(start.parameters(), after.parameters(), strict=True)
    ]
    assert any(moved)
    # the CLI spelling; another tokenizer's checkpoint is refused before anything runs
    other = RVQTokenizer.fit(ds.z.astype(np.float64), codebook_size=16, iters=1, seed=5)
    other.save(tmp_path / "other.safetensors")
    args = ["sft", "--data", str(data), "--tokenizer", str(tmp_path / "other.safetensors")]
    args += ["--out", str(tmp_path / "e"), "--init", str(one_step)]
    assert main([*args, *OVERRIDES, "--set", "learner.sft.dagger_rounds=1"]) != 0


def test_collect_cli_with_a_policy_acting_in_worker_processes(tiny, one_step, tmp_path):
    from rl_service.app.cli.main import main

    _, _, tok, _ = tiny
    tok.save(tmp_path / "rvq.safetensors")
    base = ["collect", "--out", str(tmp_path / "d"), "--episodes", "1", *OVERRIDES]
    assert main([*base, "--policy", str(one_step)]) == 2  # no tokenizer: refused
    rvq = ["--tokenizer", str(tmp_path / "rvq.safetensors")]
    dagger = ["--policy", str(one_step), *rvq, "--tasks", "vln,tracking", "--workers", "2"]
    assert main([*base, *dagger]) == 0
    ds = ExpertDataset.load(tmp_path / "d")
    assert sorted(e["task"] for e in ds.episodes) == ["tracking", "vln"]
    assert all(e["actor"] == "policy" for e in ds.episodes)


def test_a_killed_sft_run_resumes_to_the_uninterrupted_weights(tiny, tmp_path, monkeypatch):
    import learner.sft.train as train_mod
    from learner.sft.resume import resume_dir

    cfg, ds, tok, _ = tiny
    sets = [*SETS, "learner.sft.max_steps=12"]
    whole, _ = train_sft(
        load_config(None, sets), ds, tok, tmp_path / "a.safetensors", progress=False
    )

    saving = load_config(None, [*sets, "learner.sft.checkpoint_min=1e-9"])  # before every step
    real, calls = train_mod._batch_inputs, []

    def dies_at_step_7(*args, **kwargs):
        calls.append(1)
        if len(calls) == 8:  # steps 0..6 ran, the state before step 7 is saved
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(train_mod, "_batch_inputs", dies_at_step_7)
    out = tmp_path / "b.safetensors"
    with pytest.raises(KeyboardInterrupt):
        train_sft(saving, ds, tok, out, progress=False)
    assert not out.exists()
    state = json.loads((resume_dir(out) / "state.json").read_text())
    assert state["step"] == 7
    monkeypatch.setattr(train_mod, "_batch_inputs", real)
    resumed, result = train_sft(saving, ds, tok, out, progress=False)
    assert result.steps == 12 and not resume_dir(out).exists()  # spent once the checkpoint is whole
    for a, b in zip(whole.model.parameters(), resumed.model.parameters(), strict=True):
        assert torch.equal(a, b)


def test_an_sft_state_of_another_run_is_refused_by_name(tiny, tmp_path, monkeypatch):
    import learner.sft.train as train_mod

    cfg, ds, tok, _ = tiny
    sets = [*SETS, "learner.sft.max_steps=5", "learner.sft.checkpoint_min=1e-9"]
    real, calls = train_mod._batch_inputs, []

    def dies_at_step_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(train_mod, "_batch_inputs", dies_at_step_2)
    out = tmp_path / "c.safetensors"
    with pytest.raises(KeyboardInterrupt):
        train_sft(load_config(None, sets), ds, tok, out, progress=False)
    monkeypatch.setattr(train_mod, "_batch_inputs", real)
    other = load_config(None, [*sets, "learner.sft.batch_size=4"])
    with pytest.raises(ValueError, match=r"batch_size: saved 8, now 4.*remove the folder"):
        train_sft(other, ds, tok, out, progress=False)


def test_a_rerun_dagger_skips_the_finished_collection_and_rounds(tiny, tmp_path, monkeypatch):
    import shutil

    import learner.sft.dagger as dagger_mod
    from learner.sft.data import shard_paths

    cfg, ds, tok, _ = tiny
    data = tmp_path / "data"
    shutil.copytree(ds.shards[0].parent, data)
    tok.save(tmp_path / "rvq.safetensors")
    sets = [*SETS, "learner.sft.max_steps=2", "learner.sft.dagger_rounds=2"]
    cfg2 = load_config(None, [*sets, "learner.sft.dagger_episodes=1"])
    rvq, out = tmp_path / "rvq.safetensors", tmp_path / "p.safetensors"
    real_collect, collected = dagger_mod.collect_parallel, []

    def counted(*args, **kwargs):
        collected.append(kwargs["seed"])
        return real_collect(*args, **kwargs)

    monkeypatch.setattr(dagger_mod, "collect_parallel", counted)
    real_train = dagger_mod.train_sft

    def dies_in_round_2(*args, **kwargs):
        if str(args[3]).endswith("p.safetensors"):  # the last round's training
            raise KeyboardInterrupt
        return real_train(*args, **kwargs)

    monkeypatch.setattr(dagger_mod, "train_sft", dies_in_round_2)
    with pytest.raises(KeyboardInterrupt):
        dagger_mod.run_sft(cfg2, data, rvq, out, False)
    assert len(collected) == 2 and (tmp_path / "p_r1.safetensors").is_file()
    shards = len(shard_paths(data))
    r1 = json.loads((data / "dagger_p_r1.json").read_text())
    assert r1["done"] is True and r1["seed"] == collected[0]

    monkeypatch.setattr(dagger_mod, "train_sft", real_train)
    summary = dagger_mod.run_sft(cfg2, data, rvq, out, False)
    assert len(collected) == 2  # both rounds' rollouts were collected before: none again
    assert len(shard_paths(data)) == shards
    assert [r["round"] for r in summary["rounds"]] == [0, 1, 2] and out.is_file()
    assert summary["rounds"][1]["seconds"] == 0.0  # round 1 read back, not trained again

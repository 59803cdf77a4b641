"""SFT on a tiny model, the no-pointing ablation labels, and the evaluation harness."""

import json

import numpy as np
import pytest
import torch

from learner.eval.agent import PolicyAgent, random_agent
from learner.eval.evaluate import run_agent
from learner.eval.tables import evaluate, markdown, write_report
from learner.sft.collect import collect
from learner.sft.data import ExpertDataset
from learner.sft.train import decision_tokens, shift_stop_logit, stop_logit_shift, train_sft
from rl_service.config import load_config
from rl_service.policy import load_policy
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Decision, Vocabulary

SETS = [
    "learner.sft.train_scenes=2",
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "learner.sft.batch_size=8",
    "learner.sft.lr=0.003",
    "sim.max_steps=10",
    "rewards.vln.t0=10",
]
OVERRIDES = [x for kv in SETS for x in ("--set", kv)]  # the same, as CLI arguments


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cfg = load_config(None, SETS)
    data = tmp_path_factory.mktemp("data")
    collect(cfg, data, episodes_per_task=2, progress=False)
    ds = ExpertDataset.load(data)
    tok = RVQTokenizer.fit(ds.z.astype(np.float64), codebook_size=16, iters=3, refine_rounds=0)
    return cfg, ds, tok, tmp_path_factory.mktemp("ckpt")


@pytest.fixture(scope="module")
def one_step(tiny, tmp_path_factory):
    """A checkpoint after one SFT step on the tiny data (its sidecar records tok's hash)."""
    _, ds, tok, _ = tiny
    cfg = load_config(None, [*SETS, "learner.sft.max_steps=1"])
    out = tmp_path_factory.mktemp("one_step") / "p.safetensors"
    return train_sft(cfg, ds, tok, out, progress=False)[1].checkpoint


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


def test_eval_harness_on_a_tiny_model(tiny, one_step, tmp_path):
    cfg, _, tok, _ = tiny
    policy = load_policy(one_step)  # the module's own checkpoint (this test runs alone too)
    agent = PolicyAgent(policy, tok, greedy=True)
    records = run_agent(agent, cfg, episodes=1, num_scenes=2, progress=False)
    tables = evaluate(records)
    paths = write_report(tables, records, tmp_path, "tiny")
    assert {"NE", "OS", "SR", "SPL", "nDTW"} <= set(tables["vln"])
    assert {"seen", "synonym", "unseen"} <= set(tables["objectnav"])
    assert {"STT", "DT"} <= set(tables["tracking"])
    assert paths["heatmap"].stat().st_size > 1000
    assert json.loads(paths["json"].read_text())["tables"]["mean_SR"] == tables["mean_SR"]
    assert "| VLN |" in markdown(tables)


def test_eval_splits_success_by_goal_visibility_from_the_start():
    """SR / OS per goal-from-start and start-distance split, tracking end causes, by hand."""
    base = {"scene_type": "house", "episode_type": "base", "ne": 1.0, "spl": 0.0, "ndtw": 0.0}
    vln = [
        {**base, "success": 1.0, "os": 1.0, "goal_from_start": 1.0, "d_initial": 3.2},
        {**base, "success": 0.0, "os": 1.0, "goal_from_start": 1.0, "d_initial": 5.0},
        {**base, "success": 0.0, "os": 0.0, "goal_from_start": 1.0, "d_initial": 12.0},
        {**base, "success": 0.0, "os": 1.0, "goal_from_start": 0.0, "d_initial": 4.9},
    ]
    track = [
        {
            "episode_type": "stt",
            "success": 0.0,
            "tr": 0.5,
            "cr": 1.0,
            "collision_person": 1.0,
            "lost": 0.0,
        },
        {
            "episode_type": "stt",
            "success": 0.0,
            "tr": 0.1,
            "cr": 0.0,
            "collision_person": 0.0,
            "lost": 1.0,
        },
        {
            "episode_type": "dt",
            "success": 1.0,
            "tr": 0.9,
            "cr": 0.0,
            "collision_person": 0.0,
            "lost": 0.0,
        },
    ]
    tables = evaluate({"vln": vln, "tracking": track})
    split = tables["vln"]["goal_from_start"]
    assert split["visible"] == {"episodes": 3, "SR": pytest.approx(1 / 3), "OS": 2 / 3}
    assert split["hidden"] == {"episodes": 1, "SR": 0.0, "OS": 1.0}
    near, far = (tables["vln"]["start_distance"][k] for k in ("near", "far"))
    assert near == {"episodes": 2, "SR": 0.5, "OS": 1.0}  # 3.2 m and 4.9 m; 5.0 m is far
    assert far == {"episodes": 2, "SR": 0.0, "OS": 0.5}
    stt = tables["tracking"]["STT"]
    assert (stt["CR_person"], stt["lost"]) == (0.5, 0.5)
    assert tables["tracking"]["lost"] == pytest.approx(1 / 3)
    text = markdown(tables)
    assert "| in view at some heading | 33.3 | 66.7 | 3 |" in text
    assert "| < 5 m | 50.0 | 100.0 | 2 |" in text and "| >= 5 m | 0.0 | 50.0 | 2 |" in text
    assert "| STT | 0.0 | 30.0 | 50.0 | 50.0 | 50.0 | 2 |" in text


def test_random_agent_emits_valid_actions():
    vocab = Vocabulary(codebook_size=16)
    from rl_service.tokens.motion import synthetic_chunks

    tok = RVQTokenizer.fit(synthetic_chunks(500), codebook_size=16, iters=2, refine_rounds=0)
    rng = np.random.default_rng(0)
    actions = [random_agent(rng, tok, vocab) for _ in range(200)]
    assert all(a["waypoints"].shape == (10, 3) for a in actions)
    stops = np.mean([a["stop"] for a in actions])
    assert 0 < stops < 0.1  # two chances in 67 per decision


def test_eval_cli_policy_sampled_and_random(tiny, one_step, tmp_path):
    import contextlib
    import io

    from rl_service.app.cli.main import main

    _, _, tok, _ = tiny
    tok.save(tmp_path / "rvq.safetensors")
    common = ["--tokenizer", str(tmp_path / "rvq.safetensors"), "--split", "val-unseen"]
    common += ["--tasks", "vln,tracking", "--episodes", "1", "--scenes", "2"]
    common += OVERRIDES
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        ckpt = ["--checkpoint", str(one_step), "--sample", "--seed", "3"]
        assert main(["eval", *ckpt, "--out", str(tmp_path / "pol"), *common]) == 0
        assert main(["eval", "--random", "--out", str(tmp_path / "rnd"), *common]) == 0
    pol = json.loads((tmp_path / "pol" / "eval.json").read_text())
    assert set(pol["records"]) == {"vln", "tracking"}
    assert [r["sample"] for r in pol["records"]["vln"]] == [0, 1, 2, 3]  # --sample: 4 each
    assert pol["settings"]["samples"] == 4 and pol["settings"]["randomize_camera"] is True
    assert pol["clustered"]["all"]["rows"] == 8 and pol["clustered"]["all"]["episodes"] == 2
    text = (tmp_path / "pol" / "eval.md").read_text()
    assert "(sampled at T 1, seed 3, 4 samples per episode), randomised camera" in text
    rnd = json.loads((tmp_path / "rnd" / "eval.json").read_text())
    assert rnd["settings"]["decoding"] == "greedy" and len(rnd["records"]["vln"]) == 1
    assert "uniform-random" in (tmp_path / "rnd" / "eval.md").read_text()
    with pytest.raises(SystemExit, match="--samples 2 needs --sample"):
        main(["eval", "--checkpoint", str(one_step), "--samples", "2", "--out", "x", *common])


def test_eval_workers_give_the_records_of_one_process(tiny, one_step, tmp_path):
    """``--workers 2``: one process per family, the same records and tables, no part left."""
    import contextlib
    import io

    from rl_service.app.cli.main import main

    _, _, tok, _ = tiny
    tok.save(tmp_path / "rvq.safetensors")
    common = ["--tokenizer", str(tmp_path / "rvq.safetensors"), "--checkpoint", str(one_step)]
    common += ["--tasks", "vln,tracking", "--episodes", "2", "--scenes", "2", *OVERRIDES]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(["eval", "--out", str(tmp_path / "one"), *common]) == 0
        assert main(["eval", "--workers", "2", "--out", str(tmp_path / "two"), *common]) == 0
    one = json.loads((tmp_path / "one" / "eval.json").read_text())
    two = json.loads((tmp_path / "two" / "eval.json").read_text())
    # the same episodes and outcomes (floats to rounding: the processes may use other thread
    # counts than this one, so matmul reductions can differ in the last bits)
    assert len(two["records"]["tracking"]) == 2
    for task, recs in one["records"].items():
        assert [r["seed"] for r in two["records"][task]] == [r["seed"] for r in recs]
        for a, b in zip(two["records"][task], recs, strict=True):
            assert a.keys() == b.keys()
            assert a == {k: pytest.approx(v) if isinstance(v, float) else v for k, v in b.items()}
    assert two["tables"]["mean_SR"] == pytest.approx(one["tables"]["mean_SR"])
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == [
        "eval.json",
        "eval.md",
        "vln_matrix.png",
    ]


def test_a_failed_eval_worker_is_named(tiny, tmp_path):
    """A family whose process fails (here: a checkpoint that is not there) is a clear error."""
    from learner.eval.evaluate import eval_spec, run_parallel
    from rl_service.runtime.parallel import WorkerFailed

    cfg, _, tok, _ = tiny
    tok.save(tmp_path / "rvq.safetensors")
    spec_of = eval_spec(tmp_path / "rvq.safetensors", tmp_path / "missing.safetensors", episodes=1)
    with pytest.raises(WorkerFailed, match="tracking.*missing.safetensors"):
        run_parallel(cfg, tmp_path / "out", ["tracking"], spec_of, 1, progress=False)


def test_a_tokenizer_with_other_codebooks_is_refused(tiny, one_step, tmp_path):
    import contextlib
    import io

    from rl_service.app.cli.main import main
    from rl_service.policy.meta import CheckpointError

    _, ds, tok, _ = tiny
    policy = load_policy(one_step)
    PolicyAgent(policy, tok)  # the tokenizer it was trained with
    other = RVQTokenizer.fit(ds.z.astype(np.float64), codebook_size=16, iters=1, refine_rounds=0)
    assert other.codebook_hash != tok.codebook_hash
    with pytest.raises(CheckpointError, match="codebook hash"):
        PolicyAgent(policy, other)
    other.save(tmp_path / "other.safetensors")
    args = ["eval", "--checkpoint", str(one_step), "--split", "val-unseen"]
    args += ["--tokenizer", str(tmp_path / "other.safetensors"), "--out", str(tmp_path / "e")]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert main([*args, "--episodes", "1", "--scenes", "2", *OVERRIDES]) != 0
    assert "other.safetensors" in err.getvalue() and "codebook hash" in err.getvalue()
    assert not (tmp_path / "e").exists()  # refused before any episode ran


def test_pool_cli_builds_the_same_candidates_in_one_process_or_one_per_family(
    tiny, one_step, tmp_path
):
    import contextlib
    import io

    from learner.grpo.pool import load_pool
    from rl_service.app.cli.main import main

    _, _, tok, _ = tiny
    tok.save(tmp_path / "rvq.safetensors")
    args = ["pool", "--checkpoint", str(one_step), "--candidates", "4", "--k", "2"]
    args += ["--tokenizer", str(tmp_path / "rvq.safetensors"), "--tasks", "vln,tracking"]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main([*args, "--out", str(tmp_path / "seq.json"), *OVERRIDES]) == 0
        assert main([*args, "--out", str(tmp_path / "par.json"), "--workers", "2", *OVERRIDES]) == 0
    seq, par = load_pool(tmp_path / "seq.json"), load_pool(tmp_path / "par.json")
    key = [(e.task, e.seed, e.scene_hash, e.rollouts) for e in seq]
    assert key == [(e.task, e.seed, e.scene_hash, e.rollouts) for e in par]
    assert [e.task for e in par] == ["vln", "vln", "tracking", "tracking"]
    names = sorted(p.name for p in tmp_path.glob("*.json*"))  # no part file left
    assert names == ["par.json", "par.report.json", "seq.json", "seq.report.json"]
    report = json.loads((tmp_path / "seq.report.json").read_text())
    assert report["k"] == 2 and set(report["families"]) == {"vln", "tracking"}
    assert sum(report["families"]["vln"]["successes"]) == 2  # 2 vln candidates, 0..K wins each
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        bad = [*args[:-1], "vln,swimming", "--out", str(tmp_path / "x.json"), *OVERRIDES]
        with pytest.raises(SystemExit) as exc:  # an argparse error: usage and one line
            main(bad)
        assert exc.value.code == 2
    assert "swimming" in err.getvalue()
    gone = [*args, "--out", str(tmp_path / "y.json"), "--workers", "2", *OVERRIDES]
    gone[2] = str(tmp_path / "missing.safetensors")
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert main(gone) == 2  # checked before any family's process starts
    assert "missing.safetensors" in err.getvalue()
    assert not (tmp_path / "y.json").exists()


def test_eval_skips_a_seed_that_makes_no_episode(tiny, monkeypatch):
    from learner.eval.agent import RandomAgent
    from rl_service.interfaces import EpisodeSamplingError
    from sim_worker.env import NavEnv

    cfg, _, tok, _ = tiny
    real_reset = NavEnv.reset

    def reset(self, *, seed=None, options=None):
        if seed == 1:
            raise EpisodeSamplingError("scene-x: could not make a VLN episode")
        return real_reset(self, seed=seed, options=options)

    monkeypatch.setattr(NavEnv, "reset", reset)
    agent = RandomAgent(tok, Vocabulary.from_config(cfg.tokens))
    records = run_agent(agent, cfg, ("vln",), episodes=3, num_scenes=2, progress=False)
    assert [r["seed"] for r in records["vln"]] == [0, 2]
    assert evaluate(records)["vln"]["episodes"] == 2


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

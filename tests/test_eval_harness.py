"""The evaluation harness and the pool CLI on a tiny SFT model (its training:
tests/test_sft.py), and the evaluation tables' splits by hand."""

import json

import numpy as np
import pytest

from learner.eval.agent import PolicyAgent, random_agent
from learner.eval.evaluate import run_agent
from learner.eval.tables import evaluate, markdown, write_report
from rl_service.policy import load_policy
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Vocabulary
from tests.sft_tiny import OVERRIDES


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

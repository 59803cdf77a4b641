"""``navrl trial``'s analysis: paired differences and their standard errors, by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from rl_service.app.trial_analysis import (
    analyse,
    episode_spread,
    pool_seeds,
    seed_contrasts,
    target,
)
from rl_service.app.trial_report import markdown


def _rec(seed: int, success: float, reward: float, scene: int | None = None, sample: int = 0):
    """An evaluation row; its scene is the episode seed's unless given."""
    row = {"seed": seed, "success": success, "reward": reward, "sample": sample}
    return {**row, "scene_id": f"s{seed if scene is None else scene}"}


def _report(evals: dict) -> dict:
    """A one-seed trial report of ``evals`` (as run_trial builds it)."""
    rep = analyse(evals)
    per_seed = [{"seed": 0, "arms": rep["arms"], "contrasts": seed_contrasts(evals)}]
    pooled = pool_seeds(per_seed)
    return {
        "seeds": [0],
        "per_seed": per_seed,
        "pooled": pooled,
        "target": target(rep["contrasts"]),
    }


def test_pooled_se_adds_the_shared_episodes_to_the_spread_between_seeds_by_hand():
    scene = [0, 0, 1, 1]  # episodes 0, 1 in scene 0; 2, 3 in scene 1
    diffs = {0: [1, 0, 0, 1], 1: [1, 1, 1, 0]}  # GRPO - placebo success per episode and seed
    seed_evals, per_seed = [], []
    for s, d in diffs.items():
        evals = {
            "grpo": {"greedy": {"vln": [_rec(i, v, 0.0, scene[i]) for i, v in enumerate(d)]}},
            "placebo": {"greedy": {"vln": [_rec(i, 0, 0.0, scene[i]) for i in range(4)]}},
        }
        seed_evals.append(evals)
        per_seed.append(
            {"seed": s, "arms": analyse(evals)["arms"], "contrasts": seed_contrasts(evals)}
        )
    episode = episode_spread(seed_evals)["grpo-placebo"]["greedy"]
    # averaged over seeds: 1, .5, .5, .5 (mean .625); residuals .375, -.125, -.125, -.125;
    # scene sums .25, -.25: se^2 = G / (G - 1) * sum S_g^2 / n^2 = 2 * .125 / 16
    assert episode["vln"]["success"] == pytest.approx(0.125)
    assert episode["all"]["success"] == pytest.approx(0.125)
    assert episode["vln"]["reward"] == pytest.approx(0.0)
    pooled = pool_seeds(per_seed, {"grpo-placebo": {"greedy": episode}})
    c = pooled["contrasts"]["grpo-placebo"]["greedy"]["vln"]["success"]
    # seed means .5 and .75: between = sd(ddof 1) / sqrt(2) = (.25 / sqrt 2) / sqrt 2 = .125
    assert c["mean"] == pytest.approx(0.625) and c["between_se"] == pytest.approx(0.125)
    assert c["episode_se"] == pytest.approx(0.125)
    assert c["se"] == pytest.approx(math.sqrt(0.125**2 + 0.125**2))
    assert c["z"] == pytest.approx(0.625 / math.sqrt(2 * 0.125**2))
    # without the episodes' part the SE is the spread between seeds alone (as before)
    alone = pool_seeds(per_seed)["contrasts"]["grpo-placebo"]["greedy"]["vln"]["success"]
    assert alone["se"] == pytest.approx(0.125) and alone["episode_se"] is None
    # a seed that lacks one arm's evaluation leaves the contrast out
    assert "grpo-placebo" not in episode_spread([*seed_evals, {"grpo": seed_evals[0]["grpo"]}])


def test_contrasts_are_paired_by_episode_and_clustered_by_scene_by_hand():
    scene = {0: 0, 3: 0, 1: 1, 2: 1}  # episodes 0 and 3 in scene 0, 1 and 2 in scene 1
    grpo = [_rec(i, s, 0.5, scene[i]) for i, s in enumerate([1, 0, 1, 1])]
    sft = [_rec(i, s, 0.5, scene[i]) for i, s in enumerate([0, 0, 1, 0])]
    grpo.append(_rec(9, 1, 0.5))  # no partner in sft: left out of the contrast
    rep = analyse({"grpo": {"greedy": {"vln": grpo}}, "sft": {"greedy": {"vln": sft}}})
    c = rep["contrasts"]["grpo-sft"]["greedy"]["vln"]["success"]
    # d = [1, 0, 0, 1], mean 0.5; residuals [.5, -.5, -.5, .5]: scene sums S0 = 1, S1 = -1;
    # se^2 = G / (G - 1) * sum S^2 / n^2 = 2 * 2 / 16 = 0.25 (unclustered: sqrt(1/3) / 2)
    assert c["n"] == 4 and c["mean"] == pytest.approx(0.5) and c["clusters"] == 2
    assert c["se"] == pytest.approx(0.5) and c["z"] == pytest.approx(1.0)
    # the arm's own mean over its 5 rows, clustered by its 3 scenes: y = [1, 0, 1, 1, 1]
    # mean 0.8, residuals .2, -.8, .2, .2, .2: S0 = .4, S1 = -.6, S9 = .2;
    # se^2 = 3 / 2 * (.16 + .36 + .04) / 25 = 0.0336
    arm = rep["arms"]["grpo"]["greedy"]["vln"]["success"]
    assert arm["mean"] == pytest.approx(0.8) and arm["se"] == pytest.approx(math.sqrt(0.0336))
    assert math.isnan(rep["arms"]["grpo"]["greedy"]["tracking"]["success"]["mean"])
    same = analyse({"grpo": {"greedy": {"vln": sft}}, "sft": {"greedy": {"vln": sft}}})
    s = same["contrasts"]["grpo-sft"]["greedy"]["vln"]["success"]
    assert s["mean"] == 0 and s["z"] == 0.0


def test_sampled_rows_pair_by_sample_and_an_older_trials_modes_read_the_same():
    # vln: 3 episodes x 2 samples, tracking: 1 episode x 2 samples, one scene per episode
    def arm(greedy, s0, s1):
        g = {"vln": [_rec(i, *greedy[i]) for i in range(3)], "tracking": [_rec(7, 0, 0.5)]}
        k0 = {"vln": [_rec(i, *s0[i], sample=0) for i in range(3)], "tracking": [_rec(7, 1, 1.0)]}
        k1 = {
            "vln": [_rec(i, *s1[i], sample=1) for i in range(3)],
            "tracking": [_rec(7, 0, 0.0, sample=1)],
        }
        sampled = {f: k0[f] + k1[f] for f in k0}
        return {"greedy": g, "sampled": sampled}, {"greedy": g, "sample0": k0, "sample1": k1}

    (sft, sft_old) = arm([(0, 0.1), (1, 0.9), (0, 0.2)], [(0, 0.0)] * 3, [(1, 1.0)] * 3)
    (grpo, grpo_old) = arm([(1, 0.8), (1, 0.9), (0, 0.2)], [(1, 1.0)] * 3, [(1, 1.0)] * 3)
    rep = analyse({"sft": sft, "grpo": grpo, "placebo": sft})
    old = analyse({"sft": sft_old, "grpo": grpo_old, "placebo": sft_old})
    assert json.dumps(rep, sort_keys=True) == json.dumps(old, sort_keys=True)
    assert rep["arms"]["sft"]["sampled"]["vln"]["success"]["mean"] == pytest.approx(0.5)
    c = rep["contrasts"]["grpo-sft"]
    # greedy reward d = [0.7, 0, 0] on vln, one scene each: the plain paired SE
    g = c["greedy"]["vln"]["reward"]
    assert g["mean"] == pytest.approx(0.7 / 3)
    assert g["se"] == pytest.approx(0.7 / math.sqrt(3) / math.sqrt(3))
    # sampled SR d = [1, 1, 1] (sample 0) and [0, 0, 0] (sample 1) on vln: mean 0.5; each
    # scene (episode) holds one 1 and one 0, so its residual sum is 0: se 0, z infinite
    s = c["sampled"]["vln"]["success"]
    assert s["mean"] == pytest.approx(0.5) and s["n"] == 6 and s["se"] == 0
    assert s["z"] == math.inf
    # "all" pools the families' rows: vln 6 + tracking 2 (d = 0 there)
    assert c["sampled"]["all"]["success"]["n"] == 8
    assert c["sampled"]["all"]["success"]["mean"] == pytest.approx(0.5 * 6 / 8)
    assert "grpo-placebo" in rep["contrasts"] and "placebo-sft" in rep["contrasts"]
    text = markdown(_report({"sft": sft, "grpo": grpo, "placebo": sft}))
    assert "| grpo-placebo | SR |" in text


def test_target_not_met_when_grpo_equals_placebo():
    rows = {"greedy": {"vln": [_rec(i, i % 2, 0.5) for i in range(6)]}}
    rows |= {"sampled": rows["greedy"]}
    rep = analyse({"sft": rows, "grpo": rows, "placebo": rows})
    assert not rep["target"]["met"] and rep["target"]["families"] == []
    assert "the target: **not met**" in markdown(
        _report({"sft": rows, "grpo": rows, "placebo": rows})
    )


def test_a_trial_with_greedy_evaluation_only_still_tabulates():
    rows = {"greedy": {"vln": [_rec(i, i % 2, 0.5) for i in range(4)]}}
    rep = analyse({"sft": rows, "grpo": rows, "placebo": rows})
    assert set(rep["arms"]["grpo"]) == {"greedy"} and "sampled" not in rep["contrasts"]["grpo-sft"]
    text = markdown(_report({"sft": rows, "grpo": rows, "placebo": rows}))
    assert "| grpo | SR |" in text and not rep["target"]["met"]


@pytest.fixture
def fake_stages(monkeypatch):
    """The trial's real stages over a fake learner and a fake evaluation (no fleet, no sim).

    The fake learner resumes from its run folder's learner_state.json as the real one does,
    writing one state per iteration; ``interrupt`` = (arm, seed, iteration) stops it there.
    Evaluations score each checkpoint by what the fake learner wrote into it.
    """
    from learner.eval import evaluate as ev
    from learner.eval import tables
    from learner.grpo.runstate import read_iteration
    from rl_service.app.fleet import launch

    log = {"train": [], "eval": [], "interrupt": None}

    def run_learner(cfg, path, progress):
        run = Path(cfg.fleet.run_dir)
        arm, seed = run.parent.name, cfg.learner.seed
        assert path == run / "fleet.yaml" and cfg.learner.grpo.placebo == (arm == "placebo")
        start = read_iteration(run)
        log["train"].append((arm, seed, start))
        for it in range(start, cfg.learner.iterations):
            if log["interrupt"] == (arm, seed, it):
                raise KeyboardInterrupt
            with (run / "metrics.jsonl").open("a") as f:
                f.write(json.dumps({"iteration": it + 1, "reward_mean": 0.1, "sr": 0.1}) + "\n")
            (run / "learner_state.json").write_text(json.dumps({"iteration": it + 1}))
        (run / "policy_latest.safetensors").write_text(f"{arm} {seed}")

    def run_families(make_agent, cfg, tok, ckpt, folder, workers, tasks, split, n, *rest):
        arm, *seed = Path(ckpt).read_text().split()
        log["eval"].append((arm, *map(int, seed), folder.name))
        gain = {"sft": 0.0, "placebo": 0.0, "grpo": 0.1 * (1 + int(seed[0]) if seed else 0)}
        return {"vln": [_rec(i, float(i % 2), 0.2 * (i % 3) + gain[arm]) for i in range(n)]}

    def write_report(tables_, records, folder, title):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "eval.json").write_text(json.dumps({"records": records}))

    monkeypatch.setattr(launch, "run_learner", run_learner)
    monkeypatch.setattr(ev, "run_families", run_families)
    monkeypatch.setattr(tables, "evaluate", lambda records: {})
    monkeypatch.setattr(tables, "write_report", write_report)
    return log


def test_trial_runs_every_seed_skips_what_is_done_and_resumes_an_interrupted_run(
    tmp_path, fake_stages
):
    from rl_service.app.trial import run_trial
    from rl_service.config import load_config

    cfg = load_config(None, ["learner.iterations=3"])
    sft = tmp_path / "sft.safetensors"
    sft.write_text("sft")
    out = tmp_path / "trial"
    args = (cfg, sft, tmp_path / "rvq.safetensors", tmp_path / "pool.json", out)
    kw = {"episodes": 6, "samples": 1, "workers": 1, "scenes": 5, "train_seeds": 3}
    fake_stages["interrupt"] = ("placebo", 1, 1)  # Ctrl-C in seed 1's placebo run
    with pytest.raises(KeyboardInterrupt):
        run_trial(*args, **kw)
    assert fake_stages["train"] == [
        ("grpo", 0, 0),
        ("placebo", 0, 0),
        ("grpo", 1, 0),
        ("placebo", 1, 0),
    ]
    partial = json.loads((out / "trial.json").read_text())
    assert partial["seeds"] == [0] and "NaN" not in (out / "trial.json").read_text()
    assert partial["seeds"] == [0] and len(partial["per_seed"]) == 1  # seed 0's table is out
    assert (out / "placebo" / "seed1" / "learner_state.json").is_file()

    fake_stages.update(train=[], eval=[], interrupt=None)
    report = run_trial(*args, **kw)  # the same command: resume
    # seed 0 and seed 1's GRPO run are done; seed 1's placebo resumes at its state's iteration 1
    assert fake_stages["train"] == [("placebo", 1, 1), ("grpo", 2, 0), ("placebo", 2, 0)]
    assert [e[:2] for e in fake_stages["eval"] if e[1:2] == (1,)] == [("grpo", 1)] * 2 + [
        ("placebo", 1)
    ] * 2  # seed 1's evaluations (greedy, sample0), none of seed 0 nor of SFT again
    assert not [e for e in fake_stages["eval"] if e[0] == "sft" or e[1:2] == (0,)]
    assert report["schema"] == "navrl-trial-2" and report["seeds"] == [0, 1, 2]
    assert [r["seed"] for r in report["per_seed"]] == [0, 1, 2]
    for r in report["per_seed"]:
        assert r["runs"]["grpo"].endswith(f"grpo/seed{r['seed']}")
    # the fake GRPO adds 0.1 (1 + seed) reward to every episode: per-seed 0.1, 0.2, 0.3
    pooled = report["pooled"]["contrasts"]["grpo-placebo"]["greedy"]["all"]["reward"]
    assert pooled["per_seed"] == pytest.approx([0.1, 0.2, 0.3])
    assert pooled["mean"] == pytest.approx(0.2) and pooled["se"] == pytest.approx(
        0.1 / math.sqrt(3)
    )
    assert pooled["eval_se"] == pytest.approx(0.0, abs=1e-12)  # a constant shift: no eval spread
    text = (out / "trial.md").read_text()
    assert "## Seed 2" in text and "## Pooled over seeds: greedy" in text

    fake_stages.update(train=[], eval=[])
    again = run_trial(*args, **kw)  # everything done: no stage runs
    assert fake_stages["train"] == [] and fake_stages["eval"] == []
    assert json.dumps(again["pooled"]) == json.dumps(report["pooled"])

    more = run_trial(*args, **{**kw, "train_seeds": 4})  # one more seed: only its stages
    assert fake_stages["train"] == [("grpo", 3, 0), ("placebo", 3, 0)]
    assert {e[:2] for e in fake_stages["eval"]} == {("grpo", 3), ("placebo", 3)}
    assert more["seeds"] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="other episodes"):
        run_trial(*args, **{**kw, "episodes": 7})
    with pytest.raises(ValueError, match="train-seeds expected >= 1"):
        run_trial(*args, **{**kw, "train_seeds": 0})


def test_navrl_trial_command_finishes_with_status_0_and_prints_the_table(
    tmp_path, fake_stages, capsys, monkeypatch
):
    from rl_service.app.cli import main as cli

    monkeypatch.setattr(cli, "check_args", lambda args: None)  # the stand-ins are not real files
    main = cli.main
    sft = tmp_path / "sft.safetensors"
    sft.write_text("sft")
    for name in ("rvq.safetensors", "pool.json"):
        (tmp_path / name).write_text("{}")
    argv = ["trial", "--checkpoint", str(sft), "--tokenizer", str(tmp_path / "rvq.safetensors")]
    argv += ["--pool", str(tmp_path / "pool.json"), "--out", str(tmp_path / "trial")]
    argv += ["--episodes", "4", "--samples", "1", "--train-seeds", "2", "--workers", "1"]
    assert main([*argv, "--set", "learner.iterations=2"]) == 0  # the report has no "arms" key
    assert "# GRPO trial" in capsys.readouterr().out
    assert fake_stages["train"] == [
        ("grpo", 0, 0),
        ("placebo", 0, 0),
        ("grpo", 1, 0),
        ("placebo", 1, 0),
    ]

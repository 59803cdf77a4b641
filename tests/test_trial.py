"""``navrl trial``'s analysis: paired differences and their standard errors, by hand."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from rl_service.app.trial import analyse, markdown, paired, pool_seeds, seed_contrasts, target


def _rec(seed: int, success: float, reward: float) -> dict:
    return {"seed": seed, "success": success, "reward": reward}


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


def test_paired_difference_by_hand():
    a = {("vln", 0): 1.0, ("vln", 1): 0.0, ("vln", 2): 1.0, ("vln", 3): 1.0, ("vln", 9): 1.0}
    b = {("vln", 0): 0.0, ("vln", 1): 0.0, ("vln", 2): 1.0, ("vln", 3): 0.0}
    got = paired(a, b)  # episode 9 has no partner and is left out
    # d = [1, 0, 0, 1]: mean 0.5, sample sd sqrt(1/3), se sqrt(1/3) / 2
    assert got["n"] == 4 and got["mean"] == pytest.approx(0.5)
    assert got["se"] == pytest.approx(math.sqrt(1 / 3) / 2)
    assert got["z"] == pytest.approx(0.5 / (math.sqrt(1 / 3) / 2))
    same = paired(b, b)
    assert same["mean"] == 0 and same["z"] == 0.0
    assert math.isnan(paired({("vln", 0): 1.0}, {("vln", 0): 0.0})["se"])


def test_analyse_pairs_by_episode_and_averages_samples():
    # two families, 3 episodes each; sampled values are per-episode means over 2 samples
    def arm(greedy, s0, s1):
        return {
            "greedy": {
                "vln": [_rec(i, *greedy[i]) for i in range(3)],
                "tracking": [_rec(0, 0, 0.5)],
            },
            "sample0": {"vln": [_rec(i, *s0[i]) for i in range(3)], "tracking": [_rec(0, 1, 1.0)]},
            "sample1": {"vln": [_rec(i, *s1[i]) for i in range(3)], "tracking": [_rec(0, 0, 0.0)]},
        }

    evals = {
        "sft": arm([(0, 0.1), (1, 0.9), (0, 0.2)], [(0, 0.0)] * 3, [(1, 1.0)] * 3),
        "grpo": arm([(1, 0.8), (1, 0.9), (0, 0.2)], [(1, 1.0)] * 3, [(1, 1.0)] * 3),
        "placebo": arm([(0, 0.1), (1, 0.9), (0, 0.2)], [(0, 0.0)] * 3, [(1, 1.0)] * 3),
    }
    rep = analyse(evals)
    vln = rep["arms"]["grpo"]["greedy"]["vln"]
    assert vln["success"]["mean"] == pytest.approx(2 / 3) and vln["success"]["n"] == 3
    # sampled SR of sft on vln: each episode (0 + 1) / 2 = 0.5
    assert rep["arms"]["sft"]["sampled"]["vln"]["success"]["mean"] == pytest.approx(0.5)
    c = rep["contrasts"]["grpo-sft"]
    # greedy reward d = [0.7, 0, 0] on vln: mean 0.7/3, sd of [0.7, 0, 0] = 0.7/sqrt(3)
    g = c["greedy"]["vln"]["reward"]
    assert g["mean"] == pytest.approx(0.7 / 3) and g["se"] == pytest.approx(
        0.7 / math.sqrt(3) / math.sqrt(3)
    )
    # sampled SR d = 0.5 on every vln episode: no spread; z infinite
    s = c["sampled"]["vln"]["success"]
    assert s["mean"] == pytest.approx(0.5) and s["se"] == 0 and s["z"] == math.inf
    # "all" pools the families' episodes: vln 3 + tracking 1 (d = 0 there)
    assert c["sampled"]["all"]["success"]["n"] == 4
    assert c["sampled"]["all"]["success"]["mean"] == pytest.approx(0.5 * 3 / 4)
    assert rep["target"]["met"] and "vln" in rep["target"]["families"]
    assert "grpo-placebo" in rep["contrasts"] and "placebo-sft" in rep["contrasts"]
    text = markdown(_report(evals))
    assert "| grpo-placebo | SR |" in text and "the target: **met**" in text


def test_target_not_met_when_grpo_equals_placebo():
    rows = {"greedy": {"vln": [_rec(i, i % 2, 0.5) for i in range(6)]}}
    rows |= {"sample0": rows["greedy"]}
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


def _cell(mean: float, se: float) -> dict:
    return {"mean": mean, "se": se, "n": 10}


def test_pooled_contrast_is_the_mean_over_seeds_with_the_between_run_se_by_hand():
    def seed_row(seed, d, d_se, grpo_sr):
        con = {"grpo-placebo": {"sampled": {"all": {"success": _cell(d, d_se)}}}}
        arms = {
            "sft": {"sampled": {"all": {"success": _cell(0.1, 0.02)}}},
            "grpo": {"sampled": {"all": {"success": _cell(grpo_sr, 0.03)}}},
        }
        return {"seed": seed, "arms": arms, "contrasts": con}

    rows = [seed_row(0, 0.1, 0.05, 0.1), seed_row(1, 0.3, 0.07, 0.2), seed_row(2, 0.2, 0.06, 0.3)]
    got = pool_seeds(rows)
    c = got["contrasts"]["grpo-placebo"]["sampled"]["all"]["success"]
    # per-seed contrasts 0.1, 0.3, 0.2: mean 0.2, sd sqrt((0.01 + 0.01 + 0) / 2) = 0.1
    assert c["mean"] == pytest.approx(0.2) and c["se"] == pytest.approx(0.1 / math.sqrt(3))
    assert c["eval_se"] == pytest.approx(0.06)  # the mean of 0.05, 0.07, 0.06
    assert c["z"] == pytest.approx(0.2 / (0.1 / math.sqrt(3)))
    assert c["n_seeds"] == 3 and c["df"] == 2 and c["per_seed"] == pytest.approx([0.1, 0.3, 0.2])
    grpo = got["arms"]["grpo"]["sampled"]["all"]["success"]
    assert grpo["mean"] == pytest.approx(0.2) and grpo["se"] == pytest.approx(0.1 / math.sqrt(3))
    sft = got["arms"]["sft"]["sampled"]["all"]["success"]  # one checkpoint: its own SE
    assert sft["se"] == 0.02 and sft["n_seeds"] == 1
    one = pool_seeds(rows[:1])["contrasts"]["grpo-placebo"]["sampled"]["all"]["success"]
    assert one["se"] is None and one["z"] is None and one["eval_se"] == 0.05


def test_target_needs_the_placebo_contrast_and_three_sr_points_over_sft():
    def contrasts(z, sft_gain):
        return {
            "grpo-placebo": {
                "sampled": {
                    "vln": {"success": {"z": 1.0}, "reward": {"z": z}},
                    "all": {"success": {"z": 0.5}, "reward": {"z": None}},
                }
            },
            "grpo-sft": {"sampled": {"all": {"success": {"mean": sft_gain}}}},
        }

    met = target(contrasts(2.5, 0.04))
    assert (
        met["met"] and met["families"] == ["vln"] and met["placebo"]["hits"] == {"vln": ["reward"]}
    )
    assert not target(contrasts(2.5, 0.02))["met"]  # +2 SR points over SFT: not enough
    assert not target(contrasts(1.9, 0.04))["met"]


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

"""``navrl trial`` with asynchronous GRPO (``learner.max_staleness = 1``): GRPO and placebo runs
start, a Ctrl-C in the placebo's run resumes, and the trial reports.

The trial's own training stage (:func:`rl_service.app.trial.run_trial` with its ``_train``:
the run folder, the arm's config, the skip and resume by ``learner_state.json``) over the
real learner (:func:`learner.grpo.process.main`, on a thread in place of the supervisord
fleet ``launch.run_learner`` would start) and a real fleet (router, inference server, two
workers: :class:`tests.fleet.Fleet`) on the probe task (``sim.simulator: probe``, whose
episodes end in 1-3 decisions; MuJoCo's took minutes an iteration under load). Only the
evaluation is a stand-in (a record per episode; ``tests/test_trial.py`` tests the analysis
by hand). The learner's rows show the
asynchronous loop (eta 1, staleness <= 1, the decoupled loss's behaviour weights), and the
placebo's permutations were drawn (its generator moved from its seed's start).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from rl_service.config import load_config
from tests.fleet import KEY, Fleet

ETA, ITERATIONS = 1, 3
PROBE = ["sim.simulator=probe"]  # episodes of 1-3 decisions (bench learn's task): seconds


def _probe_pool(path: Path) -> None:
    """Six probe scenes, so (eta + 1) B = 4 groups can be in flight on distinct scenes."""
    from learner.grpo.pool import PoolEntry, save_pool
    from sim_worker.probe_sim import TASK, probe_scene_hash

    scenes = [f"probe-train-{i:04d}" for i in range(6)]
    save_pool(
        [PoolEntry(TASK, s, probe_scene_hash(s), 11 + i, 1, 2) for i, s in enumerate(scenes)], path
    )


def _rows(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow  # a real fleet and three learner starts
def test_async_trial_trains_resumes_and_reports(assets, tmp_path, monkeypatch):
    from learner.grpo.process import LearnerArgs, main
    from learner.grpo.rngstate import rng_state
    from learner.grpo.runstate import read_iteration
    from learner.grpo.seeds import generator
    from rl_service.app.fleet import launch
    from rl_service.app.trial import run_trial

    monkeypatch.setenv("NAVRL_FLEET_KEY", KEY)
    pool = tmp_path / "pool6.json"
    _probe_pool(pool)
    fleet = Fleet(assets, tmp_path, extra_sets=PROBE)
    starts: list[tuple[str, int, int, int]] = []  # arm, seed, eta, iteration it started at
    interrupt = {"at": ("placebo", 0)}  # the placebo's first start is stopped after 1

    def run_learner(cfg, path, progress):  # the learner of the arm's fleet, in this process
        run = Path(cfg.fleet.run_dir)
        arm = "placebo" if cfg.learner.grpo.placebo else "grpo"
        starts.append((arm, cfg.learner.seed, cfg.learner.max_staleness, read_iteration(run)))
        args = LearnerArgs(
            "l0", str(run), cfg.fleet.sft_checkpoint, cfg.fleet.pool, (fleet.ep,), None
        )
        stop, out = threading.Event(), {}
        t = threading.Thread(target=lambda: out.update(rc=main(cfg, args, stop)), daemon=True)
        t.start()
        cut = interrupt.get("at") == (arm, cfg.learner.seed)  # once: the resume runs on
        if cut:
            del interrupt["at"]
        while t.is_alive():
            t.join(0.2)
            if cut and read_iteration(run) >= 1:
                stop.set()  # Ctrl-C in the middle of the run: the learner stops in iteration 2
        assert out.get("rc") == 0
        if cut:
            raise KeyboardInterrupt

    def evaluate(cfg, label, ckpt, tokenizer, folder, mode, episodes, scenes, workers):
        assert Path(ckpt).is_file(), ckpt  # the trained run's exported policy
        bonus = 0.1 if label.startswith("grpo") else 0.0
        rows = [{"seed": i, "scene_id": f"s{i % 2}", "success": i % 2} for i in range(4)]
        return {"vln": [{**r, "reward": 0.2 + bonus} for r in rows]}

    monkeypatch.setattr(launch, "run_learner", run_learner)
    cfg = load_config(
        None, [*fleet.sets, f"learner.max_staleness={ETA}", f"learner.iterations={ITERATIONS}"]
    )
    out = tmp_path / "trial"
    args = (cfg, assets / "sft.safetensors", assets / "rvq.safetensors", pool, out)
    kw = {"episodes": 4, "samples": 1, "workers": 1, "scenes": 2, "train_seeds": 1}
    try:
        with pytest.raises(KeyboardInterrupt):
            run_trial(*args, evaluate=evaluate, **kw)
        stopped = read_iteration(out / "placebo" / "seed0")
        assert 1 <= stopped < ITERATIONS
        report = run_trial(*args, evaluate=evaluate, **kw)  # the same command: resume
    finally:
        fleet.stop()
    # GRPO ran once; the placebo started, was stopped, and resumed where its state was
    assert starts == [("grpo", 0, ETA, 0), ("placebo", 0, ETA, 0), ("placebo", 0, ETA, stopped)]
    for arm in ("grpo", "placebo"):
        run = out / arm / "seed0"
        rows = _rows(run)
        assert [r["iteration"] for r in rows] == [1, 2, 3]  # each written once, also resumed
        for r in rows:
            assert r["max_staleness"] == ETA and r["staleness_max"] <= ETA, r
            assert r["dropped_jobs"] == 0 and "behaviour_weight_mean" in r  # decoupled loss
        jobs = [j for r in rows for j in r["trained_jobs"]]
        assert len(jobs) == len(set(jobs))  # no group trained twice across the resume
        state = json.loads((run / "learner_state.json").read_text())
        assert state["iteration"] == ITERATIONS
        if arm == "placebo":  # its permutations were drawn: the generator left its start
            assert state["placebo_rng"] != rng_state(generator(0, "placebo"))
    assert report["seeds"] == [0] and report["per_seed"][0]["runs"]["placebo"].endswith(
        "placebo/seed0"
    )
    assert set(report["per_seed"][0]["training"]) == {"grpo", "placebo"}
    d = report["pooled"]["contrasts"]["grpo-placebo"]["greedy"]["all"]["reward"]
    assert d["mean"] == pytest.approx(0.1)  # the stand-in evaluation's GRPO bonus
    assert (out / "trial.md").is_file()

"""Expert data: collection, quality control, the shard format, the balanced index, the tokenizer."""

import contextlib
import io
import json
import shutil
import warnings

import numpy as np
import pytest

from learner.sft.collect import (
    Episode,
    collect,
    episode_seed,
    free_seed_offset,
    pack_shard,
    quality_control,
)
from learner.sft.data import DatasetError, ExpertDataset, summarize, write_shard
from learner.sft.index import build_index, cap_masses
from learner.sft.tokenizer_fit import fit_tokenizer, tokenizer_summary
from rl_service.app.cli.main import main
from rl_service.config import load_config
from rl_service.tokens.rvq import RVQTokenizer

CELLS = 64  # the default 8 x 8 pointing grid
NV = CELLS + 2  # the "not visible" reserved index
SMALL = ["learner.sft.train_scenes=2"]


def _run_cli(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        status = main(argv)
    return status, out.getvalue()


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """2 oracle episodes per task over 2 train scenes, through the CLI."""
    d = tmp_path_factory.mktemp("expert")
    argv = ["collect", "--out", str(d), "--episodes", "2"]
    status, out = _run_cli(argv + [a for s in SMALL for a in ("--set", s)])
    assert status == 0
    return d, json.loads(out)


# --- synthetic episodes and shards ----------------------------------------------------------


def _episode(n, opos, stop_at=(), success=True, seed=0, frame_px=2):
    """An episode of ``n`` decisions; ``opos`` an int or a list; stop labels at ``stop_at``."""
    opos = np.broadcast_to(np.asarray(opos, np.int32), (n,)).copy()
    stop = np.zeros(n, np.uint8)
    stop[list(stop_at)] = 1
    meta = {
        "scene_id": "house-train-0000",
        "scene_type": "house",
        "seed": seed,
        "instruction": "go",
        "instruction_type": "base",
        "success": success,
        "num_steps": n,
        "actor": "oracle",
    }
    frames = np.full((n, frame_px, frame_px, 3), seed % 256, np.uint8)
    z = np.zeros((n, 10, 3), np.float32)
    z[:, :, 0] = 0.1
    return Episode(meta, frames, z, np.zeros(n, np.int32), opos, stop)


def _write(d, task, episodes, k=0):
    kept = [quality_control(e, task, CELLS, expert=False)[0] for e in episodes]
    meta, tensors = pack_shard(task, kept)
    write_shard(d / f"shard_{task}_{k}", meta, tensors)


# --- collection -----------------------------------------------------------------------------


def test_collect_shapes_dtypes_and_summary(collected):
    d, summary = collected
    ds = ExpertDataset.load(d)
    n = len(ds)
    assert ds.frames.shape == (n, 96, 96, 3) and ds.frames.dtype == np.uint8
    assert ds.z.shape == (n, 10, 3) and ds.z.dtype == np.float32
    for name in ("apos", "opos", "episode_id", "step"):
        assert getattr(ds, name).shape == (n,) and getattr(ds, name).dtype == np.int32
    assert ds.stop.dtype == np.uint8 and ds.keep.dtype == np.uint8
    assert sorted(ds.tasks) == ["objectnav", "tracking", "vln"]
    assert summary["samples"] == n and summary["train_samples"] == int(ds.keep.sum())
    for task, t in summary["tasks"].items():
        assert t["episodes_run"] == 2 and t["oracle_sr"] is not None
        assert t["samples"] == int((ds.task_of_sample == task).sum())
        # expert data are successes; every kept episode saw its target (VLN, ObjectNav)
        eps = [e for e in ds.episodes if e["task"] == task]
        assert len(eps) == 2 - t["dropped_failed"] - t["dropped_unseen"] - t["dropped_empty"]
        assert all(e["success"] for e in eps)
        assert all(e["target_seen"] for e in eps if task != "tracking")
    seeds = [e["seed"] for e in ds.episodes]
    assert len(set(seeds)) == len(seeds)  # distinct across tasks
    assert {e["seed"] for e in ds.episodes if e["task"] == "objectnav"} <= {
        episode_seed("objectnav", 0, i) for i in range(2)
    }
    assert all(
        e["instruction_type"] in ("stt", "dt") for e in ds.episodes if e["task"] == "tracking"
    )


def test_steps_consecutive_and_history(collected):
    ds = ExpertDataset.load(collected[0])
    for ep in range(len(ds.episodes)):
        idx = np.flatnonzero(ds.episode_id == ep)
        assert np.array_equal(idx, np.arange(idx[0], idx[-1] + 1))  # contiguous
        assert np.array_equal(ds.step[idx], np.arange(len(idx)))
        assert len(idx) == ds.episodes[ep]["num_samples"]
        assert len(idx) == 1 or not (ds.frames[idx] == ds.frames[idx[0]]).all()  # real frames
        for i in idx:
            expected = idx[ds.step[idx] <= ds.step[i]]
            assert np.array_equal(ds.history(int(i)), expected)
    assert ds.history(0).tolist() == [0]
    assert ds.instruction_of(0) == ds.episodes[0]["instruction"] != ""
    with pytest.raises(IndexError):
        ds.history(len(ds))


def test_stop_only_on_last_sample_with_target_visible(collected):
    ds = ExpertDataset.load(collected[0])
    assert ds.stop.any()  # VLN and ObjectNav episodes end in a stop
    for i in np.flatnonzero(ds.stop):
        ep = ds.episode_id[i]
        assert i == np.flatnonzero(ds.episode_id == ep)[-1]
        assert ds.opos[i] < CELLS
    # a stop whose target was not visible leaves the episode one sample short
    for e in ds.episodes:
        assert e["num_samples"] == e["num_steps"] - int(e["last_dropped"])


def test_collect_refuses_a_reused_seed_and_appends_new_shards(collected, tmp_path):
    d = tmp_path / "more"
    shutil.copytree(collected[0], d)
    cfg = load_config(None, SMALL)
    with pytest.raises(ValueError, match="overlap"):
        collect(cfg, d, tasks=("vln",), episodes_per_task=1, seed=1, progress=False)
    collect(cfg, d, tasks=("vln",), episodes_per_task=1, seed=2, progress=False)
    assert (d / "shard_vln_1.json").is_file()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no duplicate-seed warning
        ds = ExpertDataset.load(d)
    assert episode_seed("vln", 2, 0) in [e["seed"] for e in ds.episodes]
    # vln seeds 0, 1 (fixture) and 2 are taken: the first free offset for one episode is 3
    assert free_seed_offset(d, ("vln",), 1, start=0, step=1) == 3
    # two episodes from offset 1 would reuse vln seed 1 and 2: the next step, 11, is free
    assert free_seed_offset(d, ("vln", "objectnav"), 2, start=1, step=10) == 11
    assert free_seed_offset(d, ("tracking",), 2, start=5) == 5


def test_collect_skips_an_unsampleable_seed_and_counts_it(tmp_path, monkeypatch):
    import learner.sft.collect as lc
    from rl_service.interfaces import EpisodeSamplingError

    real = lc._run_episode
    bad = episode_seed("vln", 0, 0)

    def run(env, seed, policy):
        if seed == bad:
            raise EpisodeSamplingError("outdoor-train-0001: could not make a VLN episode")
        return real(env, seed, policy)

    monkeypatch.setattr(lc, "_run_episode", run)
    collect(load_config(None, SMALL), tmp_path, ("vln",), 2, progress=False)
    meta = json.loads((tmp_path / "shard_vln_0.json").read_text())
    assert meta["qc"]["unsampleable"] == 1
    assert [e["seed"] for e in meta["episodes"]] == [episode_seed("vln", 0, 1)]


def test_collect_parallel_runs_tasks_in_processes_and_reports_a_failed_worker(tmp_path):
    from learner.sft.collect import collect_parallel

    cfg = load_config(None, SMALL)
    collect_parallel(cfg, tmp_path, ("vln", "objectnav"), 1, seed=0, workers=2, progress=False)
    ds = ExpertDataset.load(tmp_path)
    assert sorted(ds.tasks) == ["objectnav", "vln"]
    assert not list(tmp_path.glob("*.yaml"))  # the shared config file is cleaned up
    with pytest.raises(RuntimeError, match=r"objectnav \(exit 2\).*overlap"):  # seed reused
        collect_parallel(cfg, tmp_path, ("tracking", "objectnav"), 1, seed=0, workers=2)
    assert (tmp_path / "shard_tracking_0.json").is_file()  # the other worker's shard stays


def test_dagger_labels_are_the_oracles(tmp_path):
    """A policy that always drives forward acts; the stored labels are the oracle's."""
    from sim_worker.env import NavEnv

    sets = SMALL + ["sim.max_steps=12", "rewards.vln.t0=12"]
    cfg = load_config(None, sets)
    forward = np.zeros((10, 3))
    forward[:, 0] = 0.1 * np.arange(1, 11)  # straight ahead, 0.1 m per waypoint

    def policy(obs, info, env):
        assert "oracle" in info
        return {"waypoints": forward, "stop": 0}

    collect(cfg, tmp_path, ("vln", "objectnav"), 2, policy=policy, progress=False)
    ds = ExpertDataset.load(tmp_path)
    summary = summarize(tmp_path)
    assert all(t["dropped_failed"] == 0 for t in summary["tasks"].values())  # failures kept
    assert all(e["actor"] == "policy" and not e["success"] for e in ds.episodes)
    ep = 0
    meta = ds.episodes[ep]
    idx = np.flatnonzero(ds.episode_id == ep)
    env = NavEnv(meta["task"], "train", num_scenes=2, oracle_labels=True, config=cfg)
    _, info = env.reset(seed=meta["seed"])
    replay_z, replay_stop = [], []
    for _ in idx:  # replay the actor's actions and read the oracle at each visited state
        replay_z.append(info["oracle"]["z"])
        replay_stop.append(info["oracle"]["stop"])
        _, _, term, trunc, info = env.step({"waypoints": forward, "stop": 0})
        if term or trunc:
            break
    env.close()
    np.testing.assert_allclose(ds.z[idx], np.stack(replay_z), atol=1e-6)
    assert not np.allclose(ds.z[idx][:, :, 2], 0.0)  # the oracle turns; the actor never does
    # an oracle stop before the last step is a stop sample where the target is in view
    early = np.asarray(replay_stop[:-1], bool)
    seen = ds.opos[idx][:-1] < CELLS
    assert (ds.stop[idx][:-1] == (early & seen)).all()
    assert (ds.keep[idx][:-1][early & ~seen] == 0).all()


# --- quality control (synthetic) ------------------------------------------------------------


def test_quality_control_rules():
    # target never a grid cell: removed for VLN and ObjectNav, kept for tracking
    assert quality_control(_episode(5, NV), "vln", CELLS) == (None, "unseen")
    assert quality_control(_episode(5, NV), "objectnav", CELLS, expert=False)[1] == "unseen"
    kept, _ = quality_control(_episode(5, NV), "tracking", CELLS)
    assert kept is not None and kept.meta["target_seen"] is False
    # failed expert episodes are removed; in DAgger mode they stay
    assert quality_control(_episode(5, 3, success=False), "vln", CELLS) == (None, "failed")
    assert quality_control(_episode(5, 3, success=False), "vln", CELLS, expert=False)[0]
    # final stop with the target visible: kept as the only stop
    kept, _ = quality_control(_episode(5, 3, stop_at=[4]), "vln", CELLS)
    assert kept.stop.tolist() == [0, 0, 0, 0, 1] and len(kept) == 5
    # final stop with the target not visible (but seen before): the last sample is dropped
    kept, _ = quality_control(_episode(5, [3, 3, 3, 3, NV], stop_at=[4]), "vln", CELLS)
    assert len(kept) == 4 and kept.meta["last_dropped"] and not kept.stop.any()
    assert kept.meta["num_samples"] == 4 and kept.meta["num_steps"] == 5
    # an oracle stop label before the end (DAgger: the policy drove on) with the target in
    # view stays a stop sample; without it in view the state is history only
    ep = _episode(6, [3, 3, NV, 3, 3, 3], stop_at=[1, 2, 5])
    kept, _ = quality_control(ep, "objectnav", CELLS, expert=False)
    assert kept.stop.tolist() == [0, 1, 0, 0, 0, 1] and kept.keep.tolist() == [1, 1, 0, 1, 1, 1]
    # a one-decision episode whose only sample is dropped leaves nothing
    assert quality_control(_episode(1, NV, stop_at=[0]), "tracking", CELLS)[1] == "empty"


def test_synthetic_shard_round_trip(tmp_path):
    eps = [_episode(4, 3, stop_at=[3], seed=0), _episode(3, [3, 3, NV], stop_at=[2], seed=1)]
    _write(tmp_path, "vln", eps)
    ds = ExpertDataset.load(tmp_path)
    assert len(ds) == 4 + 2 and ds.frames.shape == (6, 2, 2, 3)
    assert ds.step.tolist() == [0, 1, 2, 3, 0, 1]
    assert ds.stop.tolist() == [0, 0, 0, 1, 0, 0]
    assert ds.history(5).tolist() == [4, 5]
    assert [e["last_dropped"] for e in ds.episodes] == [False, True]


# --- the balanced index ---------------------------------------------------------------------


def test_cap_masses_hand_computed():
    # cap the first at 0.25; the others share 0.75 as 3:2 -> 0.45, 0.30
    np.testing.assert_allclose(cap_masses([0.5, 0.3, 0.2], [0.25, 1, 1]), [0.25, 0.45, 0.30])
    # cascade: capping group 0 (0.6 -> 0.2) lifts group 1 to 0.3 / 0.4 * 0.8 = 0.6 > 0.5,
    # so it is capped too, and group 2 takes the remaining 0.3
    np.testing.assert_allclose(cap_masses([0.6, 0.3, 0.1], [0.2, 0.5, 1]), [0.2, 0.5, 0.3])


def _index_dataset(tmp_path):
    """One task, 10 episodes of 10 decisions each ending in a visible stop: 100 samples,
    10 stop samples (10%). Of the 90 non-stop, 50 get L0 code 0 and 40 codes 1..40."""
    _write(tmp_path, "vln", [_episode(10, 3, stop_at=[9], seed=s) for s in range(10)])
    ds = ExpertDataset.load(tmp_path)
    codes = np.full(len(ds), -1)
    nonstop = np.flatnonzero(ds.stop == 0)
    codes[nonstop[:50]] = 0
    codes[nonstop[50:]] = np.arange(1, 41)
    return ds, codes


def test_build_index_caps_hand_computed(tmp_path):
    ds, codes = _index_dataset(tmp_path)
    w = build_index(ds, codes, stop_cap=0.02, cluster_cap=0.05)
    stop = ds.stop == 1
    # uniform weights give stop 0.10 and cluster 0 0.50; both capped (0.02, 0.05); the 40
    # single-sample clusters share the remaining 0.93: 0.02325 each
    assert w.sum() == pytest.approx(1.0)
    assert w[stop].sum() == pytest.approx(0.02)
    assert w[codes == 0].sum() == pytest.approx(0.05)
    np.testing.assert_allclose(w[codes >= 1], 0.93 / 40)
    np.testing.assert_allclose(w[stop], 0.002)  # equal within the group
    # without codes only the stop cap applies: 0.02 stop, 0.98 over the 90 others
    w = build_index(ds, None, stop_cap=0.02)
    assert w[stop].sum() == pytest.approx(0.02)
    np.testing.assert_allclose(w[~stop], 0.98 / 90)


def test_build_index_balances_tasks_and_skips_history_only(tmp_path):
    # task vln: 3 episodes x 10 = 30 samples; tracking: 1 x 10 = 10; no stop, no codes
    _write(tmp_path, "vln", [_episode(10, 3, seed=s) for s in range(3)])
    blind = [3, 3, NV, 3, 3, 3, 3, 3, 3, 3]  # one early stop, the target out of view there
    _write(tmp_path, "tracking", [_episode(10, blind, stop_at=[2], seed=9)])
    ds = ExpertDataset.load(tmp_path)
    w = build_index(ds)
    vln, trk = ds.task_of_sample == "vln", ds.task_of_sample == "tracking"
    assert w[vln].sum() == pytest.approx(0.5) and w[trk].sum() == pytest.approx(0.5)
    np.testing.assert_allclose(w[vln], 1 / 60)
    assert w[ds.keep == 0].tolist() == [0.0]  # the early stop is history only
    np.testing.assert_allclose(w[trk & (ds.keep == 1)], 0.5 / 9)


def test_stop_prior_shares_hand_computed(tmp_path):
    from learner.sft.train import stop_prior

    # 4 oracle episodes of 5 decisions, each ending in a visible stop (20 samples, 4 stops),
    # and 2 DAgger episodes the policy drove for 20 decisions without a stop (40 samples)
    oracle = [_episode(5, 3, stop_at=[4], seed=s) for s in range(4)]
    driven = [_episode(20, 3, success=False, seed=10 + s) for s in range(2)]
    for e in driven:
        e.meta["actor"] = "policy"
    _write(tmp_path, "vln", oracle + driven)
    ds = ExpertDataset.load(tmp_path)
    assert (len(ds), int(ds.stop.sum())) == (60, 4)
    codes = np.arange(len(ds))  # one L0 cluster per sample: the 5% cap never binds
    weights = build_index(ds, codes, stop_cap=0.02, cluster_cap=0.05)

    def sft(prior):
        return load_config(None, [f"learner.sft.stop_prior={prior}"]).learner.sft

    got = stop_prior(ds, codes, weights, sft("expert"))
    assert got["trained"] == pytest.approx(0.02)
    assert got["natural"] == pytest.approx(4 / 60)  # the uncapped aggregate
    assert got["expert"] == pytest.approx(4 / 20)  # the oracle's episodes alone
    # logit(0.2) - logit(0.02) = ln(0.25) - ln(0.02 / 0.98) = 2.5055
    assert got["logit_shift"] == pytest.approx(2.505526, abs=1e-6)
    natural = stop_prior(ds, codes, weights, sft("natural"))["logit_shift"]
    assert natural == pytest.approx(np.log((4 / 60) / (56 / 60)) - np.log(0.02 / 0.98))
    assert stop_prior(ds, codes, weights, sft("capped"))["logit_shift"] == 0.0
    # DAgger shards alone: no expert share; "natural" still works, "expert" names the problem
    policy_only = tmp_path / "policy_only"
    policy_only.mkdir()
    stopped = _episode(5, 3, stop_at=[4], seed=20)
    stopped.meta["actor"] = "policy"
    _write(policy_only, "vln", [*driven, stopped])
    ds2 = ExpertDataset.load(policy_only)
    codes2 = np.arange(len(ds2))
    w2 = build_index(ds2, codes2, stop_cap=0.02, cluster_cap=0.05)
    assert stop_prior(ds2, codes2, w2, sft("natural"))["expert"] is None
    with pytest.raises(ValueError, match="stop_prior=expert: the data hold no oracle episode"):
        stop_prior(ds2, codes2, w2, sft("expert"))


def test_build_index_infeasible_cluster_cap_warns(tmp_path):
    ds, codes = _index_dataset(tmp_path)
    codes = np.where(ds.stop == 1, -1, np.arange(len(ds)) % 3)  # only 3 clusters
    with pytest.warns(UserWarning, match="infeasible"):
        w = build_index(ds, codes, stop_cap=0.02, cluster_cap=0.05)
    # the stop cap holds; the clusters end equal at (1 - 0.02) / 3
    assert w[ds.stop == 1].sum() == pytest.approx(0.02)
    for c in range(3):
        assert w[(ds.stop == 0) & (codes == c)].sum() == pytest.approx(0.98 / 3)
    with pytest.raises(ValueError, match="codes_l0"):
        build_index(ds, codes[:-1])


# --- format errors --------------------------------------------------------------------------


def test_missing_and_corrupt_shards_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        ExpertDataset.load(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="no shards"):
        ExpertDataset.load(tmp_path)
    good = [_episode(4, 3, stop_at=[3])]

    def fresh(name):
        d = tmp_path / name
        d.mkdir()
        _write(d, "vln", good)
        return d, d / "shard_vln_0.json", d / "shard_vln_0.safetensors"

    d, js, st = fresh("truncated")
    st.write_bytes(st.read_bytes()[:100])
    with pytest.raises(DatasetError, match=r"shard_vln_0\.safetensors: not a readable"):
        ExpertDataset.load(d)

    d, js, st = fresh("no_json")
    js.unlink()
    with pytest.raises(DatasetError, match=r"shard_vln_0\.safetensors: no shard metadata"):
        ExpertDataset.load(d)

    d, js, st = fresh("no_tensors")
    st.unlink()
    with pytest.raises(DatasetError, match=r"shard_vln_0\.safetensors: missing"):
        ExpertDataset.load(d)

    d, js, st = fresh("bad_format")
    js.write_text(json.dumps({**json.loads(js.read_text()), "format": "other"}))
    with pytest.raises(DatasetError, match=r"shard_vln_0\.json: format: expected 'navrl-shard-v1'"):
        ExpertDataset.load(d)

    d, js, st = fresh("bad_json")
    js.write_text("{not json")
    with pytest.raises(DatasetError, match=r"shard_vln_0\.json: unreadable"):
        ExpertDataset.load(d)

    from safetensors.numpy import load_file, save_file

    d, js, st = fresh("missing_key")
    t = load_file(str(st))
    save_file({k: v for k, v in t.items() if k != "keep"}, str(st))
    with pytest.raises(DatasetError, match="missing tensor 'keep'"):
        ExpertDataset.load(d)

    d, js, st = fresh("bad_dtype")
    save_file({**t, "z": t["z"].astype(np.float64)}, str(st))
    with pytest.raises(DatasetError, match="z: expected float32 with 3 dims, got float64"):
        ExpertDataset.load(d)

    d, js, st = fresh("bad_steps")
    save_file({**t, "step": np.array([0, 1, 3, 4], np.int32)}, str(st))
    with pytest.raises(DatasetError, match="step: expected consecutive steps"):
        ExpertDataset.load(d)

    d, js, st = fresh("bad_count")
    meta = json.loads(js.read_text())
    meta["episodes"][0]["num_samples"] = 7
    js.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"episodes\[0\]\.num_samples: expected 4"):
        ExpertDataset.load(d)

    d, js, st = fresh("bad_size")
    meta = json.loads(js.read_text())
    meta["image_size"] = [96, 96]
    js.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"frames: expected \[N, 96, 96, 3\]"):
        ExpertDataset.load(d)

    status, _ = _run_cli(["fit-tokenizer", "--data", str(d), "--out", str(tmp_path / "r.st")])
    assert status == 2


# --- the tokenizer --------------------------------------------------------------------------


def test_fit_tokenizer_on_collected_data(collected, tmp_path):
    d = collected[0]
    sets = ["rvq.codebook_size=8", "tokens.codebook_size=8", "rvq.kmeans_iters=5"]
    sets += ["rvq.refine_rounds=1", "rvq.beam_width=4"]
    out = tmp_path / "rvq.safetensors"
    argv = ["fit-tokenizer", "--data", str(d), "--out", str(out)]
    status, text = _run_cli(argv + [a for s in sets for a in ("--set", s)])
    assert status == 0
    report = json.loads(text)
    tok = RVQTokenizer.load(out)
    assert tok.codebook_size == 8 and tok.levels == 3
    ds = ExpertDataset.load(d)
    n_chunks = int(((ds.stop == 0) & (ds.keep == 1)).sum())
    assert report["train_chunks"] + report["test_chunks"] == n_chunks
    assert report["test_chunks"] == round(0.1 * n_chunks)
    assert len(report["ade_per_level"]) == 3 and all(np.isfinite(report["ade_per_level"]))
    assert report == {"out": str(out), **tokenizer_summary(ds, tok, load_config(None, sets))}
    # the L0 codes feed the cluster cap
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 8 clusters cannot meet a 5% cap
        w = build_index(ds, tok.encode(ds.z)[:, 0])
    assert w.sum() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="fewer than rvq.codebook_size"):
        fit_tokenizer(ds, load_config(None, []), tmp_path / "big.safetensors", progress=False)

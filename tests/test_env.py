"""Gymnasium envs: the env checker, determinism, token mode, the oracle solving episodes."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim_worker  # noqa: F401  (registers the envs)
from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import RVQTokenizer
from sim_worker.env import ENV_IDS


@pytest.mark.parametrize("env_id", ["navrl/VLN-v0", "navrl/ObjectNav-v0", "navrl/Tracking-v0"])
def test_check_env(env_id):
    env = gym.make(env_id, num_scenes=2)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", ["vln", "objectnav", "tracking"])
def test_seeded_resets_are_deterministic(task):
    env = gym.make(
        ENV_IDS[task],
        num_scenes=3,
        oracle_labels=True,
    ).unwrapped
    obs1, info1 = env.reset(seed=5)
    o = info1["oracle"]
    step1 = env.step({"waypoints": o["waypoints"], "stop": int(o["stop"])})
    obs2, info2 = env.reset(seed=5)
    step2 = env.step(
        {"waypoints": info2["oracle"]["waypoints"], "stop": int(info2["oracle"]["stop"])}
    )
    assert obs1["instruction"] == obs2["instruction"] and np.array_equal(obs1["rgb"], obs2["rgb"])
    assert np.array_equal(step1[0]["rgb"], step2[0]["rgb"])
    assert info1["scene_hash"] == info2["scene_hash"]
    other, _ = env.reset(seed=6)
    assert not np.array_equal(other["rgb"], obs1["rgb"])


@pytest.mark.parametrize("task", ["vln", "objectnav", "tracking"])
def test_oracle_solves_its_task(task):
    from sim_worker.env import NavEnv

    env = NavEnv(task=task, split="val_unseen", num_scenes=5)
    results = []
    for seed in range(3):
        env.reset(seed=seed)
        while True:
            chunk, labels = env.task.oracle()
            assert 0 <= labels.apos < env.vocab.pointing_size
            assert 0 <= labels.opos < env.vocab.pointing_size
            assert np.all(np.abs(chunk.z[:, 2]) <= env.sim.embodiment.w_max * env.sim.dt + 1e-9)
            _, reward, term, trunc, info = env.step(
                {"waypoints": chunk.waypoints, "stop": int(chunk.stop)}
            )
            if term or trunc:
                break
        assert "metrics" in info and "reward_total" in info["reward_terms"]
        assert reward == pytest.approx(info["reward_terms"]["reward_total"])
        results.append(info["metrics"]["success"])
        if "os" in info["metrics"]:  # came within the radius before stopping there
            assert info["metrics"]["os"] >= info["metrics"]["success"]
    assert np.mean(results) == 1.0


def test_objectnav_oracle_success_counts_a_pass_without_a_stop():
    from rl_service.config import load_config
    from sim_worker.env import NavEnv

    cfg = load_config(None, ["sim.max_steps=40", "rewards.vln.t0=40"])
    env = NavEnv(task="objectnav", split="val_unseen", num_scenes=5, config=cfg)
    env.reset(seed=0)
    for _ in range(41):  # the oracle's motion, but never its stop: reaches, never succeeds
        chunk, _ = env.task.oracle()
        _, _, term, trunc, info = env.step({"waypoints": chunk.waypoints, "stop": 0})
        if term or trunc:
            break
    assert trunc and info["metrics"]["success"] == 0.0 and info["metrics"]["os"] == 1.0
    env.reset(seed=0)
    _, _, term, _, info = env.step({"waypoints": np.zeros((10, 3)), "stop": 1})  # stop at once
    assert term and info["metrics"]["os"] == float(info["metrics"]["d_initial"] <= 1.0)


def test_token_mode_decodes_codes_and_stop():
    tok = RVQTokenizer.fit(synthetic_chunks(1500), codebook_size=16, iters=3, refine_rounds=0)
    env = gym.make("navrl/ObjectNav-v0", tokenizer=tok, num_scenes=2, oracle_labels=True).unwrapped
    _, info = env.reset(seed=1)
    stop = env.vocab.reserved("stop")
    codes = info["oracle"]["codes"]
    _, reward, term, trunc, info = env.step(np.array([stop, 0, *codes]))
    assert term and info["events"]["stop"]
    with pytest.raises(ValueError, match="family indices"):
        env.reset(seed=1)
        env.step(np.array([999, 0, 0, 0, 0]))


@pytest.mark.parametrize("task", ["vln", "objectnav"])
def test_goal_visibility_at_start_agrees_with_the_oracle_labels(task):
    """The start flags: the first view is the oracle's opos label; the spot check turns back."""
    from sim_worker.env import NavEnv

    env = NavEnv(task=task, split="val_unseen", num_scenes=5, oracle_labels=True)
    cells = env.vocab.grid_rows * env.vocab.grid_cols
    kinds = set()
    for seed in range(12):
        _, info = env.reset(seed=seed)
        first, from_spot = env.task.goal_at_start
        assert first == (info["oracle"]["opos"] < cells)  # same projection and occlusion test
        assert from_spot or not first
        kinds.add((first, from_spot))
        pose = env.sim.pose()
        assert env.task.goal_visibility() == (first, from_spot)
        assert np.array_equal(env.sim.pose(), pose)  # the spot check puts the robot back
        if from_spot and not first:  # seen only at another heading: turn there, then it is in view
            for k in range(1, 12):
                env.sim.set_pose(pose + np.array([0.0, 0.0, 2 * np.pi * k / 12]))
                if env.task.goal_in_view():
                    break
            else:
                pytest.fail("goal_visibility saw the goal at a heading where goal_in_view does not")
    assert (False, True) in kinds  # 12 seeds include a goal seen only after turning


def test_goal_flags_reach_the_episode_metrics():
    from sim_worker.env import NavEnv

    env = NavEnv(task="vln", split="val_unseen", num_scenes=2)
    env.reset(seed=0)
    flags = env.task.goal_at_start
    _, _, _, _, info = env.step({"waypoints": np.zeros((10, 3)), "stop": 1})
    assert info["metrics"]["goal_first_view"] == float(flags[0])
    assert info["metrics"]["goal_from_start"] == float(flags[1])


def test_vln_starts_where_the_target_is_in_view_at_one_of_4_headings():
    """INSIGHT-Bench's start constraint (``sim.vln_start_headings``), and 0 switches it off."""
    from rl_service.config import load_config
    from sim_worker.env import NavEnv

    def flags(headings: int) -> list[tuple[bool, bool]]:
        cfg = load_config(None, [f"sim.vln_start_headings={headings}"])
        env = NavEnv(task="vln", split="val_unseen", num_scenes=6, config=cfg)
        out = []
        for seed in range(18):
            env.reset(seed=seed)
            out.append((env.task.goal_in_view(), env.task.goal_visibility(4)[1]))
        env.close()
        return out

    constrained = flags(4)
    assert all(spot for _, spot in constrained)
    assert not all(first for first, _ in constrained)  # the start heading stays random
    assert not all(spot for _, spot in flags(0))  # unconstrained starts include hidden targets


def test_tracking_starts_behind_the_target_with_a_clear_line_to_it():
    from sim_worker.env import NavEnv
    from sim_worker.oracle import _arc, _point_at
    from sim_worker.tasks.tracking import START_GAP

    env = NavEnv(task="tracking", split="val_unseen", num_scenes=12)
    for seed in range(12):
        env.reset(seed=seed)
        task, pose = env.task, env.sim.pose()
        route = task.target.route
        tgt = task.target.position(0.0)
        # the target stands START_GAP along its own route, which starts at the follower
        assert np.allclose(route[0], pose[:2])
        assert np.allclose(tgt, _point_at(route, _arc(route), START_GAP))
        assert env.sim.grid.line_of_sight(pose[:2], tgt)  # nothing in between
        bearing = np.arctan2(tgt[1] - pose[1], tgt[0] - pose[0]) - pose[2]
        assert abs(np.angle(np.exp(1j * bearing))) < 1e-6  # facing it


def test_tracking_expert_does_not_read_the_targets_walking_speed():
    """Two targets that differ only in their (unseen) walking speed get the same first chunk;
    a larger gap gets a faster one."""
    from sim_worker.env import NavEnv
    from sim_worker.tasks.tracking import PURSUIT_SPEED

    env = NavEnv(task="tracking", split="val_unseen", num_scenes=5)
    env.reset(seed=2)
    task = env.task
    first = task._oracle_chunk().waypoints  # noqa: SLF001
    task.target.speed = 0.9 if task.target.speed < 0.7 else 0.3
    assert np.array_equal(task._oracle_chunk().waypoints, first)  # noqa: SLF001
    # the speed law: PURSUIT_SPEED + 0.5 * (gap along the route), gap = 0.3 m at the start
    step = np.linalg.norm(first[0, :2])
    assert step == pytest.approx((PURSUIT_SPEED + 0.5 * 0.3) * env.sim.dt, rel=0.05)
    task.target.offset += 0.2  # the target 0.2 m further ahead: 0.1 m/s faster
    faster = np.linalg.norm(task._oracle_chunk().waypoints[0, :2])  # noqa: SLF001
    assert faster == pytest.approx(step + 0.1 * env.sim.dt, rel=0.05)
    assert faster < 0.8 * env.sim.embodiment.v_max * env.sim.dt  # below the speed cap

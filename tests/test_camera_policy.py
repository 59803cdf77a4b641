"""One camera policy (``sim.randomize_camera``): the eval env and the sim worker's simulator
show the same first view of the same seed, with the randomisation on and off."""

import gymnasium as gym
import numpy as np
import pytest

from rl_service.config import load_config
from rl_service.families import get_family
from sim_worker.worker import simulator_factory

SETS = ["sim.image_width=32", "sim.image_height=32"]


def _eval_env(cfg, task):
    """The env ``navrl eval`` makes (by Gymnasium id, no camera argument)."""
    return gym.make(get_family(task).gym_entry, split="val_unseen", num_scenes=3, config=cfg)


@pytest.mark.parametrize("randomize", [True, False])
def test_eval_and_training_see_the_same_first_view_of_a_seed(randomize):
    cfg = load_config(None, [*SETS, f"sim.randomize_camera={str(randomize).lower()}"])
    env = _eval_env(cfg, "objectnav").unwrapped
    sim = simulator_factory(cfg)()  # what a sim worker of the fleet rolls episodes in
    for seed in (0, 4):
        obs, info = env.reset(seed=seed)
        sim.load_scene(info["scene_id"])
        frame, instruction = sim.reset("objectnav", seed)
        assert instruction == obs["instruction"]
        assert np.array_equal(frame, obs["rgb"])
        for ours, theirs in zip(env.sim.camera_params(), sim.sim.camera_params(), strict=True):
            assert np.array_equal(np.asarray(ours), np.asarray(theirs))
        fovy = env.sim.camera_params()[2]
        default = env.sim.embodiment.cam_fovy
        assert (fovy != pytest.approx(default)) if randomize else fovy == pytest.approx(default)
    env.close()


def test_the_camera_draw_leaves_the_episode_the_same():
    """The camera is drawn either way, so with it fixed a seed still starts where it did."""
    poses, views = [], []
    for randomize in ("true", "false"):
        cfg = load_config(None, [*SETS, f"sim.randomize_camera={randomize}"])
        env = _eval_env(cfg, "objectnav").unwrapped
        env.reset(seed=2)
        poses.append(env.sim.pose().copy())
        views.append(env.sim.camera_params()[2])
        env.close()
    assert np.array_equal(poses[0], poses[1]) and views[0] != views[1]

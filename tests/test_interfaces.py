"""Both scene simulators satisfy the SceneSimulator protocol; shared scene assets."""

import numpy as np

import sim_worker  # noqa: F401
from rl_service.config import load_config
from rl_service.interfaces import SceneSimulator
from sim_worker.episode_sim import MujocoEpisodeSim
from sim_worker.simulator import SceneCache
from tests.fakes import FakeSceneSimulator


def test_protocol_is_satisfied_and_runs_an_episode():
    cfg = load_config()
    for sim in (FakeSceneSimulator(), MujocoEpisodeSim(cfg)):
        assert isinstance(sim, SceneSimulator)
        assert sim.load_scene("apartment-train-0002") is True
        assert sim.load_scene("apartment-train-0002") is False
        frame, instruction = sim.reset("objectnav", 3)
        assert frame.dtype == np.uint8 and instruction
        for _ in range(300):
            label = sim.expert()
            step = sim.execute(label.waypoints, label.stop)
            if step.done:
                break
        assert step.done and step.metrics["success"] == 1.0
        assert step.reward == step.reward_terms["reward_total"]


def test_simulators_of_one_worker_share_scene_assets():
    cfg = load_config()
    cache = SceneCache()
    sims = [MujocoEpisodeSim(cfg, cache=cache) for _ in range(3)]
    for s in sims:
        s.load_scene("house-train-0001")
    assert cache.builds == 1
    assert len({s.scene_hash for s in sims}) == 1
    assert sims[0].sim.grid is sims[2].sim.grid
    # independent episodes in lockstep
    frames = [s.reset("vln", seed)[0] for seed, s in enumerate(sims)]
    assert not np.array_equal(frames[0], frames[1])

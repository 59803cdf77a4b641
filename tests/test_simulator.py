"""The resident-scene MuJoCo simulator: residency, rendering, execution, collisions."""

import numpy as np
import pytest

import sim_worker  # noqa: F401  (selects MUJOCO_GL before mujoco is imported)
from rl_service.net.messages import EVENT_COLLISION, EVENT_LARGE_TURN, EVENT_STOP, EVENT_STUCK
from rl_service.tokens.rvq import integrate_se2
from sim_worker.embodiment import CameraPose
from sim_worker.simulator import MujocoSceneSimulator
from sim_worker.tasks.base import events_of


@pytest.fixture(scope="module")
def sim():
    s = MujocoSceneSimulator("wheeled")
    s.load_scene("apartment-train-0000")
    return s


def _open_spot(sim, clearance=1.6):
    rng = np.random.default_rng(1)
    for p in sim.grid.sample_free(rng, 200):
        ahead = p + clearance * np.array([1.0, 0.0])
        if sim.grid.line_of_sight(p, ahead):
            return p
    raise AssertionError("no open spot")


def test_scene_is_built_once(sim):
    loads, h = sim.timings.scene_loads, sim.scene_hash
    assert sim.load_scene("apartment-train-0000") is False
    assert sim.timings.scene_loads == loads and sim.scene_hash == h
    other = MujocoSceneSimulator("wheeled")
    other.load_scene("apartment-train-0001")
    assert other.scene_hash != h


def test_render_is_not_blank_and_depends_on_the_view(sim):
    p = _open_spot(sim)
    sim.set_pose(np.array([p[0], p[1], 0.0]))
    a = sim.render()
    sim.set_pose(np.array([p[0], p[1], np.pi]))
    b = sim.render()
    assert a.shape == (96, 96, 3) and a.dtype == np.uint8
    assert a.std() > 10 and len(np.unique(a.reshape(-1, 3), axis=0)) > 20
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5
    sim.set_camera(CameraPose(120.0, 1.4, -10.0))
    assert not np.array_equal(sim.render(), b)
    sim.set_camera(CameraPose(100.0, 0.8, 0.0))


def test_follower_executes_a_straight_chunk(sim):
    p = _open_spot(sim)
    sim.set_pose(np.array([p[0], p[1], 0.0]))
    z = np.tile([0.12, 0.0, 0.0], (10, 1))  # 0.6 m/s for 2 s; 1 s is executed
    out = sim.execute(integrate_se2(z))
    assert not out.collision
    assert out.moved == pytest.approx(0.6, abs=0.12)
    assert abs(out.end[1] - p[1]) < 0.05 and abs(out.turned) < 0.05


def test_driving_into_a_wall_is_a_collision_and_stuck(sim):
    spec = sim.spec
    # face the west perimeter wall from 0.4 m away
    y = spec.depth / 2
    for y in np.linspace(0.6, spec.depth - 0.6, 40):
        if sim.grid.is_free(np.array([0.6, y])):
            break
    sim.set_pose(np.array([0.5, y, np.pi]))
    plan = integrate_se2(np.tile([0.2, 0.0, 0.0], (10, 1)))
    first = sim.execute(plan)
    second = sim.execute(plan)
    assert first.collision or second.collision
    assert events_of(second, plan[:5], stop=False) & (EVENT_COLLISION | EVENT_STUCK)


def test_events_hand_cases(sim):
    p = _open_spot(sim)
    sim.set_pose(np.array([p[0], p[1], 0.0]))
    turn = integrate_se2(np.tile([0.0, 0.0, 0.25], (10, 1)))  # 1.25 rad over the executed half
    out = sim.execute(turn)
    bits = events_of(out, turn[:5], stop=False)
    assert bits & EVENT_LARGE_TURN and not bits & EVENT_STOP
    assert events_of(out, np.zeros((5, 3)), stop=True) & EVENT_STOP

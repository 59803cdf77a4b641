"""Procedural scenes and the occupancy grid."""

import numpy as np
import pytest

from sim_worker.navmesh import NavGrid
from sim_worker.scenes import (
    CATEGORIES,
    SCENE_TYPES,
    SEEN,
    SYNONYMS,
    UNSEEN,
    generate_scene,
    parse_scene_id,
    scene_ids,
)


def test_scene_generation_is_deterministic_and_ids_differ():
    a, b = generate_scene("house-train-0003"), generate_scene("house-train-0003")
    assert a == b
    assert generate_scene("house-train-0004") != a
    assert a.scene_type == "house" and a.split == "train"


@pytest.mark.parametrize("scene_type", SCENE_TYPES)
def test_every_scene_type_generates_rooms_and_furniture(scene_type):
    spec = generate_scene(f"{scene_type}-val_unseen-0001")
    assert len(spec.rooms) >= 2
    assert len(spec.objects) >= 6
    assert len(spec.walls) >= 4
    for o in spec.objects:
        assert 0 <= o.pos[0] <= spec.width and 0 <= o.pos[1] <= spec.depth
        assert o.category in CATEGORIES


def test_category_splits():
    assert len(SEEN) >= 12
    assert not set(SEEN) & set(UNSEEN)
    assert all(c in SEEN for c in SYNONYMS.values())
    assert not set(SYNONYMS) & set(CATEGORIES)  # a synonym is a new word
    # some scenes hold several instances of a category (for extremum / ordinal references)
    spec = generate_scene("institution-train-0000")
    cats = [o.category for o in spec.objects]
    assert max(cats.count(c) for c in set(cats)) >= 2


def test_bad_scene_ids_are_clear_errors():
    with pytest.raises(ValueError, match="expected '<type>-<split>-<index>'"):
        parse_scene_id("castle-train-0001")
    with pytest.raises(ValueError, match="numeric index"):
        parse_scene_id("house-train-x")
    assert scene_ids("val_seen", 6)[5] == "apartment-val_seen-0001"


def test_free_space_is_one_component_and_reaches_most_objects():
    spec = generate_scene("house-val_unseen-0002")
    grid = NavGrid.from_scene(spec, robot_radius=0.37)
    start = grid.to_cell(grid.sample_free(np.random.default_rng(0))[0])
    field = grid.distance_field("start", start[None])
    assert np.isfinite(field[grid.free]).all()  # every navigable cell reaches the start
    from sim_worker.tasks.goals import object_field

    reachable = [np.isfinite(object_field(grid, [o], 1.0)).any() for o in spec.objects]
    assert np.mean(reachable) >= 0.8


def test_distance_field_hand_computed():
    # A 5 x 7 open box with 1 m cells: straight steps cost 1 m, diagonal steps sqrt(2) m.
    occ = np.zeros((7, 9), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    grid = NavGrid(occ, res=1.0, origin=(0.0, 0.0), robot_radius=0.0)
    field = grid.distance_field("corner", np.array([[1, 1]]))
    assert field[1, 1] == 0.0
    assert field[1, 4] == pytest.approx(3.0)  # three straight steps
    assert field[3, 3] == pytest.approx(2 * np.sqrt(2))  # two diagonal steps
    assert field[5, 7] == pytest.approx(4 * np.sqrt(2) + 2)  # four diagonal + two straight
    assert np.isinf(field[0, 0])  # walls are not navigable
    path = grid.shortest_path(field, np.array([7.5, 5.5]), smooth=False)
    assert np.allclose(path[-1], (1.5, 1.5))
    assert grid.line_of_sight(np.array([1.5, 1.5]), np.array([7.5, 5.5]))
    assert not grid.line_of_sight(np.array([1.5, 1.5]), np.array([1.5, 8.5]))

"""Rule-template instructions, INSIGHT-Bench style, that refer to one landmark uniquely.

Five instruction types (the paper's taxonomy): ``base`` (category and room), ``direction``
(a view-aware sector of the start view, in a turn-verb or a locative phrasing), ``relation``
(next to another object), ``extremum`` (largest / smallest / nearest / farthest of its
category) and ``ordinal`` (second from the left, ...). Sectors split the start view into 8
45-degree sectors: ahead, front-left, left, behind-left, behind, behind-right, right,
front-right.

Offers:
    SECTORS, INSTRUCTION_TYPES, sector_of, make_instruction.
"""

from __future__ import annotations

import numpy as np

from sim_worker.embodiment import wrap_angle
from sim_worker.scenes import ObjectInstance, SceneSpec

__all__ = ["INSTRUCTION_TYPES", "SECTORS", "make_instruction", "sector_of"]

INSTRUCTION_TYPES = ("base", "direction", "relation", "extremum", "ordinal")
SECTORS = (
    "ahead",
    "front-left",
    "left",
    "behind-left",
    "behind",
    "behind-right",
    "right",
    "front-right",
)
TURN_VERB = {
    "ahead": "Go straight ahead",
    "front-left": "Bear left",
    "left": "Turn left",
    "behind-left": "Turn around to your left",
    "behind": "Turn around",
    "behind-right": "Turn around to your right",
    "right": "Turn right",
    "front-right": "Bear right",
}
LOCATIVE = {
    "ahead": "in front of you",
    "front-left": "ahead on your left",
    "left": "on your left",
    "behind-left": "behind you on the left",
    "behind": "behind you",
    "behind-right": "behind you on the right",
    "right": "on your right",
    "front-right": "ahead on your right",
}
ORDINALS = ("first", "second", "third", "fourth")


def _bearing(pose: np.ndarray, xy: tuple[float, float]) -> float:
    return float(wrap_angle(np.arctan2(xy[1] - pose[1], xy[0] - pose[0]) - pose[2]))


def sector_of(pose: np.ndarray, xy: tuple[float, float]) -> str:
    """The view-aware sector of a point seen from ``pose`` (bearing counter-clockwise = left)."""
    b = _bearing(pose, xy)
    return SECTORS[int(np.floor((b + np.pi / 8) / (np.pi / 4))) % 8]


def _phrase(cat: str) -> str:
    return f"the {cat}"


def make_instruction(
    kind: str,
    target: ObjectInstance,
    spec: SceneSpec,
    pose: np.ndarray,
    distances: dict[str, float],
    rng: np.random.Generator,
) -> str | None:
    """An instruction of type ``kind`` that picks out ``target`` uniquely, or None if impossible.

    Args:
        kind: One of :data:`INSTRUCTION_TYPES`.
        target: The landmark to reach.
        spec: The scene.
        pose: Start pose (for view-aware sectors and ordinals).
        distances: Geodesic distance from the start to each object uid (for nearest / farthest).
        rng: Picks among equivalent phrasings.
    """
    same = [o for o in spec.objects if o.category == target.category]
    room = spec.rooms[target.room].name
    if kind == "base":
        if sum(o.room == target.room for o in same) != 1:
            return None
        forms = (
            f"Walk to the {target.category} in the {room}.",
            f"Go into the {room} and stop by the {target.category}.",
            f"Head to the {room} and wait next to the {target.category}.",
        )
        return str(rng.choice(forms))
    if kind == "direction":
        sector = sector_of(pose, target.pos)
        if sum(sector_of(pose, o.pos) == sector for o in same) != 1:
            return None
        if rng.random() < 0.5:
            return f"{TURN_VERB[sector]} and walk to the {target.category}."
        return f"Go to the {target.category} {LOCATIVE[sector]}."
    if kind == "relation":
        others = [o for o in spec.objects if o.category != target.category]
        if not others:
            return None

        def nearest(o: ObjectInstance) -> ObjectInstance:
            return min(others, key=lambda x: np.hypot(x.pos[0] - o.pos[0], x.pos[1] - o.pos[1]))

        anchor = nearest(target)
        if np.hypot(anchor.pos[0] - target.pos[0], anchor.pos[1] - target.pos[1]) > 3.0:
            return None
        if sum(nearest(o).category == anchor.category for o in same) != 1:
            return None
        word = str(rng.choice(("next to", "beside", "near")))
        return f"Go to the {target.category} {word} the {anchor.category}."
    if kind == "extremum":
        if len(same) < 2:
            return None
        options = []
        vols = sorted(same, key=lambda o: o.volume)
        if vols[-1] is target and vols[-1].volume > 1.1 * vols[-2].volume:
            options.append(f"Go to the largest {target.category}.")
        if vols[0] is target and vols[1].volume > 1.1 * vols[0].volume:
            options.append(f"Go to the smallest {target.category}.")
        dist = sorted(same, key=lambda o: distances.get(o.uid, np.inf))
        d = [distances.get(o.uid, np.inf) for o in dist]
        if dist[0] is target and d[1] - d[0] > 1.0:
            options.append(f"Walk to the nearest {target.category}.")
        if dist[-1] is target and np.isfinite(d[-1]) and d[-1] - d[-2] > 1.0:
            options.append(f"Walk to the farthest {target.category}.")
        return str(rng.choice(options)) if options else None
    if kind == "ordinal":
        if not 2 <= len(same) <= len(ORDINALS):
            return None
        bearings = [_bearing(pose, o.pos) for o in same]
        if max(abs(b) for b in bearings) > np.radians(80):  # all in the frontal half-view
            return None
        order = sorted(same, key=lambda o: -_bearing(pose, o.pos))  # left to right
        gaps = np.diff(sorted(bearings))
        if gaps.min() < np.radians(8):
            return None
        i = order.index(target)
        if rng.random() < 0.5:
            return f"Go to the {ORDINALS[i]} {target.category} from the left."
        return f"Go to the {ORDINALS[len(order) - 1 - i]} {target.category} from the right."
    raise ValueError(f"kind: expected one of {list(INSTRUCTION_TYPES)}, got {kind!r}")

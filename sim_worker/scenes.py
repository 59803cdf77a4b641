"""Procedural navigation scenes: deterministic floor plans with furniture, from a scene id.

A scene id reads ``<type>-<split>-<index>``, e.g. ``house-val_unseen-0004``: type one of
:data:`SCENE_TYPES`, split one of :data:`SPLITS`. Everything about the scene follows from the
id (a seeded generator): the footprint, rooms split by walls with door gaps, and furniture of
open-vocabulary categories placed so free space stays connected. Outdoor scenes have a
perimeter fence, zones instead of rooms, and scattered obstacles.

Object categories are split as HM3D-OVON: :data:`SEEN` categories are targets in training,
:data:`SYNONYMS` are new words for seen categories (``couch`` for ``sofa``) and :data:`UNSEEN`
categories are never targets in training (they still furnish training scenes).

Offers:
    SceneSpec, Room, ObjectInstance: the generated layout (metres, radians).
    generate_scene: scene id -> SceneSpec (deterministic).
    scene_ids: the ids of a split.
    Category tables: CATEGORIES, SEEN, UNSEEN, SYNONYMS.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CATEGORIES",
    "SCENE_TYPES",
    "SEEN",
    "SPLITS",
    "SYNONYMS",
    "UNSEEN",
    "ObjectInstance",
    "Room",
    "SceneSpec",
    "generate_scene",
    "parse_scene_id",
    "scene_ids",
]

GENERATOR_VERSION = 1
SCENE_TYPES = ("apartment", "house", "commercial", "institution", "outdoor")
SPLITS = ("train", "val_seen", "val_unseen")
WALL_HEIGHT = 2.5  # m
WALL_THICK = 0.12  # m
DOOR_WIDTH = 1.3  # m


@dataclass(frozen=True)
class Category:
    """A furniture category: shape, nominal size (m) and base colour (RGBA)."""

    name: str
    shape: str  # "box" | "cylinder"
    size: tuple[float, float, float]  # full extents x, y, z (m); cylinders: (d, d, h)
    rgba: tuple[float, float, float, float]
    outdoor: bool = False


CATEGORIES: dict[str, Category] = {
    c.name: c
    for c in (
        Category("sofa", "box", (1.9, 0.85, 0.8), (0.55, 0.33, 0.2, 1)),
        Category("bed", "box", (2.0, 1.5, 0.55), (0.85, 0.85, 0.95, 1)),
        Category("table", "box", (1.3, 0.8, 0.75), (0.72, 0.52, 0.3, 1), outdoor=True),
        Category("chair", "box", (0.5, 0.5, 0.95), (0.85, 0.15, 0.15, 1), outdoor=True),
        Category("tv", "box", (1.1, 0.2, 0.75), (0.06, 0.06, 0.08, 1)),
        Category("plant", "cylinder", (0.5, 0.5, 1.1), (0.15, 0.6, 0.2, 1), outdoor=True),
        Category("fridge", "box", (0.75, 0.7, 1.8), (0.92, 0.92, 0.92, 1)),
        Category("toilet", "box", (0.45, 0.65, 0.75), (0.98, 0.98, 1.0, 1)),
        Category("bookshelf", "box", (1.1, 0.35, 1.9), (0.35, 0.22, 0.12, 1)),
        Category("lamp", "cylinder", (0.3, 0.3, 1.6), (0.95, 0.85, 0.2, 1), outdoor=True),
        Category("cabinet", "box", (0.9, 0.5, 1.0), (0.5, 0.5, 0.55, 1)),
        Category("bench", "box", (1.6, 0.45, 0.5), (0.1, 0.5, 0.55, 1), outdoor=True),
        Category("piano", "box", (1.5, 0.6, 1.25), (0.02, 0.02, 0.02, 1)),
        Category("washing machine", "box", (0.65, 0.65, 0.9), (0.6, 0.8, 0.95, 1)),
        Category("bathtub", "box", (1.7, 0.8, 0.6), (0.7, 0.9, 0.95, 1)),
        Category("trash can", "cylinder", (0.4, 0.4, 0.7), (0.1, 0.3, 0.1, 1), outdoor=True),
        Category("tree", "cylinder", (0.6, 0.6, 2.4), (0.2, 0.45, 0.15, 1), outdoor=True),
    )
}
SEEN = (
    "sofa",
    "bed",
    "table",
    "chair",
    "tv",
    "plant",
    "fridge",
    "toilet",
    "bookshelf",
    "lamp",
    "cabinet",
    "bench",
    "tree",
)
UNSEEN = ("piano", "washing machine", "bathtub", "trash can")
SYNONYMS = {
    "couch": "sofa",
    "television": "tv",
    "potted plant": "plant",
    "refrigerator": "fridge",
    "bookcase": "bookshelf",
    "cupboard": "cabinet",
    "dining table": "table",
    "floor lamp": "lamp",
}

ROOM_NAMES = {
    "apartment": ("living room", "bedroom", "kitchen", "bathroom", "study"),
    "house": (
        "living room",
        "bedroom",
        "kitchen",
        "bathroom",
        "dining room",
        "study",
        "laundry room",
        "hallway",
    ),
    "commercial": ("lobby", "shop", "cafe", "storage room", "office"),
    "institution": ("classroom", "office", "library", "corridor", "meeting room"),
    "outdoor": ("plaza", "garden", "courtyard", "park"),
}
ROOM_FURNITURE = {
    "living room": ("sofa", "tv", "table", "chair", "plant", "lamp", "bookshelf", "piano"),
    "bedroom": ("bed", "cabinet", "lamp", "chair", "plant", "bookshelf"),
    "kitchen": ("fridge", "table", "chair", "cabinet", "trash can"),
    "bathroom": ("toilet", "bathtub", "cabinet", "washing machine"),
    "study": ("bookshelf", "table", "chair", "lamp", "plant"),
    "dining room": ("table", "chair", "cabinet", "plant", "lamp"),
    "laundry room": ("washing machine", "cabinet", "trash can"),
    "hallway": ("plant", "bench", "cabinet", "lamp"),
    "lobby": ("sofa", "plant", "bench", "tv", "trash can"),
    "shop": ("cabinet", "bookshelf", "table", "plant"),
    "cafe": ("table", "chair", "sofa", "plant", "trash can"),
    "storage room": ("cabinet", "bookshelf", "trash can"),
    "office": ("table", "chair", "cabinet", "plant", "bookshelf", "lamp"),
    "classroom": ("table", "chair", "tv", "cabinet", "piano"),
    "library": ("bookshelf", "table", "chair", "lamp", "sofa"),
    "corridor": ("bench", "plant", "trash can"),
    "meeting room": ("table", "chair", "tv", "plant"),
}
OUTDOOR_FURNITURE = ("tree", "bench", "lamp", "trash can", "plant", "table", "chair")
FOOTPRINT = {  # (min, max) side lengths (m)
    "apartment": ((8.0, 11.0), (7.0, 9.0)),
    "house": ((11.0, 14.0), (9.0, 12.0)),
    "commercial": ((13.0, 17.0), (10.0, 13.0)),
    "institution": ((14.0, 18.0), (11.0, 14.0)),
    "outdoor": ((13.0, 17.0), (13.0, 17.0)),
}
MIN_ROOM = 2.6  # m, smallest room side


@dataclass(frozen=True)
class Room:
    """A rectangular room (or outdoor zone): name and bounds (m)."""

    name: str
    x0: float
    y0: float
    x1: float
    y1: float

    def contains(self, x: float, y: float) -> bool:
        """Whether the point lies inside the room's rectangle."""
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1


@dataclass(frozen=True)
class ObjectInstance:
    """One piece of furniture.

    Attributes:
        uid: Unique name within the scene (``chair_2``).
        category: Category name (a key of :data:`CATEGORIES`).
        pos: Centre of the footprint ``(x, y)`` (m).
        size: Full extents ``(sx, sy, sz)`` after the yaw is applied (axis-aligned) (m).
        shape: ``"box"`` or ``"cylinder"``.
        rgba: Colour.
        room: Index into :attr:`SceneSpec.rooms`.
    """

    uid: str
    category: str
    pos: tuple[float, float]
    size: tuple[float, float, float]
    shape: str
    rgba: tuple[float, float, float, float]
    room: int

    @property
    def volume(self) -> float:
        """Bounding volume (m^3), for "largest" / "smallest" references."""
        return float(np.prod(self.size))


@dataclass(frozen=True)
class SceneSpec:
    """A generated scene layout.

    Attributes:
        scene_id: The id it was generated from.
        scene_type: One of :data:`SCENE_TYPES`.
        split: One of :data:`SPLITS`.
        width: Footprint along x (m).
        depth: Footprint along y (m).
        walls: Wall boxes ``(x0, y0, x1, y1)`` (m), perimeter included.
        rooms: Rooms or outdoor zones.
        objects: Furniture.
    """

    scene_id: str
    scene_type: str
    split: str
    width: float
    depth: float
    walls: tuple[tuple[float, float, float, float], ...]
    rooms: tuple[Room, ...]
    objects: tuple[ObjectInstance, ...] = field(default=())

    def room_of(self, x: float, y: float) -> int:
        """Index of the room containing the point (-1 if none)."""
        for i, room in enumerate(self.rooms):
            if room.contains(x, y):
                return i
        return -1

    def categories(self) -> tuple[str, ...]:
        """Categories present in the scene, sorted."""
        return tuple(sorted({o.category for o in self.objects}))


def parse_scene_id(scene_id: str) -> tuple[str, str, int]:
    """Split ``<type>-<split>-<index>`` into its parts; a clear ValueError otherwise."""
    parts = scene_id.split("-")
    if len(parts) != 3 or parts[0] not in SCENE_TYPES or parts[1] not in SPLITS:
        raise ValueError(
            f"scene id: expected '<type>-<split>-<index>' with type in {list(SCENE_TYPES)} and "
            f"split in {list(SPLITS)}, got {scene_id!r}"
        )
    if not parts[2].isdigit():
        raise ValueError(f"scene id: expected a numeric index, got {scene_id!r}")
    return parts[0], parts[1], int(parts[2])


def scene_ids(split: str, count: int, types: tuple[str, ...] = SCENE_TYPES) -> list[str]:
    """The first ``count`` scene ids of a split, cycling through the scene types."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {list(SPLITS)}, got {split!r}")
    return [f"{types[i % len(types)]}-{split}-{i // len(types):04d}" for i in range(count)]


def _rng(scene_id: str) -> np.random.Generator:
    digest = hashlib.sha256(f"navrl-scene-v{GENERATOR_VERSION}:{scene_id}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "big"))


def _split_rooms(
    rng: np.random.Generator, rect: tuple[float, float, float, float], target: int
) -> tuple[list[tuple[float, ...]], list[tuple[float, ...]], list[tuple[float, float]]]:
    """Binary space partition into about ``target`` rooms; one door gap per split wall.

    Returns:
        ``(rooms, walls, doors)``: room rectangles, internal wall boxes (door cut out), and
        door-gap centres.
    """
    rooms, walls, doors = [rect], [], []  # doors: (x, y) centres of door gaps
    for _ in range(8 * target):
        if len(rooms) >= target:
            break
        rooms.sort(key=lambda r: -(r[2] - r[0]) * (r[3] - r[1]))
        x0, y0, x1, y1 = rooms[0]
        vertical = (x1 - x0) >= (y1 - y0)  # split the long side with a wall across it
        lo, hi = (x0, x1) if vertical else (y0, y1)
        if hi - lo < 2 * MIN_ROOM:
            break
        for _try in range(10):
            cut = float(rng.uniform(lo + MIN_ROOM, hi - MIN_ROOM))
            # keep the new wall clear of the door gaps it would end at
            if all(abs((dx if vertical else dy) - cut) > DOOR_WIDTH for dx, dy in doors):
                break
        else:
            break
        span = (y0, y1) if vertical else (x0, x1)
        door = float(rng.uniform(span[0] + 0.4 + DOOR_WIDTH / 2, span[1] - 0.4 - DOOR_WIDTH / 2))
        t = WALL_THICK / 2
        if vertical:
            walls += [
                (cut - t, y0, cut + t, door - DOOR_WIDTH / 2),
                (cut - t, door + DOOR_WIDTH / 2, cut + t, y1),
            ]
            doors.append((cut, door))
            rooms[0:1] = [(x0, y0, cut, y1), (cut, y0, x1, y1)]
        else:
            walls += [
                (x0, cut - t, door - DOOR_WIDTH / 2, cut + t),
                (door + DOOR_WIDTH / 2, cut - t, x1, cut + t),
            ]
            doors.append((door, cut))
            rooms[0:1] = [(x0, y0, x1, cut), (x0, cut, x1, y1)]
    return rooms, walls, doors


def _overlaps(
    a: tuple[float, float, float, float], b: tuple[float, float, float, float], margin: float
) -> bool:
    return not (
        a[2] + margin <= b[0]
        or b[2] + margin <= a[0]
        or a[3] + margin <= b[1]
        or b[3] + margin <= a[1]
    )


def generate_scene(scene_id: str) -> SceneSpec:
    """Generate the scene of an id; the same id always gives the same scene.

    Connectivity of the free space is checked by the simulator's occupancy grid
    (:mod:`sim_worker.navmesh`); the generator keeps furniture away from door gaps and from
    each other so that rooms stay reachable.
    """
    scene_type, split, _ = parse_scene_id(scene_id)
    rng = _rng(scene_id)
    (wlo, whi), (dlo, dhi) = FOOTPRINT[scene_type]
    width, depth = float(rng.uniform(wlo, whi)), float(rng.uniform(dlo, dhi))
    t = WALL_THICK
    perimeter = [
        (-t, -t, width + t, 0.0),
        (-t, depth, width + t, depth + t),
        (-t, 0.0, 0.0, depth),
        (width, 0.0, width + t, depth),
    ]
    outdoor = scene_type == "outdoor"
    if outdoor:
        hw, hd = width / 2, depth / 2
        rects = [
            (0.0, 0.0, hw, hd),
            (hw, 0.0, width, hd),
            (0.0, hd, hw, depth),
            (hw, hd, width, depth),
        ]
        inner, doors = [], []
    else:
        target = {"apartment": 4, "house": 6, "commercial": 4, "institution": 6}[scene_type]
        rects, inner, doors = _split_rooms(rng, (0.0, 0.0, width, depth), target)
    names = list(ROOM_NAMES[scene_type])
    rng.shuffle(names)
    rooms = tuple(Room(names[i % len(names)], *r) for i, r in enumerate(rects))
    # Furniture: place per room, away from walls' door gaps and from other objects.
    keepout = [(dx - 1.1, dy - 1.1, dx + 1.1, dy + 1.1) for dx, dy in doors]
    placed: list[tuple[float, float, float, float]] = []
    objects: list[ObjectInstance] = []
    counts: dict[str, int] = {}
    for ri, room in enumerate(rooms):
        pool = OUTDOOR_FURNITURE if outdoor else ROOM_FURNITURE[room.name]
        area = (room.x1 - room.x0) * (room.y1 - room.y0)
        n_obj = int(np.clip(round(area / (9.0 if outdoor else 7.0) + rng.uniform(-0.5, 1.5)), 2, 6))
        for _ in range(n_obj):
            # repeat categories within a room sometimes, for extremum / ordinal references
            if objects and objects[-1].room == ri and rng.random() < 0.35:
                name = objects[-1].category
            else:
                name = str(rng.choice(pool))
            cat = CATEGORIES[name]
            scale = float(rng.uniform(0.8, 1.2))
            sx, sy, sz = (s * scale for s in cat.size)
            if rng.random() < 0.5 and cat.shape == "box":
                sx, sy = sy, sx  # a quarter turn
            for _try in range(20):
                against_wall = not outdoor and rng.random() < 0.6
                gap = 0.08 + t / 2 if against_wall else 1.0
                xlo, xhi = room.x0 + sx / 2 + gap, room.x1 - sx / 2 - gap
                ylo, yhi = room.y0 + sy / 2 + gap, room.y1 - sy / 2 - gap
                if xhi < xlo or yhi < ylo:
                    continue
                x, y = float(rng.uniform(xlo, xhi)), float(rng.uniform(ylo, yhi))
                if against_wall:  # flush with one of the room's walls
                    side = int(rng.integers(4))
                    x = (xlo, xhi, x, x)[side]
                    y = (y, y, ylo, yhi)[side]
                box = (x - sx / 2, y - sy / 2, x + sx / 2, y + sy / 2)
                if any(_overlaps(box, k, 0.0) for k in keepout):
                    continue
                if any(_overlaps(box, p, 0.9) for p in placed):
                    continue
                placed.append(box)
                counts[name] = counts.get(name, 0) + 1
                jitter = rng.uniform(-0.08, 0.08, size=3)
                rgba = tuple(
                    float(np.clip(c + j, 0, 1)) for c, j in zip(cat.rgba[:3], jitter, strict=True)
                )
                objects.append(
                    ObjectInstance(
                        uid=f"{name.replace(' ', '_')}_{counts[name]}",
                        category=name,
                        pos=(x, y),
                        size=(float(sx), float(sy), float(sz)),
                        shape=cat.shape,
                        rgba=(*rgba, 1.0),
                        room=ri,
                    )
                )
                break
    return SceneSpec(
        scene_id=scene_id,
        scene_type=scene_type,
        split=split,
        width=width,
        depth=depth,
        walls=tuple(perimeter + inner),
        rooms=rooms,
        objects=tuple(objects),
    )

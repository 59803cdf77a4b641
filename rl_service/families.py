"""The one registry of task families.

A task family is a kind of episode the simulators run and the learner trains on: its name
(the ``--tasks`` choices, the ``task`` of a rollout job), its Gymnasium id, the task class a
simulator builds (as a ``module:Class`` string, so that reading the registry imports no
simulator), the section of ``rewards`` its terminal reward reads, and the metrics its
evaluation table and the status view show, in order.

Adding a family is its task module under ``sim_worker/tasks/``, its reward and its
``rewards`` config section, one :class:`Family` in :data:`FAMILIES`, and its tests; the CLI,
the gym registration, the evaluation tables, the status columns, the pool and the trial read
the list from here (``tests/test_families.py`` walks the registry through each of them).

Offers:
    Family, FAMILIES, family_names, get_family.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FAMILIES", "Family", "family_names", "get_family"]


@dataclass(frozen=True)
class Family:
    """One task family.

    Attributes:
        name: Its name (``vln``), the ``task`` field of jobs and records.
        label: Its name in tables (``VLN``).
        gym_id: The Gymnasium id its env is registered under (``navrl/VLN-v0``).
        task_class: ``module:Class`` of its :class:`sim_worker.tasks.base.NavTask`.
        reward_section: The ``rewards.<section>`` its terminal reward reads.
        metrics: The headline metrics of its evaluation table, in order.
    """

    name: str
    label: str
    gym_id: str
    task_class: str
    reward_section: str
    metrics: tuple[str, ...]

    @property
    def gym_entry(self) -> str:
        """``sim_worker:<gym_id>``: the id that makes ``gymnasium.make`` import the simulator."""
        return f"sim_worker:{self.gym_id}"


FAMILIES: tuple[Family, ...] = (  # in the paper's order
    Family(
        "vln",
        "VLN",
        "navrl/VLN-v0",
        "sim_worker.tasks.vln:VLNTask",
        "vln",
        ("NE", "OS", "SR", "SPL", "nDTW"),
    ),
    Family(
        "objectnav",
        "ObjectNav",
        "navrl/ObjectNav-v0",
        "sim_worker.tasks.objectnav:ObjectNavTask",
        "obj",
        ("SR", "SPL", "OS"),
    ),
    Family(
        "tracking",
        "Tracking",
        "navrl/Tracking-v0",
        "sim_worker.tasks.tracking:TrackingTask",
        "evt",
        ("SR", "TR", "CR", "CR (person)", "lost"),
    ),
)


def family_names() -> tuple[str, ...]:
    """The families' names, in registry order."""
    return tuple(f.name for f in FAMILIES)


def get_family(name: str) -> Family:
    """The family called ``name``; a ``ValueError`` naming the known ones otherwise."""
    for f in FAMILIES:
        if f.name == name:
            return f
    raise ValueError(f"task family: expected one of {list(family_names())}, got {name!r}")

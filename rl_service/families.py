"""The one registry of task families.

A task family is a kind of episode the simulators run and the learner trains on: its name
(the ``--tasks`` choices, the ``task`` of a rollout job), its Gymnasium id, the task class a
simulator builds (as a ``module:Class`` string, so that reading the registry imports no
simulator), the section of ``rewards`` its terminal reward reads, the metrics its
evaluation table and the status view show, in order, and its colour in the plots.

Adding a family is its task module under ``sim_worker/tasks/``, its reward and its
``rewards`` config section, one :class:`Family` at the END of :data:`FAMILIES`, and its
tests; the CLI, the gym registration, the evaluation tables, the status columns, the pool,
collection and the trial read the list from here (``tests/test_families.py`` walks the
registry through each of them). The order is part of the data: collection gives family
``j`` the episode seeds ``j * SEED_STRIDE + ...`` (:func:`learner.sft.collect.episode_seed`),
so a family inserted before others would move their seeds.

The learner makes envs by :attr:`Family.gym_entry` (``sim_worker:navrl/VLN-v0``):
Gymnasium imports the simulator package from that string when the env is made. That string
is the Gymnasium boundary, not an import: no module under ``learner/`` imports
``sim_worker`` (``tests/test_layout.py`` checks).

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
        metrics: The headline metrics of its evaluation table, in order (names of
            :data:`learner.eval.tables.LEGEND`).
        colour: Its colour in the status plots (a matplotlib colour name).
        needs_target_seen: Collection drops its expert episodes that never see their target
            (the paper's target filter; :func:`learner.sft.collect.quality_control`).
    """

    name: str
    label: str
    gym_id: str
    task_class: str
    reward_section: str
    metrics: tuple[str, ...]
    colour: str = "tab:gray"
    needs_target_seen: bool = False

    @property
    def gym_entry(self) -> str:
        """``sim_worker:<gym_id>``: the id that makes ``gymnasium.make`` import the simulator."""
        return f"sim_worker:{self.gym_id}"


FAMILIES: tuple[Family, ...] = (  # in the paper's order; a new family goes last
    Family(
        "vln",
        "VLN",
        "navrl/VLN-v0",
        "sim_worker.tasks.vln:VLNTask",
        "vln",
        ("NE", "OS", "SR", "SPL", "nDTW"),
        colour="tab:blue",
        needs_target_seen=True,
    ),
    Family(
        "objectnav",
        "ObjectNav",
        "navrl/ObjectNav-v0",
        "sim_worker.tasks.objectnav:ObjectNavTask",
        "obj",
        ("SR", "SPL", "OS"),
        colour="tab:orange",
        needs_target_seen=True,
    ),
    Family(
        "tracking",
        "Tracking",
        "navrl/Tracking-v0",
        "sim_worker.tasks.tracking:TrackingTask",
        "evt",
        ("SR", "TR", "CR", "CR (person)", "lost"),
        colour="tab:green",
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

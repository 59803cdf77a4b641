"""Which launcher a fleet runs under: supervisord (default) or Ray (``fleet.launcher``).

``navrl up`` starts a fleet under the config's launcher; ``navrl down`` and ``navrl status``
find the launcher of a run folder by what ``up`` left there (``ray_fleet.json`` for Ray,
else supervisord's files). Ray is imported only for a Ray fleet, so this module, like the
supervisord launcher, works without the ``[ray]`` extra.

Offers:
    up, down, fleet_report, is_ray_fleet.
"""

from __future__ import annotations

import sys
from pathlib import Path

from rl_service.app.fleet import launch, supervisord
from rl_service.config import NavrlConfig

__all__ = ["down", "fleet_report", "is_ray_fleet", "up"]

RAY_FLEET_FILE = "ray_fleet.json"  # rl_service.app.fleet.ray_launch.FLEET_FILE (no Ray import)


def _ray():
    """:mod:`rl_service.app.fleet.ray_launch`; without Ray, a FleetError naming the extra."""
    try:
        from rl_service.app.fleet import ray_launch
    except ImportError as exc:
        raise supervisord.FleetError(str(exc)) from None
    return ray_launch


def is_ray_fleet(run_dir: str | Path) -> bool:
    """Whether ``navrl up --launcher ray`` started the fleet of ``run_dir`` (not yet down)."""
    return (Path(run_dir) / RAY_FLEET_FILE).is_file()


def up(
    cfg: NavrlConfig, config_path: str | Path, iterations: int | None = None, wait: bool = True
) -> Path:
    """:func:`rl_service.app.fleet.launch.up` or :func:`.ray_launch.up`, by ``fleet.launcher``.

    Returns a file in the run folder (supervisord.conf, or ray_fleet.json).
    """
    if cfg.fleet.launcher == "ray":
        return _ray().up(cfg, config_path, iterations, wait)
    return launch.up(cfg, config_path, iterations, wait)


def down(run_dir: str | Path) -> None:
    """Stop the fleet of ``run_dir`` under the launcher that started it."""
    if is_ray_fleet(run_dir):  # its words to stderr, as supervisorctl's
        rows = _ray().down(run_dir)
        said = ", ".join(f"{r['name']} {r['said']}" for r in rows)
        print(f"navrl down: {said or 'its supervisor actor was gone'}", file=sys.stderr)
        return
    supervisord.down(run_dir)


def fleet_report(run_dir: str | Path) -> str:
    """The programs of the fleet of ``run_dir`` and their states; "" when none runs."""
    if is_ray_fleet(run_dir):
        return _ray().fleet_report(run_dir)
    return supervisord.fleet_report(run_dir)

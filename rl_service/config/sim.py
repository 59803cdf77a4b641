"""Configuration sections of the simulation: MuJoCo, embodiment, camera and task rewards.

Offers:
    SimConfig: the ``sim`` section (rendering, decision period, embodiment, simulator,
        camera randomisation and whether it is on, episode budget).
    RewardsConfig: the ``rewards`` section, with VLNRewardConfig (``rewards.vln``),
        OBJRewardConfig (``rewards.obj``) and EVTRewardConfig (``rewards.evt``): the
        task-specific terminal rewards, at the paper's values.

The sections follow the rules of :mod:`rl_service.config` (every field a ``param`` with its
unit, doc and bounds; defaults are the paper's where it gives one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rl_service.config.schema import NO_VALUE as _NO_VALUE
from rl_service.config.schema import ConfigError, Section, param, require, section

__all__ = [
    "EVTRewardConfig",
    "OBJRewardConfig",
    "RewardsConfig",
    "SimConfig",
    "VLNRewardConfig",
]


@dataclass(frozen=True)
class SimConfig(Section):
    """MuJoCo simulation, embodiment and camera randomisation."""

    image_width: int = param(  # px
        96, "px", "Rendered RGB width (CPU default; the paper streams 480).", ge=8
    )
    image_height: int = param(  # px
        96, "px", "Rendered RGB height (CPU default; the paper streams 270).", ge=8
    )
    decision_period: float = param(  # s
        1.0, "s", "Sim time a decoded chunk runs before the next decision" + _NO_VALUE, gt=0
    )
    embodiment: Literal["wheeled", "legged"] = param(  # unitless
        "wheeled", "unitless", "Base: differential-drive wheeled or holonomic legged-like."
    )
    simulator: Literal["mujoco", "probe"] = param(  # unitless
        "mujoco",
        "unitless",
        "SceneSimulator of the sim workers: 'mujoco' (the three tasks) or 'probe' (the"
        " known-answer probe task of navrl bench learn: the frame fixes the correct turn).",
    )
    fov_range: tuple[float, float] = param(  # deg
        (90.0, 130.0), "deg", "Horizontal FOV sampled per episode (paper: 90-130).", gt=0, lt=180
    )
    height_range: tuple[float, float] = param(  # metres
        (0.5, 1.5), "m", "Camera height sampled per episode (paper: 0.5-1.5).", gt=0
    )
    pitch_range: tuple[float, float] = param(  # deg
        (-15.0, 15.0), "deg", "Camera pitch sampled per episode (paper: -15..15).", ge=-90, le=90
    )
    randomize_camera: bool = param(  # unitless
        True,
        "unitless",
        "Sample each episode's camera from fov_range, height_range and pitch_range (the"
        " paper's randomisation); false: the embodiment's fixed camera. One setting for the"
        " sim workers, navrl collect, navrl pool and navrl eval, so an episode seed is the"
        " same episode (and first view) in each.",
    )
    max_steps: int = param(  # decision steps
        300, "decision steps", "Episode budget T0 (paper: 300).", ge=1
    )
    vln_start_headings: int = param(  # count
        4,
        "count",
        "VLN starts where the target is in view at one of this many evenly spaced headings"
        " (paper, INSIGHT-Bench: 4 inventory views); 0 = any start.",
        ge=0,
    )

    def _check(self) -> None:
        for name in ("fov_range", "height_range", "pitch_range"):
            low, high = getattr(self, name)
            if low > high:
                raise ConfigError(
                    name, f"expected [low, high] with low <= high, got {[low, high]!r}"
                )


@dataclass(frozen=True)
class VLNRewardConfig(Section):
    """R_VLN = (1 + nDTW) 1[success] + exp(-max(d_T, d_clip)^2 / sigma_d^2) - 0.25 1[timeout]."""

    success_radius: float = param(  # metres
        3.0, "m", "Success if stopped within this distance (paper: 3.0).", gt=0
    )
    sigma_d: float = param(  # metres
        3.0, "m", "Width sigma_d of the proximity kernel (paper: 3.0).", gt=0
    )
    d_clip: float = param(  # metres
        2.0, "m", "The kernel is flat below this distance (paper: 2.0).", ge=0
    )
    timeout_penalty: float = param(  # unitless
        0.25, "unitless", "Charged when the budget ends with no stop (paper: 0.25).", ge=0
    )
    t0: int = param(  # decision steps
        300, "decision steps", "Budget T0 whose exhaustion is a timeout (paper: 300).", ge=1
    )

    def _check(self) -> None:
        require(self, "d_clip", "<=", "success_radius")


@dataclass(frozen=True)
class OBJRewardConfig(Section):
    """R_OBJ = (1 + 0.25 PL) 1[success] + 0.25 exp(-max(d_T, d_clip)^2 / sigma_d^2)."""

    success_radius: float = param(  # metres
        1.0, "m", "Success if stopped within this distance (paper: 1.0).", gt=0
    )
    sigma_d: float = param(  # metres
        3.0, "m", "Width sigma_d of the proximity kernel (paper: 3.0).", gt=0
    )
    d_clip: float = param(  # metres
        1.0, "m", "The kernel is flat below this distance (paper: 1.0).", ge=0
    )
    efficiency_bonus: float = param(  # unitless
        0.25, "unitless", "Weight of PL = d0/max(d0, l) on success (paper: 0.25).", ge=0
    )
    proximity_weight: float = param(  # unitless
        0.25, "unitless", "Weight of the proximity kernel (paper: 0.25).", ge=0
    )

    def _check(self) -> None:
        require(self, "d_clip", "<=", "success_radius")


@dataclass(frozen=True)
class EVTRewardConfig(Section):
    """R_EVT = 1[success] - 0.5 1[collision] + sum_t (0.7 q_t + 0.3 m_t) / T_norm."""

    alpha0: float = param(  # rad
        0.14, "rad", "Dead zone alpha_0 of the bearing factor c (paper: 0.14).", ge=0
    )
    sigma_alpha: float = param(  # rad
        0.35, "rad", "Width sigma_alpha of c outside the dead zone (paper: 0.35).", gt=0
    )
    band_low: float = param(  # metres
        1.5, "m", "Lower edge of the flat range band b (paper: 1.5).", ge=0
    )
    band_high: float = param(  # metres
        3.0, "m", "Upper edge of the flat range band b (paper: 3.0).", gt=0
    )
    sigma_near: float = param(  # metres
        0.35, "m", "Width of b closer than band_low (paper: 0.35).", gt=0
    )
    sigma_far: float = param(  # metres
        1.0, "m", "Width of b farther than band_high (paper: 1.0).", gt=0
    )
    w_quality: float = param(  # unitless
        0.7, "unitless", "Weight of the view quality q_t (paper: 0.7).", ge=0
    )
    w_motion: float = param(  # unitless
        0.3, "unitless", "Weight of the plan match m_t (paper: 0.3).", ge=0
    )
    collision_penalty: float = param(  # unitless
        0.5, "unitless", "Charged on a collision (paper: 0.5).", ge=0
    )
    t0: int = param(  # decision steps
        300, "decision steps", "T0 of T_norm = max(T, T0) on an early end (paper: 300).", ge=1
    )
    success_min_dist: float = param(  # metres
        1.0, "m", "Success needs the target at least this far (paper: 1).", ge=0
    )
    success_max_dist: float = param(  # metres
        3.0, "m", "Success needs the target at most this far (paper: 3).", gt=0
    )
    success_max_bearing: float = param(  # rad
        0.52, "rad", "Success needs |bearing| <= this" + _NO_VALUE, gt=0
    )

    def _check(self) -> None:
        require(self, "band_low", "<", "band_high")
        require(self, "success_min_dist", "<", "success_max_dist")


@dataclass(frozen=True)
class RewardsConfig(Section):
    """Task-specific terminal rewards (paper section Task-Specific Terminal Rewards)."""

    vln: VLNRewardConfig = section(VLNRewardConfig, "Instruction following, R_VLN.")
    obj: OBJRewardConfig = section(OBJRewardConfig, "Object goal navigation, R_OBJ.")
    evt: EVTRewardConfig = section(EVTRewardConfig, "Embodied visual tracking, R_EVT.")

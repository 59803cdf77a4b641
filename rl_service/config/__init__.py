"""Typed navrl configuration: YAML loaded into frozen, validated dataclasses.

The package holds the root and its loaders here, the sections in one module per group of
sections that change together, and the machinery apart:

- :mod:`rl_service.config.fleet`: TransportConfig, FleetConfig (ROLES, STARTSECS);
- :mod:`rl_service.config.tokens`: TokensConfig, RVQConfig, HistoryConfig;
- :mod:`rl_service.config.sim`: SimConfig, RewardsConfig with VLN/OBJ/EVTRewardConfig;
- :mod:`rl_service.config.policy`: PolicyConfig with HFPolicyConfig, InferenceConfig;
- :mod:`rl_service.config.learner`: LearnerConfig with GRPOConfig, PoolConfig, SFTConfig, ...;
- :mod:`rl_service.config.schema`: typing, validation, key-path errors, YAML in and out.

Every section class is re-exported here, so ``from rl_service.config import SimConfig`` works;
nothing in the package imports torch.

Offers:
    NavrlConfig: the root, one frozen section per component (the classes above).
    load_config: a YAML file (or nothing) plus dotted overrides into a NavrlConfig.
    config_from_dict / config_to_dict / dump_config: round trips through plain data and YAML.
    describe_config: (key path, value, unit, doc) rows for ``navrl config show``.
    ConfigError: every bad key or value; the message names the key path, what was expected
        and what arrived, e.g. ``learner.grpo.clip_eps: expected a float in (0, 1), got 'abc'``.
    param: the field helper that carries each field's doc, unit and bounds as metadata.

Every key is optional and defaults to the paper's value where the paper gives one (its doc
says "(paper: x)"); the other defaults are design choices for the embedded CPU run. The YAML
mirrors the dataclasses (``deploy/configs/default.yaml`` lists every key)::

    transport: {namespace: navrl, mode: peer, connect: [tcp/127.0.0.1:7447], listen: []}
    tokens: {grid_rows: 8, grid_cols: 8, codebook_size: 256, levels: 3, num_timestamps: 64}
    rvq: {horizon: 10, levels: 3, codebook_size: 256, lam: 0.3, dt: 0.2}
    history: {f_max: 1.0, tau_s: 8.0, tau_p: 2.0, max_frames: 8, visual_token_budget: 192}
    sim: {image_width: 96, embodiment: wheeled, fov_range: [90.0, 130.0], max_steps: 300}
    rewards:
      vln: {success_radius: 3.0, sigma_d: 3.0, d_clip: 2.0, timeout_penalty: 0.25, t0: 300}
      obj: {success_radius: 1.0, sigma_d: 3.0, d_clip: 1.0}
      evt: {alpha0: 0.14, band_low: 1.5, band_high: 3.0, w_quality: 0.7, w_motion: 0.3}
    inference: {max_batch: 64, max_wait_ms: 50.0, prefix_len: 3}
    learner:
      grpo: {group_size: 8, batch_seeds: 32, clip_eps: 0.2, kl_beta: 0.01, lr: 1.0e-06}
      pool: {rollouts_per_candidate: 8, share_mixed: 0.8, share_always: 0.1, share_never: 0.1}
    fleet: {num_sim_workers: 2, num_infer_servers: 1, run_dir: runs/default}

How values are typed and validated, and how errors get their key paths, is the machinery of
:mod:`rl_service.config.schema`: types follow the type hints (a bool is never an int, a list is
stored as a tuple, ``1e-6`` is read as a float), and the checks run in each section's
``__post_init__``, so they also guard direct construction and ``dataclasses.replace``.

Example:
    >>> cfg = load_config(None, ["learner.grpo.lr=2.0e-6"])
    >>> cfg.learner.grpo.lr, cfg.learner.grpo.group_size
    (2e-06, 8)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rl_service.config import schema
from rl_service.config.fleet import ROLES, STARTSECS, FleetConfig, TransportConfig
from rl_service.config.learner import LearnerConfig
from rl_service.config.policy import HFPolicyConfig, InferenceConfig, PolicyConfig
from rl_service.config.schema import ConfigError, Section, param, require, section
from rl_service.config.sim import (
    EVTRewardConfig,
    OBJRewardConfig,
    RewardsConfig,
    SimConfig,
    VLNRewardConfig,
)
from rl_service.config.tokens import HistoryConfig, RVQConfig, TokensConfig

__all__ = [
    "ROLES",
    "STARTSECS",
    "ConfigError",
    "EVTRewardConfig",
    "FleetConfig",
    "HFPolicyConfig",
    "HistoryConfig",
    "InferenceConfig",
    "LearnerConfig",
    "NavrlConfig",
    "OBJRewardConfig",
    "PolicyConfig",
    "RVQConfig",
    "RewardsConfig",
    "SimConfig",
    "TokensConfig",
    "TransportConfig",
    "VLNRewardConfig",
    "config_from_dict",
    "config_to_dict",
    "describe_config",
    "dump_config",
    "load_config",
    "param",
]


@dataclass(frozen=True)
class NavrlConfig(Section):
    """Root of the navrl configuration.

    Cross-section checks: tokens.levels and tokens.codebook_size equal rvq's,
    inference.prefix_len <= rvq.levels, tokens.num_timestamps >= history.max_frames,
    sim.decision_period <= rvq.horizon * rvq.dt (a decision never outlives its chunk),
    rewards.vln.t0 == sim.max_steps (a timeout is the budget running out) and
    learner.grpo.group_size <= fleet.max_group_size (the workers run the learner's groups).
    """

    transport: TransportConfig = section(TransportConfig, "Zenoh session settings.")
    tokens: TokensConfig = section(TokensConfig, "The 5-token decision interface.")
    rvq: RVQConfig = section(RVQConfig, "Residual VQ action tokenizer.")
    history: HistoryConfig = section(HistoryConfig, "Visual history compression.")
    policy: PolicyConfig = section(PolicyConfig, "The policy model (built-in or Hugging Face).")
    sim: SimConfig = section(SimConfig, "Simulation and camera randomisation.")
    rewards: RewardsConfig = section(RewardsConfig, "Task-specific terminal rewards.")
    inference: InferenceConfig = section(InferenceConfig, "Inference server.")
    learner: LearnerConfig = section(LearnerConfig, "GRPO learner.")
    fleet: FleetConfig = section(FleetConfig, "Processes to launch.")

    def _check(self) -> None:
        require(self, "tokens.levels", "==", "rvq.levels")
        require(self, "tokens.codebook_size", "==", "rvq.codebook_size")
        require(self, "inference.prefix_len", "<=", "rvq.levels")
        require(self, "tokens.num_timestamps", ">=", "history.max_frames")
        chunk_s = self.rvq.horizon * self.rvq.dt
        require(self, "sim.decision_period", "<=", "rvq.horizon * rvq.dt", chunk_s)
        require(self, "rewards.vln.t0", "==", "sim.max_steps")
        require(self, "learner.grpo.group_size", "<=", "fleet.max_group_size")


# --- public loading and dumping ---------------------------------------------------------------


def config_from_dict(data: Mapping[str, Any]) -> NavrlConfig:
    """Build a validated NavrlConfig from plain data (missing keys take their defaults).

    Args:
        data: Nested mapping shaped like the YAML.

    Returns:
        The frozen config.

    Raises:
        ConfigError: On an unknown key or a bad value, naming its full key path.
    """
    return schema.from_dict(NavrlConfig, data)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Return plain nested data (tuples as lists) that config_from_dict turns back into cfg."""
    return schema.to_dict(cfg)


def load_config(
    path: str | Path | None = None, overrides: Mapping[str, Any] | Sequence[str] = ()
) -> NavrlConfig:
    """Load a YAML config file, apply dotted-key overrides, validate.

    Args:
        path: YAML file; None means all defaults. An empty file is all defaults too.
        overrides: Either a mapping ``{"learner.grpo.lr": 2e-6}`` or strings
            ``"learner.grpo.lr=2.0e-6"`` whose value part is read with ``yaml.safe_load``.
            A mapping value given for a section is merged into it.

    Returns:
        The frozen, validated config.

    Raises:
        ConfigError: On a missing or unreadable file, a YAML syntax error, a top level that is
            not a mapping, a malformed override, or any bad key or value.
    """
    return schema.load(NavrlConfig, path, overrides)


def dump_config(cfg: NavrlConfig, *, comments: bool = False) -> str:
    """Return cfg as YAML that load_config reads back to an equal config.

    Args:
        cfg: The config to write.
        comments: Put each field's doc above it and its unit after it (the layout of
            ``deploy/configs/default.yaml``).

    Returns:
        The YAML text.
    """
    return schema.dump(cfg, comments=comments)


def describe_config(cfg: Any, prefix: str = "") -> list[tuple[str, Any, str, str]]:
    """Return one (key path, value, unit, doc) row per leaf field, in declaration order.

    Args:
        cfg: A NavrlConfig or any section of it.
        prefix: Key path of ``cfg`` itself ("" for the root).

    Returns:
        Rows such as ``("learner.grpo.clip_eps", 0.2, "unitless", "Clip range ...")``.
    """
    return schema.describe(cfg, prefix)

"""Typed navrl configuration: YAML loaded into frozen, validated dataclasses.

Offers:
    NavrlConfig: the root, one frozen section per component (TransportConfig, TokensConfig,
        RVQConfig, HistoryConfig, SimConfig, RewardsConfig with VLN/OBJ/EVTRewardConfig,
        InferenceConfig, PolicyConfig, LearnerConfig with GRPOConfig, PoolConfig and
        SFTConfig (in :mod:`rl_service.config.learner`),
        FleetConfig).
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
    history: {f_max: 1.0, tau_s: 8.0, tau_p: 16.0, max_frames: 16, visual_token_budget: 1024}
    sim: {image_width: 96, embodiment: wheeled, fov_range: [90.0, 130.0], max_steps: 300}
    rewards:
      vln: {success_radius: 3.0, sigma_d: 3.0, d_clip: 2.0, timeout_penalty: 0.25, t0: 300}
      obj: {success_radius: 1.0, sigma_d: 3.0, d_clip: 1.0}
      evt: {alpha0: 0.14, band_low: 1.5, band_high: 3.0, w_quality: 0.7, w_motion: 0.3}
    inference: {max_batch: 64, max_wait_ms: 5.0, prefix_len: 3}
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
from typing import Any, Literal

from rl_service.config import schema
from rl_service.config.learner import LearnerConfig
from rl_service.config.schema import NO_VALUE as _NO_VALUE
from rl_service.config.schema import ConfigError, Section, param, require, section

# (regex, what it means): a string field must fully match the regex; errors show the meaning.
_ENDPOINT = (r"[a-z0-9]+/\S+", "zenoh endpoints like tcp/127.0.0.1:7447")
_KEY_EXPR = (r"[^/*$#?\s]+(/[^/*$#?\s]+)*", "zenoh key chunks without wildcards, e.g. navrl")
_ENV_NAME = (r"[A-Za-z_][A-Za-z0-9_]*", "an environment variable name")
_NON_EMPTY = (r"\S.*", "a non-empty path")
_OPTIONAL_PATH = (r"(\S.*)?", "a path or ''")
_OPTIONAL_ID = (r"[^\s]{0,200}", "up to 200 characters without whitespace, or ''")
ROLES = ("router", "infer", "workers", "learner")  # what `navrl up` can start (fleet.roles)
_ROLE = ("|".join(ROLES), "router, infer, workers or learner")
_HOST = (r"([A-Za-z0-9][A-Za-z0-9_-]{0,31})?", "up to 32 letters, digits, '-' or '_', or ''")
STARTSECS = 10  # s: fleet.startsecs (measured: see rl_service/app/fleet/launch.py)


@dataclass(frozen=True)
class TransportConfig(Section):
    """Zenoh session settings shared by every process (DESIGN section 6)."""

    namespace: str = param(  # unitless
        "navrl", "unitless", "Root of every key: <ns>/alive/..., <ns>/status/...", pattern=_KEY_EXPR
    )
    mode: Literal["peer", "client", "router"] = param(  # unitless
        "peer", "unitless", "Zenoh session mode; router only for `navrl router`."
    )
    connect: tuple[str, ...] = param(  # unitless
        ("tcp/127.0.0.1:7447",),
        "unitless",
        "Endpoints to connect to (a router).",
        pattern=_ENDPOINT,
    )
    listen: tuple[str, ...] = param(  # unitless
        (), "unitless", "Endpoints to listen on; a router lists its own here.", pattern=_ENDPOINT
    )
    multicast_scouting: bool = param(  # unitless
        False, "unitless", "Multicast discovery; off so only explicit endpoints are used."
    )
    shared_key_env: str = param(  # unitless
        "NAVRL_FLEET_KEY",
        "unitless",
        "Env var with the fleet key: it seals every fleet message and signs the weights.",
        pattern=_ENV_NAME,
    )
    authenticate: bool = param(  # unitless
        True, "unitless", "Seal every fleet message in an authenticated envelope (MAC under the "
        "fleet key over its bytes, key and run id); false only to benchmark without it: any "
        "process on the network can then forge jobs, results and status.",
    )  # fmt: skip
    run_id: str = param(  # unitless
        "", "unitless", "Run id bound into every message MAC; messages of another run id do "
        "not open, even under the same key. '' = the namespace.", pattern=_OPTIONAL_ID,
    )  # fmt: skip
    replay_window_s: float = param(  # s
        120.0, "s", "A message sealed further than this from the receiver's clock is refused "
        "(clock skew plus delivery delay); within it a replay is refused by sender sequence.",
        gt=0,
    )  # fmt: skip
    announce_every_s: float = param(  # s
        1.0, "s", "Period of each process's signed announcement (membership).", gt=0
    )
    member_timeout_s: float = param(  # s
        10.0, "s", "A process whose last signed announcement is older than this, or whose "
        "liveliness token vanished, is no member (a token alone never makes one).", gt=0,
    )  # fmt: skip
    tls_root_ca: str = param(  # unitless
        "", "unitless", "PEM file of the CA that signs the routers' and clients' certificates "
        "(tls/ endpoints; deploy/README.md); '' = no TLS settings.", pattern=_OPTIONAL_PATH,
    )  # fmt: skip
    tls_certificate: str = param(  # unitless
        "", "unitless", "PEM certificate this process presents on tls/ links (listen and "
        "connect).", pattern=_OPTIONAL_PATH,
    )  # fmt: skip
    tls_private_key: str = param(  # unitless
        "", "unitless", "PEM private key of tls_certificate.", pattern=_OPTIONAL_PATH
    )
    tls_mutual: bool = param(  # unitless
        True, "unitless", "Mutual TLS: a listener refuses a peer without a certificate of "
        "tls_root_ca, and a client presents its own.",
    )  # fmt: skip
    acl_common_names: tuple[str, ...] = param(  # unitless
        (), "unitless", "Router only: zenoh access control, default deny; the fleet's keys "
        "(<namespace>/**) only over links whose TLS certificate common name is one of these "
        "hosts (deploy/zenoh/router_acl.json5); () = off. Needs tls_mutual.",
    )  # fmt: skip

    def _check(self) -> None:
        require(self, "announce_every_s", "<", "member_timeout_s")
        if self.acl_common_names and not (self.tls_mutual and self.tls_certificate):
            raise ConfigError(
                "acl_common_names",
                "expected mutual TLS (tls_mutual true, tls_certificate set): access control "
                f"matches peers by their certificate's name, got {list(self.acl_common_names)} "
                f"with tls_mutual {self.tls_mutual} and tls_certificate "
                f"{self.tls_certificate!r}",
            )
        if bool(self.tls_certificate) != bool(self.tls_private_key):
            raise ConfigError(
                "tls_private_key",
                "expected tls_certificate and tls_private_key both set or both '', got "
                f"{self.tls_certificate!r} and {self.tls_private_key!r}",
            )


@dataclass(frozen=True)
class TokensConfig(Section):
    """The 5-token decision interface: pointing grid, action and timestamp tokens."""

    grid_rows: int = param(8, "count", "Pointing-grid rows H_g" + _NO_VALUE, ge=1)  # count
    grid_cols: int = param(8, "count", "Pointing-grid columns W_g" + _NO_VALUE, ge=1)  # count
    codebook_size: int = param(  # count
        256, "count", "Action tokens per RVQ level (paper: 256).", ge=2
    )
    levels: int = param(3, "count", "RVQ action tokens per decision (paper: 3).", ge=1)  # count
    num_timestamps: int = param(  # count
        64, "count", "Timestamp tokens, one per kept history frame.", ge=1
    )


@dataclass(frozen=True)
class RVQConfig(Section):
    """Residual vector-quantised action tokenizer over 10-waypoint SE(2) chunks."""

    horizon: int = param(10, "count", "Waypoints per action chunk (paper: 10).", ge=1)  # count
    levels: int = param(3, "count", "Residual codebooks (paper: 3).", ge=1)  # count
    codebook_size: int = param(256, "count", "Codewords per level (paper: 256).", ge=2)  # count
    lam: float = param(  # m/rad
        0.3, "m/rad", "lambda of d_traj = ADE + lambda |dtheta - dtheta_hat| (paper: 0.3).", ge=0
    )
    kmeans_iters: int = param(  # count
        20, "count", "Lloyd iterations per level of the greedy residual k-means pass.", ge=1
    )
    refine_rounds: int = param(  # count
        4, "count", "Rounds of joint re-encoding and refit of every level; 0 greedy.", ge=0
    )
    beam_width: int = param(  # count
        16, "count", "Beam width of the joint search over levels (fit and encode).", ge=1
    )
    irls: bool = param(  # unitless
        True,
        "unitless",
        "Re-weight the fit towards mean distance (ADE) not mean square.",
    )
    seed: int = param(0, "unitless", "Seed of the k-means initialisation.", ge=0)  # unitless
    dt: float = param(0.2, "s", "Time between consecutive waypoints" + _NO_VALUE, gt=0)  # s
    baseline_codebook_size: int = param(  # count
        4096, "count", "Single-level VADv2-style baseline K (paper: 4096).", ge=2
    )


@dataclass(frozen=True)
class HistoryConfig(Section):
    """Temporally aware history compression (paper eqs. history-sampling, history-pooling).

    The paper gives no numbers for these; the defaults suit the small built-in model.
    """

    f_max: float = param(  # frames per decision step
        1.0, "frames/decision step", "Max sampling rate f_s^max" + _NO_VALUE, gt=0, le=1
    )
    tau_s: float = param(  # decision steps
        8.0, "decision steps", "Decay tau_s of f_s = f_max exp(-dT/tau_s)" + _NO_VALUE, gt=0
    )
    tau_p: float = param(  # decision steps
        2.0, "decision steps", "tau_p of stride max(1, floor(exp(dT/tau_p)))" + _NO_VALUE, gt=0
    )
    max_frames: int = param(  # count
        8, "count", "Most history frames kept besides the current view" + _NO_VALUE, ge=0
    )
    visual_token_budget: int = param(  # tokens
        192, "tokens", "Cap on visual tokens per context (CPU default)" + _NO_VALUE, ge=1
    )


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


@dataclass(frozen=True)
class InferenceConfig(Section):
    """Inference server: batching, decoding and the per-episode history cache."""

    max_batch: int = param(64, "count", "Most episodes decoded in one batch.", ge=1)  # count
    max_wait_ms: float = param(  # ms
        50.0, "ms", "Longest a batch waits for workers whose episodes are under way.", ge=0
    )
    cache_timeout_s: float = param(  # s
        120.0, "s", "Idle episode history caches are dropped after this.", gt=0
    )
    prefix_len: int = param(  # count
        3, "count", "Default RVQ tokens decoded per step, L in {1, 2, 3}.", ge=1, le=3
    )
    temperature: float = param(  # unitless
        1.0,
        "unitless",
        "Sampling temperature of the fleet, the pool build and `eval --sample`; 0 decodes "
        "greedily. The learner scores rollouts at the same temperature.",
        ge=0,
    )
    greedy_l0: Literal["argmax", "mbr"] = param(  # unitless
        "argmax", "unitless", "How greedy decoding (`navrl eval`, the quickstart's evaluation) "
        "picks the coarse RVQ token: argmax, or mbr, the L0 code of least expected trajectory "
        "distance d_traj under the policy's L0 distribution (minimum Bayes risk).",
    )  # fmt: skip
    max_cached_episodes: int = param(  # count
        4096, "count", "Most episodes whose frame history one server caches; a request that "
        "starts more is refused (episodes idle past cache_timeout_s are dropped first).", ge=1,
    )  # fmt: skip
    max_instruction_bytes: int = param(  # bytes
        1024, "bytes", "Longest instruction (UTF-8) a request may carry; the policy reads its "
        "first policy.max_instruction_bytes.", ge=1,
    )  # fmt: skip
    max_weight_chunk_bytes: int = param(  # bytes
        8 * 2**20, "bytes", "Largest weight chunk a server accepts (the learner sends 4 MiB).",
        ge=1,
    )  # fmt: skip
    max_weight_chunks_in_flight: int = param(  # count
        512, "count", "Verified weight chunks a server holds for unfinished versions (memory "
        "at most this x max_weight_chunk_bytes); a version of more chunks is refused.", ge=1,
    )  # fmt: skip
    request_timeout_s: float = param(  # s
        60.0, "s", "Longest a simulator worker waits for an announced inference server and "
        "for its reply; then the job fails as an infrastructure failure (retried with backoff, "
        "never the seed's fault).", gt=0,
    )  # fmt: skip
    max_weight_versions_in_flight: int = param(  # count
        2, "count", "Unfinished weight versions a server assembles at once; a new one evicts "
        "the one that gained a chunk least recently.", ge=1,
    )  # fmt: skip


_LORA_TARGET = (r"[A-Za-z_][A-Za-z0-9_.]*", "module names like q_proj")


@dataclass(frozen=True)
class HFPolicyConfig(Section):
    """A Hugging Face Qwen3-VL / Qwen2.5-VL policy (``policy.backend: hf``; extra ``[hf]``)."""

    path: str = param(  # unitless
        "", "unitless", "Local model folder (Hugging Face format, safetensors) or a navrl HF "
        "checkpoint folder; '' only with backend navvlm.", pattern=_OPTIONAL_PATH,
    )  # fmt: skip
    device: str = param(  # unitless
        "auto", "unitless", "cpu, cuda, cuda:N or auto (CUDA when available).",
        pattern=(r"cpu|auto|cuda(:\d+)?", "cpu, cuda, cuda:N or auto"),
    )  # fmt: skip
    dtype: Literal["float32", "bfloat16"] = param(  # unitless
        "bfloat16", "unitless", "Weights dtype for serving and training (float32 for exact "
        "CPU checks).",
    )  # fmt: skip
    image_size: int = param(  # px
        224, "px", "Frames are resized to this square side before the vision tower; a "
        "multiple of patch * merge (32 for Qwen3-VL, 28 for Qwen2.5-VL).", ge=8,
    )  # fmt: skip
    max_instruction_tokens: int = param(  # tokens
        64, "tokens", "Instruction tokens kept (longer ones are cut).", ge=1
    )
    lora_rank: int = param(  # count
        0, "count", "LoRA rank r; 0 = no adapters (full fine-tuning).", ge=0
    )
    lora_alpha: float = param(  # unitless
        32.0, "unitless", "LoRA scale alpha (the update is alpha / r * B A).", gt=0
    )
    lora_dropout: float = param(  # unitless
        0.0, "unitless", "Dropout on the LoRA input.", ge=0, lt=1
    )
    lora_targets: tuple[str, ...] = param(  # unitless
        ("q_proj", "k_proj", "v_proj", "o_proj"), "unitless", "Language-model modules that "
        "get adapters (the added tokens' rows always train).", pattern=_LORA_TARGET,
    )  # fmt: skip
    tiny: bool = param(  # unitless
        False, "unitless", "Tests and smoke runs: when policy.hf.path does not exist, build a "
        "tiny random Qwen3-VL there (image_size side, byte tokenizer; rl_service.policy.hf.tiny).",
    )  # fmt: skip


@dataclass(frozen=True)
class PolicyConfig(Section):
    """The policy: the built-in VLM (sizes from the preset) or a Hugging Face VLM."""

    backend: Literal["navvlm", "hf"] = param(  # unitless
        "navvlm", "unitless", "navvlm: the built-in model; hf: a Qwen-VL from policy.hf.path."
    )

    preset: Literal["tiny", "compact", "small"] = param(  # unitless
        "small", "unitless", "Model size preset: tiny (tests), compact, small."
    )
    max_instruction_bytes: int = param(  # tokens
        96, "tokens", "Instruction bytes kept (longer ones are cut).", ge=8
    )
    dtype: Literal["float32", "bfloat16"] = param(  # unitless
        "float32", "unitless", "Inference dtype (bfloat16 pays on CPUs with AMX)."
    )
    hf: HFPolicyConfig = section(HFPolicyConfig, "The Hugging Face backend.")

    def _check(self) -> None:
        if self.backend == "hf" and not self.hf.path:
            raise ConfigError("hf.path", "expected a model folder with backend hf, got ''")


@dataclass(frozen=True)
class FleetConfig(Section):
    """How many processes of each role to launch, and where the run writes."""

    num_sim_workers: int = param(2, "count", "Simulator worker processes.", ge=1)  # count
    num_infer_servers: int = param(1, "count", "Inference server processes.", ge=1)  # count
    run_dir: str = param(  # unitless
        "runs/default", "unitless", "Run folder: checkpoints, metrics, plots.", pattern=_NON_EMPTY
    )
    router: str = param(  # unitless
        "tcp/127.0.0.1:7447", "unitless", "Endpoint this host's navrl router listens on."
    )
    sft_checkpoint: str = param(  # unitless
        "", "unitless", "SFT policy checkpoint served first and used as the KL reference."
    )
    tokenizer: str = param("", "unitless", "RVQ tokenizer file for the workers.")  # unitless
    pool: str = param("", "unitless", "Episode pool file (navrl pool).")  # unitless
    max_group_size: int = param(  # count
        16, "count", "Largest group a simulator worker runs (a job's group_size and its "
        "members; each member is a simulator kept resident): a larger job is refused.", ge=1,
    )  # fmt: skip
    roles: tuple[str, ...] = param(  # unitless
        ("router", "infer", "workers", "learner"), "unitless", "The roles `navrl up` starts on "
        "this host (a subset): router, infer (inference servers), workers, learner.",
        pattern=_ROLE,
    )  # fmt: skip
    host: str = param(  # unitless
        "", "unitless", "Short name of this host; set, every program name and process id is "
        "prefixed `<host>-` (hostb-worker0), so ids are unique across hosts. '' = none.",
        pattern=_HOST,
    )  # fmt: skip
    router_connect: tuple[str, ...] = param(  # unitless
        (), "unitless", "Endpoints of other hosts' routers this host's router connects to.",
        pattern=_ENDPOINT,
    )  # fmt: skip
    startsecs: int = param(  # s
        STARTSECS, "s", "A supervised program that exits sooner after its start failed to "
        "start (supervisord's startsecs): it must outlast the start-up (imports, loads, router "
        "wait; measured in rl_service/app/fleet/launch.py).", ge=1,
    )  # fmt: skip
    startretries: int = param(  # count
        3, "count", "Failed starts in a row after which a program is FATAL (not restarted).",
        ge=0,
    )  # fmt: skip
    ready_timeout_s: float = param(  # s
        180.0, "s", "`navrl up` waits at most this long for every program to write its start "
        "line (or go FATAL); one that has not by then fails the up, which stops the fleet.",
        gt=0,
    )  # fmt: skip

    def _check(self) -> None:
        if not self.roles:
            raise ConfigError("roles", f"expected at least one of {', '.join(ROLES)}, got []")
        dup = sorted({r for r in self.roles if self.roles.count(r) > 1})
        if dup:
            raise ConfigError("roles", f"expected each role once, got {dup[0]!r} twice")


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

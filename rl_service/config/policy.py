"""Configuration sections of the policy and its serving: the model and the inference server.

Offers:
    PolicyConfig: the ``policy`` section (the built-in VLM's preset, or a Hugging Face VLM),
        with HFPolicyConfig (``policy.hf``: model folder, device, dtype, LoRA).
    InferenceConfig: the ``inference`` section (batching, decoding, the per-episode history
        cache, the bounds on requests and weight chunks a server accepts).

The sections follow the rules of :mod:`rl_service.config` (every field a ``param`` with its
unit, doc and bounds).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rl_service.config.schema import OPTIONAL_PATH, ConfigError, Section, param, section

__all__ = ["HFPolicyConfig", "InferenceConfig", "PolicyConfig"]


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
    max_queued_requests: int = param(  # count
        1024, "count", "Most requests one server holds waiting for a batch; a request past it "
        "gets an immediate 'server busy' error reply (the job fails as an infrastructure "
        "failure and is retried with backoff), never an unbounded wait.", ge=1,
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
        "checkpoint folder; '' only with backend navvlm.", pattern=OPTIONAL_PATH,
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

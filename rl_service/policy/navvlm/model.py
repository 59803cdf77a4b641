"""The built-in small VLM: a patch ViT, a causal transformer and one LM head, in plain PyTorch.

No task head, no task-id token: every task is the same sequence (instruction bytes, the
compressed visual history with a timestamp token per frame, the current view) followed by
the 5 decision tokens decoded through the one LM head over the extended vocabulary.

Offers:
    PRESETS, ModelSpec, VisionEncoder, NavVLM (``encode_frames``, ``forward``,
    ``prefill`` / ``decode_step`` with a KV cache), flops_per_decision.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PRESETS", "ModelSpec", "NavVLM", "VisionEncoder", "flops_per_decision", "param_count"]


@dataclass(frozen=True)
class ModelSpec:
    """Sizes of the model (one preset of :data:`PRESETS`, plus the vocabulary size)."""

    vocab_size: int
    image: int = 96  # px, square input
    patch: int = 12  # px
    vit_dim: int = 128
    vit_layers: int = 2
    vit_heads: int = 4
    d_model: int = 192
    layers: int = 4
    heads: int = 4
    max_len: int = 512  # tokens
    stem: int = 0  # channels of a convolutional patch stem; 0 = one linear patch projection

    @property
    def grid(self) -> int:
        """Patch-grid side."""
        return self.image // self.patch

    def to_dict(self) -> dict[str, int]:
        """For the checkpoint sidecar."""
        return asdict(self)


PRESETS = {
    "tiny": dict(vit_dim=32, vit_layers=1, vit_heads=2, d_model=48, layers=2, heads=2),
    "small": dict(vit_dim=128, vit_layers=2, vit_heads=4, d_model=256, layers=4, heads=4),
    "compact": dict(vit_dim=64, vit_layers=1, vit_heads=2, d_model=128, layers=3, heads=4),
}


def _patch_embedding(spec: ModelSpec) -> nn.Module:
    """Frame -> ``[N, vit_dim, grid, grid]``.

    ``stem = 0``: one ``patch x patch`` linear projection per patch (the plain ViT).
    ``stem = c``: two stride-2 3x3 convolutions (``c``, ``2c`` channels) and a final
    ``patch/4`` projection to the same grid, the "early convolutions" stem that makes a ViT
    trained from scratch on little data converge much faster (Xiao et al., 2021).
    """
    if spec.stem == 0:
        return nn.Conv2d(3, spec.vit_dim, spec.patch, spec.patch)
    if spec.patch % 4:
        raise ValueError(f"a conv stem needs patch divisible by 4, got {spec.patch}")
    c = spec.stem
    return nn.Sequential(
        nn.Conv2d(3, c, 3, 2, 1),
        nn.GELU(),
        nn.Conv2d(c, 2 * c, 3, 2, 1),
        nn.GELU(),
        nn.Conv2d(2 * c, spec.vit_dim, spec.patch // 4, spec.patch // 4),
    )


class VisionEncoder(nn.Module):
    """Patch embedding + a small pre-norm transformer; one frame -> ``grid^2`` tokens."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        self.patch = _patch_embedding(spec)
        self.pos = nn.Parameter(torch.zeros(spec.grid * spec.grid, spec.vit_dim))
        layer = nn.TransformerEncoderLayer(
            spec.vit_dim,
            spec.vit_heads,
            4 * spec.vit_dim,
            dropout=0.0,
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, spec.vit_layers, enable_nested_tensor=False)
        self.out = nn.Sequential(nn.LayerNorm(spec.vit_dim), nn.Linear(spec.vit_dim, spec.d_model))
        nn.init.normal_(self.pos, std=0.02)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """``frames [N, H, W, 3]`` uint8 -> ``[N, grid^2, d_model]`` patch features."""
        x = frames.permute(0, 3, 1, 2).to(self.pos.dtype) / 127.5 - 1.0  # [N, 3, H, W]
        x = self.patch(x).flatten(2).transpose(1, 2) + self.pos  # [N, P, vit_dim]
        return self.out(self.blocks(x))  # [N, P, d_model]


class Block(nn.Module):
    """Pre-norm causal self-attention block with an optional KV cache."""

    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor,
        cache: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """``x [B, L, d]``; ``mask [B, 1, L, L_total]`` bool (True = attend)."""
        b, length, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=-1)
        q, k, v = (
            t.view(b, length, self.heads, d // self.heads).transpose(1, 2) for t in (q, k, v)
        )
        if cache is not None:
            k, v = torch.cat([cache[0], k], dim=2), torch.cat([cache[1], v], dim=2)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [B, h, L, dh]
        x = x + self.proj(att.transpose(1, 2).reshape(b, length, d))
        x = x + self.mlp(self.ln2(x))
        return x, (k, v)


class NavVLM(nn.Module):
    """Vision encoder + token embeddings + causal transformer + LM head."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        self.vision = VisionEncoder(spec)
        self.tok = nn.Embedding(spec.vocab_size, spec.d_model)
        self.pos = nn.Embedding(spec.max_len, spec.d_model)
        self.blocks = nn.ModuleList(Block(spec.d_model, spec.heads) for _ in range(spec.layers))
        self.ln_f = nn.LayerNorm(spec.d_model)
        self.head = nn.Linear(spec.d_model, spec.vocab_size)
        nn.init.normal_(self.tok.weight, std=0.02)
        nn.init.normal_(self.pos.weight, std=0.02)

    @classmethod
    def from_preset(cls, preset: str, vocab_size: int, **overrides: int) -> NavVLM:
        """Build a preset (``tiny`` or ``small``) for a vocabulary."""
        if preset not in PRESETS:
            raise ValueError(f"preset: expected one of {list(PRESETS)}, got {preset!r}")
        return cls(ModelSpec(vocab_size=vocab_size, **{**PRESETS[preset], **overrides}))

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``[N, H, W, 3]`` uint8 -> ``[N, grid^2, d_model]``; reusable across decisions."""
        return self.vision(frames)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, L, V]`` for input embeddings ``x [B, L, d]`` (no cache).

        Args:
            x: Input embeddings.
            pos: ``[B, L]`` position ids.
            mask: ``[B, 1, L, L]`` bool attention mask (True = attend).
        """
        return self.head(self.hidden(x, pos, mask))

    def hidden(self, x: torch.Tensor, pos: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Final normalised hidden states ``[B, L, d]``; ``head`` of them is :meth:`forward`.

        Teacher forcing reads logits at a few decision positions only: applying the LM head
        there instead of at every context position saves its ``L x d x V`` matmul.
        """
        h = x + self.pos(pos)
        for blk in self.blocks:
            h, _ = blk(h, mask)
        return self.ln_f(h)

    def prefill(
        self, x: torch.Tensor, pos: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """Run the context; returns the last position's logits ``[B, V]`` and the KV cache."""
        h = x + self.pos(pos)
        cache = []
        for blk in self.blocks:
            h, kv = blk(h, mask)
            cache.append(kv)
        return self.head(self.ln_f(h[:, -1])), cache

    def decode_step(
        self,
        token: torch.Tensor,
        pos: torch.Tensor,
        key_mask: torch.Tensor,
        cache: list[tuple[torch.Tensor, torch.Tensor]],
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """One token per row: ``token [B]``, ``pos [B]``, ``key_mask [B, L_cache + 1]``."""
        h = self.tok(token)[:, None] + self.pos(pos)[:, None]  # [B, 1, d]
        mask = key_mask[:, None, None, :]  # [B, 1, 1, L + 1]
        new = []
        for blk, kv in zip(self.blocks, cache, strict=True):
            h, kv = blk(h, mask, kv)
            new.append(kv)
        return self.head(self.ln_f(h[:, 0])), new


def flops_per_decision(
    spec: ModelSpec, context_len: int, new_frames: int = 1, out_tokens: int = 5
) -> float:
    """Multiply-adds x 2 of one decision: encode the new frame(s), prefill, decode.

    Counts the matmuls (linear layers and attention scores/values), which dominate.
    """
    p = spec.grid * spec.grid
    dv, d = spec.vit_dim, spec.d_model
    if spec.stem:
        c, half, quarter = spec.stem, spec.image // 2, spec.image // 4
        embed = 2 * (half**2 * 27 * c + quarter**2 * 9 * c * 2 * c)
        embed += 2 * p * (spec.patch // 4) ** 2 * 2 * c * dv
    else:
        embed = 2 * p * (3 * spec.patch**2) * dv
    vit = new_frames * (
        embed + spec.vit_layers * (2 * p * 12 * dv * dv + 4 * p * p * dv) + 2 * p * dv * d
    )
    per_token = spec.layers * 2 * 12 * d * d + 2 * d * spec.vocab_size
    prefill = context_len * per_token + spec.layers * 4 * context_len**2 * d
    decode = sum(per_token + spec.layers * 4 * (context_len + i) * d for i in range(out_tokens))
    return float(vit + prefill + decode)


def param_count(model: nn.Module) -> int:
    """Parameters of a module."""
    return sum(p.numel() for p in model.parameters())

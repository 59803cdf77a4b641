"""What a Qwen-VL model takes as input: patches of a still frame and multimodal positions.

The layouts of Qwen-VL's image processor and of its ``get_rope_index``, re-derived for
navrl's pooled history grids; they change with the model family, not with the policy.

Offers:
    frames_to_patches, mrope_positions, IMAGE_NORM.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["IMAGE_NORM", "frames_to_patches", "mrope_positions"]

# Image normalisation of each family's processor (Qwen3-VL: 0.5; Qwen2.5-VL: OpenAI CLIP).
IMAGE_NORM = {
    "qwen3_vl": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
    "qwen2_5_vl": ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)),
}


def frames_to_patches(
    frames: torch.Tensor,
    size: int,
    patch: int,
    merge: int,
    temporal: int,
    mean: tuple[float, ...],
    std: tuple[float, ...],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames -> the flattened patches and ``grid_thw`` a Qwen-VL vision tower takes.

    The layout is that of ``Qwen2VLImageProcessor`` for a still image: the frame is resized to
    ``size x size``, normalised, repeated ``temporal`` times, and its ``patch x patch``
    patches are ordered by ``merge x merge`` block, so the tower's merged output is the
    row-major ``(size / patch / merge)^2`` grid.

    Args:
        frames: ``[N, H, W, 3]`` uint8.
        size: Side the frames are resized to (px), a multiple of ``patch * merge``.
        patch: Vision patch size (px).
        merge: Spatial merge size.
        temporal: Temporal patch size.
        mean: Per-channel normalisation mean.
        std: Per-channel normalisation std.

    Returns:
        ``(pixel_values [N * g * g, 3 * temporal * patch^2], grid_thw [N, 3])`` with
        ``g = size / patch``.
    """
    if size % (patch * merge):
        raise ValueError(f"image_size: expected a multiple of {patch * merge} px, got {size}")
    n = frames.shape[0]
    x = frames.permute(0, 3, 1, 2).float() / 255.0  # [N, 3, H, W]
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
    m = torch.tensor(mean, device=x.device)[:, None, None]
    s = torch.tensor(std, device=x.device)[:, None, None]
    x = (x - m) / s
    g = size // patch
    x = x[:, None].expand(n, temporal, 3, size, size)  # [N, T, 3, S, S]
    x = x.reshape(n, temporal, 3, g // merge, merge, patch, g // merge, merge, patch)
    x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)  # [N, gh/m, gw/m, m, m, 3, T, p, p]
    pixels = x.reshape(n * g * g, 3 * temporal * patch * patch)
    thw = torch.tensor([[1, g, g]] * n, device=x.device)
    return pixels, thw


def mrope_positions(segments: list[tuple[str, int, int]]) -> torch.Tensor:
    """Multimodal rotary position ids ``[3, L]`` (temporal, height, width) of one sequence.

    The scheme of Qwen-VL's ``get_rope_index`` for still images: a text token advances all
    three by 1; a visual block of an ``h x w`` grid starting at ``s`` (one past the previous
    maximum) gives token ``(r, c)`` the ids ``(s, s + r, s + c)``, and the next token starts
    at ``s + max(h, w)``. Here the grids are the pooled ones.

    Args:
        segments: ``("text", n, 0)`` for ``n`` text tokens, ``("grid", h, w)`` for a visual
            block, in sequence order.

    Returns:
        ``[3, L]`` int64.
    """
    parts, nxt = [], 0
    for kind, a, b in segments:
        if kind == "text":
            parts.append(torch.arange(nxt, nxt + a).expand(3, a))
            nxt += a
        else:
            r = torch.arange(a).repeat_interleave(b)  # [h * w] row of each token
            c = torch.arange(b).repeat(a)  # [h * w] column
            parts.append(torch.stack([torch.zeros_like(r), r, c]) + nxt)
            nxt += max(a, b)
    return torch.cat(parts, dim=1) if parts else torch.zeros(3, 0, dtype=torch.long)

"""A tiny, randomly initialised Qwen3-VL (or Qwen2.5-VL) and a byte-level tokenizer, built in code.

No model hub is reachable from the machines navrl is tested on, so tests (and a tiny HF
quickstart) build the model from ``transformers``' config classes and a tokenizer from the
``tokenizers`` library: 256 byte tokens (no merges) plus the chat and vision markers the
Qwen processors use.

For benchmarks, :func:`qwen3_vl_2b_shape` builds a random-weight Qwen3-VL of
Qwen3-VL-2B-Instruct's shape (2.1 B parameters) without the cost of initialising it twice.

Offers:
    MARKERS, tiny_tokenizer, tiny_qwen_vl, qwen3_vl_2b_shape, QWEN3_VL_2B_TEXT,
    QWEN3_VL_2B_VISION.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "MARKERS",
    "QWEN3_VL_2B_TEXT",
    "QWEN3_VL_2B_VISION",
    "qwen3_vl_2b_shape",
    "tiny_qwen_vl",
    "tiny_tokenizer",
]

MARKERS = (
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
    "<|vision_pad|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|endoftext|>",
)


def tiny_tokenizer():
    """A byte-level BPE tokenizer without merges: ids 0..255 are bytes, then :data:`MARKERS`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    alphabet = pre_tokenizers.ByteLevel.alphabet()
    vocab = {ch: i for i, ch in enumerate(sorted(alphabet))}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok)
    fast.add_special_tokens(
        {"pad_token": "<|endoftext|>", "additional_special_tokens": list(MARKERS[:-1])}
    )
    return fast


def tiny_qwen_vl(
    tokenizer, family: str = "qwen3_vl", image_size: int = 32, seed: int = 0, **text: Any
):
    """A tiny random Qwen3-VL (``family="qwen3_vl"``) or Qwen2.5-VL (``"qwen2_5_vl"``).

    The vision tower has patch 2 and merge 2, so an ``image_size`` of 32 px gives an 8 x 8
    grid of merged visual tokens per frame.

    Args:
        tokenizer: From :func:`tiny_tokenizer`; its marker ids go into the config.
        family: Model family.
        image_size: Side of the frames the model will see (px).
        seed: Seed of the random initialisation.
        **text: Overrides of the text config (hidden_size, num_hidden_layers, ...).

    Returns:
        The model in fp32, in eval mode.
    """
    import torch

    ids = {m: tokenizer.convert_tokens_to_ids(m) for m in MARKERS}
    text_cfg = dict(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=8,
        max_position_embeddings=4096,
        rope_theta=10000.0,
        rope_scaling={"rope_type": "default", "mrope_section": [2, 1, 1]},
        tie_word_embeddings=True,
    )
    text_cfg.update(text)
    vision = dict(depth=2, hidden_size=16, num_heads=2, patch_size=2, spatial_merge_size=2)
    vision["out_hidden_size"] = text_cfg["hidden_size"]
    common = dict(
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=text_cfg["tie_word_embeddings"],
    )
    torch.manual_seed(seed)
    if family == "qwen3_vl":
        from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

        vision.update(
            intermediate_size=32,
            num_position_embeddings=(image_size // 2) ** 2,
            deepstack_visual_indexes=[0],
        )
        cfg = Qwen3VLConfig(text_config=text_cfg, vision_config=vision, **common)
        model = Qwen3VLForConditionalGeneration(cfg)
    elif family == "qwen2_5_vl":
        from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

        vision.update(intermediate_size=32, fullatt_block_indexes=[1], window_size=8)
        text_cfg.pop("head_dim")
        cfg = Qwen2_5_VLConfig(text_config=text_cfg, vision_config=vision, **common)
        model = Qwen2_5_VLForConditionalGeneration(cfg)
    else:
        raise ValueError(f"family: expected 'qwen3_vl' or 'qwen2_5_vl', got {family!r}")
    return model.eval()


# Qwen/Qwen3-VL-2B-Instruct's config.json (revision 89644892e4d85e24eaac8bacfd4f463576704203),
# as a public repository's model validator pins it: text hidden 2048, intermediate 6144, 28
# layers, 16 heads, 8 KV heads, head_dim 128, vocab 151936; vision depth 24, hidden 1024,
# intermediate 4096, 16 heads, patch 16, merge 2, temporal patch 2, out 2048, 2304 position
# embeddings, deepstack layers [5, 11, 17]. InfiniLM's Qwen3-VL loader prints the same text
# and vision sizes and rope_theta 5e6. Assumed, not found in those sources: tied embeddings
# (as Qwen3-1.7B, its language model), mrope_section [24, 20, 20] interleaved (the larger
# Qwen3-VL configs), GELU-tanh in the vision MLP, max_position_embeddings 262144.
QWEN3_VL_2B_TEXT = dict(
    vocab_size=151936,
    hidden_size=2048,
    intermediate_size=6144,
    num_hidden_layers=28,
    num_attention_heads=16,
    num_key_value_heads=8,
    head_dim=128,
    hidden_act="silu",
    rms_norm_eps=1e-6,
    max_position_embeddings=262144,
    rope_theta=5_000_000.0,
    rope_scaling={"rope_type": "default", "mrope_section": [24, 20, 20], "mrope_interleaved": True},
    tie_word_embeddings=True,
)
QWEN3_VL_2B_VISION = dict(
    depth=24,
    hidden_size=1024,
    intermediate_size=4096,
    num_heads=16,
    patch_size=16,
    spatial_merge_size=2,
    temporal_patch_size=2,
    out_hidden_size=2048,
    num_position_embeddings=2304,
    deepstack_visual_indexes=[5, 11, 17],
    hidden_act="gelu_pytorch_tanh",
)


def qwen3_vl_2b_shape(tokenizer, dtype: str = "bfloat16", seed: int = 0, std: float = 0.02):
    """A random-weight Qwen3-VL of Qwen3-VL-2B-Instruct's shape (~2.1 B parameters).

    Built for benchmarks (FLOPs and speed do not depend on the weights' values): the model
    is constructed in ``dtype`` with ``torch.nn.init`` switched off (``no_init_weights``), so
    memory is allocated once (~4.3 GB in bfloat16), and then every matrix is filled with
    ``N(0, std^2)`` (norm weights 1, biases 0), which takes seconds where the default
    initialisation of 2 B parameters in fp32 takes minutes and twice the memory.

    Args:
        tokenizer: From :func:`tiny_tokenizer` (its marker ids go into the config; the
            instruction is byte-tokenized, longer than with Qwen's BPE tokenizer).
        dtype: ``"bfloat16"`` or ``"float32"``.
        seed: Seed of the random weights.
        std: Standard deviation of the matrices (the config's ``initializer_range``).

    Returns:
        The model, in eval mode.
    """
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.modeling_utils import no_init_weights

    torch_dtype = {"bfloat16": torch.bfloat16, "float32": torch.float32}.get(dtype)
    if torch_dtype is None:
        raise ValueError(f"dtype: expected 'bfloat16' or 'float32', got {dtype!r}")
    ids = {m: tokenizer.convert_tokens_to_ids(m) for m in MARKERS}
    cfg = Qwen3VLConfig(
        text_config=dict(QWEN3_VL_2B_TEXT),
        vision_config=dict(QWEN3_VL_2B_VISION),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=QWEN3_VL_2B_TEXT["tie_word_embeddings"],
    )
    with no_init_weights():
        model = Qwen3VLForConditionalGeneration._from_config(cfg, dtype=torch_dtype)
    model.tie_weights()  # skipped with the initialisation
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():  # tied weights are listed once
            if p.ndim == 1 and "norm" in name:
                p.fill_(1.0)
            elif p.ndim == 1:
                p.zero_()
            else:
                p.normal_(0.0, std, generator=gen)
    return model.eval()

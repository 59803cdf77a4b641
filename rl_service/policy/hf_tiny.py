"""A tiny, randomly initialised Qwen3-VL (or Qwen2.5-VL) and a byte-level tokenizer, built in code.

No model hub is reachable from the machines navrl is tested on, so tests (and a tiny HF
quickstart) build the model from ``transformers``' config classes and a tokenizer from the
``tokenizers`` library: 256 byte tokens (no merges) plus the chat and vision markers the
Qwen processors use.

Offers:
    MARKERS, tiny_tokenizer, tiny_qwen_vl.
"""

from __future__ import annotations

from typing import Any

__all__ = ["MARKERS", "tiny_qwen_vl", "tiny_tokenizer"]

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

r"""A Hugging Face Qwen3-VL (or Qwen2.5-VL) policy behind the same protocol as ``TorchPolicy``.

The paper's recipe ("Model Architecture"): keep the pretrained VLM and only extend its
vocabulary (:func:`rl_service.policy.hf.vocab.extend_vocabulary`, on construction). Decisions
are decoded through the
model's own LM head, restricted at decision position ``p`` to the columns of family
``DECISION_FAMILIES[p]`` (a log-softmax over those columns equals the masked log-softmax
over the full vocabulary with :meth:`Vocabulary.decision_masks`).

A context is one causal sequence::

    <|im_start|>user\n instruction [<t_age> <|vision_start|> pooled frame <|vision_end|>]...
    <t_0> <|vision_start|> current frame <|vision_end|> <|im_end|>\n<|im_start|>assistant\n

Frames are encoded once each by the model's vision tower (:meth:`HFPolicy.encode_frames`;
the merged patch grid, with Qwen3-VL's deepstack features beside it on the last axis, is what
the inference server caches), kept by the paper's sampling rule and grid-pooled with its
stride rule (:func:`rl_service.policy.history.select_history`), and placed with the model's
own multimodal rotary positions computed for the pooled grids
(:func:`rl_service.policy.hf.inputs.mrope_positions`, the scheme of ``get_rope_index``).
Batches are left-padded; each row's positions start at 0, so a row's numbers do not depend on
what it is batched with. Sampling prefills once and decodes with the model's KV cache;
teacher forcing runs context + tokens in one pass; both apply the same family restriction
and log-softmax (:mod:`rl_service.policy.decoding`), so an unchanged policy's importance
ratio is 1.

Tokens at this interface are navrl vocabulary ids (``rl_service.tokens.vocab.Vocabulary``), as
with the built-in backend; the map to the model's ids is :attr:`HFPolicy.token_map`.

Offers:
    HFPolicy, HFContext, resolve_device, resolve_dtype.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from rl_service.policy.backend import EpisodeInput
from rl_service.policy.decoding import (
    choose_token,
    decoding_mode,
    family_log_softmax,
    keyed_gumbel,
)
from rl_service.policy.hf.inputs import IMAGE_NORM, frames_to_patches, mrope_positions
from rl_service.policy.hf.vocab import extend_vocabulary
from rl_service.policy.history import grid_pool, select_history
from rl_service.tokens.vocab import DECISION_FAMILIES, TokenError, Vocabulary

__all__ = ["HFContext", "HFPolicy", "resolve_device", "resolve_dtype"]

PROMPT_PREFIX = "<|im_start|>user\n"
PROMPT_SUFFIX = "<|im_end|>\n<|im_start|>assistant\n"


def resolve_device(device: str) -> torch.device:
    """``"cpu"``, ``"cuda"`` (``"cuda:1"``) or ``"auto"`` (CUDA when available)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} asked for, but torch sees no CUDA device")
    if device != "cpu" and not device.startswith("cuda"):
        raise ValueError(f"device: expected 'cpu', 'cuda' or 'auto', got {device!r}")
    return torch.device(device)


def resolve_dtype(dtype: str | torch.dtype) -> torch.dtype:
    """``"float32"`` or ``"bfloat16"`` (or a torch dtype) -> the torch dtype."""
    if isinstance(dtype, torch.dtype):
        return dtype
    table = {"float32": torch.float32, "bfloat16": torch.bfloat16}
    if dtype not in table:
        raise ValueError(f"dtype: expected one of {list(table)}, got {dtype!r}")
    return table[dtype]


# --- the policy -----------------------------------------------------------------------------


@dataclass
class HFContext:
    """A left-padded batch of contexts.

    Attributes:
        emb: ``[B, L, d]`` input embeddings (visual tokens already in place).
        pos: ``[3, B, L]`` multimodal rotary position ids.
        valid: ``[B, L]`` bool, False on left padding.
        visual: ``[B, L]`` bool, True on visual tokens.
        deepstack: Per deepstack layer ``[N_visual, d]`` features of the visual tokens in
            row-major ``(B, L)`` order (Qwen3-VL; empty for Qwen2.5-VL).
        next_pos: ``[B]`` position id of the first decision token.
    """

    emb: torch.Tensor
    pos: torch.Tensor
    valid: torch.Tensor
    visual: torch.Tensor
    deepstack: list[torch.Tensor]
    next_pos: torch.Tensor

    @property
    def batch(self) -> int:
        """Rows in the batch."""
        return self.emb.shape[0]


class HFPolicy:
    """A Hugging Face Qwen-VL with navrl's vocabulary, history settings and token interface.

    Call sequence (as :class:`rl_service.policy.TorchPolicy`)::

        policy = HFPolicy(model, tokenizer, vocab, cfg.history)   # extends the vocabulary
        feats = policy.encode_frames(frames)                       # [N, P, D], cache per episode
        ctx = policy.context([EpisodeInput(instruction, feats_by_step), ...])
        tokens, behaviour_lp = policy.sample(ctx)                  # [B, 5] navrl ids, log-probs
        new_lp = policy.logprobs(ctx, tokens)                      # teacher forcing

    Args:
        model: A ``Qwen3VLForConditionalGeneration`` or ``Qwen2_5_VLForConditionalGeneration``
            (optionally wrapped by peft: pass the ``PeftModel``).
        tokenizer: Its tokenizer (navrl's tokens are added when missing).
        vocab: The navrl vocabulary layout.
        history: ``HistoryConfig`` (f_max, tau_s, tau_p, max_frames, visual_token_budget).
        image_size: Side the frames are resized to before the vision tower (px).
        max_instruction_tokens: Instruction tokens kept.
        policy_version: Version stamped on everything this policy produces.
        seed: Seed of the new rows' initialisation.
    """

    def __init__(
        self,
        model,
        tokenizer,
        vocab: Vocabulary,
        history,
        image_size: int = 224,
        max_instruction_tokens: int = 64,
        policy_version: int = 0,
        seed: int = 0,
    ) -> None:
        hf = model.get_base_model() if hasattr(model, "get_base_model") else model
        self.family = hf.config.model_type
        if self.family not in IMAGE_NORM:
            raise ValueError(f"model: expected a qwen3_vl or qwen2_5_vl model, got {self.family!r}")
        self.model, self._hf, self.tokenizer = model, hf, tokenizer
        self.vocab, self.history = vocab, history
        self.image_size, self.max_instruction_tokens = image_size, max_instruction_tokens
        self.policy_version = policy_version
        self.lora: dict[str, Any] | None = None  # set by hf_checkpoint.add_lora
        self.stop_shift = 0.0  # added to the <apos_stop> logit (SFT's stop prior, see below)
        self.vocab_record = extend_vocabulary(hf, tokenizer, vocab, seed=seed)
        vc = hf.config.vision_config
        self.patch, self.merge = vc.patch_size, vc.spatial_merge_size
        self.temporal = vc.temporal_patch_size
        if image_size % (self.patch * self.merge):
            raise ValueError(
                f"image_size: expected a multiple of patch * merge = {self.patch * self.merge} "
                f"px, got {image_size}"
            )
        self.grid = image_size // (self.patch * self.merge)  # merged tokens per side
        self.image_mean, self.image_std = IMAGE_NORM[self.family]
        fam = self.vocab_record["families"]
        self.token_map = torch.full((vocab.size,), -1, dtype=torch.long)  # navrl id -> HF id
        for family, (first, count) in fam.items():
            start, _ = vocab.offsets[family]
            self.token_map[start : start + count] = torch.arange(first, first + count)
        decision = DECISION_FAMILIES[: 2 + vocab.levels]
        self._fam_cols = [torch.arange(fam[f][0], fam[f][0] + fam[f][1]) for f in decision]
        self._fam_start = [vocab.offsets[f][0] for f in decision]
        tid = tokenizer.convert_tokens_to_ids
        self._vis_start, self._vis_end = tid("<|vision_start|>"), tid("<|vision_end|>")
        self._pad = tid("<|image_pad|>")
        self._prefix = tokenizer(PROMPT_PREFIX, add_special_tokens=False)["input_ids"]
        self._suffix = tokenizer(PROMPT_SUFFIX, add_special_tokens=False)["input_ids"]

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """``(H, W, 3)`` of the frames an inference server admits: ``image_size`` square.

        :meth:`encode_frames` resizes frames of any size; a server takes exactly this one
        (``sim.image_width`` / ``image_height`` should equal ``policy.hf.image_size``).
        """
        return (self.image_size, self.image_size, 3)

    def shift_stop_logit(self, shift: float) -> None:
        """Add ``shift`` to the ``<apos_stop>`` logit from now on (the LM head has no bias).

        The shift applies wherever the family's log-softmax does (sampling, teacher forcing,
        the reference), and is saved in the checkpoint's sidecar (``stop_shift``).
        """
        self.stop_shift += float(shift)

    # --- device, dtype, modes ---------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        """Where the weights live."""
        return self._hf.model.language_model.norm.weight.device

    @property
    def dtype(self) -> torch.dtype:
        """The weights' dtype."""
        return self._hf.model.language_model.norm.weight.dtype

    def to(self, device: str | torch.device = "cpu", dtype: str | torch.dtype | None = None):
        """Move the model (``device`` may be ``"auto"``; dtype ``"float32"``/``"bfloat16"``)."""
        dev = resolve_device(device) if isinstance(device, str) else device
        self.model.to(dev) if dtype is None else self.model.to(dev, resolve_dtype(dtype))
        return self

    @contextlib.contextmanager
    def reference(self) -> Iterator[HFPolicy]:
        """The GRPO reference policy: the base with LoRA adapters disabled (no weight copy).

        Without adapters this is the policy itself (a learner then keeps its own reference).
        """
        if hasattr(self.model, "disable_adapter"):
            with self.model.disable_adapter():
                yield self
        else:
            yield self

    # --- frames and contexts ----------------------------------------------------------------

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``[N, H, W, 3]`` uint8 -> ``[N, P, D]`` merged visual tokens (cacheable per episode).

        ``P = grid^2`` (row-major); ``D = d`` for Qwen2.5-VL and ``d * (1 + deepstack layers)``
        for Qwen3-VL, whose deepstack features travel beside the merged tokens (grid pooling
        is per channel, so pooling them together pools each).
        """
        pixels, thw = frames_to_patches(
            frames.to(self.device),
            self.image_size,
            self.patch,
            self.merge,
            self.temporal,
            self.image_mean,
            self.image_std,
        )
        out = self._hf.model.visual(pixels.to(self.dtype), grid_thw=thw)
        feats = list(out) if isinstance(out, tuple) else [out]
        if len(feats) == 2 and isinstance(feats[1], list):  # Qwen3-VL: (merged, deepstack)
            feats = [feats[0], *feats[1]]
        n = frames.shape[0]
        return torch.cat([f.reshape(n, self.grid * self.grid, -1) for f in feats], dim=-1)

    def plan(self, step: int):
        """The history plan of decision ``step`` (the paper's sampling and stride rules)."""
        h = self.history
        return select_history(
            step, self.grid, h.f_max, h.tau_s, h.tau_p, h.max_frames, h.visual_token_budget
        )

    def needed_steps(self, step: int) -> list[int]:
        """Decision indices whose frames the context of ``step`` reads."""
        return [step - a for a in self.plan(step).ages]

    def _sequence(self, inp: EpisodeInput) -> tuple[list[int], torch.Tensor, torch.Tensor]:
        """One context: its HF ids, visual features and rotary positions.

        Returns:
            ``(ids [L]`` with ``<|image_pad|>`` in the visual slots, ``features [N_vis, D]``
            in sequence order, ``positions [3, L])``.
        """
        step = inp.current
        plan = self.plan(step)
        instr = self.tokenizer(inp.instruction, add_special_tokens=False)["input_ids"]
        text = self._prefix + instr[: self.max_instruction_tokens]
        ids, feats, segs = list(text), [], [("text", len(text), 0)]
        n_ts = self.vocab.num_timestamps
        for age, stride in zip(plan.ages, plan.strides, strict=True):
            stamp = int(self.token_map[self.vocab.token("timestamp", min(age, n_ts - 1))])
            pooled = grid_pool(inp.frames[step - age].to(self.device), self.grid, stride)
            side = -(-self.grid // stride)  # [side^2, D] after pooling
            ids += [stamp, self._vis_start] + [self._pad] * pooled.shape[0] + [self._vis_end]
            segs += [("text", 2, 0), ("grid", side, side), ("text", 1, 0)]
            feats.append(pooled)
        ids += self._suffix
        segs.append(("text", len(self._suffix), 0))
        return ids, torch.cat(feats), mrope_positions(segs)

    def context(self, inputs: list[EpisodeInput]) -> HFContext:
        """Left-padded batch of contexts."""
        seqs = [self._sequence(i) for i in inputs]
        b, length = len(seqs), max(len(s[0]) for s in seqs)
        limit = self._hf.config.get_text_config().max_position_embeddings
        if length + 5 > limit:
            raise ValueError(f"context of {length} tokens exceeds max_position_embeddings {limit}")
        dev = self.device
        ids = torch.full((b, length), self._pad, dtype=torch.long)
        pos = torch.ones(3, b, length, dtype=torch.long)  # pads: 1, as get_rope_index
        valid = torch.zeros(b, length, dtype=torch.bool)
        for r, (s, _, p) in enumerate(seqs):
            ids[r, length - len(s) :] = torch.tensor(s)
            pos[:, r, length - len(s) :] = p
            valid[r, length - len(s) :] = True
        ids, pos, valid = ids.to(dev), pos.to(dev), valid.to(dev)
        visual = valid & (ids == self._pad)
        feats = torch.cat([f for _, f, _ in seqs]).to(self.dtype)  # [N_vis, D], row-major
        d = self._hf.config.get_text_config().hidden_size
        emb = self._embed(ids)  # [B, L, d]
        emb = emb.masked_scatter(visual[..., None], feats[:, :d])
        deepstack = list(feats[:, d:].split(d, dim=1)) if feats.shape[1] > d else []
        next_pos = pos.amax(dim=(0, 2)) + 1  # [B]
        return HFContext(emb, pos, valid, visual, deepstack, next_pos)

    # --- the language model -----------------------------------------------------------------

    def _embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self._hf.get_input_embeddings()(ids)

    def _hidden(
        self,
        emb: torch.Tensor,
        pos: torch.Tensor,
        valid: torch.Tensor,
        visual: torch.Tensor | None = None,
        deepstack: list[torch.Tensor] | None = None,
        cache=None,
    ):
        """Final normalised hidden states ``[B, L, d]`` and the KV cache."""
        kwargs = {}
        if deepstack:
            kwargs = dict(visual_pos_masks=visual, deepstack_visual_embeds=deepstack)
        past = cache.get_seq_length() if cache is not None else 0
        out = self._hf.model.language_model(
            inputs_embeds=emb,
            attention_mask=valid.long(),
            position_ids=pos,
            past_key_values=cache,
            use_cache=cache is not None,
            cache_position=torch.arange(past, past + emb.shape[1], device=emb.device),
            **kwargs,
        )
        return out.last_hidden_state, out.past_key_values

    def _logprobs(self, h: torch.Tensor, p: int, temperature: float = 1.0) -> torch.Tensor:
        """Log-softmax ``[..., K_p]`` of the LM head's family-``p`` columns at hidden ``h``."""
        logits = self._hf.lm_head(h)[..., self._fam_cols[p].to(h.device)].float()
        if p == 0 and self.stop_shift:
            stop = self.vocab.reserved("stop")  # column of <apos_stop> in the apos family
            logits = logits + F.one_hot(torch.tensor(stop), logits.shape[-1]).to(logits) * (
                self.stop_shift
            )
        return family_log_softmax(logits, temperature)

    @torch.no_grad()
    def sample(
        self,
        ctx: HFContext,
        n_tokens: int = 5,
        greedy: bool = False,
        generator: torch.Generator | None = None,
        temperature: float = 1.0,
        l0_cost: torch.Tensor | None = None,
        noise_keys: list[tuple[int, ...]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Constrained decoding of ``n_tokens`` (2 + RVQ prefix length) per row.

        Args:
            ctx: The contexts, one row per episode.
            n_tokens: Tokens to decode: 2 pointing tokens + the RVQ prefix length.
            greedy: Argmax instead of sampling.
            generator: The sampler's random generator (on the model's device).
            temperature: Sampling temperature (0: greedy).
            l0_cost: ``[K, K]`` level-0 codeword distances (greedy only): the L0 token is the
                minimum-Bayes-risk code instead of the argmax, as the built-in backend.
            noise_keys: One key of non-negative integers per row (sampling only):
                Gumbel-max draws with keyed noise, as the built-in backend.

        Returns:
            ``(tokens [B, n] int64 navrl ids, logprobs [B, n] float32)``.
        """
        from transformers import DynamicCache

        if not 3 <= n_tokens <= len(self._fam_cols):
            raise ValueError(f"n_tokens: expected 3..{len(self._fam_cols)}, got {n_tokens}")
        greedy, temperature = decoding_mode(greedy, temperature)
        if noise_keys is not None and len(noise_keys) != ctx.batch:
            raise ValueError(f"noise_keys: expected {ctx.batch} keys, got {len(noise_keys)}")
        cache = DynamicCache(config=self._hf.config.get_text_config())
        h, cache = self._hidden(ctx.emb, ctx.pos, ctx.valid, ctx.visual, ctx.deepstack, cache)
        h, valid, b = h[:, -1], ctx.valid, ctx.batch  # [B, d]
        tokens, logps = [], []
        for p in range(n_tokens):
            lp = self._logprobs(h, p, temperature)  # [B, K_p]
            gumbel = None
            if noise_keys is not None and not greedy:
                gumbel = keyed_gumbel(noise_keys, p, lp.shape[-1])  # [B, K_p]
            idx = choose_token(lp, DECISION_FAMILIES[p], greedy, generator, l0_cost, 0, gumbel)
            tokens.append(idx + self._fam_start[p])
            logps.append(lp.gather(1, idx[:, None])[:, 0])
            if p + 1 < n_tokens:
                hf_ids = self._fam_cols[p].to(idx.device)[idx]  # [B]
                valid = torch.cat([valid, valid.new_ones(b, 1)], dim=1)
                pos = (ctx.next_pos + p)[None, :, None].expand(3, b, 1)
                h, cache = self._hidden(self._embed(hf_ids)[:, None], pos, valid, cache=cache)
                h = h[:, 0]
        return torch.stack(tokens, 1), torch.stack(logps, 1)

    def logprobs(
        self, ctx: HFContext, tokens: torch.Tensor, temperature: float = 1.0
    ) -> torch.Tensor:
        """Teacher-forced log-probs ``[B, n]`` of given navrl decision tokens (differentiable)."""
        if not temperature > 0:
            raise ValueError(f"temperature: expected > 0, got {temperature}")
        b, n = tokens.shape
        hf_ids = self.token_map.to(tokens.device)[tokens]  # [B, n]
        for p in range(n):
            start = self._fam_start[p]
            bad = (tokens[:, p] < start) | (tokens[:, p] >= start + len(self._fam_cols[p]))
            if bad.any():
                raise TokenError(f"tokens[:, {p}]: expected {DECISION_FAMILIES[p]} tokens")
        dev = ctx.emb.device
        steps = torch.arange(n - 1, device=dev)
        emb = torch.cat([ctx.emb, self._embed(hf_ids[:, :-1].to(dev))], dim=1)
        pos = torch.cat([ctx.pos, (ctx.next_pos[:, None] + steps).expand(3, b, n - 1)], dim=2)
        valid = torch.cat([ctx.valid, ctx.valid.new_ones(b, n - 1)], dim=1)
        visual = torch.cat([ctx.visual, ctx.visual.new_zeros(b, n - 1)], dim=1)
        h, _ = self._hidden(emb, pos, valid, visual, ctx.deepstack)
        h = h[:, ctx.emb.shape[1] - 1 :]  # [B, n, d] at the decision positions
        out = []
        for p in range(n):
            lp = self._logprobs(h[:, p], p, temperature)  # [B, K_p]
            out.append(lp.gather(1, (tokens[:, p] - self._fam_start[p])[:, None].to(dev))[:, 0])
        return torch.stack(out, 1)

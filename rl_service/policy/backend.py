"""The built-in policy backend: contexts, constrained decoding, log-probs.

A context is ``<bos> <instr> bytes... [<frame> <t_age> pooled-frame]... <img> frame <act>``;
the decision tokens follow. Batches are left-padded so the decision positions line up;
padded keys are masked and position ids are anchored at the end of the context (``<act>`` is
always at ``max_len - 5``), so a sample's numbers do not depend on what it is batched with
and the current view sits at the same positions whatever the instruction length. Sampling
prefills the context once and decodes the 5 tokens with a KV cache; teacher forcing runs
context + tokens in one pass (padded, or packed several samples per row with a
block-diagonal causal mask for SFT). Both apply the same family mask and the same
log-softmax, so for an unchanged policy the importance ratio is 1 to float precision.

Offers:
    EpisodeInput, Context, TorchPolicy.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn.utils.rnn import pad_sequence

from rl_service.policy.decoding import (
    choose_token,
    decoding_mode,
    family_log_softmax,
    family_mask,
    keyed_gumbel,
)
from rl_service.policy.history import grid_pool, select_history
from rl_service.policy.navvlm.model import NavVLM
from rl_service.tokens.vocab import DECISION_FAMILIES, Vocabulary

__all__ = ["Context", "EpisodeInput", "TorchPolicy"]


@dataclass
class EpisodeInput:
    """One episode's state at a decision.

    Attributes:
        instruction: The instruction text.
        frames: Encoded frames by decision index: a ``[T, P, d]`` tensor of decisions
            ``0..T-1`` or a mapping ``step -> [P, d]``; only the frames the history plan of
            ``step`` keeps are read (see :meth:`TorchPolicy.needed_steps`).
        step: The current decision index; default the last row of a tensor.
    """

    instruction: str
    frames: torch.Tensor | dict[int, torch.Tensor]
    step: int | None = None

    @property
    def current(self) -> int:
        """The current decision index."""
        if self.step is not None:
            return self.step
        if isinstance(self.frames, dict):
            return max(self.frames)
        return self.frames.shape[0] - 1


@dataclass
class Context:
    """A left-padded batch: embeddings ``[B, L, d]``, ``pos [B, L]``, ``valid [B, L]``."""

    emb: torch.Tensor
    pos: torch.Tensor
    valid: torch.Tensor

    @property
    def batch(self) -> int:
        """Rows in the batch."""
        return self.emb.shape[0]


def _causal_mask(valid: torch.Tensor) -> torch.Tensor:
    """``[B, 1, L, L]`` bool: attend to valid keys at or before the query; pads see themselves."""
    length = valid.shape[1]
    causal = torch.ones(length, length, dtype=torch.bool, device=valid.device).tril()
    mask = causal[None] & valid[:, None, :]
    mask |= torch.eye(length, dtype=torch.bool, device=valid.device)[None]
    return mask[:, None]


class TorchPolicy:
    """A :class:`NavVLM` with its vocabulary and history settings.

    Args:
        model: The network.
        vocab: Token table (families, reserved indices).
        history: ``HistoryConfig`` (f_max, tau_s, tau_p, max_frames, visual_token_budget).
        max_instruction_bytes: Instruction bytes kept.
        policy_version: Version stamped on everything this policy produces.
    """

    def __init__(
        self,
        model: NavVLM,
        vocab: Vocabulary,
        history,
        max_instruction_bytes: int = 96,
        policy_version: int = 0,
    ) -> None:
        if model.spec.vocab_size != vocab.size:
            raise ValueError(
                f"model vocab_size {model.spec.vocab_size} != vocabulary size {vocab.size}"
            )
        self.model, self.vocab, self.history = model, vocab, history
        self.max_instruction_bytes = max_instruction_bytes
        self.policy_version = policy_version
        self._neg_mask = family_mask(vocab)  # [5, V] additive family masks
        sp = {n: vocab.special(n) for n in ("<bos>", "<instr>", "<frame>", "<img>", "<act>")}
        self._special = sp

    # --- frames and contexts ---------------------------------------------------------------

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """``(H, W, 3)`` of the frames the vision encoder takes (``spec.image`` square)."""
        side = self.model.spec.image
        return (side, side, 3)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """``[N, H, W, 3]`` uint8 -> ``[N, P, d]`` (cacheable per episode)."""
        return self.model.encode_frames(frames)

    def plan(self, step: int):
        """The history plan of decision ``step``."""
        h = self.history
        return select_history(
            step,
            self.model.spec.grid,
            h.f_max,
            h.tau_s,
            h.tau_p,
            h.max_frames,
            h.visual_token_budget,
        )

    def needed_steps(self, step: int) -> list[int]:
        """Decision indices whose frames the context of ``step`` reads."""
        return [step - a for a in self.plan(step).ages]

    def _sequence(self, inp: EpisodeInput) -> torch.Tensor:
        """Embeddings ``[L, d]`` of one context."""
        tok = self.model.tok
        step = inp.current
        plan = self.plan(step)
        text = list(inp.instruction.encode("utf-8")[: self.max_instruction_bytes])
        ids = [self._special["<bos>"], self._special["<instr>"], *text]
        parts = [tok(torch.tensor(ids))]
        n_ts = self.vocab.num_timestamps
        grid = self.model.spec.grid
        for age, stride in zip(plan.ages, plan.strides, strict=True):
            feats = inp.frames[step - age]  # [P, d]
            if age == 0:
                parts.append(tok(torch.tensor([self._special["<img>"]])))
            else:
                marker = [
                    self._special["<frame>"],
                    self.vocab.token("timestamp", min(age, n_ts - 1)),
                ]
                parts.append(tok(torch.tensor(marker)))
            parts.append(grid_pool(feats, grid, stride))
        parts.append(tok(torch.tensor([self._special["<act>"]])))
        return torch.cat(parts)

    def context(self, inputs: list[EpisodeInput]) -> Context:
        """Left-padded batch of contexts."""
        seqs = [self._sequence(i) for i in inputs]
        length = max(s.shape[0] for s in seqs)
        if length + 5 > self.model.spec.max_len:
            raise ValueError(
                f"context of {length} tokens exceeds max_len {self.model.spec.max_len}"
            )
        d = seqs[0].shape[1]
        emb = seqs[0].new_zeros(len(seqs), length, d)
        valid = torch.zeros(len(seqs), length, dtype=torch.bool)
        for b, s in enumerate(seqs):
            emb[b, length - s.shape[0] :] = s
            valid[b, length - s.shape[0] :] = True
        pos = self._positions(length).expand(len(seqs), length)
        return Context(emb, pos, valid)

    def _positions(self, length: int) -> torch.Tensor:
        """Position ids of a context of ``length`` tokens, anchored at its end.

        The ``<act>`` token is always at ``max_len - 5`` and the decision tokens follow it,
        so the current view and the decision keep the same positions whatever the lengths
        of the instruction and the history before them. (Left padding takes the ids before
        the first real token; pads are masked.)
        """
        anchor = self.model.spec.max_len - 5
        return (torch.arange(length) + (anchor - length + 1)).clamp_min(0)

    # --- decoding ----------------------------------------------------------------------------

    def _logprobs(
        self, logits: torch.Tensor, position: int | torch.Tensor, temperature: float = 1.0
    ) -> torch.Tensor:
        """Log-softmax of ``logits / temperature [..., V]`` under the family mask of position(s)."""
        return family_log_softmax(logits, temperature, self._neg_mask[position])

    @torch.no_grad()
    def sample(
        self,
        ctx: Context,
        n_tokens: int = 5,
        greedy: bool = False,
        generator: torch.Generator | None = None,
        temperature: float = 1.0,
        l0_cost: torch.Tensor | None = None,
        noise_keys: list[tuple[int, ...]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Constrained decoding of ``n_tokens`` (2 + RVQ prefix length) per row.

        Sampling draws from ``softmax(logits / temperature)`` (0: greedy) and reports the
        log-probs of that distribution, which :meth:`logprobs` at the same temperature
        reproduces.

        Args:
            ctx: The encoded contexts, one row per episode.
            n_tokens: Tokens to decode: 2 pointing tokens + the RVQ prefix length.
            greedy: Argmax instead of sampling.
            generator: The sampler's random generator.
            temperature: Sampling temperature (0: greedy).
            l0_cost: ``[K, K]`` distances between the level-0 codewords (greedy only). The
                L0 token is then the minimum-Bayes-risk code ``argmin_k sum_j p_j C[k, j]``
                under the policy's L0 distribution ``p`` instead of its argmax; the other
                tokens stay argmax.
            noise_keys: One key of non-negative integers per row (sampling only): the
                token at position ``p`` is the Gumbel-max draw with the noise
                ``keyed_gumbel(noise_keys, p, ...)`` of its family, instead of a draw from
                ``generator`` (common random numbers, :mod:`rl_service.policy.decoding`).

        Returns:
            ``(tokens [B, n] int64 ids, logprobs [B, n] float32)`` under the masked policy.
        """
        if not 3 <= n_tokens <= len(DECISION_FAMILIES):
            raise ValueError(f"n_tokens: expected 3..5 (prefix length 1..3), got {n_tokens}")
        greedy, temperature = decoding_mode(greedy, temperature)
        l0_start, k = self.vocab.offsets["act_L0"]  # the L0 family: ids l0_start + code
        if l0_cost is not None and l0_cost.shape != (k, k):
            raise ValueError(f"l0_cost: expected [{k}, {k}], got {tuple(l0_cost.shape)}")
        if noise_keys is not None and len(noise_keys) != ctx.batch:
            raise ValueError(f"noise_keys: expected {ctx.batch} keys, got {len(noise_keys)}")
        logits, cache = self.model.prefill(ctx.emb, ctx.pos, _causal_mask(ctx.valid))
        pos = ctx.pos[:, -1]
        key_mask = ctx.valid
        tokens, logps = [], []
        for p in range(n_tokens):
            family = DECISION_FAMILIES[p]
            lp = self._logprobs(logits, p, temperature)  # [B, V]
            gumbel = None
            if noise_keys is not None and not greedy:
                start, width = self.vocab.offsets[family]
                gumbel = keyed_gumbel(noise_keys, p, width, start, lp.shape[-1])  # [B, V]
            tok = choose_token(lp, family, greedy, generator, l0_cost, l0_start, gumbel)
            tokens.append(tok)
            logps.append(lp.gather(1, tok[:, None])[:, 0])
            if p + 1 < n_tokens:
                pos = pos + 1
                key_mask = torch.cat([key_mask, torch.ones_like(key_mask[:, :1])], dim=1)
                logits, cache = self.model.decode_step(tok, pos, key_mask, cache)
        return torch.stack(tokens, 1), torch.stack(logps, 1)

    def logprobs(
        self, ctx: Context, tokens: torch.Tensor, temperature: float = 1.0
    ) -> torch.Tensor:
        """Teacher-forced log-probs ``[B, n]`` of given decision tokens (differentiable).

        They are of ``softmax(logits / temperature)``, the distribution :meth:`sample` drew from.
        """
        if not temperature > 0:
            raise ValueError(f"temperature: expected > 0, got {temperature}")
        n = tokens.shape[1]
        x = torch.cat([ctx.emb, self.model.tok(tokens[:, :-1])], dim=1)
        valid = torch.cat([ctx.valid, torch.ones_like(tokens[:, :-1], dtype=torch.bool)], dim=1)
        pos = torch.cat(
            [ctx.pos, ctx.pos[:, -1:] + torch.arange(1, n, device=tokens.device)], dim=1
        )
        h = self.model.hidden(x, pos, _causal_mask(valid))[:, ctx.emb.shape[1] - 1 :]
        logits = self.model.head(h)  # [B, n, V]
        lp = self._logprobs(logits, torch.arange(n), temperature)  # [B, n, V]
        return lp.gather(2, tokens[..., None])[..., 0]

    def packed_logprobs(
        self, seqs: list[torch.Tensor], tokens: torch.Tensor, pack_len: int
    ) -> torch.Tensor:
        """Teacher-forced log-probs with sequence packing (the SFT path).

        Samples are packed greedily, in order, into rows of about ``pack_len`` tokens with a
        block-diagonal causal mask; all rows go through the transformer as one batch (rows
        shorter than the longest are padded at the end, and the pads are masked), and the LM
        head is applied at the decision positions only.

        Args:
            seqs: Per-sample context embeddings ``[L_i, d]``.
            tokens: ``[N, n]`` decision token ids.
            pack_len: Row length; samples are packed greedily in order.

        Returns:
            ``[N, n]`` log-probs, equal to :meth:`logprobs` on the same samples.
        """
        n = tokens.shape[1]
        rows: list[list[int]] = [[]]
        used = 0
        for i, s in enumerate(seqs):
            need = s.shape[0] + n - 1
            if rows[-1] and used + need > pack_len:
                rows.append([])
                used = 0
            rows[-1].append(i)
            used += need
        parts, segs, poss, ends = [], [], [], []  # per row; ends = (row, offset), sample order
        for r, members in enumerate(rows):
            row_parts, row_segs, row_pos, offset = [], [], [], 0
            for k, i in enumerate(members):
                s = torch.cat([seqs[i], self.model.tok(tokens[i, :-1])])
                row_parts.append(s)
                row_segs.append(torch.full((s.shape[0],), k))
                ctx_pos = self._positions(seqs[i].shape[0])
                row_pos.append(torch.cat([ctx_pos, ctx_pos[-1] + torch.arange(1, n)]))
                ends.append((r, offset + seqs[i].shape[0] - 1))
                offset += s.shape[0]
            parts.append(torch.cat(row_parts))
            segs.append(torch.cat(row_segs))
            poss.append(torch.cat(row_pos))
        x = pad_sequence(parts, batch_first=True)  # rows end-padded to the longest
        pos = pad_sequence(poss, batch_first=True)
        seg = pad_sequence(segs, batch_first=True, padding_value=-1)  # -1: a row's padding
        length = x.shape[1]
        causal = torch.ones(length, length, dtype=torch.bool).tril()
        mask = (seg[:, :, None] == seg[:, None, :]) & causal  # pads attend to pads before them
        h = self.model.hidden(x, pos, mask[:, None])  # [R, length, d]
        row = torch.tensor([r for r, _ in ends]).repeat_interleave(n)
        at = torch.cat([torch.arange(e, e + n) for _, e in ends])
        logits = self.model.head(h[row, at]).view(len(ends), n, -1)  # decision positions only
        lp = self._logprobs(logits, torch.arange(n))  # [N, n, V]
        return lp.gather(2, tokens[..., None])[..., 0]

"""The Hugging Face backend's rows of ``navrl bench infer``: decisions/s, FLOPs, matmul share.

Each model is timed through the calls the inference server makes per decision step
(:class:`rl_service.policy.hf.backend.HFPolicy`): the newest frame of every episode through
the vision tower (its older frames come from the per-episode cache), the context with the
history compression, and the constrained decoding of the 5 decision tokens with the KV
cache. Models:

    tiny       the random tiny Qwen3-VL of the tests (32 px frames, an 8 x 8 token grid)
    2b-shape   a random-weight Qwen3-VL of Qwen3-VL-2B-Instruct's shape
               (:func:`rl_service.policy.hf.tiny.qwen3_vl_2b_shape`)
    config     the model of ``policy.hf.path`` (a local Qwen-VL folder or a navrl checkpoint)

FLOPs per decision are counted by ``torch.utils.flop_counter.FlopCounterMode`` on one
decision (every matmul, convolution and attention kernel; CPU's fused attention kernel is
added to the counter's table with the same formula as the GPU kernels: ``4 H L S d`` for
``L`` queries over ``S`` keys, the full square even where causal) and cross-checked against
:func:`hf_flops_per_decision`, which counts the same terms from the config. Each batch size
is timed for at least ``min_time`` seconds (one run at least); a batch size whose predicted
time (the last batch's seconds per decision times the batch) exceeds ``max_row_s`` is
skipped and says so.

With ``server=True`` each batch size is also timed through the inference server's own code
(``InferenceService.handle`` of one encoded request of B episodes whose history is in the
server's frame cache: admission, the batched vision tower on the newest frames, contexts,
decoding, the encoded reply), as ``server_decisions_per_s`` beside the policy-path numbers.

Offers:
    HF_MODELS, build_policy, hf_flops_per_decision, count_flops, bench_model, server_call.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from rl_service.config import NavrlConfig
from rl_service.policy.backend import EpisodeInput
from rl_service.tokens.vocab import Vocabulary

__all__ = [
    "HF_MODELS",
    "bench_model",
    "build_policy",
    "count_flops",
    "hf_flops_per_decision",
    "server_call",
]

HF_MODELS = ("tiny", "2b-shape", "config")
TINY_IMAGE = 32  # px: the tiny model's frames (patch 2, merge 2 -> 8 x 8 merged tokens)


def build_policy(name: str, cfg: NavrlConfig, vocab: Vocabulary):
    """One of :data:`HF_MODELS` as an ``HFPolicy`` on ``policy.hf``'s device and dtype."""
    from rl_service.policy.hf.backend import HFPolicy
    from rl_service.policy.hf.tiny import qwen3_vl_2b_shape, tiny_qwen_vl, tiny_tokenizer

    hc = cfg.policy.hf
    if name == "config":
        from rl_service.policy.hf.checkpoint import hf_policy_from_config

        if not hc.path:
            raise ValueError("--hf config: expected policy.hf.path to name a model folder")
        return hf_policy_from_config(cfg, vocab)
    tok = tiny_tokenizer()
    if name == "tiny":
        model, size = tiny_qwen_vl(tok, image_size=TINY_IMAGE), TINY_IMAGE
    elif name == "2b-shape":
        model, size = qwen3_vl_2b_shape(tok, dtype=hc.dtype), hc.image_size
    else:
        raise ValueError(f"--hf: expected one of {list(HF_MODELS)}, got {name!r}")
    policy = HFPolicy(model, tok, vocab, cfg.history, size, hc.max_instruction_tokens)
    return policy.to(hc.device, hc.dtype)


def _cpu_sdpa(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of ``aten._scaled_dot_product_flash_attention_for_cpu`` (as the GPU kernels)."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def count_flops(fn: Callable[[], Any]) -> tuple[int, dict[str, int]]:
    """FLOPs of one call of ``fn`` (total and per aten op), CPU attention included."""
    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa}
    with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        fn()
    per_op = {str(k): int(v) for k, v in counter.get_flop_counts().get("Global", {}).items()}
    return int(counter.get_total_flops()), per_op


def hf_flops_per_decision(
    config,
    context_len: int,
    image_size: int,
    new_frames: int = 1,
    out_tokens: int = 5,
    lm_rows: int | None = None,
) -> dict[str, int]:
    """Matmul FLOPs (2 x multiply-adds) of one decision of a Qwen3-VL, from its config.

    Terms (``d`` width, ``I`` MLP width, ``H`` / ``K`` query / KV heads of ``h`` dims):

    - vision, per new frame of ``P = (image_size / patch)^2`` patches: the patch
      projection ``2 P (3 T p^2) d_v``; per block ``2 P (4 d_v^2 + 2 d_v I_v)`` for qkv,
      proj and the MLP, plus attention ``4 P^2 d_v``; the merger and each deepstack merger
      ``2 (P / m^2) ((m^2 d_v)^2 + m^2 d_v d_out)``;
    - prefill of ``L`` context tokens: ``L`` times the per-token linear cost
      ``2 n_layers (d H h + 2 d K h + H h d + 3 d I)`` plus attention ``4 n_layers H h L^2``
      (the full square, the counter's convention);
    - decode of tokens 2..n with the KV cache: the per-token linear cost and attention over
      ``L + p`` keys for the ``p``-th;
    - LM head: ``2 d V`` per decision token (``V`` rows, ``lm_rows``).

    Left out (well under 0.1% at either size): the rotary tables' ``[h/2, 1] x [1, L]``
    products, norms, activations, softmax.

    Returns:
        ``{"vision", "prefill", "decode", "lm_head", "total"}`` in FLOPs.
    """
    tc, vc = config.get_text_config(), config.vision_config
    d, inter, layers = tc.hidden_size, tc.intermediate_size, tc.num_hidden_layers
    heads, kv = tc.num_attention_heads, tc.num_key_value_heads
    hd = getattr(tc, "head_dim", None) or d // heads
    rows = lm_rows if lm_rows is not None else tc.vocab_size
    per_token = 2 * layers * (d * heads * hd + 2 * d * kv * hd + heads * hd * d + 3 * d * inter)

    def attention(queries: int, keys: int) -> int:
        return 4 * layers * heads * hd * queries * keys

    prefill = context_len * per_token + attention(context_len, context_len)
    decode = sum(per_token + attention(1, context_len + p) for p in range(1, out_tokens))
    lm_head = out_tokens * 2 * d * rows
    dv, iv, m = vc.hidden_size, vc.intermediate_size, vc.spatial_merge_size
    p_, t_ = vc.patch_size, vc.temporal_patch_size
    patches = (image_size // p_) ** 2
    embed = 2 * patches * (3 * t_ * p_ * p_) * dv
    blocks = vc.depth * (2 * patches * (4 * dv * dv + 2 * dv * iv) + 4 * patches * patches * dv)
    mergers = 1 + len(getattr(vc, "deepstack_visual_indexes", []) or [])
    merge = (
        mergers * 2 * (patches // (m * m)) * ((m * m * dv) ** 2 + m * m * dv * vc.out_hidden_size)
    )
    vision = new_frames * (embed + blocks + merge)
    total = vision + prefill + decode + lm_head
    return dict(vision=vision, prefill=prefill, decode=decode, lm_head=lm_head, total=total)


def server_call(
    policy, instruction: str, history: dict[int, torch.Tensor], step: int, new: torch.Tensor
) -> Callable[[], None]:
    """One decision step of ``new.shape[0]`` episodes through ``InferenceService.handle``.

    The episodes' cache entries hold ``history`` (the encoded frames the plan of ``step``
    keeps) and stand at ``step - 1``; the request asks for ``step`` greedily, and asking for
    the same step again is what the server admits as a repeat, so the call can be timed
    repeatedly.
    """
    import numpy as np

    from inference_server.admission import ServiceLimits
    from inference_server.service import InferenceService
    from rl_service.config import InferenceConfig
    from rl_service.net.messages import InferenceReply, InferenceRequest, decode, encode

    b = new.shape[0]
    base = ServiceLimits.from_config(InferenceConfig())
    service = InferenceService(
        policy, limits=dataclasses.replace(base, max_batch=max(b, base.max_batch))
    )
    episodes = tuple(f"bench-{i}" for i in range(b))
    for ep in episodes:
        entry = service.cache.start(ep, "bench", instruction, service.clock())
        entry.frames.update(history)
        entry.last_step = step - 1
    data = encode(
        InferenceRequest(
            request_id="bench",
            worker_id="bench",
            episode_ids=episodes,
            step_index=np.full(b, step, np.int32),
            frames=new.numpy(),
            instructions=(instruction,) * b,
            prefix_len=policy.vocab.levels,
            sample=False,
            finished_episodes=(),
        )
    )

    def run() -> None:
        (reply,) = service.handle([data])
        error = decode(reply, InferenceReply).error
        if error:
            raise RuntimeError(f"server path: {error}")

    return run


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(
    fn: Callable[[], Any], device, min_time: float, warmup: bool
) -> tuple[float, int, float]:
    """Seconds per call (over ``min_time`` s, one call at least), calls, and the CPU share.

    The CPU share is this process's CPU seconds over wall seconds x torch's threads: below 1
    where other processes took the cores.
    """
    if warmup:
        fn()
        _sync(device)
    reps, start, cpu = 0, time.perf_counter(), time.process_time()
    while reps < 1 or time.perf_counter() - start < min_time:
        fn()
        _sync(device)
        reps += 1
    wall = time.perf_counter() - start
    return wall / reps, reps, (time.process_time() - cpu) / (wall * torch.get_num_threads())


def bench_model(
    policy,
    rates: dict[str, float],
    instruction: str,
    batches: tuple[int, ...] = (1, 8, 32),
    step: int = 12,
    min_time: float = 1.0,
    max_row_s: float = 120.0,
    server: bool = False,
) -> dict[str, Any]:
    """Time one decision step per batch size (see the module docstring).

    Args:
        policy: An ``HFPolicy``.
        rates: Dense matmul FLOP/s of the policy's device by dtype name (``"bfloat16"``).
        instruction: The instruction of every episode.
        batches: Batch sizes, in the order they are run.
        step: Decision index (the history holds the frames its plan keeps).
        min_time: Seconds each batch size is timed for at least.
        max_row_s: A batch size predicted to take longer than this per step is skipped.
        server: Also time each batch size through the inference server's code.

    Returns:
        The model's sizes, its FLOPs per decision (counted and from the config) and one
        entry per batch size.
    """
    hf, dev = policy._hf, policy.device  # noqa: SLF001 (the HF model under a peft wrapper)
    dtype = str(policy.dtype).removeprefix("torch.")
    n_tokens = 2 + policy.vocab.levels
    needed = policy.needed_steps(step)
    frame_hw = (policy.image_size, policy.image_size)  # what a server admits: no resize
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # older frames: encoded once, as the server's cache holds them
        hist = torch.randint(0, 256, (len(needed), *frame_hw, 3), generator=gen)
        feats = policy.encode_frames(hist.to(torch.uint8))  # [T, P, D]
    history = {s: feats[i] for i, s in enumerate(needed) if s != step}

    phases = {"vision": 0.0, "context": 0.0, "decode": 0.0}  # seconds of the last call

    def decision(new: torch.Tensor) -> Callable[[], None]:
        def run() -> None:
            with torch.no_grad():
                t0 = time.perf_counter()
                newest = policy.encode_frames(new)  # [B, P, D]
                _sync(dev)
                t1 = time.perf_counter()
                inputs = [
                    EpisodeInput(instruction, {**history, step: newest[i]}, step)
                    for i in range(new.shape[0])
                ]
                ctx = policy.context(inputs)
                _sync(dev)
                t2 = time.perf_counter()
                policy.sample(ctx, n_tokens, greedy=True)
                _sync(dev)
                phases.update(vision=t1 - t0, context=t2 - t1, decode=time.perf_counter() - t2)

        return run

    def frames(b: int) -> torch.Tensor:
        return torch.randint(0, 256, (b, *frame_hw, 3), generator=gen).to(torch.uint8)

    one = decision(frames(1))
    one()  # warm-up before counting
    flops, per_op = count_flops(one)
    with torch.no_grad():
        ctx = policy.context([EpisodeInput(instruction, {**history, step: feats[-1]}, step)])
    ctx_len = ctx.emb.shape[1]
    lm_rows = hf.get_output_embeddings().weight.shape[0]
    analytic = hf_flops_per_decision(
        hf.config, ctx_len, policy.image_size, 1, n_tokens, lm_rows=lm_rows
    )
    rate = rates[dtype]
    vision_params = sum(p.numel() for p in hf.model.visual.parameters())
    report: dict[str, Any] = {
        "params": sum(p.numel() for p in hf.parameters()),
        "params_vision": vision_params,
        "dtype": dtype,
        "device": str(dev),
        "image_size": policy.image_size,
        "visual_tokens_per_frame": policy.grid * policy.grid,
        "decision_step": step,
        "history_frames": len(needed),
        "context_tokens": ctx_len,
        "flops_per_decision": flops,
        "flops_per_decision_analytic": analytic,
        "flops_counted_vs_analytic": flops / analytic["total"],
        "flops_by_op": per_op,
        "matmul_flops_per_s": rate,
        "batches": {},
    }
    per_decision_s = None
    for b in batches:
        predicted = per_decision_s * b if per_decision_s is not None else None
        if predicted is not None and predicted > max_row_s:
            report["batches"][str(b)] = {
                "skipped": f"predicted {predicted:.0f} s per step > max_row_s {max_row_s:.0f} s"
            }
            continue
        # Batch 1 was warmed up before counting; a larger one only when that is cheap.
        warm = predicted is not None and predicted <= min_time
        t, reps, share = _timed(one if b == 1 else decision(frames(b)), dev, min_time, warm)
        per_decision_s = t / b
        row = {
            "decisions_per_s": b / t,
            "ms_per_batch": 1e3 * t,
            "timed_calls": reps,
            "cpu_share": share,
            "warmup": warm or b == 1,
            "achieved_flops_per_s": b * flops / t,
            "fraction_of_matmul": b * flops / t / rate,
            # The last timed call's split: vision tower on the newest frames; the contexts
            # (history compression, embedding); prefill and the 5-token decode.
            "ms_last_call_by_phase": {k: 1e3 * v for k, v in phases.items()},
        }
        if server:
            call = server_call(policy, instruction, history, step, frames(b))
            ts, reps_s, share_s = _timed(call, dev, min_time, warmup=b == 1 or warm)
            row.update(
                server_decisions_per_s=b / ts, server_timed_calls=reps_s, server_cpu_share=share_s
            )
        report["batches"][str(b)] = row
    return report

"""``navrl bench infer``: decisions/s of the built-in backend, and how close it runs to the CPU.

For batch sizes 1, 8, 32, 64 it times one decision step of a batch of episodes at decision
``step`` (so the compressed history holds several frames): with the per-episode frame cache
only the newest frame of each episode goes through the vision encoder; without it every
frame the history plan keeps is re-encoded. It reports decisions/s, the model's FLOPs per
decision (matmuls, counted analytically), and the achieved FLOP/s as a fraction of this
machine's dense matmul rate in the model's dtype, measured in the same run with a large
``torch.mm``.
"""

from __future__ import annotations

import time
from typing import Any

import torch

from rl_service.config import NavrlConfig
from rl_service.policy import EpisodeInput, NavVLM, TorchPolicy
from rl_service.policy.model import flops_per_decision, param_count
from rl_service.tokens import Vocabulary

INSTRUCTION = "Go to the second chair from the left, then stop next to it."


def matmul_rate(dtype: torch.dtype, n: int = 2048, repeats: int = 10) -> float:
    """Dense matmul FLOP/s of this machine (``n x n`` by ``n x n``, best of ``repeats``)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best


def _time(fn, min_time: float = 1.0, min_reps: int = 3) -> float:
    fn()
    reps, start = 0, time.perf_counter()
    while reps < min_reps or time.perf_counter() - start < min_time:
        fn()
        reps += 1
    return (time.perf_counter() - start) / reps


def run(
    cfg: NavrlConfig,
    batches: tuple[int, ...] = (1, 8, 32, 64),
    step: int = 12,
    dtype: str | None = None,
) -> dict[str, Any]:
    """Benchmark one decision step per batch size (see the module docstring)."""
    vocab = Vocabulary.from_config(cfg.tokens)
    torch_dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype or cfg.policy.dtype]
    torch.manual_seed(0)
    model = NavVLM.from_preset(cfg.policy.preset, vocab.size).eval().to(torch_dtype)
    policy = TorchPolicy(model, vocab, cfg.history, cfg.policy.max_instruction_bytes)
    plan = policy.plan(step)
    rate = matmul_rate(torch_dtype)
    report: dict[str, Any] = {
        "bench": "infer",
        "preset": cfg.policy.preset,
        "dtype": str(torch_dtype),
        "params": param_count(model),
        "threads": torch.get_num_threads(),
        "decision_step": step,
        "history_frames": len(plan.ages),
        "visual_tokens": plan.total_tokens,
        "matmul_flops_per_s": rate,
        "batches": {},
    }
    for b in batches:
        frames = torch.randint(0, 256, (b, step + 1, 96, 96, 3), dtype=torch.uint8)
        with torch.no_grad():
            cached = [policy.encode_frames(frames[i]) for i in range(b)]  # [T, P, d] per episode
        needed = policy.needed_steps(step)

        def with_cache(b=b, frames=frames, cached=cached, needed=needed) -> None:
            with torch.no_grad():
                newest = policy.encode_frames(frames[:, step])  # [B, P, d]
                inputs = [
                    EpisodeInput(
                        INSTRUCTION, {**{s: cached[i][s] for s in needed}, step: newest[i]}, step
                    )
                    for i in range(b)
                ]
                policy.sample(policy.context(inputs), 5, greedy=True)

        def without_cache(b=b, frames=frames, needed=needed) -> None:
            with torch.no_grad():
                feats = policy.encode_frames(frames[:, needed].reshape(-1, 96, 96, 3))
                feats = feats.view(b, len(needed), *feats.shape[1:])
                inputs = [
                    EpisodeInput(INSTRUCTION, dict(zip(needed, feats[i], strict=True)), step)
                    for i in range(b)
                ]
                policy.sample(policy.context(inputs), 5, greedy=True)

        with torch.no_grad():
            ctx_len = policy.context([EpisodeInput(INSTRUCTION, cached[0], step)]).emb.shape[1]
        t_cache, t_nocache = _time(with_cache), _time(without_cache)
        f_cache = flops_per_decision(model.spec, ctx_len, new_frames=1)
        f_nocache = flops_per_decision(model.spec, ctx_len, new_frames=len(needed))
        report["batches"][str(b)] = {
            "context_tokens": ctx_len,
            "decisions_per_s_cache": b / t_cache,
            "decisions_per_s_no_cache": b / t_nocache,
            "ms_per_batch_cache": 1e3 * t_cache,
            "flops_per_decision_cache": f_cache,
            "flops_per_decision_no_cache": f_nocache,
            "achieved_flops_per_s_cache": b * f_cache / t_cache,
            "fraction_of_matmul_cache": b * f_cache / t_cache / rate,
            "fraction_of_matmul_no_cache": b * f_nocache / t_nocache / rate,
        }
    b1, b32 = report["batches"].get("1"), report["batches"].get("32")
    if b1 and b32:
        report["batch32_vs_batch1_decisions"] = (
            b32["decisions_per_s_cache"] / b1["decisions_per_s_cache"]
        )
    return report

"""``navrl bench infer``: decisions/s of the policy backends, and how close they run to the chip.

For batch sizes 1, 8, 32, 64 it times one decision step of a batch of episodes at decision
``step`` (so the compressed history holds several frames): with the per-episode frame cache
only the newest frame of each episode goes through the vision encoder; without it every
frame the history plan keeps is re-encoded. It reports decisions/s, the model's FLOPs per
decision (matmuls, counted analytically), and the achieved FLOP/s as a fraction of this
machine's dense matmul rate in the model's dtype, measured in the same run with a large
``torch.mm``.

With ``hf_models`` (``--hf tiny --hf 2b-shape``, or ``config`` for ``policy.hf.path``) the
Hugging Face backend is timed in the same run (:mod:`rl_service.app.bench.infer_hf`: batch 1, 8,
32 through the calls the inference server makes, FLOPs counted by ``FlopCounterMode``), and
``rows`` sets every backend's decisions/s, FLOPs per decision and fraction of the matmul rate
side by side. The matmul rate is measured in both dtypes (``matmul_flops_per_s_by_dtype``)
on each device used, and the load average of the machine before and after is recorded.
"""

from __future__ import annotations

import gc
import os
import time
from typing import Any

import torch

from rl_service.config import NavrlConfig
from rl_service.policy import EpisodeInput, NavVLM, TorchPolicy
from rl_service.policy.navvlm.model import flops_per_decision, param_count
from rl_service.tokens.vocab import Vocabulary

INSTRUCTION = "Go to the second chair from the left, then stop next to it."


def matmul_rate(
    dtype: torch.dtype, n: int = 2048, repeats: int = 10, device: str | torch.device = "cpu"
) -> float:
    """Dense matmul FLOP/s of this machine (``n x n`` by ``n x n``, best of ``repeats``)."""
    device = torch.device(device)
    a = torch.randn(n, n, dtype=dtype, device=device)
    b = torch.randn(n, n, dtype=dtype, device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.mm(a, b)
    sync()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        sync()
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
    hf_models: tuple[str, ...] = (),
    hf_batches: tuple[int, ...] = (1, 8, 32),
    max_row_s: float = 120.0,
    min_time: float = 1.0,
    server: bool = False,
) -> dict[str, Any]:
    """Benchmark one decision step per batch size (see the module docstring).

    Args:
        cfg: The config (``policy`` and ``history`` sections).
        batches: Batch sizes of the built-in backend.
        step: Decision index timed.
        dtype: The built-in backend's dtype (default ``policy.dtype``).
        hf_models: Hugging Face models to time beside it (``infer_hf.HF_MODELS``).
        hf_batches: Their batch sizes.
        max_row_s: An HF batch size predicted to take longer than this per step is skipped.
        min_time: Seconds each batch size is timed for at least.
        server: Also time the HF models through the inference server's code
            (``server_decisions_per_s``).
    """
    load_before = os.getloadavg()
    vocab = Vocabulary.from_config(cfg.tokens)
    torch_dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype or cfg.policy.dtype]
    torch.manual_seed(0)
    model = NavVLM.from_preset(cfg.policy.preset, vocab.size).eval().to(torch_dtype)
    policy = TorchPolicy(model, vocab, cfg.history, cfg.policy.max_instruction_bytes)
    plan = policy.plan(step)
    rates = {"float32": matmul_rate(torch.float32), "bfloat16": matmul_rate(torch.bfloat16)}
    rate = rates[str(torch_dtype).removeprefix("torch.")]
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
        t_cache, t_nocache = _time(with_cache, min_time), _time(without_cache, min_time)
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
    report["matmul_flops_per_s_by_dtype"] = {"cpu": rates}
    rows = [
        dict(
            backend="navvlm",
            model=cfg.policy.preset,
            dtype=report["dtype"].removeprefix("torch."),
            batch=int(b),
            decisions_per_s=r["decisions_per_s_cache"],
            flops_per_decision=r["flops_per_decision_cache"],
            fraction_of_matmul=r["fraction_of_matmul_cache"],
        )
        for b, r in report["batches"].items()
    ]
    if hf_models:
        report["hf"] = _run_hf(
            cfg, vocab, hf_models, hf_batches, step, max_row_s, min_time, server, report
        )
        for name, m in report["hf"].items():
            for b, r in m["batches"].items():
                rows.append(
                    dict(
                        backend="hf",
                        model=name,
                        dtype=m["dtype"],
                        batch=int(b),
                        decisions_per_s=r.get("decisions_per_s"),
                        flops_per_decision=m["flops_per_decision"],
                        fraction_of_matmul=r.get("fraction_of_matmul"),
                        cpu_share=r.get("cpu_share"),
                        **(
                            {"server_decisions_per_s": r["server_decisions_per_s"]}
                            if "server_decisions_per_s" in r
                            else {}
                        ),
                        **({"skipped": r["skipped"]} if "skipped" in r else {}),
                    )
                )
    report["rows"] = rows
    report["load_average_1_5_15"] = {"before": load_before, "after": os.getloadavg()}
    report["cpus"] = os.cpu_count()
    return report


def _run_hf(
    cfg, vocab, models, batches, step, max_row_s, min_time, server, report
) -> dict[str, Any]:
    """Each HF model in turn (built, timed, released), matmul rates of its device in ``report``."""
    from rl_service.app.bench import infer_hf

    out = {}
    for name in models:
        t = time.perf_counter()
        policy = infer_hf.build_policy(name, cfg, vocab)
        build_s = time.perf_counter() - t
        dev = str(policy.device)
        rates = report["matmul_flops_per_s_by_dtype"]
        if dev not in rates:
            rates[dev] = {
                "float32": matmul_rate(torch.float32, device=dev),
                "bfloat16": matmul_rate(torch.bfloat16, device=dev),
            }
        res = infer_hf.bench_model(
            policy,
            rates[dev],
            INSTRUCTION,
            batches,
            step,
            min_time,
            max_row_s,
            server,
        )
        out[name] = {"build_s": build_s, **res}
        del policy
        gc.collect()  # the 2b-shape model's 4 GB before the next one
    return out

"""``navrl bench infer`` with the Hugging Face backend: its JSON, and the FLOP count.

The tiny Qwen3-VL (tests' model): text width d = 32, MLP I = 64, 2 layers, H = 4 query and
K = 2 KV heads of h = 8; vision width 16, MLP 32, 2 blocks, patch 2, temporal patch 2, merge
2, output 32, one deepstack layer; 32 px frames.
"""

from __future__ import annotations

import json

import pytest
import torch

pytest.importorskip("transformers")

from rl_service.app.bench import infer, infer_hf  # noqa: E402
from rl_service.app.cli.main import build_parser  # noqa: E402
from rl_service.config import load_config  # noqa: E402
from rl_service.policy.hf.tiny import tiny_qwen_vl, tiny_tokenizer  # noqa: E402
from rl_service.tokens.vocab import Vocabulary  # noqa: E402


def test_analytic_flops_of_the_tiny_config_by_hand():
    """A 10-token context, one new 32 px frame, 3 decision tokens, an LM head of 300 rows.

    Text, per token: 2 layers x (q 32*32 + k 32*16 + v 32*16 + o 32*32 + MLP 3*32*64 = 9216)
    multiply-adds = 18432 MACs = 36864 FLOPs.
      prefill: 10 * 36864 + attention 4 * 2 layers * 4 heads * 8 * 10 * 10 = 368640 + 25600
      decode (tokens 2 and 3, over 11 and 12 keys): 2 * 36864 + 256 * (11 + 12) = 79616
      LM head: 3 tokens * 2 * 32 * 300 = 57600
    Vision, P = (32 / 2)^2 = 256 patches:
      patch projection 2 * 256 * (3 * 2 * 2 * 2) * 16 = 196608
      per block 2 * 256 * (4 * 16^2 + 2 * 16 * 32) + attention 4 * 256^2 * 16
        = 1048576 + 4194304, two blocks = 10485760
      merger + 1 deepstack merger: 2 * 2 * (256 / 4) * ((4 * 16)^2 + 4 * 16 * 32) = 1572864
    """
    config = tiny_qwen_vl(tiny_tokenizer()).config
    f = infer_hf.hf_flops_per_decision(config, 10, 32, new_frames=1, out_tokens=3, lm_rows=300)
    assert f["prefill"] == 368640 + 25600
    assert f["decode"] == 79616
    assert f["lm_head"] == 57600
    assert f["vision"] == 196608 + 10485760 + 1572864
    assert f["total"] == 394240 + 79616 + 57600 + 12255232


@pytest.fixture(scope="module")
def report() -> dict:
    cfg = load_config(None, ["policy.preset=tiny", "policy.hf.dtype=float32"])
    return infer.run(
        cfg, batches=(1,), hf_models=("tiny",), hf_batches=(1, 2), min_time=0.05, max_row_s=60
    )


def test_bench_infer_hf_tiny_json(report):
    json.dumps(report)  # plain JSON
    hf = report["hf"]["tiny"]
    assert hf["device"] == "cpu" and hf["dtype"] == "float32"
    assert hf["params"] > hf["params_vision"] > 0
    assert hf["context_tokens"] > hf["visual_tokens_per_frame"] == 64
    assert hf["flops_per_decision"] > 0
    # The counter and the config-derived count agree (the rotary tables' tiny products apart).
    assert hf["flops_counted_vs_analytic"] == pytest.approx(1.0, abs=1e-3)
    rates = report["matmul_flops_per_s_by_dtype"]["cpu"]
    assert rates["float32"] > 0 and rates["bfloat16"] > 0
    for b in ("1", "2"):
        row = hf["batches"][b]
        assert row["decisions_per_s"] > 0 and row["timed_calls"] >= 1 and row["cpu_share"] > 0
        assert set(row["ms_last_call_by_phase"]) == {"vision", "context", "decode"}
        assert all(v > 0 for v in row["ms_last_call_by_phase"].values())
        assert 0 < row["fraction_of_matmul"] <= 1
        assert row["achieved_flops_per_s"] == pytest.approx(
            row["decisions_per_s"] * hf["flops_per_decision"]
        )
    rows = {(r["backend"], r["model"], r["batch"]) for r in report["rows"]}
    assert rows == {("navvlm", "tiny", 1), ("hf", "tiny", 1), ("hf", "tiny", 2)}
    for r in report["rows"]:
        assert r["decisions_per_s"] > 0 and r["flops_per_decision"] > 0
        assert 0 < r["fraction_of_matmul"] <= 1
    assert len(report["load_average_1_5_15"]["before"]) == 3


@pytest.fixture(scope="module")
def tiny_policy():
    cfg = load_config(None, ["policy.hf.dtype=float32"])
    return infer_hf.build_policy("tiny", cfg, Vocabulary.from_config(cfg.tokens))


def test_a_batch_predicted_too_slow_is_skipped(tiny_policy):
    rates = {"float32": 1e12}
    out = infer_hf.bench_model(tiny_policy, rates, "go", (1, 4), min_time=0.0, max_row_s=1e-9)
    assert out["batches"]["1"]["decisions_per_s"] > 0
    assert out["batches"]["4"]["skipped"].startswith("predicted")


def test_server_path_times_the_inference_service(tiny_policy):
    rates = {"float32": 1e12}
    out = infer_hf.bench_model(tiny_policy, rates, "go", (1, 3), min_time=0.0, server=True)
    for b in ("1", "3"):
        assert out["batches"][b]["server_decisions_per_s"] > 0
        assert out["batches"][b]["server_timed_calls"] >= 1
        assert out["batches"][b]["server_cpu_share"] > 0


def test_cli_bench_infer_options():
    parser = build_parser()
    args = parser.parse_args(["bench", "infer", "--hf", "tiny", "--hf", "2b-shape"])
    assert args.hf == ["tiny", "2b-shape"] and args.max_row_s == 120.0 and not args.server_path
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "infer", "--hf", "7b"])
    with pytest.raises(ValueError, match="policy.hf.path"):
        infer_hf.build_policy("config", load_config(None, []), None)


@pytest.mark.slow
def test_qwen3_vl_2b_shape_sizes():
    """~2.1 B parameters (tied embeddings), built in bf16 in well under a minute."""
    from rl_service.policy.hf.tiny import qwen3_vl_2b_shape

    model = qwen3_vl_2b_shape(tiny_tokenizer())
    n = sum(p.numel() for p in model.parameters())
    assert 2.0e9 < n < 2.3e9
    assert model.lm_head.weight is model.get_input_embeddings().weight
    assert model.lm_head.weight.dtype == torch.bfloat16
    assert torch.isfinite(model.lm_head.weight[:8]).all()

"""The GPU path, for the day a device is lent: marked ``gpu``, skipped without CUDA.

Run with ``pytest -m gpu tests/test_gpu.py`` on a machine with an NVIDIA GPU (two for the
NCCL test). What each checks:

- the Hugging Face backend in bf16 on CUDA: constrained sampling gives in-range tokens with
  finite log-probs, and the learner's teacher-forced log-probs of the same batch equal the
  behaviour log-probs (the importance ratio is 1 for an unchanged policy);
- the inference server (:class:`inference_server.service.InferenceService`) serving a
  request from a policy on CUDA;
- data-parallel equality over NCCL: ``tests/ddp_ranks.py`` on two ranks (one GPU each; the
  collectives run on the GPUs) against one rank: the ranks bit-identical, the summed
  gradients those of one rank within the summation-order bound of ``tests/test_ddp.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]

KEY = b"k" * 32


def _hf_policy(dtype: str = "bfloat16"):
    pytest.importorskip("transformers")
    from rl_service.config import HistoryConfig
    from rl_service.policy.hf.backend import HFPolicy
    from rl_service.policy.hf.tiny import tiny_qwen_vl, tiny_tokenizer
    from rl_service.tokens.vocab import Vocabulary

    vocab = Vocabulary(grid_rows=4, grid_cols=4, codebook_size=16, levels=3, num_timestamps=8)
    history = HistoryConfig(f_max=1.0, tau_s=8.0, tau_p=2.0, max_frames=5, visual_token_budget=512)
    tok = tiny_tokenizer()
    policy = HFPolicy(tiny_qwen_vl(tok, seed=0), tok, vocab, history, image_size=32)
    policy.to("cuda", dtype)
    policy.model.eval()
    return policy


def test_hf_bf16_on_cuda_samples_in_range_with_ratio_one():
    from rl_service.policy.backend import EpisodeInput

    policy = _hf_policy("bfloat16")
    assert policy.device.type == "cuda"
    gen = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8, generator=gen)
    with torch.no_grad():
        feats = policy.encode_frames(frames)
        batch = [EpisodeInput("go to the red chair", feats, 3), EpisodeInput("stop", feats[:1])]
        ctx = policy.context(batch)
        tokens, behaviour = policy.sample(ctx, n_tokens=5, generator=None)
        again = policy.logprobs(policy.context(batch), tokens)
    assert tokens.shape == behaviour.shape == (2, 5)
    assert torch.isfinite(behaviour).all() and (behaviour <= 0).all()
    for p, fam in enumerate(("apos", "opos", "act_L0", "act_L1", "act_L2")):
        first, count = policy.vocab.offsets[fam]
        assert ((tokens[:, p] >= first) & (tokens[:, p] < first + count)).all(), fam
    # The same batch through the same kernels: bf16 logits round to 8 significant bits, so
    # the two paths may differ by the rounding of one log-softmax (|logit| <~ 30 here:
    # 30 * 2^-8 ~ 0.12 nats at worst); in practice they are equal. Ratio within that bound.
    assert torch.allclose(again.float().cpu(), behaviour.float().cpu(), atol=0.12)


def test_inference_service_serves_a_cuda_policy():
    from inference_server.service import InferenceService
    from rl_service.net.messages import InferenceReply, InferenceRequest, decode, encode

    policy = _hf_policy("bfloat16")
    service = InferenceService(policy, KEY, seed=3, temperature=1.0)
    rng = np.random.default_rng(0)
    req = InferenceRequest(
        request_id="r0",
        worker_id="w0",
        episode_ids=("a", "b"),
        step_index=np.asarray([0, 0], np.int32),
        frames=rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8),
        instructions=("go to the chair", "follow the person"),
        prefix_len=3,
        sample=True,
        finished_episodes=(),
    )
    reply = decode(service.handle([encode(req)])[0], InferenceReply)
    assert not reply.error, reply.error
    assert np.isfinite(np.asarray(reply.logprobs)).all()
    assert np.asarray(reply.tokens).shape[0] == 2


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="NCCL equality needs two GPUs")
def test_two_nccl_ranks_update_equals_one_rank(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    from safetensors.torch import load_file

    from learner.distributed import Ranks, pack_results
    from rl_service.tokens.rvq import RVQTokenizer
    from tests.ddp_ranks import config, run, sampled_rollouts, synthetic_dataset, tiny_policy

    cfg = config()
    policy = tiny_policy(cfg, "navvlm")
    a, b = sampled_rollouts(policy, (0, 1, 2)), sampled_rollouts(policy, (3, 4, 5), first=1)
    (tmp_path / "rollouts_a.bin").write_bytes(pack_results(a))
    (tmp_path / "rollouts_b.bin").write_bytes(pack_results(b))
    z = synthetic_dataset(cfg).z.astype(np.float64)
    tok = RVQTokenizer.fit(z, codebook_size=16, iters=3, refine_rounds=0)
    tok.save(tmp_path / "tokenizer.safetensors")
    env = {**os.environ, "NAVRL_TEST_DIST_BACKEND": "nccl"}
    cmd = [sys.executable, "-m", "tests.ddp_ranks", str(tmp_path), "--nproc", "2"]
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run(Ranks(), tmp_path, "navvlm")  # one rank
    for phase in ("a", "b", "sft"):
        one = load_file(str(tmp_path / f"{phase}1_rank0.safetensors"))
        r0 = load_file(str(tmp_path / f"{phase}2_rank0.safetensors"))
        r1 = load_file(str(tmp_path / f"{phase}2_rank1.safetensors"))
        for k in one:
            assert torch.equal(r0[k], r1[k]), (phase, k)  # one all-reduce, one step
        for k in (k for k in one if k.startswith("grad/")):  # test_ddp.py's GRAD_RTOL bound
            scale = float(one[k].abs().max())
            torch.testing.assert_close(r0[k], one[k], rtol=0.0, atol=1e-4 * scale)

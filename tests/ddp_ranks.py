"""The rank program of tests/test_ddp.py: GRPO updates, a resume and an SFT step on N ranks.

    python -m tests.ddp_ranks DIR --nproc N

:func:`run` is the same sequence for one rank (the test calls it in its own process) and for
N ranks (this module as a program: rank 0 starts the others through
:func:`learner.distributed.launch`). From ``DIR/rollouts_a.bin`` and ``DIR/rollouts_b.bin``
(:func:`learner.distributed.pack_results`) and ``DIR/tokenizer.safetensors``, each rank writes
``DIR/<phase>_rank<r>.safetensors`` (parameters and gradients) after each phase, and rank 0
``DIR/<phase>_stats.json``:

1. ``a``: one GRPO update of the tiny policy on rollouts A.
2. ``b``: a trainer resumed from the checkpoint of phase a (policy, optimiser moments, RNG
   state, as ``navrl learner`` resumes) runs one placebo update on rollouts B.
3. ``sft``: one SFT step on a small synthetic expert dataset (:func:`synthetic_dataset`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

SETS = [
    "policy.preset=tiny",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "learner.grpo.decisions_per_episode=4",  # the episodes are longer: decisions are sampled
    "learner.grpo.lr=0.001",  # a step that moves the parameters well above float noise
    "learner.grpo.max_grad_norm=1000000",  # unclipped: the gradients compare as computed
    "learner.sft.batch_size=6",
    "learner.sft.max_steps=1",
    "learner.sft.lr=0.05",
    "learner.distributed.timeout_s=60",
    "learner.distributed.wait_timeout_s=120",
]


def config():
    """The tests' config (:data:`SETS`)."""
    from rl_service.config import load_config

    return load_config(None, SETS)


def tiny_policy(cfg):
    """The tiny built-in policy, the same on every rank (seed 0)."""
    from rl_service.policy import NavVLM, TorchPolicy
    from rl_service.tokens import Vocabulary

    vocab = Vocabulary.from_config(cfg.tokens)
    torch.manual_seed(0)
    model = NavVLM.from_preset("tiny", vocab.size).eval()
    return TorchPolicy(model, vocab, cfg.history)


def synthetic_dataset(cfg, episodes: int = 4, steps: int = 4):
    """An expert dataset of random frames and chunks (``episodes`` x ``steps`` samples)."""
    from learner.data import ExpertDataset

    rng = np.random.default_rng(0)
    n = episodes * steps
    h, w = cfg.sim.image_height, cfg.sim.image_width
    stop = np.zeros(n, np.uint8)
    stop[steps - 1 :: steps] = 1  # an expert episode stops on its last sample
    return ExpertDataset(
        frames=rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
        z=rng.normal(0, 0.05, (n, cfg.rvq.horizon, 3)).astype(np.float32),
        apos=rng.integers(0, 8, n).astype(np.int32),
        opos=rng.integers(0, 8, n).astype(np.int32),
        stop=stop,
        keep=np.ones(n, np.uint8),
        episode_id=np.repeat(np.arange(episodes), steps).astype(np.int32),
        step=np.tile(np.arange(steps), episodes).astype(np.int32),
        episodes=[
            {"task": "vln", "instruction": f"go to door {e}", "seed": e, "actor": "oracle"}
            for e in range(episodes)
        ],
        task_of_sample=np.array(["vln"] * n),
    )


def _save(out: Path, phase: str, rank: int, policy) -> None:
    from safetensors.torch import save_file

    tensors = {}
    for name, p in policy.model.named_parameters():
        tensors[f"param/{name}"] = p.detach().clone().contiguous()
        if p.grad is not None:
            tensors[f"grad/{name}"] = p.grad.detach().clone().contiguous()
    save_file(tensors, str(out / f"{phase}_rank{rank}.safetensors"))


def run(ranks, out: Path) -> None:
    """The three phases (module docstring) on ``ranks`` (one rank: ``Ranks()``)."""
    from learner.distributed import unpack_results
    from learner.runstate import load_state, save_checkpoint
    from learner.sft import train_sft
    from learner.trainer import GRPOTrainer
    from rl_service.policy import load_policy
    from rl_service.rvq import RVQTokenizer

    cfg = config()
    g = cfg.learner.grpo
    run_dir = out / f"run{ranks.world}"
    trainer = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), g, seed=3, ranks=ranks)
    for phase in ("a", "b"):
        if phase == "b":  # resume from phase a's checkpoint, as navrl learner does
            state = load_state(run_dir)
            policy = load_policy(state["policy_path"])
            placebo = dataclasses.replace(g, placebo=True)  # the permutations draw the RNG too
            trainer = GRPOTrainer(policy, tiny_policy(cfg), placebo, seed=99, ranks=ranks)
            load_state(run_dir, trainer)
            trainer.rng.bit_generator.state = state["trainer_rng"]
        if ranks.leader:
            results, _ = unpack_results((out / f"rollouts_{phase}.bin").read_bytes())
            stats = trainer.update(results)
            ranks.stop()
            (out / f"{phase}_stats{ranks.world}.json").write_text(json.dumps(stats))
            if phase == "a":
                state = {"iteration": 1, "trainer_rng": trainer.rng.bit_generator.state}
                save_checkpoint(run_dir, trainer, state)
        else:
            assert trainer.follow() == 1
        _save(out, f"{phase}{ranks.world}", ranks.rank, trainer.policy)
        ranks.barrier()  # phase a's checkpoint is on disk before any rank resumes from it
    tok = RVQTokenizer.load(out / "tokenizer.safetensors")
    ds = synthetic_dataset(cfg)
    policy, result = train_sft(
        cfg, ds, tok, out / f"sft{ranks.world}.safetensors",
        weights=np.full(len(ds), 1 / len(ds)), progress=False, ranks=ranks,
    )  # fmt: skip
    _save(out, f"sft{ranks.world}", ranks.rank, policy)
    if ranks.leader:
        (out / f"sft_stats{ranks.world}.json").write_text(json.dumps({"loss": result.final_loss}))


def main(argv: list[str]) -> int:
    """Run :func:`run` on ``--nproc`` ranks (this process is rank 0, or a rank it started)."""
    from learner.distributed import launch

    p = argparse.ArgumentParser(prog="python -m tests.ddp_ranks")
    p.add_argument("out", type=Path)
    p.add_argument("--nproc", type=int, default=2)
    p.add_argument("--die", action="store_true", help="rank 1 exits with status 3 at once")
    args = p.parse_args(argv)
    dcfg = config().learner.distributed
    with launch(args.nproc, argv, dcfg, "test", module="tests.ddp_ranks") as ranks:
        if args.die and ranks.rank == 1:
            sys.exit(3)
        run(ranks, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The rank program of tests/test_ddp.py: GRPO updates, a resume, a skip, an SFT step on N ranks.

    python -m tests.ddp_ranks DIR --nproc N [--backend navvlm|hf]

:func:`run` is the same sequence for one rank (the test calls it in its own process) and for
N ranks (this module as a program: rank 0 starts the others through
:func:`learner.distributed.launch`). From ``DIR/rollouts_{a,b}<hf>.bin``
(:func:`learner.distributed.pack_results`; ``<hf>`` is ``_hf`` for the Hugging Face backend)
and ``DIR/tokenizer.safetensors``, each rank writes ``DIR/<phase><N><hf>_rank<r>.safetensors``
(parameters and gradients) after each phase, and rank 0 ``DIR/<phase>_stats<N><hf>.json``:

1. ``a``: one GRPO update of the tiny policy on rollouts A.
2. ``b``: a trainer resumed from the checkpoint of phase a (policy, optimiser moments, RNG
   state, as ``navrl learner`` resumes) runs one placebo update on rollouts B.
3. ``skip``: an update whose loss is infinite in rank 1's group only is skipped by all.
4. ``sft``: one SFT step on a small synthetic expert dataset (:func:`synthetic_dataset`).

With ``--bench K`` it times K GRPO updates instead (:func:`bench`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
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

    # gloo unless a test asks for NCCL (tests/test_gpu.py): a CUDA machine's "auto" would
    # otherwise put the CPU tests' ranks on NCCL, two of them on one GPU
    backend = os.environ.get("NAVRL_TEST_DIST_BACKEND", "gloo")
    return load_config(None, [*SETS, f"learner.distributed.backend={backend}"])


def tiny_policy(cfg, backend: str = "navvlm"):
    """The tiny policy of ``backend`` (built-in, or a tiny random Qwen3-VL), seed 0."""
    from rl_service.policy import NavVLM, TorchPolicy
    from rl_service.tokens.vocab import Vocabulary

    vocab = Vocabulary.from_config(cfg.tokens)
    if backend == "hf":
        from rl_service.policy.hf.backend import HFPolicy
        from rl_service.policy.hf.tiny import tiny_qwen_vl, tiny_tokenizer

        tok = tiny_tokenizer()
        return HFPolicy(tiny_qwen_vl(tok, seed=0), tok, vocab, cfg.history, image_size=32)
    torch.manual_seed(0)
    model = NavVLM.from_preset("tiny", vocab.size).eval()
    return TorchPolicy(model, vocab, cfg.history)


def synthetic_dataset(cfg, episodes: int = 4, steps: int = 4):
    """An expert dataset of random frames and chunks (``episodes`` x ``steps`` samples)."""
    from learner.sft.data import ExpertDataset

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


def sampled_rollouts(policy, seeds, g: int = 2, t: int = 6, first: int = 0) -> list:
    """Episodes of :func:`tests.rollouts.rollouts`, rewards spread and one stuck decision each.

    Member ``k`` is stuck at decision ``k + 1`` (the stratified subset draws around it),
    its reward is ``(k + 1) x (seed % 3 + 1)`` and it succeeds when ``k`` > 0.
    """
    from tests.rollouts import rollouts

    out = []
    for r in rollouts(policy, 1.0, seeds, g, t, first):
        k = r.group_index
        events = np.zeros(t, np.uint8)
        events[k + 1] = 2
        reward = float((k + 1) * (r.seed % 3 + 1))
        out.append(dataclasses.replace(r, events=events, reward=reward, success=bool(k)))
    return out


def _poisoned(r):
    """``r`` with a behaviour log-prob of -1e30 (finite, so it passes the message checks;
    its importance ratio is inf, and so is the loss of a group with a negative advantage)."""
    lp = r.logprobs.copy()
    lp[:, 0] = -1e30
    return dataclasses.replace(r, logprobs=lp)


def _save(out: Path, phase: str, rank: int, policy) -> None:
    from safetensors.torch import save_file

    tensors = {}
    for name, p in policy.model.named_parameters():
        tensors[f"param/{name}"] = p.detach().clone().contiguous()
        if p.grad is not None:
            tensors[f"grad/{name}"] = p.grad.detach().clone().contiguous()
    save_file(tensors, str(out / f"{phase}_rank{rank}.safetensors"))


def run(ranks, out: Path, backend: str = "navvlm") -> None:
    """The three phases (module docstring) on ``ranks`` (one rank: ``Ranks()``).

    Files are named ``<phase><world><tag>`` (``tag`` ``_hf`` for the Hugging Face backend).
    """
    from learner.distributed import unpack_results
    from learner.grpo.runstate import load_state, save_checkpoint
    from learner.grpo.trainer import GRPOTrainer
    from learner.sft.train import train_sft
    from rl_service.policy import load_any
    from rl_service.tokens.rvq import RVQTokenizer

    cfg = config()
    g = cfg.learner.grpo
    hf = "_hf" if backend == "hf" else ""
    tag = f"{ranks.world}{hf}"
    run_dir = out / f"run{tag}"
    pol = lambda: tiny_policy(cfg, backend)  # noqa: E731
    trainer = GRPOTrainer(pol(), pol(), g, seed=3, ranks=ranks)
    for phase in ("a", "b"):
        if phase == "b":  # resume from phase a's checkpoint, as navrl learner does
            state = load_state(run_dir)
            policy = load_any(state["policy_path"])
            placebo = dataclasses.replace(g, placebo=True)  # the permutations draw the RNG too
            trainer = GRPOTrainer(policy, pol(), placebo, seed=99, ranks=ranks)
            load_state(run_dir, trainer)
            trainer.rng.bit_generator.state = state["trainer_rng"]
        if ranks.leader:
            results, _ = unpack_results((out / f"rollouts_{phase}{hf}.bin").read_bytes())
            stats = trainer.update(results)
            ranks.stop()
            (out / f"{phase}_stats{tag}.json").write_text(json.dumps(stats))
            if phase == "a":
                state = {"iteration": 1, "trainer_rng": trainer.rng.bit_generator.state}
                save_checkpoint(run_dir, trainer, state)
        else:
            assert trainer.follow() == 1
        _save(out, f"{phase}{tag}", ranks.rank, trainer.policy)
        ranks.barrier()  # phase a's checkpoint is on disk before any rank resumes from it
    # an infinite loss in rank 1's group alone (group j1): every rank skips the step
    if ranks.leader:
        results, _ = unpack_results((out / f"rollouts_a{hf}.bin").read_bytes())
        bad = [_poisoned(r) if r.job_id == "j1" else r for r in results]
        stats = trainer.update(bad)
        ranks.stop()
        (out / f"skip_stats{tag}.json").write_text(json.dumps(stats))
    else:
        assert trainer.follow() == 1
    _save(out, f"skip{tag}", ranks.rank, trainer.policy)
    tok = RVQTokenizer.load(out / "tokenizer.safetensors")
    ds = synthetic_dataset(cfg)
    policy, result = train_sft(
        cfg, ds, tok, out / f"sft{tag}.safetensors", init=pol() if backend == "hf" else None,
        weights=np.full(len(ds), 1 / len(ds)), progress=False, ranks=ranks,
    )  # fmt: skip
    _save(out, f"sft{tag}", ranks.rank, policy)
    if ranks.leader:
        (out / f"sft_stats{tag}.json").write_text(json.dumps({"loss": result.final_loss}))


def bench(ranks, out: Path, repeats: int) -> None:
    """Wall time of ``repeats`` GRPO updates of the tiny policy on 8 groups of 4 episodes.

    Rank 0 times :meth:`GRPOTrainer.update` (the hand-off of the rollouts included) and
    writes ``DIR/bench<N>.json``; the rollouts are sampled in rank 0 (seeded).
    """
    import time

    from learner.grpo.trainer import GRPOTrainer

    cfg = config()
    g = dataclasses.replace(cfg.learner.grpo, decisions_per_episode=8)
    trainer = GRPOTrainer(tiny_policy(cfg), tiny_policy(cfg), g, seed=0, ranks=ranks)
    if not ranks.leader:
        trainer.follow()
        return
    results = sampled_rollouts(tiny_policy(cfg), range(8), g=4, t=12)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        trainer.update(results)
        times.append(time.perf_counter() - t0)
    ranks.stop()
    record = {
        "ranks": ranks.world,
        "threads_per_rank": torch.get_num_threads(),
        "groups": 8,
        "episodes": len(results),
        "decisions_per_episode": 8,
        "update_s": times,
        "median_s": float(np.median(times)),
    }
    (out / f"bench{ranks.world}.json").write_text(json.dumps(record))
    print(json.dumps(record))


def main(argv: list[str]) -> int:
    """Run :func:`run` on ``--nproc`` ranks (this process is rank 0, or a rank it started)."""
    from learner.distributed import launch
    from rl_service.runtime.child import FunctionSpec

    p = argparse.ArgumentParser(prog="python -m tests.ddp_ranks")
    p.add_argument("out", type=Path)
    p.add_argument("--nproc", type=int, default=2)
    p.add_argument("--backend", choices=["navvlm", "hf"], default="navvlm")
    p.add_argument("--die", action="store_true", help="rank 1 exits with status 3 at once")
    p.add_argument(
        "--stranger", action="store_true", help="rank 1 joins without the launch's secret"
    )
    p.add_argument("--bench", type=int, default=0, help="time this many updates instead")
    args = p.parse_args(argv)
    dcfg = config().learner.distributed
    spec = FunctionSpec("tests.ddp_ranks.main", {"argv": list(argv)})  # what ranks 1..N-1 run
    if args.stranger and os.environ.get("NAVRL_RANK") == "1":  # as another user's process
        os.environ["NAVRL_RANK_SECRET"] = os.urandom(32).hex()
    with launch(args.nproc, spec, dcfg, "test") as ranks:
        if args.die and ranks.rank == 1:
            sys.exit(3)
        if args.bench:
            bench(ranks, args.out, args.bench)
        else:
            run(ranks, args.out, args.backend)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The rank programs of tests/test_offpolicy.py, and the stale rollouts and config they share.

``python -m tests.offpolicy_ranks DIR --nproc N``: one decoupled GRPO update on stale
rollouts over N ranks (gloo); rank 0 writes its statistics (``stats<N>.json``) and the
summed gradient (``grad<N>.npy``) to DIR. The test runs :func:`rank_run` on one rank in its
own process and compares.

``python -m tests.offpolicy_ranks DIR --nproc N --train K``: K updates at ``max_staleness``
1 with ``off_policy: decoupled`` (:func:`rank_train`), each on rollouts the weights one
version older sampled, as the asynchronous loop trains them; every rank writes the sha256
of its parameters after each update (``digests_rank<r>.json``), rank 0 the statistics
(``train_stats.json``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from tests.rollouts import rollouts, tiny_policy

__all__ = ["config", "main", "rank_run", "rank_train", "rollouts", "stale", "tiny_policy"]


def config():
    """The default config, 3 decisions kept per episode (the rollouts' length)."""
    from rl_service.config import load_config

    return load_config(None, ["learner.grpo.decisions_per_episode=3"])


def stale(results, shift: float = math.log(3.0)):
    """The same episodes as if a policy 3x less likely on the first token had sampled them."""
    out = []
    for r in results:
        lp = r.logprobs.copy()
        lp[:, 0] -= shift  # pi_prox / pi_behaviour = 3 on column 0 (above the cap 2)
        out.append(dataclasses.replace(r, logprobs=lp))
    return out


def rank_run(ranks, out: Path) -> None:
    """One decoupled update on stale rollouts; rank 0 writes its statistics and gradient."""
    from learner.grpo.trainer import GRPOTrainer

    cfg = config()
    g = dataclasses.replace(cfg.learner.grpo, lr=1e-3, max_grad_norm=1e6)
    trainer = GRPOTrainer(
        tiny_policy(cfg), tiny_policy(cfg), g, seed=3, ranks=ranks, max_staleness=2
    )
    if ranks.leader:
        stats = trainer.update(stale(rollouts(tiny_policy(cfg), seeds=(0, 1, 2))))
        ranks.stop()
        (out / f"stats{ranks.world}.json").write_text(json.dumps(stats))
        params = trainer.policy.model.parameters()
        flat = torch.cat([p.grad.reshape(-1) for p in params])  # summed over the ranks
        np.save(out / f"grad{ranks.world}.npy", flat.numpy())
    else:
        assert trainer.follow() == 1


def digest(policy) -> str:
    """sha256 of every parameter's bytes, in order: equal digests are bit-identical weights."""
    h = hashlib.sha256()
    for p in policy.model.parameters():
        h.update(p.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def rank_train(ranks, out: Path, steps: int) -> None:
    """``steps`` decoupled updates at eta = 1, each on rollouts of the previous version.

    Rank 0 samples each batch from a copy of the weights one update old (version v - 1,
    stamped on its decisions; the first from the start's weights), so the proximal policy
    (the weights before the update) and the behaviour policy differ from the second update
    on. Every rank records its parameters' digest at the start and after each update.
    """
    from learner.grpo.trainer import GRPOTrainer

    cfg = config()
    g = dataclasses.replace(cfg.learner.grpo, lr=1e-3, off_policy="decoupled")
    trainer = GRPOTrainer(
        tiny_policy(cfg), tiny_policy(cfg), g, seed=3, ranks=ranks, max_staleness=1
    )
    digests, stats = [digest(trainer.policy)], []
    behaviour = copy.deepcopy(trainer.policy)  # version 0
    for step in range(steps):
        if ranks.leader:
            batch = rollouts(behaviour, seeds=(3 * step, 3 * step + 1, 3 * step + 2), first=step)
            behaviour = copy.deepcopy(trainer.policy)  # the next batch's: this version
            behaviour.policy_version = step
            stats.append(trainer.update(batch))
            ranks.stop()
        else:
            assert trainer.follow() == 1
        digests.append(digest(trainer.policy))
    (out / f"digests_rank{ranks.rank}.json").write_text(json.dumps(digests))
    if ranks.leader:
        (out / "train_stats.json").write_text(json.dumps(stats))


def main(argv: list[str]) -> int:
    """The rank program: :func:`rank_run` on ``--nproc`` ranks (over gloo)."""
    from learner.distributed import launch
    from rl_service.runtime.child import FunctionSpec

    p = argparse.ArgumentParser(prog="python -m tests.offpolicy_ranks")
    p.add_argument("out", type=Path)
    p.add_argument("--nproc", type=int, default=2)
    p.add_argument("--train", type=int, default=0, help="K updates at eta = 1 instead")
    args = p.parse_args(argv)
    dcfg = dataclasses.replace(config().learner.distributed, timeout_s=60, wait_timeout_s=120)
    spec = FunctionSpec("tests.offpolicy_ranks.main", {"argv": list(argv)})  # ranks 1..N-1 run it
    with launch(args.nproc, spec, dcfg, "test") as ranks:
        if args.train:
            rank_train(ranks, args.out, args.train)
        else:
            rank_run(ranks, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

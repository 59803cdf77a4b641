"""The learner's full garbage collections (:func:`learner.grpo.process.collect_garbage`)."""

import gc

import pytest
import torch

from learner.grpo.process import collect_garbage
from learner.grpo.runstate import save_checkpoint
from learner.grpo.trainer import GRPOTrainer
from rl_service.config import load_config
from tests.rollouts import tiny_policy


def test_collect_garbage_runs_a_full_collection_at_every_nth_iteration():
    full = []

    def seen(phase, info):
        if phase == "stop" and info["generation"] == 2:
            full.append(it)

    gc.callbacks.append(seen)
    try:
        ran = []
        for it in range(1, 8):
            if collect_garbage(it, every=3):
                ran.append(it)
    finally:
        gc.callbacks.remove(seen)
    assert ran == [3, 6]
    assert set(ran) <= set(full)  # gc's own full collections may come on top
    assert not collect_garbage(5, every=0)  # 0: never


@pytest.mark.slow  # full collections of a test process: 40 s on the loaded 2-core machine
def test_checkpoints_reference_cycles_do_not_pile_up(tmp_path):
    """With the automatic collector off (as between CPython's rare full collections), the
    cycles of 5 checkpoints stay, unless collect_garbage clears them every 2 iterations:
    then only those of iteration 5 are left."""
    cfg = load_config(None, ["policy.preset=tiny"])
    trainer = GRPOTrainer(tiny_policy(cfg), None, cfg.learner.grpo)
    for p in trainer.opt.param_groups[0]["params"]:  # optimiser moments to save too
        p.grad = torch.full_like(p, 0.01)
    trainer.opt.step()
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        save_checkpoint(tmp_path, trainer, {"iteration": 0})
        one = gc.collect()  # the cyclic garbage of one checkpoint
        assert one > 0  # the premise (safetensors' ctypes casts): else this test says nothing
        for it in range(1, 6):
            save_checkpoint(tmp_path, trainer, {"iteration": it})
            collect_garbage(it, every=2)
        left = gc.collect()
    finally:
        if was:
            gc.enable()
    assert left <= one + one // 2  # iteration 5's; without the collections: 5 x one

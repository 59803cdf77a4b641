"""The Hugging Face backend in the fleet: the server's batching and frame cache, checkpoints, e2e.

A tiny random Qwen3-VL (fp32, CPU; 32 px frames, an 8 x 8 grid of merged visual tokens) with
navrl's vocabulary of a 16-code tokenizer. The first test is the importance-ratio check the
GRPO update rests on, through the real :class:`InferenceService` (admission, batching across
requests, the per-episode frame cache of ``encode_frames`` outputs, weight publication): the
learner's teacher-forced log-probs of the served tokens equal the served ones. The last test
runs one GRPO iteration over real processes (router, inference server, two simulator workers,
learner) with LoRA on.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("peft")

from inference_server.service import InferenceService  # noqa: E402
from learner.grpo.trainer import GRPOTrainer  # noqa: E402
from rl_service.app.fleet.programs import infer_server_argv, learner_argv, sim_worker_argv
from rl_service.config import load_config  # noqa: E402
from rl_service.net.messages import (  # noqa: E402
    InferenceReply,
    InferenceRequest,
    decode,
    encode,
)
from rl_service.net.weights import split_weights  # noqa: E402
from rl_service.policy import (  # noqa: E402
    checkpoint_kind,
    load_any,
    prepare_for_rl,
    publishable,
    rl_reference,
    save_any,
)
from rl_service.policy.hf.backend import HFPolicy  # noqa: E402
from rl_service.policy.hf.checkpoint import add_lora, write_tiny_base  # noqa: E402
from rl_service.policy.hf.tiny import tiny_qwen_vl, tiny_tokenizer  # noqa: E402
from rl_service.policy.meta import CheckpointError, checkpoint_digest  # noqa: E402
from rl_service.tokens.vocab import Vocabulary  # noqa: E402
from tests.fakes import LEARNER, learner_sets  # noqa: E402
from tests.fleet import KEY  # noqa: E402

SETS = [
    *learner_sets(),  # the learner's key pair: only it signs weights and jobs
    "policy.backend=hf",
    "policy.hf.path=unused",  # set per test where a process reads it
    "policy.hf.device=cpu",
    "policy.hf.dtype=float32",
    "policy.hf.image_size=32",
    "policy.hf.lora_rank=4",
    "policy.hf.lora_alpha=8.0",
    "rvq.codebook_size=16",
    "tokens.codebook_size=16",
    "history.tau_p=2.0",  # strides 1, 2, 4, 7: every history frame is pooled differently
    "history.max_frames=4",
    "sim.image_width=32",
    "sim.image_height=32",
    "sim.max_steps=6",
    "rewards.vln.t0=6",
    "learner.grpo.group_size=2",
    "learner.grpo.batch_seeds=2",
    "learner.grpo.decisions_per_episode=6",  # = sim.max_steps: all kept, weights 1
    "learner.grpo.lr=1.0e-2",
    "inference.max_wait_ms=2",
    "learner.checkpoint_every=1",
]


def _cfg(**sets):
    return load_config(None, [*SETS, *(f"{k}={v}" for k, v in sets.items())])


def _tiny(cfg, seed: int = 0) -> HFPolicy:
    tok = tiny_tokenizer()
    return HFPolicy(
        tiny_qwen_vl(tok, seed=seed), tok, Vocabulary.from_config(cfg.tokens), cfg.history, 32
    )


def _perturb(policy: HFPolicy, seed: int, scale: float = 0.3) -> None:
    """Move every trainable tensor (the adapters), so a policy is not its base."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.model.parameters():
            if p.requires_grad:
                p.add_(scale * torch.randn(p.shape, generator=gen))


@pytest.fixture(scope="module")
def sft_ckpt(tmp_path_factory) -> Path:
    """An SFT checkpoint with trained (perturbed) LoRA adapters, saved with save_any."""
    cfg = _cfg()
    policy = _tiny(cfg)
    add_lora(policy, 4, 8.0)
    _perturb(policy, 1)
    return save_any(policy, tmp_path_factory.mktemp("hf") / "sft.safetensors")


def _request(rid, worker, episodes, steps, frames, instructions, prefix=3, sample=True):
    return InferenceRequest(
        request_id=rid,
        worker_id=worker,
        episode_ids=tuple(episodes),
        step_index=np.asarray(steps, np.int32),
        frames=frames,
        instructions=tuple(instructions),
        prefix_len=prefix,
        sample=sample,
        finished_episodes=(),
    )


@dataclasses.dataclass
class _Episode:
    """What a sim worker keeps of an episode: its frames and the served decisions."""

    instruction: str
    frames: list = dataclasses.field(default_factory=list)
    tokens: list = dataclasses.field(default_factory=list)
    logprobs: list = dataclasses.field(default_factory=list)


def test_importance_ratio_is_one_through_the_servers_batching_and_frame_cache(sft_ckpt):
    """Rollouts through InferenceService, re-scored by the learner's path: ratio 1 (fp32).

    Learner and server load the SFT checkpoint separately and prepare it for RL the same
    way (adapters merged, fresh ones added); the learner's adapters are then moved and
    published, so the server serves weights it only got over the publication path. Five
    episodes of two workers, started at different decisions, are served in requests whose
    composition changes every step (1-3 episodes, two prefix lengths, so a batch mixes
    history lengths, pooled grids and prefix groups). The learner re-encodes every frame
    from the rollout's frames (GRPOTrainer._inputs) and teacher-forces the served tokens.
    """
    cfg = _cfg()
    learner = prepare_for_rl(load_any(sft_ckpt, cfg), cfg)
    served = prepare_for_rl(load_any(sft_ckpt, cfg), cfg)
    assert learner.lora["reference_base"] and served.lora["reference_base"]
    _perturb(learner, 2, 0.5)
    service = InferenceService(served, LEARNER.verifier, seed=3, temperature=1.0)
    from safetensors.torch import save

    for chunk in split_weights(save(publishable(learner)), 1, LEARNER, run_id="r", epoch=0):
        service.offer_weights(chunk)
    assert service.apply_pending_weights() and served.policy_version == 1

    rng = np.random.default_rng(0)
    names = ["a", "b", "c", "d", "e"]
    worker = {"a": "w0", "b": "w0", "c": "w1", "d": "w1", "e": "w1"}
    start = {"a": 0, "b": 0, "c": 1, "d": 2, "e": 3}  # first step each episode is served
    prefix = {"a": 3, "b": 3, "c": 2, "d": 3, "e": 2}
    eps = {n: _Episode(f"go to the {n} chair") for n in names}
    for t in range(5):  # ages up to 4: strides 1, 2, 4, 7
        live = [n for n in names if start[n] <= t]
        # changing compositions: rotate, then cut into requests of one worker and prefix
        live = live[t % len(live) :] + live[: t % len(live)]
        groups: dict[tuple, list[str]] = {}
        for n in live:
            groups.setdefault((worker[n], prefix[n], len(groups) % 2 if t % 2 else 0), []).append(n)
        requests = []
        for k, ((w, p, _), members) in enumerate(groups.items()):
            frames = rng.integers(0, 256, (len(members), 32, 32, 3), dtype=np.uint8)
            steps = [t - start[n] for n in members]
            for n, f in zip(members, frames, strict=True):
                eps[n].frames.append(f)
            requests.append(
                _request(
                    f"{t}-{k}", w, members, steps, frames, [eps[n].instruction for n in members], p
                )
            )
        replies = [decode(r, InferenceReply) for r in service.handle([encode(q) for q in requests])]
        for q, rep in zip(requests, replies, strict=True):
            assert rep.ok, rep.error
            assert rep.policy_version == 1
            for b, n in enumerate(q.episode_ids):
                eps[n].tokens.append(rep.tokens[b])
                eps[n].logprobs.append(rep.logprobs[b])
    assert max(service.stats.batch_sizes) >= 3 and service.stats.batches == 5

    trainer = GRPOTrainer(learner, rl_reference(learner, sft_ckpt, cfg), cfg.learner.grpo)
    assert trainer.reference is None  # LoRA: the reference is the base, adapters disabled
    worst = 0.0
    for n in names:
        e = eps[n]
        width = 2 + prefix[n]
        rollout = dataclasses.make_dataclass("R", ["frames", "instruction"])(
            np.stack(e.frames), e.instruction
        )
        steps = np.arange(len(e.frames))
        tokens = torch.from_numpy(np.stack(e.tokens)[:, :width].astype(np.int64))
        old = torch.from_numpy(np.stack(e.logprobs)[:, :width])
        with torch.no_grad():
            ctx = learner.context(trainer._inputs(learner, rollout, steps, grad=False))
            new = learner.logprobs(ctx, tokens)
        assert (np.stack(e.tokens)[:, width:] == -1).all()
        worst = max(worst, float((new - old).abs().max()))
        ratio = torch.exp(new - old)
        assert torch.allclose(ratio, torch.ones_like(ratio), atol=2e-5), (n, ratio)
    assert worst < 2e-5
    # and the reference (adapters disabled) is another policy: the KL term is not trivially 0
    with torch.no_grad(), learner.reference() as ref:
        e = eps["a"]
        rollout = dataclasses.make_dataclass("R", ["frames", "instruction"])(
            np.stack(e.frames), e.instruction
        )
        steps = np.arange(len(e.frames))
        ref_lp = ref.logprobs(
            ref.context(trainer._inputs(ref, rollout, steps, grad=False)),
            torch.from_numpy(np.stack(e.tokens).astype(np.int64)),
        )
    assert (ref_lp - torch.from_numpy(np.stack(e.logprobs))).abs().max() > 1e-3


def test_isolation_checks_hold_for_the_hf_server(sft_ckpt):
    """Frames of another shape and weights of another layout are refused alone."""
    cfg = _cfg()
    served = prepare_for_rl(load_any(sft_ckpt, cfg), cfg)
    service = InferenceService(served, LEARNER.verifier)
    assert service.frame_shape == (32, 32, 3)  # policy.hf.image_size, not the navvlm 96
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (1, 32, 32, 3), np.uint8)
    good = _request("g", "w0", ["x"], [0], frame, ["go"], sample=False)
    bad = _request("b", "w1", ["y"], [0], rng.integers(0, 256, (1, 96, 96, 3), np.uint8), ["go"])
    r_good, r_bad = (decode(r, InferenceReply) for r in service.handle([encode(good), encode(bad)]))
    assert r_good.ok and not r_bad.ok and "[B, 32, 32, 3]" in r_bad.error
    assert list(service.cache.entries) == ["x"]  # the cache holds the good episode only
    (cached,) = service.cache.entries["x"].frames.values()
    assert cached.shape == (64, 2 * 32)  # 8 x 8 merged tokens, with the deepstack features
    from safetensors.torch import save

    full = {k: v.detach().clone() for k, v in served.model.state_dict().items()}
    adapters = publishable(served)
    for i, state in enumerate(
        [
            full,  # the whole model: not what a LoRA server takes
            {**adapters, next(iter(adapters)): adapters[next(iter(adapters))][:1]},  # a shape
            {k: v.double() for k, v in adapters.items()},  # a dtype
        ]
    ):
        for chunk in split_weights(save(state), i + 1, LEARNER, run_id="r", epoch=0):
            service.offer_weights(chunk)
        assert not service.apply_pending_weights()
    assert service.stats.weight_load_errors == 3 and served.policy_version == 0
    again = _request("a", "w0", ["z"], [0], frame, ["go"], sample=False)  # the old weights serve
    r_again = decode(service.handle([encode(again)])[0], InferenceReply)
    assert r_again.ok and np.array_equal(r_again.tokens, r_good.tokens)
    assert np.allclose(r_again.logprobs, r_good.logprobs, atol=1e-6)


def test_hf_server_refuses_to_start_when_the_sims_frames_are_not_its_size(sft_ckpt, monkeypatch):
    from inference_server.server import ServerArgs
    from inference_server.server import main as server_main

    monkeypatch.setenv("NAVRL_FLEET_KEY", KEY)
    cfg = _cfg(**{"sim.image_width": 96, "sim.image_height": 96})
    with pytest.raises(ValueError, match="expected 32 x 32 .*got 96 x 96"):
        server_main(cfg, ServerArgs("s0", str(sft_ckpt)))


def test_checkpoint_round_trip_through_load_any_and_save_any(sft_ckpt, tmp_path):
    """Either backend by what is on disk; HF LoRA round trip keeps weights, adapters, base."""
    cfg = _cfg()
    assert sft_ckpt.is_dir() and sft_ckpt.name == "sft"  # the .safetensors suffix dropped
    assert checkpoint_kind(sft_ckpt) == "hf"
    policy = prepare_for_rl(load_any(sft_ckpt, cfg), cfg)
    _perturb(policy, 5)
    policy.policy_version = 7
    policy.shift_stop_logit(0.75)
    out = save_any(policy, tmp_path / "rl" / "policy.safetensors", "abc123")
    again = load_any(out, cfg)
    assert again.policy_version == 7 and again.stop_shift == 0.75
    assert again.lora["reference_base"] and again.meta["rvq_codebook_hash"] == "abc123"
    assert prepare_for_rl(again, cfg) is again and again.lora["reference_base"]  # no re-merge
    a, b = publishable(policy), publishable(again)
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    frames = torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8)
    from rl_service.policy import EpisodeInput

    with torch.no_grad():
        inp = [EpisodeInput("go", policy.encode_frames(frames), 2)]
        tok, lp = policy.sample(policy.context(inp), greedy=True)
        inp2 = [EpisodeInput("go", again.encode_frames(frames), 2)]
        assert torch.allclose(again.logprobs(again.context(inp2), tok), lp, atol=1e-6)
        with policy.reference() as r1, again.reference() as r2:  # the same reference base
            l1 = r1.logprobs(r1.context(inp), tok)
            l2 = r2.logprobs(r2.context(inp2), tok)
        assert torch.allclose(l1, l2, atol=1e-6)
    assert checkpoint_digest(out) and checkpoint_digest(out) != checkpoint_digest(sft_ckpt)

    # the built-in backend through the same two functions: a file pair, not a folder
    from rl_service.policy import NavVLM, TorchPolicy

    vocab = Vocabulary.from_config(cfg.tokens)
    tp = TorchPolicy(NavVLM.from_preset("tiny", vocab.size), vocab, cfg.history)
    path = save_any(tp, tmp_path / "nav.safetensors")
    assert path.suffix == ".safetensors" and checkpoint_kind(path) == "navvlm"
    back = load_any(path.with_suffix(".json"), cfg)
    assert isinstance(back, TorchPolicy) and prepare_for_rl(back, cfg) is back
    assert rl_reference(back, path, cfg) is not None  # navvlm keeps a frozen copy

    # refusals, one line each, naming what was expected
    base = write_tiny_base(tmp_path / "base")
    with pytest.raises(CheckpointError, match="without navrl.json.*point policy.hf.path"):
        load_any(base, cfg)
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        load_any(tmp_path / "nothing.safetensors", cfg)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="folder without navrl.json"):
        load_any(tmp_path / "empty", cfg)


def test_hf_learner_checkpoint_resumes_weights_and_optimiser(sft_ckpt, tmp_path):
    """save_checkpoint / load_state with a LoRA policy: a folder, adapters and moments back."""
    from learner.grpo.runstate import load_state, save_checkpoint

    cfg = _cfg()
    policy = prepare_for_rl(load_any(sft_ckpt, cfg), cfg)
    trainer = GRPOTrainer(policy, rl_reference(policy, sft_ckpt, cfg), cfg.learner.grpo)
    for p in trainer.opt.param_groups[0]["params"]:  # one optimiser step on made-up gradients
        p.grad = torch.full_like(p, 0.01)
    trainer.opt.step()
    policy.policy_version = 1
    folder = save_checkpoint(tmp_path, trainer, {"iteration": 1, "policy_version": 1})
    assert (folder / "policy" / "navrl.json").is_file() and checkpoint_kind(
        tmp_path / "policy_latest"
    ) == "hf"

    state = load_state(tmp_path)
    assert state["policy_path"] == str(folder / "policy")
    resumed = prepare_for_rl(load_any(state["policy_path"], cfg), cfg)  # its base kept as is
    again = GRPOTrainer(resumed, rl_reference(resumed, sft_ckpt, cfg), cfg.learner.grpo)
    load_state(tmp_path, again)
    a, b = publishable(policy), publishable(resumed)
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    for p, q in zip(
        trainer.opt.param_groups[0]["params"], again.opt.param_groups[0]["params"], strict=True
    ):
        assert torch.equal(trainer.opt.state[p]["exp_avg"], again.opt.state[q]["exp_avg"])


def test_sft_on_the_hf_backend_trains_only_the_adapters_and_saves_a_folder(tmp_path):
    """train_sft with policy.hf.tiny: the base is built, LoRA-only steps, a loadable folder."""
    from learner.sft.collect import collect
    from learner.sft.data import ExpertDataset
    from learner.sft.train import train_sft
    from rl_service.tokens.rvq import RVQTokenizer

    cfg = _cfg(**{
        "policy.hf.path": str(tmp_path / "base"),
        "policy.hf.tiny": "true",
        "learner.sft.max_steps": 6,
        "learner.sft.batch_size": 4,
        "learner.sft.lr": 3.0e-2,
        "learner.sft.time_budget_min": 5.0,
    })  # fmt: skip
    collect(cfg, tmp_path / "data", episodes_per_task=1, progress=False)
    ds = ExpertDataset.load(tmp_path / "data")
    from rl_service.tokens.motion import synthetic_chunks

    tok = RVQTokenizer.fit(synthetic_chunks(300), codebook_size=16, iters=2, refine_rounds=0)
    before = [p.detach().clone() for p in _tiny(cfg).model.parameters()]  # the same seed-0 base
    policy, result = train_sft(cfg, ds, tok, tmp_path / "sft.safetensors", progress=False)
    assert (tmp_path / "base" / "config.json").is_file()  # policy.hf.tiny built it
    assert result.checkpoint == tmp_path / "sft" and checkpoint_kind(result.checkpoint) == "hf"
    trainable = [n for n, p in policy.model.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n or "trainable_tokens" in n for n in trainable)
    base = [p for n, p in policy.model.named_parameters() if not p.requires_grad]
    assert len(base) == len(before)  # every base tensor frozen, none changed
    assert all(torch.equal(a, b) for a, b in zip(before, base, strict=True))
    back = load_any(result.checkpoint, cfg)
    assert back.meta["rvq_codebook_hash"] == tok.codebook_hash and back.lora["rank"] == 4
    assert back.stop_shift == pytest.approx(result.stop_shift)
    assert np.isfinite(result.final_loss) and result.steps == 6


# --- one iteration over real processes ------------------------------------------------------


def test_one_hf_fleet_iteration_over_real_processes(sft_ckpt, tmp_path):
    """Router, server, 2 workers, learner: one GRPO iteration with LoRA, weights applied."""
    from rl_service.net.keys import ROLE_INFER
    from rl_service.net.transport import free_port
    from tests.fleet import (
        StatusWatch,
        fleet_env,
        spawn,
        start_router,
        tiny_tokenizer,
        write_pool,
    )

    tok = tiny_tokenizer(tmp_path / "rvq.safetensors")
    meta = json.loads((sft_ckpt / "navrl.json").read_text())
    ckpt = tmp_path / "sft"  # the fixture's checkpoint with this tokenizer's hash
    import shutil

    shutil.copytree(sft_ckpt, ckpt)
    (ckpt / "navrl.json").write_text(json.dumps({**meta, "rvq_codebook_hash": tok.codebook_hash}))
    write_pool(tmp_path / "pool.json")
    sets = [s for s in SETS if not s.startswith("policy.hf.path")] + [f"policy.hf.path={ckpt}"]
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**fleet_env(), "OMP_NUM_THREADS": "1"}
    names = ("router", "infer", "w0", "w1", "learner")
    logs = {n: open(tmp_path / f"{n}.log", "w") for n in names}
    procs = {"router": start_router(ep, env, logs["router"])}
    watch = None
    try:
        procs["infer"] = spawn(infer_server_argv("s0", ckpt, ep, sets=sets), env, logs["infer"])
        for w in ("w0", "w1"):
            argv = sim_worker_argv(w, tmp_path / "rvq.safetensors", ep, sets=sets)
            procs[w] = spawn(argv, env, logs[w])
        watch = StatusWatch(ep)
        run = tmp_path / "run"
        argv = learner_argv(run, ckpt, tmp_path / "pool.json", ep, sets=sets, iterations=1)
        procs["learner"] = spawn(argv, env, logs["learner"])
        assert procs["learner"].wait(timeout=240) == 0, (tmp_path / "learner.log").read_text()
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        assert len(rows) == 1 and rows[0]["iteration"] == 1 and rows[0]["policy_version"] == 1
        assert rows[0]["episodes"] == 4 and np.isfinite(rows[0]["loss"])
        # the rollouts of version 0 were scored at ratio 1 by the learner
        assert rows[0]["ratio_mean"] == pytest.approx(1.0, abs=1e-4)
        state = json.loads((run / "learner_state.json").read_text())
        assert state["iteration"] == 1 and (run / state["checkpoint"] / "policy").is_dir()
        assert checkpoint_kind(run / "policy_latest") == "hf"
        latest = load_any(run / "policy_latest", _cfg())
        assert latest.lora["reference_base"] and latest.policy_version == 1
        # the server applied version 1 (the adapter tensors the learner published)
        rec = watch.wait(
            lambda r: r.role == ROLE_INFER and r.metrics.get("policy_version") == 1, timeout=30
        )
        assert rec.metrics["weight_updates"] >= 1 and rec.metrics["weight_load_errors"] == 0
    finally:
        if watch is not None:
            watch.close()
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in procs.items():
            try:
                rc = p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                rc = "killed"
            assert rc == 0, f"{name} exited {rc}: {(tmp_path / f'{name}.log').read_text()[-2000:]}"
        for f in logs.values():
            f.close()

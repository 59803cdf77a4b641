"""The Hugging Face backend on a tiny random Qwen3-VL (fp32, CPU; no model hub).

The tiny model has an 8 x 8 grid of merged visual tokens per 32 px frame (patch 2, merge 2),
a 2-layer language model of width 32 with tied embeddings and one deepstack layer.
"""

from __future__ import annotations

import json

import pytest
import torch

pytest.importorskip("transformers")

from rl_service.config import HistoryConfig  # noqa: E402
from rl_service.policy.backend import EpisodeInput  # noqa: E402
from rl_service.policy.hf.backend import HFPolicy, resolve_device, resolve_dtype  # noqa: E402
from rl_service.policy.hf.checkpoint import (  # noqa: E402
    load_hf_policy,
    load_published_state,
    publishable_state,
    save_hf_policy,
)
from rl_service.policy.hf.inputs import mrope_positions  # noqa: E402
from rl_service.policy.hf.tiny import tiny_qwen_vl, tiny_tokenizer  # noqa: E402
from rl_service.policy.hf.vocab import extend_vocabulary  # noqa: E402
from rl_service.policy.meta import CheckpointError  # noqa: E402
from rl_service.tokens.vocab import DECISION_FAMILIES, Decision, Vocabulary  # noqa: E402

VOCAB = Vocabulary(grid_rows=4, grid_cols=4, codebook_size=16, levels=3, num_timestamps=8)
# tau_p = 2: strides floor(exp(a / 2)) = 1, 2, 4, 7, 12 for ages 1..5.
HISTORY = HistoryConfig(f_max=1.0, tau_s=8.0, tau_p=2.0, max_frames=5, visual_token_budget=512)


def make_policy(seed: int = 0, **kw) -> HFPolicy:
    tok = tiny_tokenizer()
    model = tiny_qwen_vl(tok, seed=seed)
    return HFPolicy(model, tok, VOCAB, kw.pop("history", HISTORY), image_size=32, **kw)


@pytest.fixture(scope="module")
def policy() -> HFPolicy:
    return make_policy()


@pytest.fixture(scope="module")
def feats(policy) -> torch.Tensor:
    gen = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 256, (7, 24, 24, 3), dtype=torch.uint8, generator=gen)
    with torch.no_grad():
        return policy.encode_frames(frames)  # [7, 64, 2 * 32]: merged + deepstack


def batch(feats: torch.Tensor) -> list[EpisodeInput]:
    return [
        EpisodeInput("go to the red chair by the window", feats, 6),
        EpisodeInput("stop", {0: feats[0], 1: feats[1]}, 1),
        EpisodeInput("follow the person", feats[:4]),
    ]


# --- vocabulary extension ---------------------------------------------------------------------


def test_vocabulary_extension_round_trip(policy):
    tok, rec = policy.tokenizer, policy.vocab_record
    assert rec["added"] and rec["rows_before"] == len(tiny_tokenizer())
    fams = rec["families"]
    # One contiguous block per family, in table order, right after the tokenizer's own tokens.
    first = rec["rows_before"]
    for family in ("timestamp", "apos", "opos", "act_L0", "act_L1", "act_L2"):
        assert fams[family][0] == first
        first += fams[family][1]
    assert fams["apos"][1] == VOCAB.pointing_size == 16 + 3
    rows = policy._hf.get_input_embeddings().weight.shape[0]
    assert rec["rows_after"] == rows == 384  # first = 357 rows needed, padded to 64s
    # navrl ids map onto the token strings the paper names, reserved indices included.
    names = tok.convert_ids_to_tokens
    assert names(int(policy.token_map[VOCAB.token("apos", 5)])) == "<apos_5>"
    assert names(int(policy.token_map[VOCAB.token("opos", VOCAB.reserved("nv"))])) == "<opos_nv>"
    assert names(int(policy.token_map[VOCAB.token("act_L2", 15)])) == "<act_L2_15>"
    assert tok("<apos_turn><act_L0_3>", add_special_tokens=False)["input_ids"] == [
        int(policy.token_map[VOCAB.token("apos", VOCAB.reserved("turn"))]),
        int(policy.token_map[VOCAB.token("act_L0", 3)]),
    ]
    # A decoded 5-token output goes back to pointing indices and RVQ codes.
    decision = Decision(apos=VOCAB.reserved("stop"), opos=7, codes=(1, 2, 3))
    ids = torch.from_numpy(VOCAB.encode_decision(decision))[None]
    feats = policy.encode_frames(torch.zeros(2, 32, 32, 3, dtype=torch.uint8))
    lp = policy.logprobs(policy.context([EpisodeInput("go", feats)]), ids)
    assert lp.shape == (1, 5) and torch.isfinite(lp).all()
    assert VOCAB.decode_decision(ids[0].numpy()) == decision


def test_new_rows_are_mean_plus_small_noise_and_extension_is_idempotent(policy):
    w = policy._hf.get_input_embeddings().weight.detach()  # [V, d] (tied to the LM head)
    first = policy.vocab_record["rows_before"]
    mean, std = w[:first].mean(0), w[:first].std(0)
    new = w[first : first + sum(c for _, c in policy.vocab_record["families"].values())]
    assert torch.allclose(new.mean(0), mean, atol=float(std.max()) * 0.02)
    assert ((new - mean).abs() <= 0.02 * std * 6).all()  # 6 sigma of the 0.02 * std noise
    assert (new - mean).abs().sum() > 0  # not degenerate
    assert policy._hf.lm_head.weight is policy._hf.get_input_embeddings().weight
    again = extend_vocabulary(policy._hf, policy.tokenizer, VOCAB)
    assert not again["added"] and again["families"] == policy.vocab_record["families"]


# --- constrained decoding and the importance ratio ----------------------------------------------


def test_sampling_never_leaves_its_family(policy, feats):
    ctx = policy.context(batch(feats) * 4)
    gen = torch.Generator().manual_seed(0)
    for temperature in (1.0, 3.0):
        tokens, _ = policy.sample(ctx, generator=gen, temperature=temperature)
        for row in tokens.tolist():
            families = [VOCAB.family_of(t)[0] for t in row]
            assert tuple(families) == DECISION_FAMILIES
    short, _ = policy.sample(ctx, n_tokens=3, greedy=True)
    assert [VOCAB.family_of(t)[0] for t in short[0].tolist()] == list(DECISION_FAMILIES[:3])


def test_family_log_softmax_equals_the_masked_full_vocabulary(policy, feats):
    """The backend's restriction to a family's columns is the navrl mask on the full head."""
    ctx = policy.context(batch(feats))
    h, _ = policy._hidden(ctx.emb, ctx.pos, ctx.valid, ctx.visual, ctx.deepstack)
    logits = policy._hf.lm_head(h[:, -1]).float()  # [B, V_hf]
    masks = torch.from_numpy(VOCAB.decision_masks())  # [5, V_navrl]
    for p in range(5):
        allowed = torch.zeros(logits.shape[1], dtype=torch.bool)
        allowed[policy.token_map[masks[p]]] = True  # the navrl mask in HF ids
        full = torch.log_softmax(logits.masked_fill(~allowed, -1e9), -1)  # [B, V_hf]
        ours = policy._logprobs(h[:, -1], p)  # [B, K_p]
        assert torch.allclose(full[:, policy._fam_cols[p]], ours, atol=1e-6)


def test_importance_ratio_of_an_unchanged_policy_is_one(policy, feats):
    ctx = policy.context(batch(feats))
    gen = torch.Generator().manual_seed(3)
    for kw in ({"generator": gen}, {"greedy": True}, {"generator": gen, "temperature": 0.7}):
        tokens, behaviour = policy.sample(ctx, **kw)
        new = policy.logprobs(ctx, tokens, temperature=kw.get("temperature", 1.0))
        ratio = (new - behaviour).exp()  # [B, 5]
        assert torch.allclose(ratio, torch.ones_like(ratio), atol=1e-5)
    greedy, lp = policy.sample(ctx, greedy=True)
    assert torch.all(lp <= 0)


def test_a_row_does_not_depend_on_its_batch(policy, feats):
    inputs = batch(feats)
    tokens, _ = policy.sample(policy.context(inputs), greedy=True)
    together = policy.logprobs(policy.context(inputs), tokens)
    alone = torch.cat(
        [policy.logprobs(policy.context([i]), t[None]) for i, t in zip(inputs, tokens, strict=True)]
    )
    assert torch.allclose(together, alone, atol=1e-5)


def test_logprobs_are_differentiable_through_vision_and_language(policy):
    frames = torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8)
    feats = policy.encode_frames(frames)
    ctx = policy.context([EpisodeInput("go", feats)])
    tokens, _ = policy.sample(ctx, greedy=True)
    policy._hf.zero_grad()
    policy.logprobs(ctx, tokens).sum().backward()
    vision = policy._hf.model.visual.patch_embed.proj.weight.grad
    attn = policy._hf.model.language_model.layers[0].self_attn.q_proj.weight.grad
    assert vision is not None and vision.abs().sum() > 0 and attn.abs().sum() > 0
    policy._hf.zero_grad()


# --- history compression on the model's own visual tokens ---------------------------------------


def test_history_selection_and_pooled_grids_by_hand(policy, feats):
    """Step 6, f_max 1, tau_s 8, tau_p 2, an 8 x 8 grid of merged tokens.

    Sampling: the rate exp(-a/8) accumulates 0.88, 1.66, 2.35, 2.96, 3.49, 3.96 over ages
    1..6; a frame is kept where the floor steps up: ages 2, 3, 5 (and the current view).
    Strides floor(exp(a/2)): age 5 -> 12, 3 -> 4, 2 -> 2, current -> 1; pooled sides
    ceil(8 / s) = 1, 2, 4, 8, so 1 + 4 + 16 + 64 = 85 visual tokens.
    """
    plan = policy.plan(6)
    assert plan.ages == (5, 3, 2, 0) and plan.strides == (12, 4, 2, 1)
    assert plan.tokens == (1, 4, 16, 64) and plan.total_tokens == 85
    assert policy.needed_steps(6) == [1, 3, 4, 6]
    ids, vis, pos = policy._sequence(EpisodeInput("go", feats, 6))
    assert vis.shape == (85, feats.shape[2])
    # Stride 12 >= 8: the frame of age 5 (step 1) is one token, the mean of all 64.
    assert torch.allclose(vis[0], feats[1].mean(0), atol=1e-6)
    # Age 3 (step 3), stride 4: token (0, 0) averages rows 0..3, columns 0..3 of the grid;
    # token (1, 1) rows 4..7, columns 4..7.
    top_left = [8 * r + c for r in range(4) for c in range(4)]
    assert torch.allclose(vis[1], feats[3][top_left].mean(0), atol=1e-6)
    assert torch.allclose(vis[4], feats[3][[i + 36 for i in top_left]].mean(0), atol=1e-6)
    # Age 2 (step 4), stride 2: its first token is the mean of patches 0, 1, 8, 9.
    assert torch.allclose(vis[5], feats[4][[0, 1, 8, 9]].mean(0), atol=1e-6)
    # The current view (step 6) at stride 1: its 64 tokens unchanged.
    assert torch.equal(vis[21:], feats[6])
    # Each kept frame has its timestamp token <t_age> before <|vision_start|>.
    stamps = [policy.tokenizer.convert_ids_to_tokens(i) for i in ids if i in policy.token_map]
    assert stamps == ["<t_5>", "<t_3>", "<t_2>", "<t_0>"]
    ctx = policy.context([EpisodeInput("go", feats, 6)])
    assert int(ctx.visual.sum()) == 85


def test_budget_drops_the_oldest_frames(feats):
    small = HistoryConfig(f_max=1.0, tau_s=8.0, tau_p=2.0, max_frames=5, visual_token_budget=84)
    pol = make_policy(history=small)
    assert pol.plan(6).ages == (3, 2, 0) and pol.plan(6).total_tokens == 84
    ctx = pol.context([EpisodeInput("go", feats, 6)])
    assert int(ctx.visual.sum()) == 84


def test_mrope_positions_by_hand():
    """Text 0, 1; a 2 x 3 grid from 2: t = 2, h = 2 + r, w = 2 + c; next text at 2 + 3 = 5."""
    pos = mrope_positions([("text", 2, 0), ("grid", 2, 3), ("text", 1, 0)])
    expect = torch.tensor(
        [
            [0, 1, 2, 2, 2, 2, 2, 2, 5],
            [0, 1, 2, 2, 2, 3, 3, 3, 5],
            [0, 1, 2, 3, 4, 2, 3, 4, 5],
        ]
    )
    assert torch.equal(pos, expect)


def test_positions_are_the_models_own_rope_index_for_the_pooled_grids(policy, feats):
    """``get_rope_index`` on the same ids, told each frame's grid is its pooled grid."""
    ids, _, pos = policy._sequence(EpisodeInput("go left", feats, 6))
    merge = policy.merge
    sides = [-(-policy.grid // s) for s in policy.plan(6).strides]
    thw = torch.tensor([[1, s * merge, s * merge] for s in sides])
    want, _ = policy._hf.model.get_rope_index(torch.tensor([ids]), image_grid_thw=thw)
    assert torch.equal(pos, want[:, 0])


# --- checkpoints, device and dtype ----------------------------------------------------------------


def test_checkpoint_round_trip(policy, feats, tmp_path):
    policy.policy_version = 7
    folder = save_hf_policy(policy, tmp_path / "ckpt", rvq_hash="abc123")
    meta = json.loads((folder / "navrl.json").read_text())
    assert meta["rvq_codebook_hash"] == "abc123" and meta["policy_version"] == 7
    assert meta["vocab"] == VOCAB.to_dict() and (folder / "tokenizer.json").is_file()
    assert set(meta["sha256"]) == {"model.safetensors"}
    loaded = load_hf_policy(folder, device="cpu", dtype="float32")
    assert loaded.policy_version == 7 and loaded.vocab == VOCAB
    assert loaded.vocab_record["families"] == policy.vocab_record["families"]
    ctx = policy.context(batch(feats))
    tokens, lp = policy.sample(ctx, greedy=True)
    new_feats = loaded.encode_frames(torch.zeros(1, 32, 32, 3, dtype=torch.uint8))
    assert torch.allclose(new_feats, policy.encode_frames(torch.zeros(1, 32, 32, 3).byte()))
    assert torch.allclose(loaded.logprobs(loaded.context(batch(feats)), tokens), lp, atol=1e-5)
    policy.policy_version = 0


def test_checkpoint_refuses_tampering_and_pickles(policy, tmp_path):
    folder = save_hf_policy(policy, tmp_path / "ckpt")
    weights = folder / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_hf_policy(folder)
    folder = save_hf_policy(policy, tmp_path / "ckpt2")
    (folder / "pytorch_model.bin").write_bytes(b"not read")
    with pytest.raises(CheckpointError, match="pickled"):
        load_hf_policy(folder)


def test_device_and_dtype(policy, feats):
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type in ("cpu", "cuda")
    assert resolve_dtype("bfloat16") is torch.bfloat16
    with pytest.raises(ValueError, match="dtype"):
        resolve_dtype("float16")
    pol = make_policy().to("cpu", "bfloat16")
    assert pol.dtype is torch.bfloat16 and pol.device.type == "cpu"
    f = pol.encode_frames(torch.zeros(2, 32, 32, 3, dtype=torch.uint8))
    tokens, lp = pol.sample(pol.context([EpisodeInput("go", f)]), greedy=True)
    assert lp.dtype is torch.float32 and torch.isfinite(lp).all()
    assert torch.isfinite(pol.logprobs(pol.context([EpisodeInput("go", f)]), tokens)).all()


# --- LoRA, building from config, Qwen2.5-VL ------------------------------------------------------


def test_lora_trains_adapters_only_and_the_reference_is_the_base(feats, tmp_path):
    pytest.importorskip("peft")
    from rl_service.policy.hf.checkpoint import add_lora

    pol = make_policy()
    inputs = batch(feats)
    tokens, _ = pol.sample(pol.context(inputs), greedy=True)
    base_lp = pol.logprobs(pol.context(inputs), tokens).detach()
    add_lora(pol, rank=4, alpha=8.0, targets=("q_proj", "v_proj"))
    trainable = [n for n, p in pol.model.named_parameters() if p.requires_grad]
    assert trainable and all(".lora_" in n or "trainable_tokens_delta" in n for n in trainable)
    # LoRA starts at B = 0 and zero token deltas: the policy is unchanged.
    assert torch.allclose(pol.logprobs(pol.context(inputs), tokens), base_lp, atol=1e-6)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():  # stand-in for training: move every adapter parameter
        for p in pol.model.parameters():
            if p.requires_grad:
                p.add_(0.3 * torch.randn(p.shape, generator=gen))
    tuned = pol.logprobs(pol.context(inputs), tokens)
    assert not torch.allclose(tuned, base_lp, atol=1e-3)
    tuned.sum().backward()  # gradients reach adapters only
    q = pol._hf.model.language_model.layers[0].self_attn.q_proj
    assert q.base_layer.weight.grad is None and q.lora_B["default"].weight.grad is not None
    with pol.reference():  # the base with adapters disabled, no copy of the weights
        ref = pol.logprobs(pol.context(inputs), tokens)
    assert torch.allclose(ref, base_lp, atol=1e-5)
    new_tokens, behaviour = pol.sample(pol.context(inputs), generator=gen)
    ratio = (pol.logprobs(pol.context(inputs), new_tokens) - behaviour).exp()
    assert torch.allclose(ratio, torch.ones_like(ratio), atol=1e-5)
    # Publication carries the adapter only; a fresh LoRA policy takes it and matches.
    state = publishable_state(pol)
    assert set(state) == set(trainable)
    server = add_lora(make_policy(), rank=4, alpha=8.0, targets=("q_proj", "v_proj"))
    load_published_state(server, state)
    assert torch.allclose(server.logprobs(server.context(inputs), tokens), tuned, atol=1e-5)
    # Round trip: the base in the HF format, the adapter as peft's safetensors folder.
    folder = save_hf_policy(pol, tmp_path / "lora")
    assert (folder / "adapter" / "adapter_model.safetensors").is_file()
    loaded = load_hf_policy(folder)
    assert loaded.lora == pol.lora
    assert torch.allclose(loaded.logprobs(loaded.context(inputs), tokens), tuned, atol=1e-5)
    with loaded.reference():
        assert torch.allclose(loaded.logprobs(loaded.context(inputs), tokens), base_lp, atol=1e-5)


def test_policy_from_config_extends_a_base_folder(tmp_path):
    pytest.importorskip("peft")
    from rl_service.config import load_config
    from rl_service.policy.hf.checkpoint import hf_policy_from_config

    tok = tiny_tokenizer()
    tiny_qwen_vl(tok).save_pretrained(tmp_path / "base")
    tok.save_pretrained(tmp_path / "base")
    cfg = load_config(
        None,
        [
            "policy.backend=hf",
            f"policy.hf.path={tmp_path / 'base'}",
            "policy.hf.device=cpu",
            "policy.hf.dtype=float32",
            "policy.hf.image_size=32",
            "policy.hf.lora_rank=2",
        ],
    )
    pol = hf_policy_from_config(cfg)
    assert pol.vocab == Vocabulary.from_config(cfg.tokens) and pol.lora["rank"] == 2
    f = pol.encode_frames(torch.zeros(1, 20, 20, 3, dtype=torch.uint8))
    tokens, lp = pol.sample(pol.context([EpisodeInput("go", f)]), greedy=True)
    assert tokens.shape == (1, 5) and torch.isfinite(lp).all()


def test_qwen2_5_vl_is_served_by_the_same_code():
    tok = tiny_tokenizer()
    pol = HFPolicy(tiny_qwen_vl(tok, "qwen2_5_vl"), tok, VOCAB, HISTORY, image_size=32)
    with torch.no_grad():
        f = pol.encode_frames(torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8))
    assert f.shape == (4, 64, 32)  # no deepstack features
    ctx = pol.context([EpisodeInput("go", f), EpisodeInput("turn", f[:2])])
    assert ctx.deepstack == []
    tokens, behaviour = pol.sample(ctx, generator=torch.Generator().manual_seed(0))
    ratio = (pol.logprobs(ctx, tokens) - behaviour).exp()
    assert torch.allclose(ratio, torch.ones_like(ratio), atol=1e-5)


def test_frames_encode_independently(policy):
    """Each frame is encoded alone (the server caches them one by one), batched or not."""
    frames = torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8)
    with torch.no_grad():
        together = policy.encode_frames(frames)
        alone = torch.cat([policy.encode_frames(frames[i : i + 1]) for i in range(3)])
    assert torch.allclose(together, alone, atol=1e-5)


def test_full_publication_round_trip_and_refusals(policy, feats):
    state = publishable_state(policy)
    assert "lm_head.weight" in state or "model.language_model.embed_tokens.weight" in state
    other = make_policy(seed=1)
    inputs = batch(feats)
    tokens, lp = policy.sample(policy.context(inputs), greedy=True)
    load_published_state(other, state)
    assert torch.allclose(other.logprobs(other.context(inputs), tokens), lp, atol=1e-5)
    name = next(iter(state))
    with pytest.raises(CheckpointError, match="not finite"):
        load_published_state(other, {**state, name: state[name] * float("nan")})
    with pytest.raises(CheckpointError, match="missing"):
        load_published_state(other, {k: v for k, v in state.items() if k != name})

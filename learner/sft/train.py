"""Supervised fine-tuning with the unified autoregressive objective.

Every sample is the same sequence: context (instruction, compressed history, current view)
then ``<apos> <opos> <act_L0> <act_L1> <act_L2>``; the loss is the cross-entropy summed over
those 5 positions (paper "Unified Autoregressive Objective"), computed on packed rows.
Samples are drawn with the capped weights of :func:`learner.sft.index.build_index` (stop <= 2%,
one L0 cluster <= 5%, tasks balanced). With ``learner.sft.pointing = False`` (the paper's
ablation) the pointing tokens carry no spatial label: apos is only "stop" or "turn" (a stop
bit) and opos is always "not visible".

The stop cap trains the policy under a stop prior of 2% while episodes end far more often
(one stop per episode of ~15 decisions). With ``learner.sft.stop_prior = "natural"`` the saved
policy has its stop logit shifted by the log-odds of the uncapped over the trained stop share
(logit adjustment for a known prior shift): a fixed bias in the LM head, so sampling, teacher
forcing and the RL reference all see the same policy. ``"expert"`` takes the uncapped
share of the oracle's own episodes instead: DAgger episodes are the policy's, long and mostly
driving, so each round lowers the aggregate's natural share (and the saved policy stops less).

The DAgger rounds that continue a trained policy are :mod:`learner.sft.dagger`.

Offers:
    decision_tokens, train_sft, SFTResult, stop_prior, stop_logit_shift, shift_stop_logit,
    set_stop_prior, recorded_shift; sft_eta, sft_progress_line.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from learner.distributed import Ranks
from learner.sft.resume import fingerprint, load_resume, resume_dir, save_resume
from rl_service.config import NavrlConfig
from rl_service.policy import EpisodeInput, TorchPolicy, is_hf, save_any, trainable_parameters
from rl_service.policy.store import new_policy
from rl_service.runtime.progress import StatusLine
from rl_service.tokens.rvq import RVQTokenizer
from rl_service.tokens.vocab import Decision, Vocabulary

__all__ = [
    "SFTResult",
    "decision_tokens",
    "recorded_shift",
    "set_stop_prior",
    "sft_eta",
    "sft_progress_line",
    "shift_stop_logit",
    "stop_logit_shift",
    "stop_prior",
    "train_sft",
]


@dataclass(frozen=True)
class SFTResult:
    """Where the checkpoint went (None on ranks 1..N-1: rank 0 writes it), how training went."""

    checkpoint: Path | None
    steps: int
    seconds: float
    final_loss: float
    samples_seen: int
    stop_shift: float = 0.0


def _logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)


def stop_logit_shift(natural: float, trained: float) -> float:
    """Log-odds shift of the stop logit from a trained to a natural stop share.

    ``logit(natural) - logit(trained)``: with a softmax policy trained where stops make
    ``trained`` of the samples, adding it to the stop logit gives the policy of a mixture where
    stops make ``natural`` (the other tokens keep their ratios). 0 when either share is 0 or 1.

    Example: natural 0.04, trained 0.02 -> log(0.04/0.96) - log(0.02/0.98) = 0.7133.
    """
    if not (0.0 < natural < 1.0 and 0.0 < trained < 1.0):
        return 0.0
    return _logit(natural) - _logit(trained)


def stop_prior(ds, codes_l0: np.ndarray, weights: np.ndarray, s) -> dict[str, float]:
    """The stop shares of a dataset and the shift ``learner.sft.stop_prior`` gives them.

    ``trained`` is the stop mass under ``weights``, ``natural`` under the same mixture without
    the stop cap (:func:`learner.sft.index.build_index` with ``stop_cap = 1``) and ``expert`` under
    that uncapped mixture of the oracle's own episodes alone (DAgger episodes, driven by the
    policy, left out; equal to ``natural`` on expert data; None without oracle episodes, and
    then ``"expert"`` is a ValueError). ``logit_shift`` is :func:`stop_logit_shift` from
    ``trained`` to the share ``s.stop_prior`` names, 0 with ``"capped"``. This dict is what
    the checkpoint sidecar records as ``stop_prior``.
    """
    from learner.sft.index import build_index

    stops = ds.stop.astype(bool)
    trained = float(weights[stops].sum())
    natural = float(build_index(ds, codes_l0, 1.0, s.cluster_cap, s.seed)[stops].sum())
    oracle = np.array([ep.get("actor", "oracle") == "oracle" for ep in ds.episodes], dtype=bool)
    only = ds.keep.astype(bool) & oracle[ds.episode_id]  # [N]
    expert = None  # no oracle episode among the training samples: no expert share
    if only.any():
        w_exp = build_index(replace(ds, keep=only), codes_l0, 1.0, s.cluster_cap, s.seed)
        expert = float(w_exp[stops].sum())
    elif s.stop_prior == "expert":
        raise ValueError(
            "learner.sft.stop_prior=expert: the data hold no oracle episode (every shard is "
            "DAgger rollouts, actor 'policy'); use 'natural' or add expert shards"
        )
    target = {"natural": natural, "expert": expert}.get(s.stop_prior)
    shift = 0.0 if target is None else stop_logit_shift(target, trained)
    return {"trained": trained, "natural": natural, "expert": expert, "logit_shift": shift}


def shift_stop_logit(policy: TorchPolicy, shift: float) -> None:
    """Add ``shift`` to the LM-head bias of the ``<apos_stop>`` token (in place).

    A Hugging Face policy (no LM-head bias) keeps the shift beside its head instead
    (``HFPolicy.shift_stop_logit``).
    """
    if is_hf(policy):
        policy.shift_stop_logit(shift)
        return
    stop = policy.vocab.token("apos", policy.vocab.reserved("stop"))
    with torch.no_grad():
        policy.model.head.bias[stop] += shift


def decision_tokens(
    vocab: Vocabulary,
    apos: np.ndarray,
    opos: np.ndarray,
    stop: np.ndarray,
    codes: np.ndarray,
    pointing: bool = True,
) -> np.ndarray:
    """Target token ids ``[N, 5]`` of expert samples.

    Args:
        vocab: Token table.
        apos: ``[N]`` affordance indices.
        opos: ``[N]`` object indices.
        stop: ``[N]`` expert stop flags.
        codes: ``[N, 3]`` RVQ codes of the expert chunks.
        pointing: False for the ablation without pointing supervision.
    """
    out = np.empty((len(apos), 2 + codes.shape[1]), dtype=np.int64)
    turn, stop_i, nv = vocab.reserved("turn"), vocab.reserved("stop"), vocab.reserved("nv")
    for i in range(len(apos)):
        a, o = int(apos[i]), int(opos[i])
        if stop[i]:
            a = stop_i
        if not pointing:
            a, o = (stop_i if stop[i] else turn), nv
        out[i] = vocab.encode_decision(Decision(a, o, tuple(int(c) for c in codes[i])))
    return out


def sft_eta(steps: int, max_steps: int, elapsed_s: float, budget_s: float) -> tuple[float, str]:
    """Seconds left of an SFT run and what ends it: ``"max_steps"`` or ``"time budget"``.

    Training stops at ``max_steps`` or once ``budget_s`` is spent, whichever comes first:
    the steps left at the mean step time so far, ``(max_steps - steps) * elapsed_s /
    steps``, against the budget left, ``budget_s - elapsed_s`` (at least 0).
    """
    by_steps = (max_steps - steps) * elapsed_s / steps if steps > 0 else math.inf
    by_budget = max(0.0, budget_s - elapsed_s)
    return (by_steps, "max_steps") if by_steps < by_budget else (by_budget, "time budget")


def sft_progress_line(steps: int, max_steps: int, elapsed_s: float, budget_s: float) -> str:
    """``sft 1m00s/25m00s of the time budget, step 101 (max_steps 4000), ETA 24m00s ...``.

    The limit that will stop the run (:func:`sft_eta`) comes first and names the ETA.
    """
    from rl_service.runtime.progress import format_duration as dur

    eta, by = sft_eta(steps, max_steps, elapsed_s, budget_s)
    if by == "time budget":
        head = f"sft {dur(elapsed_s)}/{dur(budget_s)} of the time budget, step {steps}"
        head += f" (max_steps {max_steps})"
    else:
        head = f"sft step {steps}/{max_steps}, {dur(elapsed_s)} (time budget {dur(budget_s)})"
    return f"{head}, ETA {dur(eta)} ({by} ends it)"


def _lr(step: int, progress: float, base: float, warmup: int = 50) -> float:
    """Linear warm-up, then cosine decay over the run's progress (steps or time, further one)."""
    if step < warmup:
        return base * (step + 1) / warmup
    return base * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _batch_inputs(
    policy: TorchPolicy, ds, idx: np.ndarray, history_grad: bool = True
) -> list[EpisodeInput]:
    """Episode inputs of a batch with every needed frame encoded once.

    The current view of each sample is encoded with gradients. With ``history_grad=False``
    the history frames (those that are no sample's current view) go through the vision
    encoder without gradients: the encoder still learns from every current view, and the
    backward pass skips most of the frames (a sample reads up to ``max_frames + 1``).
    """
    current: dict[int, None] = {}
    history: dict[int, None] = {}
    plans = []
    for i in idx:
        hist = ds.history(int(i))  # global indices of steps 0..step of the episode
        step = len(hist) - 1
        rows = {s: int(hist[s]) for s in policy.needed_steps(step)}
        plans.append((step, rows))
        current[rows[step]] = None
        history.update(dict.fromkeys(g for s, g in rows.items() if s != step))
    if history_grad:
        grad_rows, free_rows = list({**current, **history}), []
    else:
        grad_rows, free_rows = list(current), [g for g in history if g not in current]
    feats = policy.encode_frames(_frames(ds, grad_rows))  # [F, P, d]
    if free_rows:
        with torch.no_grad():
            feats = torch.cat([feats, policy.encode_frames(_frames(ds, free_rows))])
    where = {g: k for k, g in enumerate(grad_rows + free_rows)}
    inputs = []
    for i, (step, rows) in zip(idx, plans, strict=True):
        instr = ds.instruction_of(int(i))
        inputs.append(EpisodeInput(instr, {s: feats[where[g]] for s, g in rows.items()}, step))
    return inputs


def _frames(ds, rows: list[int]) -> torch.Tensor:
    """``[len(rows), H, W, 3]`` uint8 frames of dataset rows."""
    return torch.from_numpy(np.ascontiguousarray(ds.frames[rows]))


def train_sft(
    cfg: NavrlConfig,
    ds,
    tokenizer: RVQTokenizer,
    out: str | Path,
    init: TorchPolicy | None = None,
    weights: np.ndarray | None = None,
    progress: bool = True,
    budget_min: float | None = None,
    lr: float | None = None,
    ranks: Ranks | None = None,
) -> tuple[TorchPolicy, SFTResult]:
    """Train (or continue training) the policy on an expert dataset.

    ``policy.backend: navvlm`` trains the built-in model on packed rows; ``hf`` the Hugging
    Face model of ``policy.hf.path`` on padded batches through the same ``context`` and
    ``logprobs`` the learner uses (only the LoRA adapters and the added tokens' rows with
    ``policy.hf.lora_rank > 0``).

    Args:
        cfg: ``learner.sft`` (batch size, lr, steps, time budget, packing, pointing) and the
            model / history / token settings.
        ds: A :class:`learner.sft.data.ExpertDataset`.
        tokenizer: RVQ tokenizer that turns expert chunks into codes.
        out: Checkpoint path (``.safetensors``; a ``.json`` sidecar is written beside it; a
            Hugging Face policy writes the folder of that name without the suffix).
        init: Continue from this policy (DAgger); a fresh model otherwise.
        weights: Sampling weights ``[N]`` (default: :func:`learner.sft.index.build_index`).
        progress: A progress line on stderr.
        budget_min: Wall-clock budget (default ``learner.sft.time_budget_min``).
        lr: Peak learning rate (default ``learner.sft.lr``).
        ranks: Data-parallel ranks (:mod:`learner.distributed`; default one). Every rank
            draws the same batch and scores its share (``ranks.mine``) of it, the loss is the
            whole batch's mean (the ranks' gradients sum to it), rank 0's clock decides
            the time budget and the learning rate, and rank 0 alone writes the checkpoint.

    Returns:
        The trained policy and a summary.
    """
    from learner.sft.index import build_index

    s = cfg.learner.sft
    torch.manual_seed(s.seed)
    rng = np.random.default_rng(s.seed)
    vocab = Vocabulary.from_config(cfg.tokens)
    codes = tokenizer.encode(ds.z.astype(np.float64))
    targets = torch.from_numpy(decision_tokens(vocab, ds.apos, ds.opos, ds.stop, codes, s.pointing))
    if weights is None:
        weights = build_index(ds, codes[:, 0], s.stop_cap, s.cluster_cap, s.seed)
    policy = new_policy(cfg, vocab) if init is None else init
    model = policy.model.train()
    ranks = ranks or Ranks()
    if ranks.world > s.batch_size:
        raise ValueError(
            f"learner.sft.batch_size: expected >= the {ranks.world} ranks, got {s.batch_size}"
        )
    hf = is_hf(policy)
    base_lr = s.lr if lr is None else lr
    params = trainable_parameters(policy)  # with LoRA: the adapters and token deltas
    opt = torch.optim.AdamW(params, lr=base_lr, weight_decay=0.01)
    budget = 60.0 * (s.time_budget_min if budget_min is None else budget_min)
    loss_ema, first = float("nan"), 0
    state_dir = resume_dir(out)
    fp = fingerprint(s, len(ds.z), tokenizer.codebook_hash, base_lr, budget)
    saved = load_resume(state_dir, model, params, opt, rng, fp)
    spent = 0.0
    if saved is not None:  # every rank reads the same state (rank 0 wrote it)
        first, loss_ema, spent = int(saved["step"]), float(saved["loss_ema"]), saved["seconds"]
        if progress:
            print(f"sft: resuming {state_dir} at step {first} ({spent:.0f} s trained)", flush=True)
    start = time.perf_counter() - spent
    last_save = time.perf_counter()
    status = StatusLine() if progress else None  # in place on a terminal, plain lines elsewhere
    ranks.check_same(params)  # every rank starts from the same weights
    step = first - 1
    for step in range(first, s.max_steps):
        if ranks.clock(time.perf_counter() - start) > budget:
            step -= 1  # the last step run
            break
        if s.checkpoint_min > 0 and time.perf_counter() - last_save > 60.0 * s.checkpoint_min:
            if ranks.leader:  # the state before this step: it resumes here
                state = {"step": step, "loss_ema": loss_ema, "fingerprint": fp}
                state["seconds"] = time.perf_counter() - start
                save_resume(state_dir, model, params, opt, rng, state)
            last_save = time.perf_counter()
        batch = rng.choice(len(weights), size=s.batch_size, p=weights)  # the same on every rank
        idx = batch[ranks.mine(len(batch))]  # this rank's samples of it
        inputs = _batch_inputs(policy, ds, idx, s.history_grad)
        if hf:  # padded, through the learner's own path (the model packs nothing)
            lp = policy.logprobs(policy.context(inputs), targets[idx]).cpu()  # [B, 5]
        else:
            seqs = [policy._sequence(i) for i in inputs]  # noqa: SLF001 (as context())
            lp = policy.packed_logprobs(seqs, targets[idx], s.pack_len)  # [B, 5]
        loss = -lp.sum(1).sum() / len(batch)  # this rank's part of the batch mean
        done = max(step / s.max_steps, ranks.clock(time.perf_counter() - start) / budget)
        for group in opt.param_groups:
            group["lr"] = _lr(step, done, base_lr)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        ranks.all_reduce_grads(params)
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        ranks.check_same(params)
        value = float(ranks.sum([loss.item()])[0])  # the batch mean
        loss_ema = value if math.isnan(loss_ema) else 0.98 * loss_ema + 0.02 * value
        if status is not None and (step % 10 == 0):
            line = sft_progress_line(step + 1, s.max_steps, time.perf_counter() - start, budget)
            status.update(f"{line}, loss {loss_ema:.3f}")
    if status is not None:
        status.close()
    model.eval()
    policy.policy_version = 0
    prior = stop_prior(ds, codes[:, 0], weights, s)
    shift_stop_logit(policy, prior["logit_shift"])
    extra = {"sft_steps": step + 1, "pointing": s.pointing, "train_loss": loss_ema}
    extra["stop_prior"] = prior
    # rank 0 alone writes the checkpoint (the others hold the same weights)
    path = save_any(policy, out, tokenizer.codebook_hash, extra=extra) if ranks.leader else None
    if ranks.leader:  # the checkpoint is whole: its resume state is spent
        shutil.rmtree(state_dir, ignore_errors=True)
    seconds = time.perf_counter() - start
    shift = prior["logit_shift"]
    result = SFTResult(path, step + 1, seconds, loss_ema, (step + 1) * s.batch_size, shift)
    return policy, result


def set_stop_prior(
    cfg: NavrlConfig,
    checkpoint: str | Path,
    data_dir: str | Path,
    tokenizer_path: str | Path,
    out: str | Path,
) -> dict:
    """Rewrite a checkpoint with the stop prior ``cfg.learner.sft.stop_prior`` of its data.

    The shift already recorded in the sidecar (``stop_prior.logit_shift``, 0 for a checkpoint
    written before the option existed) is undone first, so applying it twice changes nothing.
    The shares come from ``data_dir`` with the config's caps, as at the end of :func:`train_sft`.

    Returns:
        ``{"checkpoint", "trained", "natural", "logit_shift"}``.
    """
    from learner.sft.data import ExpertDataset
    from learner.sft.index import build_index
    from rl_service.policy import check_codebook, load_any

    s = cfg.learner.sft
    policy = load_any(checkpoint, cfg)
    tokenizer = RVQTokenizer.load(tokenizer_path)
    check_codebook(policy, tokenizer)
    ds = ExpertDataset.load(data_dir)
    codes_l0 = tokenizer.encode(ds.z.astype(np.float64))[:, 0]
    weights = build_index(ds, codes_l0, s.stop_cap, s.cluster_cap, s.seed)
    prior = stop_prior(ds, codes_l0, weights, s)
    shift_stop_logit(policy, prior["logit_shift"] - recorded_shift(policy))
    keep = {k: v for k, v in policy.meta.items() if k in ("sft_steps", "pointing", "train_loss")}
    path = save_any(policy, out, tokenizer.codebook_hash, extra={**keep, "stop_prior": prior})
    return {"checkpoint": str(path), **prior}


def recorded_shift(policy: TorchPolicy) -> float:
    """The stop-logit shift a checkpoint's sidecar records (0 before the option existed)."""
    return float(policy.meta.get("stop_prior", {}).get("logit_shift", 0.0))

"""A policy acting in a Gymnasium navigation env: frames in, decision tokens and waypoints out.

Keeps the encoded frames of the running episode (each frame through the vision encoder
once), builds the context, decodes the 5 tokens, and turns the RVQ codes into waypoints.
A sampling agent reset with an episode key draws each token by Gumbel-max with noise keyed
by ``(seed, *key, decision step, token position)``
(:func:`rl_service.policy.decoding.keyed_gumbel`): two policies evaluated on the same
episode keys share their random numbers decision by decision (common random numbers),
however long the episodes before were; without a key it draws from its generator.
Used by evaluation, DAgger rollouts and the benchmarks; the inference server does the same
per episode id over the network. :func:`dagger_actor` wraps an agent as the actor of
:func:`learner.sft.collect.collect` (here, not in :mod:`learner.sft.dagger`: every collection
process builds it, and the DAgger rounds call collection, so the actor lives below both).

Offers:
    PolicyAgent, RandomAgent, random_agent, l0_cost; dagger_actor, load_dagger_actor.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rl_service.interfaces import PolicyBackend
from rl_service.policy import EpisodeInput, check_codebook
from rl_service.tokens.rvq import RVQTokenizer, traj_distance

__all__ = [
    "PolicyAgent",
    "RandomAgent",
    "dagger_actor",
    "l0_cost",
    "load_dagger_actor",
    "random_agent",
]


class PolicyAgent:
    """Acts for one episode at a time.

    Args:
        policy: The policy backend.
        tokenizer: Decodes the RVQ codes.
        greedy: Argmax decoding (evaluation) instead of sampling.
        prefix_len: RVQ levels to decode (1..3).
        seed: Seed of the sampler: the first element of every noise key (then a
            non-negative integer), and the seed of the generator of unkeyed episodes.
        temperature: Sampling temperature (``inference.temperature``; unused when greedy).
        greedy_l0: ``argmax``, or ``mbr`` (``inference.greedy_l0``): greedy decoding takes
            the level-0 RVQ code of least expected trajectory distance (the tokenizer's
            ``d_traj``) under the policy's L0 distribution. Many L0 codewords are
            near-duplicate motions that split the probability of one manoeuvre between
            them, so the argmax can fall on the one distinct code (standing still) while
            most of the mass says "drive on".

    Raises:
        CheckpointError: ``tokenizer`` is not the one the loaded checkpoint was trained with.
    """

    def __init__(
        self,
        policy: PolicyBackend,
        tokenizer: RVQTokenizer,
        greedy: bool = True,
        prefix_len: int = 3,
        seed: int = 0,
        temperature: float = 1.0,
        greedy_l0: str = "argmax",
    ) -> None:
        check_codebook(policy, tokenizer)
        if greedy_l0 not in ("argmax", "mbr"):
            raise ValueError(f"greedy_l0: expected 'argmax' or 'mbr', got {greedy_l0!r}")
        self.policy, self.tokenizer, self.temperature = policy, tokenizer, temperature
        self.greedy, self.prefix_len = greedy, prefix_len
        self.l0_cost = l0_cost(tokenizer) if greedy_l0 == "mbr" else None
        self.seed = seed
        self.gen = torch.Generator(getattr(policy, "device", "cpu")).manual_seed(seed)
        self.reset("")

    def reset(self, instruction: str, key: tuple[int, ...] | None = None) -> None:
        """Forget the previous episode.

        Args:
            instruction: The new episode's instruction.
            key: Non-negative integers naming the episode and sample (evaluation: family
                hash, episode seed, sample index); sampled tokens are then keyed by
                ``(seed, *key, step, position)``. None: drawn from the generator.

        Raises:
            ValueError: A key (or, with a key, the seed) that is not non-negative integers.
        """
        if key is not None:
            ints = (self.seed, *key)
            if not all(isinstance(x, int | np.integer) and x >= 0 for x in ints):
                raise ValueError(f"episode key: expected non-negative integers, got {ints}")
            key = tuple(int(x) for x in key)
        self.instruction, self.key = instruction, key
        self.frames: dict[int, torch.Tensor] = {}
        self.step = 0

    @torch.no_grad()
    def act(self, obs: dict[str, Any]) -> tuple[dict[str, Any], np.ndarray]:
        """Decision for the newest observation; returns ``(env action, token ids [2 + L])``."""
        if not self.frames:
            self.instruction = obs["instruction"]
        frame = torch.from_numpy(np.ascontiguousarray(obs["rgb"]))[None]
        self.frames[self.step] = self.policy.encode_frames(frame)[0]
        keep = set(self.policy.needed_steps(self.step))
        self.frames = {s: f for s, f in self.frames.items() if s in keep or s > self.step - 64}
        ctx = self.policy.context([EpisodeInput(self.instruction, self.frames, self.step)])
        keys = None if self.key is None else [(self.seed, *self.key, self.step)]
        tokens, _ = self.policy.sample(
            ctx, 2 + self.prefix_len, self.greedy, self.gen, self.temperature, self.l0_cost,
            noise_keys=keys,
        )  # fmt: skip
        ids = tokens[0].cpu().numpy()
        decision = self.policy.vocab.decode_decision(ids)
        stop_idx = self.policy.vocab.reserved("stop")
        stop = decision.apos == stop_idx or decision.opos == stop_idx
        self.step += 1
        return _action(self.tokenizer, stop, np.asarray([decision.codes])), ids


def l0_cost(tokenizer: RVQTokenizer) -> torch.Tensor:
    """``[K, K]`` distances ``d_traj`` between the level-0 codewords (the tokenizer's ``lam``).

    The cost matrix of minimum-Bayes-risk decoding of the L0 token.
    """
    book = np.asarray(tokenizer.codebooks[0], dtype=np.float64)  # [K, T, 3]
    cost = traj_distance(book[:, None], book[None, :], tokenizer.lam)
    return torch.from_numpy(cost).float()


def _action(tokenizer: RVQTokenizer, stop: bool, codes: np.ndarray) -> dict[str, Any]:
    """The env action of a decision: its decoded waypoints and the stop flag."""
    return {"waypoints": tokenizer.decode_waypoints(codes)[0].astype(np.float32), "stop": int(stop)}


def random_agent(rng: np.random.Generator, tokenizer: RVQTokenizer, vocab) -> dict[str, Any]:
    """A uniform-random token policy: every decision token uniform within its family."""
    apos = int(rng.integers(vocab.pointing_size))
    opos = int(rng.integers(vocab.pointing_size))
    codes = rng.integers(tokenizer.codebook_size, size=(1, tokenizer.levels))
    stop = apos == vocab.reserved("stop") or opos == vocab.reserved("stop")
    return _action(tokenizer, stop, codes)


class RandomAgent:
    """:func:`random_agent` behind the :class:`PolicyAgent` interface (``reset`` / ``act``)."""

    def __init__(self, tokenizer: RVQTokenizer, vocab, seed: int = 0) -> None:
        self.tokenizer, self.vocab, self.seed = tokenizer, vocab, seed
        self.rng = np.random.default_rng(seed)

    def reset(self, instruction: str, key: tuple[int, ...] | None = None) -> None:  # noqa: ARG002
        """No memory to forget; with an episode ``key`` the draws restart from ``(seed, *key)``."""
        if key is not None:
            self.rng = np.random.default_rng([self.seed, *key])

    def act(self, obs: dict[str, Any]) -> tuple[dict[str, Any], None]:  # noqa: ARG002
        """A uniform-random decision; no token ids."""
        return random_agent(self.rng, self.tokenizer, self.vocab), None


def dagger_actor(
    policy: PolicyBackend,
    tokenizer: RVQTokenizer,
    seed: int = 0,
    greedy: bool = True,
    greedy_l0: str = "argmax",
    temperature: float = 1.0,
):
    """A ``policy(obs, info, env) -> action`` callable for :func:`learner.sft.collect.collect`.

    The learner's policy acts (greedily as in evaluation, so the visited states are those
    the evaluated policy meets, or sampling); the oracle still labels. A new episode is
    recognised by the reset ``info`` (it carries ``episode_seed``).
    """
    agent = PolicyAgent(
        policy, tokenizer, greedy, seed=seed, temperature=temperature, greedy_l0=greedy_l0
    )

    def act(obs, info, env):  # noqa: ARG001 - the env is not needed
        if "episode_seed" in info:
            agent.reset(obs["instruction"])
        action, _ = agent.act(obs)
        return action

    return act


def load_dagger_actor(cfg, checkpoint, tokenizer, seed: int):
    """:func:`dagger_actor` of a checkpoint (either backend) and its RVQ tokenizer file.

    Greedy as ``learner.sft.dagger_greedy``, at ``inference.greedy_l0`` and
    ``inference.temperature``; the sampler seeded by ``seed``.
    """
    from rl_service.policy import load_any

    s, inf = cfg.learner.sft, cfg.inference
    return dagger_actor(
        load_any(checkpoint, cfg),  # either backend's checkpoint
        RVQTokenizer.load(tokenizer),
        seed=seed,
        greedy=s.dagger_greedy,
        greedy_l0=inf.greedy_l0,
        temperature=inf.temperature,
    )

"""The Protocols the processes meet through.

:class:`SceneSimulator`, what a simulator worker drives. MuJoCo is the built-in
implementation (``sim_worker.episode_sim.MujocoEpisodeSim``); a user with Habitat or another
simulator implements this protocol and keeps the whole service.

:class:`PolicyBackend`, what the inference server and the learner need from a policy: the
built-in ``rl_service.policy.backend.TorchPolicy`` and the Hugging Face
``rl_service.policy.hf.backend.HFPolicy`` implement it. torch is named only for type
checkers: importing this module loads no torch.

Offers:
    SceneSimulator, SimStep, ExpertLabel, EpisodeSamplingError, PolicyBackend.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import torch

    from rl_service.policy.backend import Context, EpisodeInput
    from rl_service.tokens.vocab import Vocabulary

__all__ = ["EpisodeSamplingError", "ExpertLabel", "PolicyBackend", "SceneSimulator", "SimStep"]


class EpisodeSamplingError(RuntimeError):
    """A task could not sample an episode of a seed in a scene (no valid goal or route).

    Callers that run many seeds (collection, evaluation, pool building) skip that seed and
    count it; the message names the scene and the task.
    """


@dataclass(frozen=True)
class SimStep:
    """What one decision produced.

    Attributes:
        frame: ``[H, W, 3]`` uint8, the new egocentric view.
        events: Event bitmask (``rl_service.net.messages.EVENT_*``).
        terminated: The task ended the episode (stop, success, target lost, collision...).
        truncated: The decision budget ran out.
        reward: Terminal reward on the last decision, 0 before.
        metrics: Task metrics, on the last decision only.
        reward_terms: The reward's terms (``reward_total``, ``reward_<term>``), last decision.
    """

    frame: np.ndarray
    events: int
    terminated: bool
    truncated: bool
    reward: float
    metrics: dict[str, float] = field(default_factory=dict)
    reward_terms: dict[str, float] = field(default_factory=dict)

    @property
    def done(self) -> bool:
        """The episode is over."""
        return self.terminated or self.truncated


@dataclass(frozen=True)
class ExpertLabel:
    """The oracle's label for the current state.

    Attributes:
        z: ``[T, 3]`` expert chunk as relative motions (the RVQ tokenizer's input).
        waypoints: ``[T, 3]`` the same chunk integrated, robot frame.
        stop: The expert stops here.
        apos: Affordance index (grid cell or reserved index).
        opos: Object index (grid cell or reserved index).
    """

    z: np.ndarray
    waypoints: np.ndarray
    stop: bool
    apos: int
    opos: int


@runtime_checkable
class SceneSimulator(Protocol):
    """A simulator holding one resident scene and running episodes in it.

    Call sequence (one simulator per concurrent episode; a worker's simulators may share
    the scene's CPU-side assets)::

        sim.load_scene("house-train-0003")          # once per scene; False if resident
        frame, instruction = sim.reset("vln", 17)    # episode seed within the scene
        while True:
            step = sim.execute(waypoints, stop)      # waypoints [T, 3], robot frame
            if step.done:
                break                                # step.metrics, step.reward_terms
    """

    @property
    def scene_hash(self) -> str:
        """Hash of the resident scene's content."""
        ...

    def load_scene(self, scene_id: str) -> bool:
        """Make a scene resident; True if it had to be built."""
        ...

    def reset(self, task: str, episode_seed: int) -> tuple[np.ndarray, str]:
        """Start an episode of ``task``; returns the first frame and the instruction."""
        ...

    def execute(self, waypoints: np.ndarray, stop: bool) -> SimStep:
        """Execute one decision."""
        ...

    def expert(self) -> ExpertLabel:
        """The oracle's label for the current state."""
        ...


@runtime_checkable
class PolicyBackend(Protocol):
    """What the inference server and the learner need from a policy.

    Call sequence (inference server: encode each new frame once, then sample; learner:
    the same context, then teacher-forced log-probs, so that an unchanged policy gives an
    importance ratio of exactly 1)::

        feats = policy.encode_frames(frames)                   # [N, P, d], cached per episode
        ctx = policy.context([EpisodeInput(instruction, feats_of_episode), ...])
        tokens, behaviour_lp = policy.sample(ctx, n_tokens=5)  # constrained decoding
        new_lp = policy.logprobs(ctx, tokens)                  # teacher forcing (learner)
    """

    vocab: Vocabulary
    policy_version: int

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """``(H, W, 3)`` of the frames an inference server admits for this policy."""
        ...

    def needed_steps(self, step: int) -> list[int]:
        """Decision indices whose encoded frames the context of decision ``step`` reads."""
        ...

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Encode frames once; the result is reused for every later decision of the episode."""
        ...

    def context(self, inputs: list[EpisodeInput]) -> Context:
        """Assemble a batch of contexts (instruction, compressed history, current view)."""
        ...

    def sample(
        self,
        ctx: Context,
        n_tokens: int = 5,
        greedy: bool = False,
        generator: torch.Generator | None = None,
        temperature: float = 1.0,
        l0_cost: torch.Tensor | None = None,
        noise_keys: list[tuple[int, ...]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Constrained decoding: token ids and their behaviour log-probs, ``[B, n]`` each.

        Sampling draws from ``softmax(logits / temperature)`` (0: greedy): from
        ``generator``, or, with ``noise_keys`` (one tuple of non-negative ints per row),
        by Gumbel-max with noise keyed by the row's key and the token position
        (:func:`rl_service.policy.decoding.keyed_gumbel`: common random numbers). Greedy
        with ``l0_cost`` picks the level-0 code by minimum Bayes risk.
        """
        ...

    def logprobs(
        self, ctx: Context, tokens: torch.Tensor, temperature: float = 1.0
    ) -> torch.Tensor:
        """Exact teacher-forced log-probs ``[B, n]`` of given decision tokens at ``temperature``."""
        ...

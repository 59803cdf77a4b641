"""Fakes for orchestration tests: a scene simulator without MuJoCo and a token policy.

``FakeSceneSimulator`` implements :class:`rl_service.interfaces.SceneSimulator` with a point
robot on an empty plane: the goal is a fixed point per seed, an episode ends on stop or after
``max_steps``, success is a stop within 1 m. Deterministic in (scene, task, seed).

``LEARNER`` is the tests' learner key pair (it signs weights and jobs) and
:func:`learner_sets` the ``--set`` overrides that give a fleet's processes its public key
and the learner its private key file.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from rl_service.interfaces import ExpertLabel, SimStep
from rl_service.net.messages import EVENT_STOP
from rl_service.net.signing import LearnerSigner

LEARNER = LearnerSigner.from_hex("5a" * 32)  # the tests' learner key pair
_KEY_DIR: list[Path] = []


def learner_key_file() -> Path:
    """A file (mode 0600) holding ``LEARNER``'s private key, made once per test session.

    Its folder is removed when the process that made it exits (not a forked child).
    """
    if not _KEY_DIR:
        _KEY_DIR.append(Path(tempfile.mkdtemp(prefix="navrl-learner-key-")))
        owner = os.getpid()
        atexit.register(lambda: os.getpid() == owner and shutil.rmtree(_KEY_DIR[0], True))
        path = _KEY_DIR[0] / "learner.key"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
        os.write(fd, LEARNER.private_hex().encode())
        os.close(fd)
    return _KEY_DIR[0] / "learner.key"


def learner_sets() -> list[str]:
    """``--set`` overrides for every process of a test fleet: ``LEARNER``'s keys.

    The public key for the workers and servers, the private key file for the learner (the
    others do not read it).
    """
    return [
        f"transport.learner_public_key={LEARNER.public_hex}",
        f"transport.learner_key_file={learner_key_file()}",
    ]


class FakeSceneSimulator:
    """A scene simulator for tests of workers, dispatchers and learners."""

    def __init__(self, max_steps: int = 20, size: int = 8) -> None:
        self.max_steps, self.size = max_steps, size
        self.scene_id: str | None = None
        self.loads = 0

    @property
    def scene_hash(self) -> str:
        """Hash of the scene id (there is no content)."""
        return hashlib.sha256(str(self.scene_id).encode()).hexdigest()[:16]

    def load_scene(self, scene_id: str) -> bool:
        """Record the scene; True when it changed."""
        if scene_id == self.scene_id:
            return False
        self.scene_id, self.loads = scene_id, self.loads + 1
        return True

    def reset(self, task: str, episode_seed: int) -> tuple[np.ndarray, str]:
        """Start at the origin; the goal is seeded."""
        rng = np.random.default_rng([episode_seed, len(task)])
        self.goal = rng.uniform(-3, 3, size=2)
        self.pos, self.steps = np.zeros(2), 0
        return self._frame(), f"go to {self.goal[0]:.1f} {self.goal[1]:.1f}"

    def execute(self, waypoints: np.ndarray, stop: bool) -> SimStep:
        """Jump to the first half of the chunk's landing point; stop ends the episode."""
        self.steps += 1
        if not stop:
            self.pos = self.pos + 0.5 * np.asarray(waypoints)[-1, :2]
        done = bool(stop) or self.steps >= self.max_steps
        if not done:
            return SimStep(self._frame(), EVENT_STOP if stop else 0, False, False, 0.0)
        d = float(np.linalg.norm(self.pos - self.goal))
        success = bool(stop) and d <= 1.0
        reward = float(success) + float(np.exp(-(d**2) / 9.0))
        metrics = {"success": float(success), "d_final": d}
        return SimStep(
            self._frame(),
            EVENT_STOP if stop else 0,
            bool(stop),
            not stop,
            reward,
            metrics,
            {"reward_total": reward},
        )

    def expert(self) -> ExpertLabel:
        """Straight at the goal."""
        delta = self.goal - self.pos
        wp = np.zeros((10, 3))
        wp[:, :2] = np.linspace(0, 1, 11)[1:, None] * delta[None] * 2
        stop = float(np.linalg.norm(delta)) < 0.5
        return ExpertLabel(np.diff(wp, axis=0, prepend=0), wp, stop, 0, 0)

    def _frame(self) -> np.ndarray:
        frame = np.zeros((self.size, self.size, 3), np.uint8)
        frame[..., 0] = np.uint8(np.clip(128 + 20 * self.pos[0], 0, 255))
        return frame

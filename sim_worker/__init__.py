"""navrl simulator side: MuJoCo scenes, embodiments, tasks, rewards, metrics, oracle, gym envs.

Importing this package selects offscreen rendering (``MUJOCO_GL=egl`` unless already set)
before MuJoCo is imported; set ``MUJOCO_GL=osmesa`` beforehand to use OSMesa instead.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")


def _register() -> None:
    try:
        from sim_worker.env import register_envs
    except ImportError:  # pragma: no cover - a partial install without gymnasium
        return
    register_envs()


_register()

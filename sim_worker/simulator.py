"""The resident-scene MuJoCo simulator behind the ``SceneSimulator`` protocol.

One instance keeps ONE scene resident: MjModel, MjData, an offscreen Renderer, the occupancy
grid and its cached geodesic fields are built when a scene is loaded and reused for every
episode in it; an episode reset only moves the robot, the people and the camera. Physics is
apart from tasks: this module knows poses, contacts and pixels, never goals or rewards.

Rendering is offscreen: ``MUJOCO_GL`` defaults to ``egl`` (Mesa works on CPU-only machines);
``osmesa`` is the fallback a user selects with ``MUJOCO_GL=osmesa``. If neither works the
error says what to install.

Offers:
    MujocoSceneSimulator, ExecOutcome, RenderError, Timings.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402  (MUJOCO_GL must be set first)

from sim_worker.embodiment import (  # noqa: E402
    EMBODIMENTS,
    CameraPose,
    Embodiment,
    TrajectoryFollower,
    wrap_angle,
)
from sim_worker.mjcf import NUM_PEOPLE, TIMESTEP, scene_xml  # noqa: E402
from sim_worker.navmesh import NavGrid  # noqa: E402
from sim_worker.scenes import GENERATOR_VERSION, SceneSpec, generate_scene  # noqa: E402

__all__ = [
    "ExecOutcome",
    "MujocoSceneSimulator",
    "RenderError",
    "SceneAssets",
    "SceneCache",
    "Timings",
]

CONTROL_EVERY = 2  # physics steps per follower update
PLAN_MARGIN = 0.15  # m of clearance beyond the robot radius on the planning grid


class RenderError(RuntimeError):
    """Offscreen rendering is unavailable."""


@dataclass
class Timings:
    """Accumulated wall time (s) per part of the work, and counters."""

    build: float = 0.0
    physics: float = 0.0
    follower: float = 0.0
    render: float = 0.0
    scene_loads: int = 0
    decisions: int = 0


@dataclass(frozen=True)
class ExecOutcome:
    """What executing one decision did.

    Attributes:
        collision: The robot touched a wall, furniture or a person.
        hit_person: The contact was with a person.
        start: World pose ``(x, y, theta)`` before.
        end: World pose after.
        path: ``[S, 2]`` world positions at each follower update (for path length and nDTW).
    """

    collision: bool
    hit_person: bool
    start: np.ndarray
    end: np.ndarray
    path: np.ndarray

    @property
    def moved(self) -> float:
        """Straight-line displacement (m)."""
        return float(np.linalg.norm(self.end[:2] - self.start[:2]))

    @property
    def turned(self) -> float:
        """Heading change (rad), wrapped."""
        return float(wrap_angle(self.end[2] - self.start[2]))


@dataclass(frozen=True)
class SceneAssets:
    """CPU-side assets of a scene, shared by every simulator of a worker."""

    spec: SceneSpec
    xml: str
    grid: NavGrid
    scene_hash: str


class SceneCache:
    """Keeps ONE scene's assets resident (layout, MJCF, occupancy grid and its fields)."""

    def __init__(self) -> None:
        self._assets: SceneAssets | None = None
        self.builds = 0

    def get(self, scene_id: str, embodiment: Embodiment, width: int, height: int) -> SceneAssets:
        """The assets of ``scene_id``, built if another scene (or none) is resident."""
        a = self._assets
        if a is not None and a.spec.scene_id == scene_id:
            return a
        spec = generate_scene(scene_id)
        xml = scene_xml(spec, embodiment, width, height)
        grid = NavGrid.from_scene(spec, robot_radius=embodiment.radius + PLAN_MARGIN)
        digest = hashlib.sha256(f"gen{GENERATOR_VERSION}\n{xml}".encode()).hexdigest()[:16]
        self._assets = SceneAssets(spec, xml, grid, digest)
        self.builds += 1
        return self._assets


@dataclass
class _Resident:
    spec: SceneSpec
    model: mujoco.MjModel
    data: mujoco.MjData
    renderer: mujoco.Renderer
    grid: NavGrid
    scene_hash: str
    robot_geom: int
    robot_body: int
    person_geoms: list[list[int]] = field(default_factory=list)


class MujocoSceneSimulator:
    """A MuJoCo world holding one resident scene.

    Args:
        embodiment: ``"wheeled"`` or ``"legged"`` (or an :class:`Embodiment`).
        width: Render width (px).
        height: Render height (px).
        dt: Seconds between waypoints of a decoded chunk.
        decision_period: Seconds of a chunk executed per decision.
        cache: Shared scene assets (one per worker); a private one by default.
    """

    def __init__(
        self,
        embodiment: str | Embodiment = "wheeled",
        width: int = 96,
        height: int = 96,
        dt: float = 0.2,
        decision_period: float = 1.0,
        cache: SceneCache | None = None,
    ) -> None:
        if isinstance(embodiment, str):
            if embodiment not in EMBODIMENTS:
                raise ValueError(
                    f"embodiment: expected one of {list(EMBODIMENTS)}, got {embodiment!r}"
                )
            embodiment = EMBODIMENTS[embodiment]
        self.embodiment = embodiment
        self.width, self.height = width, height
        self.dt, self.decision_period = dt, decision_period
        self.follower = TrajectoryFollower(embodiment, dt)
        self.timings = Timings()
        self.cache = cache if cache is not None else SceneCache()
        self._res: _Resident | None = None
        self._camera = CameraPose(embodiment.cam_fovy, embodiment.cam_height, 0.0)

    # --- scene residency -------------------------------------------------------------------

    def load_scene(self, scene_id: str) -> bool:
        """Make ``scene_id`` resident; returns True if it was built (False if already resident).

        The layout, MJCF and occupancy grid (with its cached geodesic fields) come from the
        shared :class:`SceneCache`, so several simulators of one worker (the G rollouts of a
        job) build them once; model, data and renderer are this simulator's own.
        """
        if self._res is not None and self._res.spec.scene_id == scene_id:
            return False
        start = time.perf_counter()
        assets = self.cache.get(scene_id, self.embodiment, self.width, self.height)
        model = mujoco.MjModel.from_xml_string(assets.xml)
        data = mujoco.MjData(model)
        if self._res is not None:
            self._res.renderer.close()
        try:
            renderer = mujoco.Renderer(model, self.height, self.width)
        except Exception as exc:  # mujoco raises plain Exceptions for GL failures
            raise RenderError(
                f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: "
                f"{exc}. "
                "Install Mesa's EGL (Debian: libegl1 libgl1) for MUJOCO_GL=egl, or OSMesa "
                "(libosmesa6) and set MUJOCO_GL=osmesa. MUJOCO_GL must be set before mujoco is "
                "first imported (importing sim_worker first does that)."
            ) from exc
        robot_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "robot_body")
        robot_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot")
        person_geoms = [
            [
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"person{i}_{p}")
                for p in ("torso", "legs", "head")
            ]
            for i in range(NUM_PEOPLE)
        ]
        self._res = _Resident(
            assets.spec,
            model,
            data,
            renderer,
            assets.grid,
            assets.scene_hash,
            robot_geom,
            robot_body,
            person_geoms,
        )
        self.timings.build += time.perf_counter() - start
        self.timings.scene_loads += 1
        return True

    @property
    def resident(self) -> _Resident:
        """The resident scene (raises if none is loaded)."""
        if self._res is None:
            raise RuntimeError("no scene loaded: call load_scene(scene_id) first")
        return self._res

    @property
    def spec(self) -> SceneSpec:
        """Layout of the resident scene."""
        return self.resident.spec

    @property
    def grid(self) -> NavGrid:
        """Occupancy grid of the resident scene."""
        return self.resident.grid

    @property
    def scene_hash(self) -> str:
        """Hash of the resident scene's content (changes whenever the MJCF would)."""
        return self.resident.scene_hash

    def geom_id(self, name: str) -> int:
        """Id of a named geom of the resident model (-1 if absent)."""
        return int(mujoco.mj_name2id(self.resident.model, mujoco.mjtObj.mjOBJ_GEOM, name))

    # --- state ---------------------------------------------------------------------------

    def set_camera(self, cam: CameraPose) -> None:
        """Set the egocentric camera (FOV, height, pitch) for the coming episode."""
        r = self.resident
        cid = 0
        r.model.cam_fovy[cid] = cam.fovy
        r.model.cam_pos[cid] = (0.05, 0.0, cam.height)
        # base orientation: camera -z along body +x, camera y up; then pitch about camera x
        base = np.zeros(4)
        mujoco.mju_mat2Quat(base, np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], float).ravel())
        pitch = np.zeros(4)
        mujoco.mju_axisAngle2Quat(pitch, np.array([1.0, 0, 0]), np.radians(cam.pitch))
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, base, pitch)
        r.model.cam_quat[cid] = quat
        self._camera = cam

    def set_pose(self, pose: np.ndarray) -> None:
        """Teleport the robot to world ``(x, y, theta)`` at rest."""
        r = self.resident
        r.data.qpos[:3] = pose
        r.data.qvel[:] = 0.0
        r.data.ctrl[:] = 0.0
        mujoco.mj_forward(r.model, r.data)

    def pose(self) -> np.ndarray:
        """Robot world pose ``(x, y, theta)``."""
        q = self.resident.data.qpos
        return np.array([q[0], q[1], float(wrap_angle(q[2]))])

    def set_person(
        self,
        index: int,
        xy: np.ndarray | None,
        yaw: float = 0.0,
        shirt: tuple[float, float, float, float] | None = None,
    ) -> None:
        """Place person ``index`` at ``xy`` facing ``yaw`` (None parks it out of sight)."""
        r = self.resident
        body = r.model.body(f"person{index}")
        mocap = int(r.model.body_mocapid[body.id])
        if xy is None:
            r.data.mocap_pos[mocap] = (-5 - 2 * index, -5, -5)
        else:
            r.data.mocap_pos[mocap] = (xy[0], xy[1], 0.0)
            r.data.mocap_quat[mocap] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        if shirt is not None:
            r.model.geom_rgba[r.person_geoms[index][0]] = shirt

    # --- execution -----------------------------------------------------------------------

    def execute(
        self, waypoints: np.ndarray, on_control: Callable[[float], None] | None = None
    ) -> ExecOutcome:
        """Run the first ``decision_period`` seconds of a chunk through the follower.

        Args:
            waypoints: ``[T, 3]`` waypoints ``(x, y, theta)`` in the robot frame at the start.
            on_control: Called with the elapsed time at every follower update (tasks move people).

        Returns:
            The outcome, with collisions from MuJoCo contacts.
        """
        r = self.resident
        m, d = r.model, r.data
        start = self.pose()
        self.follower.start(start, np.asarray(waypoints, dtype=np.float64))
        n_steps = int(round(self.decision_period / TIMESTEP))
        collision = hit_person = False
        person_ids = {g for gs in r.person_geoms for g in gs}
        path = [start[:2].copy()]
        for i in range(n_steps):
            if i % CONTROL_EVERY == 0:
                t0 = time.perf_counter()
                t = i * TIMESTEP
                if on_control is not None:
                    on_control(t)
                d.ctrl[:] = self.follower.command(self.pose(), t)
                self.timings.follower += time.perf_counter() - t0
            t0 = time.perf_counter()
            mujoco.mj_step(m, d)
            if d.ncon:
                collision = True
                for c in d.contact[: d.ncon]:
                    if c.geom1 in person_ids or c.geom2 in person_ids:
                        hit_person = True
            self.timings.physics += time.perf_counter() - t0
            if i % CONTROL_EVERY == CONTROL_EVERY - 1:
                path.append(d.qpos[:2].copy())
        if on_control is not None:
            on_control(n_steps * TIMESTEP)
        d.ctrl[:] = 0.0
        d.qvel[:] = 0.0
        self.timings.decisions += 1
        return ExecOutcome(collision, hit_person, start, self.pose(), np.asarray(path))

    # --- sensing -------------------------------------------------------------------------

    def render(self) -> np.ndarray:
        """Egocentric RGB ``[H, W, 3]`` uint8."""
        r = self.resident
        t0 = time.perf_counter()
        mujoco.mj_forward(r.model, r.data)
        r.renderer.update_scene(r.data, camera="ego")
        img = r.renderer.render()
        self.timings.render += time.perf_counter() - t0
        return img

    def render_topdown(self, size: int = 256) -> np.ndarray:
        """A bird's-eye RGB image of the whole scene (for visualisation), ``[size, size, 3]``."""
        r = self.resident
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = (r.spec.width / 2, r.spec.depth / 2, 0)
        cam.distance = 1.25 * max(r.spec.width, r.spec.depth)
        cam.elevation, cam.azimuth = -90.0, 90.0
        with mujoco.Renderer(r.model, min(size, self.height), min(size, self.width)) as renderer:
            renderer.update_scene(r.data, camera=cam)
            return renderer.render()

    def camera_params(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(cam_pos [3], cam_xmat [9], fovy_deg)`` of the egocentric camera now."""
        r = self.resident
        mujoco.mj_kinematics(r.model, r.data)
        mujoco.mj_camlight(r.model, r.data)
        return r.data.cam_xpos[0].copy(), r.data.cam_xmat[0].copy(), float(r.model.cam_fovy[0])

    def hfov_deg(self) -> float:
        """Horizontal field of view (deg) of the egocentric camera."""
        fovy = np.radians(float(self.resident.model.cam_fovy[0]))
        return float(np.degrees(2 * np.arctan(np.tan(fovy / 2) * self.width / self.height)))

    def line_of_sight(self, target: np.ndarray, target_geoms: set[int] | None = None) -> bool:
        """Whether a ray from the camera reaches ``target`` unobstructed.

        A hit on one of ``target_geoms`` (the target's own geometry) counts as seeing it.
        """
        r = self.resident
        pos, _, _ = self.camera_params()
        vec = np.asarray(target, dtype=np.float64) - pos
        dist = float(np.linalg.norm(vec))
        if dist < 1e-6:
            return True
        geomid = np.array([-1], dtype=np.int32)
        hit = mujoco.mj_ray(r.model, r.data, pos, vec / dist, None, 1, r.robot_body, geomid)
        if hit < 0 or hit >= dist - 0.05:
            return True
        return target_geoms is not None and int(geomid[0]) in target_geoms

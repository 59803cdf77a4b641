"""Pictures of episodes: egocentric frames with the pointing labels, and a top-down map.

``render_episode`` drives an episode with the oracle and writes a PNG contact sheet (frames
with the affordance point in cyan and the object point in magenta, and the map with the
path) or an animated GIF (frame and map side by side per decision).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from sim_worker.env import NavEnv

__all__ = ["draw_points", "render_episode", "topdown_map"]

CYAN, MAGENTA = (0, 230, 255), (255, 0, 220)


def draw_points(frame: np.ndarray, apos_uv, opos_uv, scale: int = 3) -> Image.Image:
    """Upscale a frame and mark the affordance (cyan) and object (magenta) points."""
    img = Image.fromarray(frame).resize(
        (frame.shape[1] * scale, frame.shape[0] * scale), Image.NEAREST
    )
    draw = ImageDraw.Draw(img)
    for uv, color in ((apos_uv, CYAN), (opos_uv, MAGENTA)):
        if uv is not None:
            x, y = uv[0] * img.width, uv[1] * img.height
            draw.ellipse((x - 6, y - 6, x + 6, y + 6), outline=color, width=3)
            draw.line((x - 9, y, x + 9, y), fill=color, width=1)
            draw.line((x, y - 9, x, y + 9), fill=color, width=1)
    return img


def topdown_map(env: NavEnv, path: np.ndarray, size: int = 288) -> Image.Image:
    """Occupancy map (walls dark, furniture grey) with the executed path and the robot."""
    grid = env.sim.grid
    occ = grid.occupied[::-1]  # rows grow with y; flip so +y is up
    img = np.where(occ[..., None], 60, 235).astype(np.uint8).repeat(3, axis=-1)
    img[~occ & ~grid.free[::-1]] = (205, 205, 205)
    pil = Image.fromarray(img)
    scale = size / max(pil.width, pil.height)
    pil = pil.resize((int(pil.width * scale), int(pil.height * scale)), Image.NEAREST)
    draw = ImageDraw.Draw(pil)
    h = grid.occupied.shape[0]

    def px(p: np.ndarray) -> tuple[float, float]:
        col = (p[0] - grid.origin[0]) / grid.res
        row = h - (p[1] - grid.origin[1]) / grid.res
        return col * scale, row * scale

    for obj in env.sim.spec.objects:
        x, y = px(np.array(obj.pos))
        rgb = tuple(int(255 * c) for c in obj.rgba[:3])
        draw.rectangle((x - 3, y - 3, x + 3, y + 3), fill=rgb)
    if len(path) > 1:
        draw.line([px(p) for p in path], fill=(220, 30, 30), width=2)
    pose = env.sim.pose()
    x, y = px(pose[:2])
    draw.ellipse((x - 5, y - 5, x + 5, y + 5), fill=(30, 60, 220))
    hx, hy = px(pose[:2] + 0.8 * np.array([np.cos(pose[2]), np.sin(pose[2])]))
    draw.line((x, y, hx, hy), fill=(30, 60, 220), width=2)
    return pil


def render_episode(
    task: str, scene_id: str, seed: int, out: str | Path, max_frames: int = 8, max_steps: int = 120
) -> dict:
    """Run an oracle episode and write it to ``out`` (``.png`` sheet or ``.gif``).

    Returns:
        The episode's metrics and instruction.
    """
    out = Path(out)
    if out.suffix.lower() not in (".png", ".gif"):
        raise ValueError(f"out: expected a .png or .gif path, got {str(out)!r}")
    env = NavEnv(task=task, scene_id=scene_id, oracle_labels=True)
    obs, info = env.reset(seed=seed)
    shots = []
    for _ in range(max_steps):
        o = info["oracle"]
        shots.append(
            (
                draw_points(obs["rgb"], o["apos_uv"], o["opos_uv"]),
                topdown_map(env, np.asarray(env.task.path)),
            )
        )
        obs, _, term, trunc, info = env.step({"waypoints": o["waypoints"], "stop": int(o["stop"])})
        if term or trunc:
            break
    final_map = topdown_map(env, np.asarray(env.task.path))
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        frames = []
        for ego, tmap in shots:
            canvas = Image.new(
                "RGB", (ego.width + tmap.width, max(ego.height, tmap.height)), "white"
            )
            canvas.paste(ego, (0, 0))
            canvas.paste(tmap, (ego.width, 0))
            frames.append(canvas)
        frames[0].save(out, save_all=True, append_images=frames[1:], duration=400, loop=0)
    else:
        pick = np.linspace(0, len(shots) - 1, min(max_frames, len(shots))).round().astype(int)
        egos = [shots[i][0] for i in pick]
        w, h = egos[0].width, egos[0].height
        cols = 4
        rows = int(np.ceil(len(egos) / cols))
        sheet = Image.new(
            "RGB", (cols * w + final_map.width, max(rows * h, final_map.height)), "white"
        )
        for i, ego in enumerate(egos):
            sheet.paste(ego, ((i % cols) * w, (i // cols) * h))
        sheet.paste(final_map, (cols * w, 0))
        ImageDraw.Draw(sheet).text((4, rows * h - 12), env.task.instruction[:90], fill=(0, 0, 0))
        sheet.save(out)
    metrics = info.get("metrics", {})
    env.close()
    return {
        "task": task,
        "scene_id": scene_id,
        "seed": seed,
        "instruction": env.task.instruction,
        "metrics": metrics,
        "out": str(out),
    }

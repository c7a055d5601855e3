"""Render the example images shipped in `jaxsparse/data/` with a small NumPy ray caster.

Scene (z up): a square checkerboard floor whose square colours drift with position (so every patch looks
different), a box with a differently patterned face per side, and a striped sphere, lit by the
sun (with shadows) and a sky. Four cameras on an arc look at the scene centre. Deterministic:
rerunning rewrites identical files.

    python tools/make_example_images.py [--output jaxsparse/data] [--width 224 --height 168]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

BOX_MIN = np.array([-0.2, -0.7, 0.0])
BOX_MAX = np.array([0.8, 0.1, 0.9])
SPHERE_CENTER = np.array([-1.0, 0.6, 0.45])
SPHERE_RADIUS = 0.45
SUN_DIRECTION = np.array([0.5, -0.35, 0.8]) / np.linalg.norm([0.5, -0.35, 0.8])
LOOK_AT = np.array([-0.1, 0.0, 0.4])
FLOOR_HALF_SIZE = 2.4
FOG_COLOR = np.array([0.78, 0.8, 0.84])
EPS = 1e-6


def look_at_camera(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation `[3, 3]` (OpenCV axes: x right, y down, z forward)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def intersect_plane(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance to the floor z = 0 (inf if missed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origins[:, 2] / dirs[:, 2]
    hit_xy = origins[:, :2] + np.where(t > EPS, t, 0.0)[:, None] * dirs[:, :2]
    inside = np.all(np.abs(hit_xy) <= FLOOR_HALF_SIZE, axis=1)
    return np.where((t > EPS) & inside, t, np.inf)


def intersect_box(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the axis-aligned box and the hit face's axis (slab method)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0 = (BOX_MIN - origins) * inv
        t1 = (BOX_MAX - origins) * inv
    t_near = np.minimum(t0, t1)
    t_far = np.maximum(t0, t1)
    entry = np.max(t_near, axis=1)
    exit_ = np.min(t_far, axis=1)
    axis = np.argmax(t_near, axis=1)
    hit = (entry <= exit_) & (entry > EPS)
    return np.where(hit, entry, np.inf), axis


def intersect_sphere(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    offset = origins - SPHERE_CENTER
    b = np.sum(offset * dirs, axis=1)
    c = np.sum(offset * offset, axis=1) - SPHERE_RADIUS**2
    disc = b * b - c
    root = np.sqrt(np.maximum(disc, 0.0))
    t = -b - root
    t = np.where(t > EPS, t, -b + root)
    return np.where((disc > 0) & (t > EPS), t, np.inf)


def floor_albedo(points: np.ndarray) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    checker = (np.floor(x / 0.4) + np.floor(y / 0.4)) % 2
    base = np.stack(
        [0.6 + 0.2 * np.sin(0.9 * x), 0.55 + 0.2 * np.cos(0.8 * y), 0.5 + 0.15 * np.sin(0.7 * (x - y))],
        axis=1,
    )
    return np.clip(base * (0.45 + 0.55 * checker[:, None]), 0.0, 1.0)


def box_albedo(points: np.ndarray, axis: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    local = (points - BOX_MIN) / (BOX_MAX - BOX_MIN)
    face_colors = np.array(
        [
            [0.85, 0.25, 0.2], [0.2, 0.45, 0.85], [0.95, 0.8, 0.2],
            [0.3, 0.75, 0.35], [0.75, 0.35, 0.8], [0.9, 0.55, 0.2],
        ]
    )
    side = (dirs[np.arange(len(dirs)), axis] > 0).astype(int)
    face = 2 * axis + side
    # two in-face coordinates per face axis
    u = np.where(axis == 0, local[:, 1], local[:, 0])
    v = np.where(axis == 2, local[:, 1], local[:, 2])
    pattern = np.select(
        [face % 3 == 0, face % 3 == 1],
        [(np.floor(u * 5) + np.floor(v * 5)) % 2, (np.floor(u * 8 + v * 3) % 2)],
        default=((u - 0.5) ** 2 + (v - 0.5) ** 2 < 0.09).astype(float),
    )
    return face_colors[face] * (0.55 + 0.45 * pattern[:, None])


def sphere_albedo(points: np.ndarray) -> np.ndarray:
    local = points - SPHERE_CENTER
    longitude = np.arctan2(local[:, 1], local[:, 0])
    stripes = (np.floor(longitude / (np.pi / 6)) % 2)[:, None]
    return np.where(stripes > 0, [0.95, 0.95, 0.9], [0.15, 0.55, 0.6])


def normals(points: np.ndarray, kind: np.ndarray, axis: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    result = np.zeros_like(points)
    result[kind == 0] = [0.0, 0.0, 1.0]
    box = kind == 1
    box_normal = np.zeros((box.sum(), 3))
    sign = -np.sign(dirs[box, axis[box]])
    box_normal[np.arange(box.sum()), axis[box]] = sign
    result[box] = box_normal
    sphere = kind == 2
    result[sphere] = (points[sphere] - SPHERE_CENTER) / SPHERE_RADIUS
    return result


def trace(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] for each ray `[N, 3]`."""
    box_t, box_axis, sphere_t = _box_and_sphere(origins, dirs)
    distances = np.stack([intersect_plane(origins, dirs), box_t, sphere_t], axis=1)
    kind = np.argmin(distances, axis=1)
    t = distances[np.arange(len(dirs)), kind]
    hit = np.isfinite(t)
    sky = np.clip(0.65 + 0.35 * dirs[:, 2:3], 0.0, 1.0) * np.array([0.55, 0.7, 0.95])
    points = origins + np.where(hit, t, 0.0)[:, None] * dirs
    albedo = np.zeros_like(points)
    albedo[kind == 0] = floor_albedo(points[kind == 0])
    albedo[kind == 1] = box_albedo(points[kind == 1], box_axis[kind == 1], dirs[kind == 1])
    albedo[kind == 2] = sphere_albedo(points[kind == 2])
    normal = normals(points, kind, box_axis, dirs)
    shadow_origins = points + 1e-4 * normal
    shadow_dirs = np.broadcast_to(SUN_DIRECTION, points.shape)
    box_t, _, sphere_t = _box_and_sphere(shadow_origins, shadow_dirs)
    lit = ~(np.isfinite(box_t) | np.isfinite(sphere_t))
    diffuse = np.maximum(normal @ SUN_DIRECTION, 0.0) * lit
    color = albedo * (0.35 + 0.75 * diffuse[:, None])
    fog = np.exp(-np.where(hit, t, 0.0) / 25.0)[:, None]
    color = fog * color + (1.0 - fog) * FOG_COLOR
    return np.where(hit[:, None], np.clip(color, 0.0, 1.0), sky)


def _box_and_sphere(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    box_t, box_axis = intersect_box(origins, dirs)
    return box_t, box_axis, intersect_sphere(origins, dirs)


def render(eye: np.ndarray, width: int, height: int, fov_x_deg: float, supersample: int) -> np.ndarray:
    """uint8 `[height, width, 3]` from a pinhole camera at `eye` looking at the scene centre."""
    rotation = look_at_camera(eye, LOOK_AT)
    focal = (width / 2) / np.tan(np.radians(fov_x_deg) / 2)
    offsets = (np.arange(supersample) + 0.5) / supersample
    xs = (np.arange(width)[:, None] + offsets[None]).reshape(-1)
    ys = (np.arange(height)[:, None] + offsets[None]).reshape(-1)
    px, py = np.meshgrid(xs, ys)
    rays = np.stack([(px - width / 2) / focal, (py - height / 2) / focal, np.ones_like(px)], axis=-1)
    dirs = rays.reshape(-1, 3) @ rotation.T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    colors = trace(np.broadcast_to(eye, dirs.shape), dirs)
    colors = colors.reshape(height, supersample, width, supersample, 3).mean(axis=(1, 3))
    return np.round(colors * 255.0).astype(np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_output = Path(__file__).resolve().parents[1] / "jaxsparse" / "data"
    parser.add_argument("--output", type=Path, default=default_output)
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--height", type=int, default=168)
    parser.add_argument("--views", type=int, default=4)
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    cameras = {}
    for index, azimuth in enumerate(np.linspace(-35.0, 35.0, args.views)):
        angle = np.radians(azimuth - 90.0)
        eye = np.array([3.4 * np.cos(angle), 3.4 * np.sin(angle), 2.3])
        image = render(eye, args.width, args.height, fov_x_deg=60.0, supersample=3)
        name = f"view_{index:02d}.png"
        Image.fromarray(image).save(args.output / name, optimize=True)
        cameras[name] = {"eye": eye.round(6).tolist(), "look_at": LOOK_AT.tolist(), "fov_x_deg": 60.0}
        print(f"wrote {args.output / name} ({(args.output / name).stat().st_size / 1024:.1f} KB)")
    print(json.dumps(cameras, indent=1))


if __name__ == "__main__":
    main()

"""Held-out scene families: their own layouts, motions, textures and sensor settings.

They exist to measure generalisation, so none of their code is shared with the training data:
no function of ``randomized.py`` and none of the classic generator's scene, motion or texture
functions is called here (``tests/test_synth_families.py`` traces the calls). What they share
with training is the physics: the ray caster, the event simulator and the ground truth of
``tes_export.synth``. They are never used for training or model selection.

- ``heldout-walls``: fronto-parallel boards at several depths before a wall; the camera
  translates at constant velocity, without rotation. Striped and checkered textures.
- ``heldout-corridor``: two side walls, floor, ceiling and an end wall; the camera moves forward
  at constant speed, yawing slowly. Cell (Voronoi) textures.
- ``heldout-orbit``: spheres and cubes standing on a floor in front of a far wall; the camera
  swings on a circular arc around them, turning to keep them in view (rotation-dominated flow).
  Mixed textures, hot pixels.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..synth import Primitive, Scene, SynthConfig, Trajectory, _rotation, make_camera

TEX = 256  # texture side (power of two, as Scene requires)


# --------------------------------------------------------------------------------------------
# Textures (own generators: gratings and cells)
# --------------------------------------------------------------------------------------------


def _box_blur(tex: np.ndarray, passes: int = 2) -> np.ndarray:
    """Periodic 3x3 box blur, repeated: edges span about a texel."""
    for _ in range(passes):
        tex = sum(np.roll(np.roll(tex, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9.0
    return tex


def _to_log_intensity(tex: np.ndarray, rng: np.random.Generator, lo: float, hi: float) -> np.ndarray:
    tex = (tex - tex.mean()) / max(float(tex.std()), 1e-6)
    return np.clip(math.log(rng.uniform(0.1, 0.4)) + rng.uniform(lo, hi) * tex, math.log(0.02), 0.0).astype(np.float32)


def grating_texture(rng: np.random.Generator) -> np.ndarray:
    """2-4 square or sine gratings of random orientation and period (periodic on the tile)."""
    yy, xx = np.mgrid[0:TEX, 0:TEX] / TEX
    tex = np.zeros((TEX, TEX))
    for _ in range(int(rng.integers(2, 5))):
        kx, ky = rng.integers(-24, 25, 2)  # integer cycles per tile keep it periodic
        if kx == 0 and ky == 0:
            kx = 8
        wave = np.sin(2 * np.pi * (kx * xx + ky * yy) + rng.uniform(0, 2 * np.pi))
        tex += rng.uniform(0.4, 1.0) * (np.sign(wave) if rng.random() < 0.6 else wave)
    return _to_log_intensity(_box_blur(tex), rng, 0.3, 0.8)


def cell_texture(rng: np.random.Generator) -> np.ndarray:
    """Voronoi cells of random intensity (periodic distances), with dark borders."""
    n = int(rng.integers(40, 160))
    seeds = rng.uniform(0, TEX, (n, 2))
    values = rng.standard_normal(n)
    yy, xx = np.mgrid[0:TEX, 0:TEX].astype(np.float64)
    best = np.full((TEX, TEX), np.inf)
    second = np.full((TEX, TEX), np.inf)
    label = np.zeros((TEX, TEX), np.int64)
    for k, (sy, sx) in enumerate(seeds):
        dy = np.abs(yy - sy)
        dx = np.abs(xx - sx)
        d = np.minimum(dy, TEX - dy) ** 2 + np.minimum(dx, TEX - dx) ** 2
        closer = d < best
        second = np.where(closer, best, np.minimum(second, d))
        label = np.where(closer, k, label)
        best = np.where(closer, d, best)
    tex = values[label] - 1.5 * (np.sqrt(second) - np.sqrt(best) < 1.5)
    return _to_log_intensity(_box_blur(tex, 1), rng, 0.4, 0.9)


# --------------------------------------------------------------------------------------------
# Families: each returns (config, scene, trajectory)
# --------------------------------------------------------------------------------------------


def _times(cfg: SynthConfig) -> tuple[np.ndarray, np.ndarray]:
    steps = cfg.duration_us // cfg.render_step_us
    us = (np.arange(steps + 1) * cfg.render_step_us).astype(np.int64)
    return us, us * 1e-6


def _board(centre, half_w, half_h, z_px_texel, focal, texture, prims, textures) -> None:
    prims.append(Primitive("rect", np.asarray(centre, float), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                           half_w, half_h, texel_m=z_px_texel * centre[2] / focal))
    textures.append(texture)


def walls(base: SynthConfig, rng: np.random.Generator):
    cfg = dataclasses.replace(base, contrast=0.2, contrast_sigma=0.02, refractory_us=1000, noise_rate_hz=0.1)
    cam = make_camera(cfg)
    fb = cam.focal_baseline
    us, t = _times(cfg)
    # Constant velocity, mostly sideways, no rotation.
    v = np.array([rng.choice([-1, 1]) * rng.uniform(0.25, 0.75), rng.uniform(-0.1, 0.1), 0.0]) * (cfg.baseline_m / 0.25)
    centre = t[:, None] * v[None, :]
    rotation = np.repeat(np.eye(3)[None], len(t), 0)
    prims: list[Primitive] = []
    textures: list[np.ndarray] = []
    d_wall = rng.uniform(3.0, 6.0)
    z_wall = fb / d_wall
    prims.append(Primitive("plane", np.array([0.0, 0.0, z_wall]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                           0.0, 0.0, texel_m=1.5 * z_wall / cam.focal))
    textures.append(grating_texture(rng))
    d_top = rng.uniform(14.0, 24.0)
    mid = centre[len(t) // 2]
    for d in np.sort(rng.uniform(d_wall + 2.0, d_top, int(rng.integers(3, 6)))):
        z = fb / d
        hw = rng.uniform(0.1, 0.3) * cam.width * z / cam.focal
        hh = hw * rng.uniform(0.6, 1.4)
        x = mid[0] + rng.uniform(-0.4, 0.4) * cam.width * z / cam.focal
        y = mid[1] + rng.uniform(-0.3, 0.3) * cam.height * z / cam.focal
        _board([x, y, z], hw, hh, rng.uniform(1.0, 2.0), cam.focal, grating_texture(rng), prims, textures)
    return cfg, Scene(tuple(prims), np.stack(textures)), Trajectory(us, rotation, centre)


def corridor(base: SynthConfig, rng: np.random.Generator):
    cfg = dataclasses.replace(base, contrast=0.3, contrast_sigma=0.05, refractory_us=300, noise_rate_hz=1.0)
    cam = make_camera(cfg)
    fb = cam.focal_baseline
    us, t = _times(cfg)
    # Wall distances from the disparity they reach at the image border: d = f b |dx| / a.
    half_x, half_y = cam.cx / cam.focal, cam.cy / cam.focal
    a_left = fb * half_x / rng.uniform(16.0, 30.0)
    a_right = fb * half_x / rng.uniform(16.0, 30.0)
    h_floor = fb * half_y / rng.uniform(12.0, 26.0)
    h_ceil = fb * half_y / rng.uniform(10.0, 20.0)
    speed = rng.uniform(0.6, 1.6) * (cfg.baseline_m / 0.25)
    yaw_amp, yaw_freq = rng.uniform(0.02, 0.06), rng.uniform(1.0, 3.0)
    yaw = yaw_amp * np.sin(yaw_freq * t)
    centre = np.stack([np.zeros_like(t), np.zeros_like(t), speed * t], -1)
    rotation = _rotation(np.zeros_like(t), yaw, np.zeros_like(t))
    z_end = speed * t[-1] + fb / rng.uniform(1.0, 2.5)
    ex, ey, ez = np.eye(3)
    specs = [
        ("plane", [-a_left, 0, 0], ez, ey, a_left),
        ("plane", [a_right, 0, 0], ez, ey, a_right),
        ("plane", [0, h_floor, 0], ex, ez, h_floor),
        ("plane", [0, -h_ceil, 0], ex, ez, h_ceil),
        ("plane", [0, 0, z_end], ex, ey, z_end),
    ]
    prims = [Primitive(s, np.asarray(o, float), u, v, 0.0, 0.0, texel_m=1.2 * dist * 2.0 / cam.focal)
             for s, o, u, v, dist in specs]
    textures = [cell_texture(rng) for _ in prims]
    return cfg, Scene(tuple(prims), np.stack(textures)), Trajectory(us, rotation, centre)


def _cube(centre: np.ndarray, half: float, spin: float, texel_m: float, tex_fn, rng, prims, textures) -> None:
    r = _rotation(np.array([0.0]), np.array([spin]), np.array([0.0]))[0]
    axes = [r[:, 0], r[:, 1], r[:, 2]]
    for i in range(3):
        u, v = axes[(i + 1) % 3], axes[(i + 2) % 3]
        for sign in (-1.0, 1.0):
            prims.append(Primitive("rect", centre + sign * half * axes[i], u, v, half, half, texel_m=texel_m))
            textures.append(tex_fn(rng))


def orbit(base: SynthConfig, rng: np.random.Generator):
    cfg = dataclasses.replace(base, contrast=0.15, contrast_sigma=0.03, refractory_us=100, noise_rate_hz=0.5,
                              hot_pixel_fraction=0.001, hot_pixel_rate_hz=50.0)
    cam = make_camera(cfg)
    fb = cam.focal_baseline
    us, t = _times(cfg)
    d_centre = rng.uniform(8.0, 18.0)
    radius = fb / d_centre  # camera-to-cluster distance
    target = np.array([0.0, 0.0, radius])
    # Swing on the circle around the target, facing it: theta(t) = A sin(2 pi t / P).
    amp, period = rng.uniform(0.12, 0.3), rng.uniform(1.5, 3.0)
    theta = amp * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    centre = target[None] + radius * np.stack([np.sin(theta), np.zeros_like(theta), -np.cos(theta)], -1)
    rotation = _rotation(np.zeros_like(theta), -theta, np.zeros_like(theta))
    prims: list[Primitive] = []
    textures: list[np.ndarray] = []
    ground = 0.35 * radius
    prims.append(Primitive("plane", np.array([0.0, ground, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]),
                           0.0, 0.0, texel_m=2.0 * radius / cam.focal))
    textures.append(grating_texture(rng))
    z_wall = radius * rng.uniform(2.0, 3.5)
    prims.append(Primitive("plane", np.array([0.0, 0.0, z_wall]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                           0.0, 0.0, texel_m=1.5 * z_wall / cam.focal))
    textures.append(cell_texture(rng))
    for _ in range(int(rng.integers(3, 7))):
        size = rng.uniform(0.06, 0.14) * radius
        pos = target + np.array([rng.uniform(-0.35, 0.35) * radius, ground - size, rng.uniform(-0.3, 0.3) * radius])
        tex_fn = grating_texture if rng.random() < 0.5 else cell_texture
        if rng.random() < 0.5:
            prims.append(Primitive("sphere", pos, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), size, size,
                                   texel_m=1.2 * radius / cam.focal))
            textures.append(tex_fn(rng))
        else:
            _cube(pos, size, rng.uniform(0, np.pi / 2), 1.2 * radius / cam.focal, tex_fn, rng, prims, textures)
    return cfg, Scene(tuple(prims), np.stack(textures)), Trajectory(us, rotation, centre)


FAMILIES = {"heldout-walls": walls, "heldout-corridor": corridor, "heldout-orbit": orbit}

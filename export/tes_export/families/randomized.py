"""The training family ``randomized``: every sequence draws its own sensor, layout, textures and motion.

Only this module's code (plus the shared renderer, event simulator and ground truth of
``tes_export.synth``) makes training data; the held-out families of ``heldout.py`` use none of
it. The distributions are listed in docs/synthetic.md ("Families").
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .. import synth
from ..synth import Primitive, Scene, StereoCamera, SynthConfig, Trajectory

LAYOUTS = ("objects", "clutter", "slanted", "planes")
LAYOUT_WEIGHTS = (0.45, 0.2, 0.2, 0.15)
# Nearest disparity of a sequence, as a share of max_disp: half small (a 72x96 view of an MVSEC-like
# scene has disparities of a few pixels), half up to the network's range.
NEAR_SHARE = ((6 / 48, 24 / 48), (24 / 48, 44 / 48))
# Back plane disparity: far (p FAR_BACKGROUND_P), near (p SynthConfig.near_back_plane_p: a share
# of d_near), else a few pixels up to 0.4 d_near. Without the near case two thirds of the training
# pixels are under 8 px (docs/synthetic.md).
FAR_BACKGROUND_P = 0.2
NEAR_BACK_PLANE_SHARE = (0.4, 0.75)
# Side walls (p SynthConfig.side_walls_p): vertical planes beside the camera, up to SIDE_WALL_YAW
# off its axis, nearest at the image border (SIDE_WALL_SHARE of d_near). Floors and ceilings recede
# vertically and the slanted layout stops at 60 degrees: without them no training surface is seen
# at a grazing angle from the side, as a corridor's or a street's walls are.
SIDE_WALL_YAW = math.radians(25.0)
SIDE_WALL_SHARE = (0.5, 0.95)


def loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def draw_config(base: SynthConfig, rng: np.random.Generator) -> SynthConfig:
    """Sensor settings: focal length, contrast threshold and its spread, refractory period, noise, hot pixels."""
    c = loguniform(rng, 0.12, 0.6)
    hot = 0.0 if rng.random() < 0.5 else float(rng.uniform(0.0, 0.003))
    return dataclasses.replace(
        base,
        focal_px=base.focal * float(rng.uniform(0.6, 1.5)),
        contrast=c,
        contrast_sigma=float(rng.uniform(0.0, 0.3)) * c,
        refractory_us=int(round(loguniform(rng, 30, 3000))),
        noise_rate_hz=loguniform(rng, 0.01, 3.0),
        hot_pixel_fraction=hot,
        hot_pixel_rate_hz=loguniform(rng, 5.0, 100.0),
    )


def random_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Log-intensity texture of random contrast, brightness, scale mix and blob count (periodic)."""
    coarse = synth._smooth_periodic(rng.standard_normal((size, size)), rng.uniform(3.0, 12.0))
    fine = synth._smooth_periodic(rng.standard_normal((size, size)), rng.uniform(0.8, 2.5))
    w_fine = rng.uniform(0.1, 1.0)
    tex = coarse / coarse.std() + w_fine * fine / fine.std()
    synth.add_blobs(tex, rng, int(rng.integers(0, 60)), radius=(2, 20), aspect_min=0.2, amplitude=(0.5, 2.5))
    tex = synth._smooth_periodic(tex, rng.uniform(0.5, 1.0))
    tex = (tex - tex.mean()) / tex.std()
    mean = math.log(rng.uniform(0.08, 0.5))
    std = rng.uniform(0.15, 1.0)  # low-contrast surfaces give sparse events, high-contrast dense
    return np.clip(mean + std * tex, math.log(0.01), 0.0).astype(np.float32)


def random_motion(cfg: SynthConfig, rng: np.random.Generator, scale_m: float) -> Trajectory:
    """Ego-motion with random direction mix, rotation, speed and pauses.

    Per axis a sum of three sinusoids (summed amplitude: a Dirichlet share of 0.3-1.0 ``scale_m``),
    a forward or backward drift, rotations up to 0.12 rad per axis; traversed through a time warp
    whose rate alternates between slow phases (0-0.3, standing still included) and fast phases
    (0.5-1.2), all times a per-sequence speed factor (0.3-2, log-uniform).
    """
    steps = cfg.duration_us // cfg.render_step_us
    dt = cfg.render_step_us * 1e-6
    t = np.arange(steps + 1, dtype=np.float64) * dt
    speed = loguniform(rng, 0.3, 2.0)
    rate = np.empty_like(t)
    pos, fast = 0, bool(rng.integers(2))
    while pos < len(t):
        seg = int(rng.uniform(0.2, 0.9) / dt)
        rate[pos:pos + seg] = speed * (rng.uniform(0.5, 1.2) if fast else rng.uniform(0.0, 0.3))
        pos, fast = pos + seg, not fast
    half = max(1, int(0.06 / dt))
    kernel = 0.5 - 0.5 * np.cos(np.linspace(0, 2 * np.pi, 2 * half + 1))
    rate = np.convolve(np.pad(rate, half, mode="edge"), kernel / kernel.sum(), mode="valid")
    tau = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])

    def wave(amplitude: float) -> np.ndarray:
        freq = rng.uniform(1.5, 5.0, 3)
        phase = rng.uniform(0, 2 * np.pi, 3)
        amp = rng.uniform(0.3, 1.0, 3)
        amp *= amplitude / amp.sum()
        return (amp[:, None] * (np.sin(freq[:, None] * tau[None] + phase[:, None]) - np.sin(phase[:, None]))).sum(0)

    share = rng.dirichlet([1.0, 0.6, 0.8]) * rng.uniform(0.3, 1.0) * scale_m
    drift = rng.uniform(-0.3, 0.5) * scale_m * tau
    centre = np.stack([wave(share[0]), wave(share[1]), wave(share[2]) + drift], -1)
    rot = rng.uniform(0.0, 0.12, 3)
    rotation = synth._rotation(wave(rot[0]), wave(rot[1]), wave(rot[2]))
    return Trajectory(times_us=(np.arange(steps + 1) * cfg.render_step_us).astype(np.int64),
                      rotation=rotation, centre=centre)


def random_layout(cfg: SynthConfig, cam: StereoCamera, traj: Trajectory, rng: np.random.Generator,
                  d_near: float, d_far: float) -> Scene:
    """Back plane at ``d_far`` px, optional floor / ceiling, then a layout of objects up to ``d_near`` px.

    Layouts: ``objects`` (2-8 rectangles, discs and spheres, a third slanted), ``clutter`` (10-25
    small ones), ``slanted`` (1-3 large planes slanted up to 60 degrees), ``planes`` (2-5
    fronto-parallel rectangles). Nearness is checked against every camera pose. Side walls
    (``side_walls``) come last, from a generator of their own, so that without them the draws are
    those of the data the shipped model was trained on.
    """
    fb = cam.focal_baseline
    z_cam_max = float(traj.centre[:, 2].max())
    lateral = float(np.abs(traj.centre[:, :2]).max())
    rot_angle = float(np.arccos(np.clip((np.trace(traj.rotation, axis1=1, axis2=2) - 1) / 2, -1, 1)).max())
    half_fov_x = math.atan(cam.cx / cam.focal)
    shrink = max(math.cos(rot_angle) - math.tan(max(half_fov_x, math.atan(cam.cy / cam.focal))) * math.sin(rot_angle) * 1.5, 0.5)
    z_min = fb / d_near / shrink + z_cam_max  # nearest allowed world depth of any object point
    texel_px = rng.uniform(0.8, 3.0)
    prims: list[Primitive] = []
    textures: list[np.ndarray] = []
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])

    def axes(tilt_x: float, tilt_y: float):
        r = synth._rotation(np.array([tilt_x]), np.array([tilt_y]), np.array([0.0]))[0]
        return r @ ex, r @ ey

    def add(shape, origin, au, av, hu, hv, z):
        prims.append(Primitive(shape, np.asarray(origin, float), au, av, hu, hv, texel_m=texel_px * z / cam.focal))
        textures.append(random_texture(rng))

    # Back plane: tilts kept where every ray still hits it (|dx tan| < 0.7).
    z_back = fb / d_far + z_cam_max
    max_tilt_y = math.atan(0.7 / (cam.cx / cam.focal + math.tan(rot_angle)))
    max_tilt_x = math.atan(0.7 / (cam.cy / cam.focal + math.tan(rot_angle)))
    au, av = axes(rng.uniform(-1, 1) * min(0.35, max_tilt_x), rng.uniform(-1, 1) * min(0.6, max_tilt_y))
    add("plane", [0.0, 0.0, z_back], au, av, 0.0, 0.0, z_back)

    slope = math.tan(math.atan(cam.cy / cam.focal) + rot_angle)
    h_min = fb / d_near * 1.3 * slope + lateral
    if rng.random() < 0.5:  # floor (y points down)
        h = h_min * rng.uniform(1.0, 2.5)
        add("plane", [0.0, h, 0.0], ex, np.array([0.0, 0.0, 1.0]), 0.0, 0.0, 3 * h)
    if rng.random() < 0.15:  # ceiling
        h = h_min * rng.uniform(1.0, 3.0)
        add("plane", [0.0, -h, 0.0], ex, np.array([0.0, 0.0, 1.0]), 0.0, 0.0, 3 * h)

    layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=LAYOUT_WEIGHTS))]
    count, size, slant_p, tilt_max = {
        "objects": (int(rng.integers(2, 9)), (0.08, 0.3), 0.35, 0.8),
        "clutter": (int(rng.integers(10, 26)), (0.03, 0.1), 0.35, 0.8),
        "slanted": (int(rng.integers(1, 4)), (0.25, 0.6), 1.0, 1.05),
        "planes": (int(rng.integers(2, 6)), (0.1, 0.35), 0.0, 0.0),
    }[layout]
    z_far = max(z_back * 0.85, z_min * 1.05)
    centre_xy = traj.centre.mean(0)[:2]
    for _ in range(count):
        kind = "rect" if layout in ("slanted", "planes") else str(rng.choice(["rect", "disc", "sphere"], p=[0.45, 0.25, 0.3]))
        tilt_x = tilt_y = 0.0
        if kind != "sphere" and rng.random() < slant_p:
            tilt = rng.uniform(-tilt_max, tilt_max)
            tilt_x, tilt_y = (tilt, 0.0) if rng.random() < 0.5 else (0.0, tilt)
            if layout == "slanted" and rng.random() < 0.5:
                tilt_x, tilt_y = rng.uniform(-0.5, 0.5), tilt
        au, av = axes(tilt_x, tilt_y)
        for _attempt in range(20):
            z = fb / rng.uniform(fb / z_far, fb / z_min)  # uniform in disparity
            half_u = rng.uniform(*size) * cam.width * z / cam.focal
            half_v = half_u * (rng.uniform(0.4, 1.6) if kind == "rect" else 1.0)
            if kind == "sphere":
                nearest = z - half_u
            else:
                nearest = z + min((su * half_u * au + sv * half_v * av)[2] for su in (-1, 1) for sv in (-1, 1))
            if nearest >= z_min:
                break
        else:
            continue
        u0 = rng.uniform(0.0, 1.0) * (cam.width - 1)
        v0 = rng.uniform(0.0, 0.9) * (cam.height - 1)
        origin = np.array([(u0 - cam.cx) / cam.focal * z + centre_xy[0], (v0 - cam.cy) / cam.focal * z + centre_xy[1], z])
        add(kind, origin, au, av, half_u, half_v, z)
    if cfg.side_walls_p:
        # Spawned, not drawn: the sequence's own stream (the event simulator's too) is left as it was.
        walls_rng = rng.spawn(1)[0]
        if walls_rng.random() < cfg.side_walls_p:
            for wall in side_walls(cam, traj, walls_rng, d_near, d_far, texel_px):
                prims.append(wall)
                textures.append(random_texture(walls_rng))
    return Scene(tuple(prims), np.stack(textures))


def side_walls(cam: StereoCamera, traj: Trajectory, rng: np.random.Generator, d_near: float, d_far: float,
               texel_px: float) -> list[Primitive]:
    """One or two vertical planes left and/or right of the camera (both p 0.5), receding to the back plane.

    Each is turned up to SIDE_WALL_YAW about the vertical (towards the axis ahead or away from it)
    and placed so that its disparity at the image border peaks at U(SIDE_WALL_SHARE) ``d_near``
    (above the back plane, so it shows). A plane ``n.X = c`` has disparity ``f b (n.R r) / (c -
    n.centre)`` on the ray ``r``, linear in the pixel, so its largest value over the image is at a
    corner: ``c`` is the smallest offset that keeps every corner of every pose at most that, and
    both cameras at least a quarter baseline short of the wall.
    """
    fb = cam.focal_baseline
    corners = np.array([[(x - cam.cx) / cam.focal, (y - cam.cy) / cam.focal, 1.0]
                        for x in (0.0, cam.width - 1.0) for y in (0.0, cam.height - 1.0)])
    rays = traj.rotation @ corners.T  # [T, 3, 4]: the image corners' rays in the world
    sides = (-1, 1) if rng.random() < 0.5 else (int(rng.choice([-1, 1])),)
    walls = []
    for side in sides:
        yaw = rng.uniform(-1.0, 1.0) * SIDE_WALL_YAW  # > 0: the wall runs towards the axis ahead
        normal = np.array([side * math.cos(yaw), 0.0, math.sin(yaw)])  # from the camera to the wall
        along = np.array([-side * math.sin(yaw), 0.0, math.cos(yaw)])
        lo = min(max(SIDE_WALL_SHARE[0], 1.15 * d_far / d_near), 0.9)
        d_wall = rng.uniform(lo, SIDE_WALL_SHARE[1]) * d_near
        reach = np.einsum("i,tij->tj", normal, rays).max(1)  # n.R r at the pose's outermost corner
        gap = 0.25 * cam.baseline
        offset = max(float((traj.centre @ normal + np.maximum(fb * reach / d_wall, gap)).max()),
                     float((traj.right_centre(cam.baseline) @ normal).max()) + gap)
        walls.append(Primitive("plane", offset * normal, along, np.array([0.0, 1.0, 0.0]), 0.0, 0.0,
                               texel_m=texel_px * 2.0 * fb / d_wall / cam.focal))
    return walls


def draw_depths(cfg: SynthConfig, rng: np.random.Generator) -> tuple[float, float]:
    """A sequence's nearest disparity ``d_near`` and back plane disparity ``d_far`` (px)."""
    lo, hi = NEAR_SHARE[int(rng.integers(2))]
    d_near = rng.uniform(lo, hi) * cfg.max_disp
    depth = rng.random()
    if depth < FAR_BACKGROUND_P:  # far background (almost no disparity)
        d_far = loguniform(rng, 0.2, 1.0)
    elif depth < FAR_BACKGROUND_P + cfg.near_back_plane_p:
        # Near back plane: a wall, a room or a corridor close to the camera fills the view with large
        # disparities, which a scene dominated by its back plane at a few pixels never shows.
        d_far = rng.uniform(*NEAR_BACK_PLANE_SHARE) * d_near
    else:
        d_far = rng.uniform(1.0, max(1.5, 0.4 * d_near))
    return d_near, d_far


def build(base: SynthConfig, rng: np.random.Generator):
    """One training sequence's (config, scene, trajectory)."""
    cfg = draw_config(base, rng)
    cam = synth.make_camera(cfg)
    d_near, d_far = draw_depths(cfg, rng)
    # Image motion is f v / Z = v d / b: motion in baselines keeps it independent of the focal length.
    scale_m = 3.0 * cfg.baseline_m
    traj = random_motion(cfg, rng, scale_m)
    scene = random_layout(cfg, cam, traj, rng, d_near, d_far)
    return cfg, scene, traj

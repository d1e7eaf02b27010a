"""Synthetic stereo event sequences with exact ground truth, written in the DSEC layout.

A static, textured, piecewise-planar 3D scene (a back plane, an optional ground plane and a few
fronto-parallel or slanted rectangles and discs at several depths, which occlude each other) is
seen by a rectified stereo pair: pinhole cameras with focal length ``f``, principal point at the
image centre, the right camera shifted by the baseline ``b`` along the left camera's +x, so a
point at depth ``Z`` has right ``x = left x - f b / Z``. The pair moves with smooth ego-motion
(translation and a small rotation) whose speed alternates between slow and fast phases.

Events come from log-intensity threshold crossings (the ESIM model): intensity frames are
ray-cast at a fine render step (1 ms by default), log-intensity is interpolated linearly per
pixel between renders, and a pixel emits an event, at its interpolated crossing time, each time
its log-intensity moves by its contrast threshold from the level of its last event. Noise:
per-pixel thresholds (fixed mismatch around ``C``), a refractory period, background events.

Ground truth at each window end ``t1`` (every window, 20 Hz at 50 ms windows) is computed from
the scene geometry, not from the rendered images, so it is exact up to float32:
disparity ``f b / Z`` of the left camera, backward optical flow of both cameras (where the pixel
seen at ``t1`` was at ``t1 - window``), and the stereoscopic flow ``[dxL, dxR, dyL, dyR]`` at 1/4
resolution (4x4 average pooling of the full-resolution flows, divided by 4).

Layout: ``docs/contract.md`` ("Sequence folders"); the details are in ``docs/synthetic.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from .config import parse_size

# HDF5 filter id of Blosc, which DSEC's event files use with the ZSTD codec.
BLOSC_FILTER_ID = 32001
# Nearest depth a ray may hit, in metres (rays start at the camera centre).
_NEAR_CLIP_M = 1e-3
# Log-intensity of a ray that hits nothing (never happens with a back plane, kept for safety).
_BACKGROUND_LOG_INTENSITY = math.log(0.2)


class SynthError(Exception):
    """Base class of the generator's errors."""


class SynthConfigError(SynthError):
    """A generator setting is out of its valid range."""


class SynthOutputError(SynthError):
    """The output folder cannot be written."""


class SynthGeometryError(SynthError):
    """A generated sequence breaks a guarantee (e.g. a disparity at or above the maximum)."""


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Settings of one generated sequence (the CLI flags, one to one)."""

    height: int = 96
    width: int = 128
    duration_s: float = 3.0
    window_ms: int = 50
    render_step_us: int = 1000  # finest render step (pose grid)
    render_motion_px: float = 0.25  # most image motion between two renders
    max_render_steps: int = 10  # coarsest render step, in finest steps
    focal_px: float | None = None  # None: 0.75 * width
    baseline_m: float = 0.25
    max_disp: int = 48  # every ground-truth disparity stays below this
    contrast: float = 0.25  # mean contrast threshold C (log-intensity)
    contrast_sigma: float = 0.03  # per-pixel threshold mismatch (std)
    refractory_us: int = 500
    noise_rate_hz: float = 0.2  # background events per pixel per second
    hot_pixel_fraction: float = 0.0  # share of pixels that fire on their own (hot pixels)
    hot_pixel_rate_hz: float = 20.0  # events per second of each hot pixel
    supersample: int = 1  # rays per pixel side when rendering intensity (anti-aliasing)
    t_offset_us: int = 1_000_000  # DSEC t_offset: the clock value of event time 0
    # randomized family only: share of sequences whose back plane is near (0.4-0.75 of the nearest
    # disparity). 0 keeps the draws of the data the shipped model was trained on.
    near_back_plane_p: float = 0.0
    # randomized family only: share of sequences with one or two side walls receding beside the
    # camera (a street, corridor or shelf). 0 keeps the draws of the data the shipped model was trained on.
    side_walls_p: float = 0.0

    @property
    def focal(self) -> float:
        return float(self.focal_px) if self.focal_px is not None else 0.75 * self.width

    @property
    def window_us(self) -> int:
        return self.window_ms * 1000

    @property
    def duration_us(self) -> int:
        return int(round(self.duration_s * 1e6))

    @property
    def num_windows(self) -> int:
        return self.duration_us // self.window_us

    def validate(self) -> None:
        def bad(msg: str) -> SynthConfigError:
            return SynthConfigError(msg)

        if self.height < 8 or self.width < 8 or self.height % 4 or self.width % 4:
            raise bad(f"size {self.height}x{self.width}: both sides must be multiples of 4, at least 8")
        if self.window_ms <= 0:
            raise bad(f"window {self.window_ms} ms: must be positive")
        if not (0 < self.render_motion_px <= 2.0) or not (1 <= self.max_render_steps <= 100):
            raise bad("render motion must be within (0, 2] px and max render steps within [1, 100]")
        if self.render_step_us <= 0 or self.window_us % self.render_step_us:
            raise bad(
                f"render step {self.render_step_us} us must be positive and divide the window "
                f"({self.window_us} us)"
            )
        if self.num_windows < 2:
            raise bad(
                f"duration {self.duration_s} s holds {self.num_windows} windows of "
                f"{self.window_ms} ms: need at least 2"
            )
        if self.duration_us % self.window_us:
            raise bad(f"duration {self.duration_s} s is not a whole number of {self.window_ms} ms windows")
        if not (self.focal > 0 and self.baseline_m > 0):
            raise bad("focal length and baseline must be positive")
        if self.max_disp < 8:
            raise bad(f"max disparity {self.max_disp}: must be at least 8")
        if not (0.05 <= self.contrast <= 2.0):
            raise bad(f"contrast threshold {self.contrast}: expected within [0.05, 2]")
        if not (0.0 <= self.contrast_sigma <= self.contrast / 3):
            raise bad(f"contrast sigma {self.contrast_sigma}: expected within [0, contrast / 3]")
        if self.refractory_us < 0 or self.noise_rate_hz < 0:
            raise bad("refractory period and noise rate must be non-negative")
        if not (0.0 <= self.hot_pixel_fraction <= 0.05) or self.hot_pixel_rate_hz < 0:
            raise bad(f"hot pixels: fraction {self.hot_pixel_fraction} must be within [0, 0.05], "
                      f"rate {self.hot_pixel_rate_hz} Hz non-negative")
        if not (1 <= self.supersample <= 4):
            raise bad(f"supersample {self.supersample}: expected 1 to 4")
        if self.t_offset_us < 0:
            raise bad("t_offset must be non-negative")
        if not (0.0 <= self.near_back_plane_p <= 0.8):
            raise bad(f"near back plane share {self.near_back_plane_p}: expected within [0, 0.8] "
                      "(the far background takes 0.2)")
        if not (0.0 <= self.side_walls_p <= 1.0):
            raise bad(f"side walls share {self.side_walls_p}: expected within [0, 1]")


@dataclasses.dataclass(frozen=True)
class StereoCamera:
    """Rectified pinhole pair; pixel centres at integer coordinates (as ``align_corners=True``)."""

    height: int
    width: int
    focal: float
    baseline: float

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    @property
    def focal_baseline(self) -> float:
        return self.focal * self.baseline


# --------------------------------------------------------------------------------------------
# Scene and motion
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Primitive:
    """A textured surface.

    ``shape`` is ``"plane"`` (unbounded), ``"rect"`` (|u| <= half_u, |v| <= half_v) or ``"disc"``
    (u^2 + v^2 <= half_u^2): points ``origin + u * axis_u + v * axis_v``; or ``"sphere"``: centre
    ``origin``, radius ``half_u``, its point ``p`` textured at ``u = axis_u . (p - origin)``,
    ``v = axis_v . (p - origin)`` (a parallel projection). The texture is sampled at
    ``(u, v) / texel_m`` texels, periodically.
    """

    shape: str
    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    half_u: float
    half_v: float
    texel_m: float

    @property
    def normal(self) -> np.ndarray:
        return np.array([self.axis_u[1] * self.axis_v[2] - self.axis_u[2] * self.axis_v[1],
                         self.axis_u[2] * self.axis_v[0] - self.axis_u[0] * self.axis_v[2],
                         self.axis_u[0] * self.axis_v[1] - self.axis_u[1] * self.axis_v[0]])


@dataclasses.dataclass(frozen=True)
class Scene:
    primitives: tuple[Primitive, ...]
    textures: np.ndarray  # [K, S, S] float32 log-intensity, periodic, S a power of two
    quads: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k, s, s2 = self.textures.shape
        if k != len(self.primitives) or s != s2 or s & (s - 1):
            raise SynthConfigError(f"textures {self.textures.shape}: need one square power-of-two texture per primitive")
        object.__setattr__(self, "quads", _texel_quads(self.textures.astype(np.float32)))


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Left-camera poses on the render grid: ``X_world = rotation @ X_cam + centre``."""

    times_us: np.ndarray  # [T] int64, render times, 0 .. duration
    rotation: np.ndarray  # [T, 3, 3]
    centre: np.ndarray  # [T, 3]

    def right_centre(self, baseline: float) -> np.ndarray:
        return self.centre + self.rotation[:, :, 0] * baseline


def _rotation(pitch: np.ndarray, yaw: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R = Rz(roll) Ry(yaw) Rx(pitch), batched over time."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    cr, sr = np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(pitch), np.zeros_like(pitch)
    rx = np.stack([one, zero, zero, zero, cp, -sp, zero, sp, cp], -1).reshape(-1, 3, 3)
    ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(-1, 3, 3)
    rz = np.stack([cr, -sr, zero, sr, cr, zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return rz @ ry @ rx


def random_trajectory(cfg: SynthConfig, rng: np.random.Generator) -> Trajectory:
    """Smooth ego-motion whose speed alternates between slow and fast phases.

    The pose follows a smooth bounded path P(tau) (sums of sinusoids, plus a forward drift)
    through a time warp tau(t) whose rate switches between slow (~0.15) and fast (~1) phases
    with raised-cosine transitions, so velocity is continuous and depth changes over time.
    """
    steps = cfg.duration_us // cfg.render_step_us
    t = np.arange(steps + 1, dtype=np.float64) * cfg.render_step_us * 1e-6
    dt = cfg.render_step_us * 1e-6
    # Phase rates: alternate slow / fast segments of random length, then smooth the steps.
    rate = np.empty_like(t)
    pos, fast = 0, bool(rng.integers(2))
    while pos < len(t):
        seg = int(rng.uniform(0.35, 0.9) / dt)
        rate[pos : pos + seg] = rng.uniform(0.8, 1.1) if fast else rng.uniform(0.08, 0.2)
        pos, fast = pos + seg, not fast
    half = max(1, int(0.08 / dt))
    kernel = 0.5 - 0.5 * np.cos(np.linspace(0, 2 * np.pi, 2 * half + 1))
    kernel /= kernel.sum()
    rate = np.convolve(np.pad(rate, half, mode="edge"), kernel, mode="valid")
    tau = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])

    def wave(amplitude: float, n: int = 3) -> np.ndarray:
        freq = rng.uniform(2.0, 5.0, n)  # rad per tau-second
        phase = rng.uniform(0, 2 * np.pi, n)
        amp = rng.uniform(0.4, 1.0, n)
        amp *= amplitude / amp.sum()
        return (amp[:, None] * (np.sin(freq[:, None] * tau[None] + phase[:, None]) - np.sin(phase[:, None]))).sum(0)

    forward = rng.uniform(0.0, 0.5) * tau
    centre = np.stack([wave(0.5), wave(0.12), wave(0.4) + forward], -1)
    rotation = _rotation(wave(0.04), wave(0.05), wave(0.03))
    return Trajectory(times_us=(np.arange(steps + 1) * cfg.render_step_us).astype(np.int64),
                      rotation=rotation, centre=centre)


def _smooth_periodic(noise: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with wrap-around (FFT), so textures tile without seams."""
    s = noise.shape[-1]
    k = np.fft.fftfreq(s)
    g = np.exp(-2 * (np.pi * sigma) ** 2 * (k[:, None] ** 2 + k[None, :] ** 2))
    return np.real(np.fft.ifft2(np.fft.fft2(noise) * g))


def add_blobs(tex: np.ndarray, rng: np.random.Generator, count: int, radius: tuple[float, float],
              aspect_min: float, amplitude: tuple[float, float]) -> None:
    """Adds `count` sharp-edged blobs (discs or rectangles of random aspect, either sign) to the
    periodic texture `tex` in place."""
    size = tex.shape[0]
    for _ in range(count):
        cx, cy = rng.uniform(0, size, 2)
        r = rng.uniform(*radius)
        # Only the blob's neighbourhood, with wrap-around indices.
        ix = np.arange(int(cx - r) - 1, int(cx + r) + 2)
        iy = np.arange(int(cy - r) - 1, int(cy + r) + 2)
        dx = (ix + 0.5 - cx)[None, :]
        dy = (iy + 0.5 - cy)[:, None]
        if rng.random() < 0.5:
            mask = dx * dx + dy * dy <= r * r
        else:
            mask = (np.abs(dx) <= r) & (np.abs(dy) <= r * rng.uniform(aspect_min, 1.0))
        tex[np.ix_(iy % size, ix % size)] += mask * (rng.choice([-1.0, 1.0]) * rng.uniform(*amplitude))


def _random_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Log-intensity texture: smooth noise at two scales plus sharp-edged blobs, band-limited."""
    coarse = _smooth_periodic(rng.standard_normal((size, size)), rng.uniform(4.0, 8.0))
    fine = _smooth_periodic(rng.standard_normal((size, size)), rng.uniform(1.2, 2.0))
    tex = 0.9 * coarse / coarse.std() + 0.35 * fine / fine.std()
    add_blobs(tex, rng, int(rng.integers(15, 40)), radius=(3, 14), aspect_min=0.3, amplitude=(0.8, 1.6))
    # Light blur: edges span about a texel, so point-sampled renders do not alias badly.
    tex = _smooth_periodic(tex, 0.7)
    tex = (tex - tex.mean()) / tex.std()
    # Intensity in (0.03, 1]: log-intensity mean log(0.25), std ~0.6, clipped to the range.
    return np.clip(math.log(0.25) + 0.6 * tex, math.log(0.03), 0.0).astype(np.float32)


def random_scene(cfg: SynthConfig, cam: StereoCamera, traj: Trajectory, rng: np.random.Generator) -> Scene:
    """Back plane, optional ground plane and 3-6 patches, all nearer than ``max_disp`` allows.

    Depths are drawn in disparity; every patch keeps ``Z >= z_safe`` from every camera pose, with
    ``z_safe = f b / (0.85 max_disp)`` plus room for the camera's travel, rotation and slant.
    """
    fb = cam.focal_baseline
    z_safe = fb / (0.85 * cfg.max_disp)
    z_cam_max = float(traj.centre[:, 2].max())
    lateral = float(np.abs(traj.centre[:, :2]).max())
    # Largest rotation away from the initial (world-aligned) orientation.
    rot_angle = float(np.arccos(np.clip((np.trace(traj.rotation, axis1=1, axis2=2) - 1) / 2, -1, 1)).max())
    half_fov = math.atan(max(cam.cx, cam.cy) / cam.focal)
    tex_size = 256
    prims: list[Primitive] = []
    textures: list[np.ndarray] = []

    def nearest_allowed(z_nominal: float) -> float:
        # A rotation by rot tilts the optical axis: a point in view at depth z ahead has
        # camera depth at least about z (cos(rot) - tan(half_fov) sin(rot)); 1.5x margin.
        shrink = math.cos(rot_angle) - math.tan(half_fov) * math.sin(rot_angle) * 1.5
        return z_nominal / max(shrink, 0.5)

    ex = np.array([1.0, 0.0, 0.0])
    ey = np.array([0.0, 1.0, 0.0])
    ez = np.array([0.0, 0.0, 1.0])

    def rot_axes(tilt_x: float, tilt_y: float) -> tuple[np.ndarray, np.ndarray]:
        r = _rotation(np.array([tilt_x]), np.array([tilt_y]), np.array([0.0]))[0]
        return r @ ex, r @ ey

    # Back plane: disparity 1.5-4 px from the nearest camera position, tilted up to 20 degrees about y.
    z_back = fb / rng.uniform(1.5, 4.0) + z_cam_max
    au, av = rot_axes(0.0, rng.uniform(-0.35, 0.35))
    prims.append(Primitive("plane", np.array([0.0, 0.0, z_back]), au, av, 0.0, 0.0,
                           texel_m=1.3 * z_back / cam.focal))
    textures.append(_random_texture(rng, tex_size))

    # Ground (camera y points down): visible below the horizon, nearest at the bottom row.
    if rng.random() < 0.7:
        slope = math.tan(math.atan(cam.cy / cam.focal) + rot_angle)
        h_min = z_safe * 1.3 * slope + lateral
        h = max(rng.uniform(0.9, 1.5), h_min)
        prims.append(Primitive("plane", np.array([0.0, h, 0.0]), ex, ez, 0.0, 0.0,
                               texel_m=1.3 * 3.0 / cam.focal))
        textures.append(_random_texture(rng, tex_size))

    z_min_patch = nearest_allowed(z_safe * 1.1) + z_cam_max
    for _ in range(int(rng.integers(3, 7))):
        tilt_x, tilt_y = 0.0, 0.0
        if rng.random() < 0.5:  # slanted about x or y, up to 45 degrees
            tilt = rng.uniform(-0.8, 0.8)
            tilt_x, tilt_y = (tilt, 0.0) if rng.random() < 0.5 else (0.0, tilt)
        au, av = rot_axes(tilt_x, tilt_y)
        z_far = max(z_back * 0.8, z_min_patch + 0.5)
        # Uniform in disparity between the back plane and the nearest allowed depth.
        for _attempt in range(20):
            z = fb / rng.uniform(fb / z_far, fb / z_min_patch)
            px_half = rng.uniform(0.10, 0.28) * cam.width
            half_u = px_half * z / cam.focal
            half_v = half_u * rng.uniform(0.5, 1.5)
            # Nearest corner of the (slanted) patch.
            corners = np.array([su * half_u * au + sv * half_v * av
                                for su in (-1, 1) for sv in (-1, 1)])
            if z + corners[:, 2].min() >= z_min_patch:
                break
        else:
            continue
        u0 = rng.uniform(0.1, 0.9) * (cam.width - 1)
        v0 = rng.uniform(0.1, 0.8) * (cam.height - 1)
        origin = np.array([(u0 - cam.cx) / cam.focal * z, (v0 - cam.cy) / cam.focal * z, z])
        origin[:2] += traj.centre.mean(0)[:2]
        shape = "disc" if rng.random() < 0.35 else "rect"
        if shape == "disc":
            half_v = half_u
        prims.append(Primitive(shape, origin, au, av, half_u, half_v, texel_m=1.3 * z / cam.focal))
        textures.append(_random_texture(rng, tex_size))
    return Scene(tuple(prims), np.stack(textures))


# --------------------------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class CastResult:
    depth: np.ndarray  # camera-frame Z (inf where nothing is hit)
    primitive: np.ndarray  # int, -1 where nothing is hit
    log_intensity: np.ndarray | None  # float32


def _corners(prim: Primitive) -> np.ndarray | None:
    """World corners bounding a bounded patch (a disc's bounding square, a sphere's bounding
    cube), None for a plane."""
    if prim.shape == "plane":
        return None
    if prim.shape == "sphere":
        r, n = prim.half_u, prim.normal
        return np.array([prim.origin + r * (su * prim.axis_u + sv * prim.axis_v + sn * n)
                         for su in (-1, 1) for sv in (-1, 1) for sn in (-1, 1)])
    return np.array([prim.origin + su * prim.half_u * prim.axis_u + sv * prim.half_v * prim.axis_v
                     for su in (-1, 1) for sv in (-1, 1)])


def _bbox(prim: Primitive, cam: StereoCamera, rotation: np.ndarray, centre: np.ndarray):
    """Pixel rows / columns that the patch may cover in any of the poses (slices), or None if none.

    A convex patch entirely in front of the camera projects inside the convex hull of its
    corners' projections, so the corners' bounding box (one pixel wider) holds every hit.
    """
    full = (slice(0, cam.height), slice(0, cam.width))
    corners = _corners(prim)
    if corners is None:
        return full
    local = np.einsum("tji,tkj->tki", rotation, corners[None] - centre[:, None, :])  # [T, K, 3]
    if (local[..., 2] <= _NEAR_CLIP_M).any():
        return full
    px = cam.focal * local[..., 0] / local[..., 2] + cam.cx
    py = cam.focal * local[..., 1] / local[..., 2] + cam.cy
    x0, x1 = max(0, int(np.floor(px.min())) - 1), min(cam.width, int(np.ceil(px.max())) + 2)
    y0, y1 = max(0, int(np.floor(py.min())) - 1), min(cam.height, int(np.ceil(py.max())) + 2)
    if x0 >= x1 or y0 >= y1:
        return None
    return slice(y0, y1), slice(x0, x1)


def _intersect(prim: Primitive, rotation: np.ndarray, centre: np.ndarray, dot, dtype, norm2=None):
    """Ray parameter s (= camera depth) and surface (u, v) of the rays given by ``dot``.

    ``dot(vec_cam)`` evaluates ``vec_cam . d`` for each ray d = ((x-cx)/f, (y-cy)/f, 1); with
    the plane n . X = n . origin: s = n . (origin - c) / ((R^T n) . d), and
    u = axis_u . (c + s R d - origin). A sphere |X - origin| = r needs ``norm2`` = |d|^2: the
    nearer root of |d|^2 s^2 - 2 s (R^T rel) . d + |rel|^2 - r^2 = 0, rel = origin - c.
    """
    rel = prim.origin[None, :] - centre  # [T, 3]
    if prim.shape == "sphere":
        half_b = dot(np.einsum("tij,ti->tj", rotation, rel).astype(dtype))  # (R^T rel) . d
        c = ((rel * rel).sum(1) - prim.half_u ** 2).astype(dtype)[:, None, None]
        disc = half_b * half_b - norm2 * c
        s = (half_b - np.sqrt(np.maximum(disc, 0))) / norm2
        hit_ok = (disc >= 0) & (c > 0)  # the camera is never inside a sphere
    else:
        den = dot(np.einsum("tij,i->tj", rotation, prim.normal).astype(dtype))
        s = (rel @ prim.normal).astype(dtype)[:, None, None] / den
    u = s * dot(np.einsum("tij,i->tj", rotation, prim.axis_u).astype(dtype)) - (rel @ prim.axis_u).astype(dtype)[:, None, None]
    v = s * dot(np.einsum("tij,i->tj", rotation, prim.axis_v).astype(dtype)) - (rel @ prim.axis_v).astype(dtype)[:, None, None]
    ok = s > _NEAR_CLIP_M
    if prim.shape == "sphere":
        ok &= hit_ok
    elif prim.shape == "rect":
        ok &= (np.abs(u) <= prim.half_u) & (np.abs(v) <= prim.half_v)
    elif prim.shape == "disc":
        ok &= u * u + v * v <= prim.half_u * prim.half_u
    return s, u, v, ok


def cast(scene: Scene, cam: StereoCamera, rotation: np.ndarray, centre: np.ndarray,
         xs: np.ndarray, ys: np.ndarray, shade: bool) -> CastResult:
    """Nearest hit of the ray through pixel (xs, ys) (any positions) of a camera at each pose.

    ``rotation [T,3,3]``, ``centre [T,3]``; ``xs, ys`` broadcast to ``[T, P]``; float64, used
    for the ground truth. The ray parameter of a hit is its camera-frame depth Z.
    """
    dx = (np.asarray(xs, np.float64) - cam.cx) / cam.focal
    dy = (np.asarray(ys, np.float64) - cam.cy) / cam.focal
    shape = np.broadcast_shapes(dx.shape, dy.shape, (rotation.shape[0], 1))
    dx = np.broadcast_to(dx, shape)[:, None, :]
    dy = np.broadcast_to(dy, shape)[:, None, :]
    best_z = np.full(shape, np.inf)
    best_k = np.full(shape, -1, dtype=np.int64)
    best_u = np.zeros(shape)
    best_v = np.zeros(shape)

    def dot(vc: np.ndarray) -> np.ndarray:
        return vc[:, 0, None, None] * dx + vc[:, 1, None, None] * dy + vc[:, 2, None, None]

    norm2 = dx * dx + dy * dy + 1.0

    with np.errstate(divide="ignore", invalid="ignore"):
        for k, prim in enumerate(scene.primitives):
            s, u, v, ok = _intersect(prim, rotation, centre, dot, np.float64, norm2)
            s, u, v, ok = s[:, 0], u[:, 0], v[:, 0], ok[:, 0] & (s[:, 0] < best_z)
            best_z = np.where(ok, s, best_z)
            best_k = np.where(ok, k, best_k)
            if shade:
                best_u = np.where(ok, u / prim.texel_m, best_u)
                best_v = np.where(ok, v / prim.texel_m, best_v)
    log_i = _sample_textures(scene, best_k, best_u, best_v) if shade else None
    return CastResult(best_z, best_k, log_i)


def render_log_intensity(scene: Scene, cam: StereoCamera, rotation: np.ndarray, centre: np.ndarray,
                         supersample: int = 1) -> np.ndarray:
    """Log-intensity frames ``[T, H*W]`` on the pixel grid (float32).

    With ``supersample > 1`` each pixel averages ``supersample^2`` rays (linear intensity, then
    log), which anti-aliases occlusion edges. The grid structure makes each ray dot product an
    outer sum of a column term and a row term, and each bounded patch is only evaluated inside
    its projected bounding box.
    """
    h, w = cam.height, cam.width
    t = rotation.shape[0]
    f32 = np.float32
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5 if supersample > 1 else np.zeros(1)
    boxes = [_bbox(p, cam, rotation, centre) for p in scene.primitives]
    acc = None
    for oy in offsets:
        for ox in offsets:
            colv = ((np.arange(w) + ox - cam.cx) / cam.focal).astype(f32)
            rowv = ((np.arange(h) + oy - cam.cy) / cam.focal).astype(f32)
            best_z = np.full((t, h, w), np.inf, f32)
            best_k = np.full((t, h, w), -1, np.int32)
            best_u = np.zeros((t, h, w), f32)
            best_v = np.zeros((t, h, w), f32)
            with np.errstate(divide="ignore", invalid="ignore"):
                for k, (prim, box) in enumerate(zip(scene.primitives, boxes)):
                    if box is None:
                        continue
                    rs, cs = box
                    cx_, ry_ = colv[cs][None, None, :], rowv[rs][None, :, None]

                    def dot(vc, cx_=cx_, ry_=ry_):
                        return vc[:, 0, None, None] * cx_ + (vc[:, 1, None, None] * ry_ + vc[:, 2, None, None])

                    norm2 = cx_ * cx_ + (ry_ * ry_ + f32(1.0))
                    s, u, v, ok = _intersect(prim, rotation, centre, dot, f32, norm2)
                    bz = best_z[:, rs, cs]
                    ok &= s < bz
                    np.copyto(bz, s, where=ok)
                    np.copyto(best_k[:, rs, cs], k, where=ok)
                    np.copyto(best_u[:, rs, cs], u / f32(prim.texel_m), where=ok)
                    np.copyto(best_v[:, rs, cs], v / f32(prim.texel_m), where=ok)
            li = _sample_textures(scene, best_k, best_u, best_v)
            if supersample == 1:
                return li.reshape(t, h * w)
            e = np.exp(li)
            acc = e if acc is None else acc + e
    return np.log(acc / (supersample * supersample)).astype(f32).reshape(t, h * w)


def _texel_quads(textures: np.ndarray) -> np.ndarray:
    """Each texel with its right, lower and lower-right neighbours (periodic) in one 16-byte item.

    Bilinear lookup then needs one gather per pixel instead of four. Index ``n`` (one past the
    textures) is a constant texture for rays that hit nothing.
    """
    n, s, _ = textures.shape
    t = np.concatenate([textures, np.full((1, s, s), _BACKGROUND_LOG_INTENSITY, np.float32)])
    right = np.roll(t, -1, 2)
    quad = np.stack([t, right, np.roll(t, -1, 1), np.roll(right, -1, 1)], -1).astype(np.float32)
    return np.ascontiguousarray(quad).view(np.complex128).reshape(-1)


def _sample_textures(scene: Scene, k: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear, periodic texture lookup at texel coordinates (u, v) of primitive k (-1: none)."""
    n, s, _ = scene.textures.shape
    u = np.asarray(u, np.float32)
    v = np.asarray(v, np.float32)
    u0 = np.floor(u)
    v0 = np.floor(v)
    fu = u - u0
    fv = v - v0
    # Two's complement: & (s - 1) is the periodic wrap for negative coordinates too.
    idx = (u0.astype(np.int32) & (s - 1)) + (v0.astype(np.int32) & (s - 1)) * s
    idx += np.where(k < 0, n, k).astype(np.int32) * (s * s)
    q = scene.quads.take(idx).view(np.float32).reshape(idx.shape + (4,))
    a, b, c, d = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    top = a + fu * (b - a)
    bottom = c + fu * (d - c)
    return top + fv * (bottom - top)


# --------------------------------------------------------------------------------------------
# Events
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Events:
    """One camera's events, sorted by time: ``t`` in us from event time 0, ``p`` in {0, 1}."""

    x: np.ndarray  # uint16
    y: np.ndarray  # uint16
    t: np.ndarray  # int64
    p: np.ndarray  # uint8

    def __len__(self) -> int:
        return int(self.t.shape[0])


class EventSimulator:
    """Per-pixel log-intensity threshold crossings between linearly interpolated renders.

    State per pixel: the reference level (log-intensity at its last event), its last event time
    (for the refractory period) and its ON / OFF thresholds. A crossing inside the refractory
    period is not emitted but still moves the reference level (the pixel stays in reset).
    """

    def __init__(self, first_frame: np.ndarray, thr_on: np.ndarray, thr_off: np.ndarray,
                 refractory_us: float) -> None:
        self.reference = first_frame.astype(np.float64)
        self.last_t = np.full(first_frame.shape, -np.inf)
        self.thr_on = thr_on.astype(np.float64)
        self.thr_off = thr_off.astype(np.float64)
        self.refractory = float(refractory_us)
        self.chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def step(self, l0: np.ndarray, l1: np.ndarray, t0: float, t1: float) -> None:
        """Events between renders ``l0`` at ``t0`` and ``l1`` at ``t1`` (us), per pixel."""
        delta = l1.astype(np.float64) - self.reference
        n_on = np.floor(np.maximum(delta, 0.0) / self.thr_on)
        n_off = np.floor(np.maximum(-delta, 0.0) / self.thr_off)
        n = np.maximum(n_on, n_off).astype(np.int64)
        pix = np.flatnonzero(n)
        if pix.size == 0:
            return
        n = n[pix]
        on = n_on[pix] > 0
        sign = np.where(on, 1.0, -1.0)
        thr = np.where(on, self.thr_on[pix], self.thr_off[pix])
        a = l0[pix].astype(np.float64)
        slope = l1[pix].astype(np.float64) - a
        ref = self.reference[pix]
        last = self.last_t[pix]
        with np.errstate(divide="ignore", invalid="ignore"):
            for i in range(1, int(n.max()) + 1):
                live = n >= i
                level = ref + sign * thr * i
                frac = np.clip((level - a) / slope, 0.0, 1.0)
                ti = t0 + frac * (t1 - t0)
                emit = live & (ti >= last + self.refractory)
                last = np.where(emit, ti, last)
                if emit.any():
                    self.chunks.append((pix[emit], ti[emit], on[emit]))
        self.reference[pix] = ref + sign * thr * n
        self.last_t[pix] = last

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.chunks:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool)
        pix, t, on = (np.concatenate(c) for c in zip(*self.chunks))
        return pix, t, on


def render_schedule(traj: Trajectory, cam: StereoCamera, cfg: SynthConfig) -> np.ndarray:
    """Indices of the trajectory's poses to render (always the first and the last).

    The step between renders grows from the finest step (``render_step_us``) up to
    ``max_render_steps`` of them while a bound on the image motion since the last render stays
    within ``render_motion_px``: ``f |dc| / Z_min + f |d theta| (1 + r^2)`` with ``Z_min = f b /
    max_disp`` (no scene point is nearer) and ``r`` the tangent of the half-diagonal field of
    view. Fast phases render every finest step, slow phases up to 10x more coarsely, so linear
    interpolation of log-intensity between renders always spans a sub-pixel motion.
    """
    z_min = cam.focal_baseline / cfg.max_disp
    r2 = (cam.cx ** 2 + cam.cy ** 2) / cam.focal ** 2
    trans = np.linalg.norm(np.diff(traj.centre, axis=0), axis=1)
    rel = np.einsum("tji,tjk->tik", traj.rotation[:-1], traj.rotation[1:])
    angle = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
    motion = cam.focal * trans / z_min + cam.focal * angle * (1 + r2)
    keep = [0]
    acc, steps = 0.0, 0
    for k, m in enumerate(motion, start=1):
        if steps > 0 and (acc + m > cfg.render_motion_px or steps >= cfg.max_render_steps):
            keep.append(k - 1)
            acc, steps = 0.0, 0
        acc += m
        steps += 1
    keep.append(len(motion))
    return np.unique(np.asarray(keep, dtype=np.int64))


def simulate_events(scene: Scene, cam: StereoCamera, traj: Trajectory, cfg: SynthConfig,
                    rng: np.random.Generator, chunk: int = 20) -> tuple[Events, Events]:
    """Left and right event streams over the trajectory."""
    npix = cam.height * cam.width
    centres = (traj.centre, traj.right_centre(cam.baseline))
    thr_on = np.clip(rng.normal(cfg.contrast, cfg.contrast_sigma, (2, npix)), 0.05, None)
    thr_off = np.clip(rng.normal(cfg.contrast, cfg.contrast_sigma, (2, npix)), 0.05, None)
    schedule = render_schedule(traj, cam, cfg)
    times = traj.times_us[schedule].astype(np.float64)
    sims: list[EventSimulator] = []
    prev: list[np.ndarray] = []
    for start in range(0, len(schedule), chunk):
        sel = schedule[start : start + chunk]
        for side in range(2):
            f = render_log_intensity(scene, cam, traj.rotation[sel], centres[side][sel], cfg.supersample)
            first = 0
            if start == 0:
                sims.append(EventSimulator(f[0], thr_on[side], thr_off[side], cfg.refractory_us))
                prev.append(f[0])
                first = 1
            for r in range(first, f.shape[0]):
                k = start + r
                sims[side].step(prev[side], f[r], times[k - 1], times[k])
                prev[side] = f[r]
    out = []
    for side in range(2):
        pix, t, on = sims[side].result()
        # Background activity: Poisson in time, uniform over pixels, random polarity.
        n_noise = int(rng.poisson(cfg.noise_rate_hz * cfg.duration_s * npix))
        pix = np.concatenate([pix, rng.integers(0, npix, n_noise)])
        t = np.concatenate([t, rng.uniform(0, cfg.duration_us, n_noise)])
        on = np.concatenate([on, rng.random(n_noise) < 0.5])
        if cfg.hot_pixel_fraction > 0:
            # Hot pixels: a fixed set firing at their own Poisson rate, each with one polarity.
            hot = rng.choice(npix, int(round(cfg.hot_pixel_fraction * npix)), replace=False)
            counts = rng.poisson(cfg.hot_pixel_rate_hz * cfg.duration_s, hot.size)
            polarity = rng.random(hot.size) < 0.5
            pix = np.concatenate([pix, np.repeat(hot, counts)])
            t = np.concatenate([t, rng.uniform(0, cfg.duration_us, int(counts.sum()))])
            on = np.concatenate([on, np.repeat(polarity, counts)])
        t_us = np.minimum(np.floor(t).astype(np.int64), cfg.duration_us - 1)
        order = np.argsort(t_us, kind="stable")
        pix, t_us, on = pix[order], t_us[order], on[order]
        out.append(Events(x=(pix % cam.width).astype(np.uint16), y=(pix // cam.width).astype(np.uint16),
                          t=t_us, p=on.astype(np.uint8)))
    return out[0], out[1]


# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class GroundTruth:
    timestamps_us: np.ndarray  # [N] int64, window ends t1 (event clock, without t_offset)
    disparity: np.ndarray  # [N, H, W] float32, left, f b / Z (0 where nothing is hit)
    depth: np.ndarray  # [N, H, W] float32, left camera-frame Z (m)
    flow_left: np.ndarray  # [N, 2, H, W] float32, backward (dx, dy), px
    flow_right: np.ndarray  # [N, 2, H, W]
    stereo_flow: np.ndarray  # [N, 4, H/4, W/4] [dxL, dxR, dyL, dyR] in 1/4-res px
    stereo_visible: np.ndarray  # [N, H, W] uint8: the left pixel's point is seen by the right camera
    flow_visible_left: np.ndarray  # [N, H, W] uint8: the point was seen at t1 - window
    flow_visible_right: np.ndarray  # [N, H, W] uint8


def _pool4(x: np.ndarray) -> np.ndarray:
    n, c, h, w = x.shape
    return x.reshape(n, c, h // 4, 4, w // 4, 4).mean(axis=(3, 5))


def compute_ground_truth(scene: Scene, cam: StereoCamera, traj: Trajectory, window_steps: int,
                         num_windows: int) -> GroundTruth:
    """Exact geometry at window ends ``k * window`` (k = 1..num_windows), from the ray casts."""
    h, w = cam.height, cam.width
    ys, xs = np.mgrid[0:h, 0:w]
    xs = xs.reshape(1, -1).astype(np.float64)
    ys = ys.reshape(1, -1).astype(np.float64)
    i1 = np.arange(1, num_windows + 1) * window_steps
    i0 = i1 - window_steps
    rot1, rot0 = traj.rotation[i1], traj.rotation[i0]
    centres = {"left": traj.centre, "right": traj.right_centre(cam.baseline)}
    flows, visible, hits = {}, {}, {}
    for side, centre in centres.items():
        c1, c0 = centre[i1], centre[i0]
        hit = cast(scene, cam, rot1, c1, xs, ys, shade=False)
        z = hit.depth
        # The pixel's point at t1 in the camera frame at t0: R0^T R1 (Z d) + R0^T (c1 - c0).
        m = np.einsum("nji,njk->nik", rot0, rot1)
        b = np.einsum("nji,nj->ni", rot0, c1 - c0)
        dx = (xs - cam.cx) / cam.focal
        dy = (ys - cam.cy) / cam.focal
        cam0 = [z * (m[:, i, 0, None] * dx + m[:, i, 1, None] * dy + m[:, i, 2, None]) + b[:, i, None]
                for i in range(3)]
        with np.errstate(divide="ignore", invalid="ignore"):
            x0 = cam.focal * cam0[0] / cam0[2] + cam.cx
            y0 = cam.focal * cam0[1] / cam0[2] + cam.cy
        z0 = cam0[2]
        hitp = hit.primitive >= 0
        fx = np.where(hitp, x0 - xs, 0.0)
        fy = np.where(hitp, y0 - ys, 0.0)
        inside = hitp & (z0 > 0) & (x0 >= 0) & (x0 <= w - 1) & (y0 >= 0) & (y0 <= h - 1)
        back = cast(scene, cam, rot0, c0, np.where(inside, x0, 0.0), np.where(inside, y0, 0.0), shade=False)
        # Visible at t0 when the ray through the projected position hits the same point.
        same = inside & (back.primitive == hit.primitive) & (np.abs(back.depth - z0) <= 1e-6 * (1 + z0))
        flows[side] = np.stack([fx, fy], 1).reshape(-1, 2, h, w).astype(np.float32)
        visible[side] = same.reshape(-1, h, w).astype(np.uint8)
        hits[side] = hit
    left = hits["left"]
    hitp = left.primitive >= 0
    disparity = np.where(hitp, cam.focal_baseline / left.depth, 0.0)
    xr = xs - disparity
    inside_r = hitp & (xr >= 0)
    right = cast(scene, cam, rot1, centres["right"][i1], np.where(inside_r, xr, 0.0), ys, shade=False)
    stereo_visible = inside_r & (right.primitive == left.primitive) & (
        np.abs(right.depth - left.depth) <= 1e-6 * (1 + left.depth))
    fl, fr = flows["left"], flows["right"]
    sf = _pool4(np.stack([fl[:, 0], fr[:, 0], fl[:, 1], fr[:, 1]], 1).astype(np.float64)) / 4.0
    return GroundTruth(
        timestamps_us=traj.times_us[i1].astype(np.int64),
        disparity=disparity.reshape(-1, h, w).astype(np.float32),
        depth=np.where(hitp, left.depth, 0.0).reshape(-1, h, w).astype(np.float32),
        flow_left=fl, flow_right=fr, stereo_flow=sf.astype(np.float32),
        stereo_visible=stereo_visible.reshape(-1, h, w).astype(np.uint8),
        flow_visible_left=visible["left"], flow_visible_right=visible["right"],
    )


# --------------------------------------------------------------------------------------------
# One sequence
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SynthSequence:
    config: SynthConfig
    camera: StereoCamera
    seed: int
    index: int
    left: Events
    right: Events
    gt: GroundTruth
    family: str = "classic"


def make_camera(cfg: SynthConfig) -> StereoCamera:
    return StereoCamera(cfg.height, cfg.width, cfg.focal, cfg.baseline_m)


def sequence_rng(seed: int, index: int) -> np.random.Generator:
    """Independent stream per (seed, sequence index)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index])))


def simulate_scene(scene: Scene, traj: Trajectory, cfg: SynthConfig, rng: np.random.Generator,
                   seed: int = 0, index: int = 0) -> SynthSequence:
    """Events and ground truth of a given scene and trajectory."""
    cfg.validate()
    cam = make_camera(cfg)
    window_steps = cfg.window_us // cfg.render_step_us
    gt = compute_ground_truth(scene, cam, traj, window_steps, cfg.num_windows)
    valid = gt.disparity[gt.disparity > 0]
    if valid.size and float(valid.max()) >= cfg.max_disp:
        raise SynthGeometryError(
            f"sequence {index} (seed {seed}): disparity {valid.max():.2f} px reaches the maximum "
            f"{cfg.max_disp}; raise --max-disp or the baseline/focal ratio is too large for the scene"
        )
    left, right = simulate_events(scene, cam, traj, cfg, rng)
    return SynthSequence(cfg, cam, seed, index, left, right, gt)


def simulate(cfg: SynthConfig, seed: int, index: int = 0) -> SynthSequence:
    """Random scene and motion for (seed, index), rendered to events and ground truth."""
    cfg.validate()
    rng = sequence_rng(seed, index)
    cam = make_camera(cfg)
    traj = random_trajectory(cfg, rng)
    scene = random_scene(cfg, cam, traj, rng)
    return simulate_scene(scene, traj, cfg, rng, seed, index)


# --------------------------------------------------------------------------------------------
# Writing (DSEC layout)
# --------------------------------------------------------------------------------------------


def _blosc_zstd():
    import hdf5plugin

    # DSEC's event files: Blosc (filter 32001), ZSTD codec, level 5, byte shuffle.
    return hdf5plugin.Blosc(cname="zstd", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE)


def ms_to_idx(t_us: np.ndarray, duration_us: int) -> np.ndarray:
    """DSEC ``ms_to_idx[m]`` = index of the first event with ``t >= 1000 m``, m = 0..ceil(T/1 ms)."""
    ms = np.arange(0, -(-duration_us // 1000) + 1, dtype=np.int64) * 1000
    return np.searchsorted(t_us, ms, side="left").astype(np.uint64)


def write_events_h5(path: Path, ev: Events, duration_us: int, t_offset_us: int) -> None:
    import h5py

    comp = _blosc_zstd()
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        g.create_dataset("x", data=ev.x.astype(np.uint16), **comp)
        g.create_dataset("y", data=ev.y.astype(np.uint16), **comp)
        g.create_dataset("t", data=ev.t.astype(np.int64), **comp)
        g.create_dataset("p", data=ev.p.astype(np.uint8), **comp)
        f.create_dataset("ms_to_idx", data=ms_to_idx(ev.t, duration_us), **comp)
        f.create_dataset("t_offset", data=np.int64(t_offset_us))


def write_rectify_map(path: Path, height: int, width: int) -> None:
    """Identity: the synthetic pair is rendered rectified."""
    import h5py

    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    with h5py.File(path, "w") as f:
        f.create_dataset("rectify_map", data=np.stack([xs, ys], -1))


def disparity_to_png16(disp: np.ndarray) -> np.ndarray:
    """DSEC encoding: uint16 round(disp * 256), 0 = invalid."""
    return np.clip(np.rint(disp.astype(np.float64) * 256.0), 0, 65535).astype(np.uint16)


def write_sequence(seq: SynthSequence, path: Path) -> None:
    """Write one sequence folder (to ``path``, which must not exist yet)."""
    import h5py
    from PIL import Image

    cfg, gt = seq.config, seq.gt
    for side, ev in (("left", seq.left), ("right", seq.right)):
        d = path / "events" / side
        d.mkdir(parents=True)
        write_events_h5(d / "events.h5", ev, cfg.duration_us, cfg.t_offset_us)
        write_rectify_map(d / "rectify_map.h5", cfg.height, cfg.width)
    disp_dir = path / "disparity" / "event"
    disp_dir.mkdir(parents=True)
    for i, disp in enumerate(gt.disparity):
        Image.fromarray(disparity_to_png16(disp)).save(disp_dir / f"{i:06d}.png")
    stamps = gt.timestamps_us + cfg.t_offset_us
    (path / "disparity" / "timestamps.txt").write_text("".join(f"{int(t)}\n" for t in stamps))
    syn = path / "synthetic"
    syn.mkdir()
    with h5py.File(syn / "ground_truth.h5", "w") as f:
        f.create_dataset("timestamps", data=stamps.astype(np.int64))
        for name in ("disparity", "depth", "flow_left", "flow_right", "stereo_flow",
                     "stereo_visible", "flow_visible_left", "flow_visible_right"):
            f.create_dataset(name, data=getattr(gt, name), compression="gzip", compression_opts=4)
        cam = seq.camera
        attrs = {
            "focal_px": cam.focal, "cx": cam.cx, "cy": cam.cy, "baseline_m": cam.baseline,
            "height": cam.height, "width": cam.width, "window_us": cfg.window_us,
            "t_offset_us": cfg.t_offset_us, "seed": seq.seed, "index": seq.index,
            "stereo_flow_pooling": "avg4_div4", "family": seq.family,
            "config": json.dumps(dataclasses.asdict(cfg)),
        }
        for k, v in attrs.items():
            f.attrs[k] = v


def _publish(tmp: Path, final: Path, overwrite: bool) -> None:
    """Move a finished temporary folder into place (rename, so readers never see half a folder)."""
    if final.exists():
        if not overwrite:
            shutil.rmtree(tmp, ignore_errors=True)
            raise SynthOutputError(f"{final} exists (pass --overwrite to replace it)")
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def sequence_name(index: int) -> str:
    return f"seq_{index:03d}"


def _generate_one(out: Path, cfg: SynthConfig, seed: int, index: int, overwrite: bool,
                  family: str = "classic") -> str:
    """Simulate and publish sequence ``index`` of ``family``; returns its summary line."""
    from . import families

    final = out / sequence_name(index)
    seq = families.simulate(family, cfg, seed, index)
    seq.family = family
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=out))
        try:
            write_sequence(seq, tmp / "seq")
            _publish(tmp / "seq", final, overwrite)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    except OSError as e:
        raise SynthOutputError(f"cannot write {final}: {e}") from e
    valid = seq.gt.disparity[seq.gt.disparity > 0]
    return (f"{final}: {len(seq.left)} left / {len(seq.right)} right events, "
            f"{len(seq.gt.timestamps_us)} ground-truth frames, disparity {valid.min():.2f}-{valid.max():.2f} px")


def generate(out: Path, cfg: SynthConfig, sequences: int, seed: int, overwrite: bool = False,
             log=None, jobs: int = 1, family: str = "classic") -> list[Path]:
    """Generate ``sequences`` folders ``out/seq_000 ...`` (``jobs`` processes); returns their paths.

    Every sequence depends only on (family, seed, index), so the output is the same for any ``jobs``.
    ``cfg`` is used as is by ``classic``; other families draw their own settings around it
    (docs/synthetic.md, "Families").
    """
    from . import families

    cfg.validate()
    if family not in families.FAMILIES:
        raise SynthConfigError(f"unknown family {family!r}: expected one of {list(families.FAMILIES)}")
    if cfg.near_back_plane_p and family != "randomized":
        # Only the randomized family draws a back plane depth; elsewhere the flag would do nothing.
        raise SynthConfigError(f"--near-back-plane-p applies to the randomized family, not {family!r}")
    if cfg.side_walls_p and family != "randomized":
        # Only the randomized family adds side walls; elsewhere the flag would do nothing.
        raise SynthConfigError(f"--side-walls-p applies to the randomized family, not {family!r}")
    if sequences < 1:
        raise SynthConfigError(f"--sequences {sequences}: need at least 1")
    if jobs < 1:
        raise SynthConfigError(f"--jobs {jobs}: need at least 1")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SynthOutputError(f"cannot create {out}: {e}") from e
    paths = [out / sequence_name(i) for i in range(sequences)]
    if not overwrite:
        for final in paths:
            if final.exists():
                raise SynthOutputError(f"{final} exists (pass --overwrite to replace it)")
    if jobs == 1 or sequences == 1:
        lines = (_generate_one(out, cfg, seed, i, overwrite, family) for i in range(sequences))
        for line in lines:
            if log is not None:
                log(line)
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(jobs, sequences)) as pool:
            futures = [pool.submit(_generate_one, out, cfg, seed, i, overwrite, family) for i in range(sequences)]
            for fut in futures:
                line = fut.result()  # re-raises a worker's SynthError here
                if log is not None:
                    log(line)
    return paths


# --------------------------------------------------------------------------------------------
# CLI: `python -m tes_export synth ...`
# --------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = SynthConfig()
    p.add_argument("--out", type=Path, required=True, help="output folder (sequences go in OUT/seq_NNN)")
    p.add_argument("--sequences", type=int, default=1, help="number of sequences (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed; sequence i uses (seed, i)")
    p.add_argument("--size", type=lambda t: parse_size(t, example="96x128"), default=(d.height, d.width), help="HxW (default 96x128)")
    p.add_argument("--duration-s", type=float, default=d.duration_s, help="seconds per sequence (default 3)")
    p.add_argument("--window-ms", type=int, default=d.window_ms, help="ground-truth window (default 50)")
    p.add_argument("--render-step-us", type=int, default=d.render_step_us, help="render step (default 1000)")
    p.add_argument("--focal-px", type=float, default=None, help="focal length (default 0.75 * width)")
    p.add_argument("--baseline-m", type=float, default=d.baseline_m, help="stereo baseline (default 0.25)")
    p.add_argument("--max-disp", type=int, default=d.max_disp, help="disparities stay below this (default 48)")
    p.add_argument("--contrast", type=float, default=d.contrast, help="contrast threshold C (default 0.25)")
    p.add_argument("--contrast-sigma", type=float, default=d.contrast_sigma, help="per-pixel C std (0.03)")
    p.add_argument("--refractory-us", type=int, default=d.refractory_us, help="refractory period (500)")
    p.add_argument("--noise-hz", type=float, default=d.noise_rate_hz, help="noise events/pixel/s (0.2)")
    p.add_argument("--supersample", type=int, default=d.supersample, help="rays per pixel side (2)")
    p.add_argument("--t-offset-us", type=int, default=d.t_offset_us, help="DSEC t_offset (1000000)")
    p.add_argument("--overwrite", action="store_true", help="replace existing sequence folders")
    p.add_argument("--jobs", type=int, default=1, help="sequences generated in parallel (default 1)")
    p.add_argument("--family", default="classic",
                   help="scene family: classic (default; the flags above as given), randomized (training: "
                        "draws sensor, layout, textures and motion per sequence) or a held-out family "
                        "(heldout-*, for `evaluate` only)")
    p.add_argument("--hot-pixels", type=float, default=d.hot_pixel_fraction,
                   help="share of hot pixels (default 0)")
    p.add_argument("--hot-pixel-hz", type=float, default=d.hot_pixel_rate_hz, help="hot pixel rate (20)")
    p.add_argument("--near-back-plane-p", type=float, default=d.near_back_plane_p,
                   help="randomized family: share of sequences whose back plane is near, 0.4-0.75 of "
                        "the nearest disparity (default 0, the shipped model's data; at most 0.8)")
    p.add_argument("--side-walls-p", type=float, default=d.side_walls_p,
                   help="randomized family: share of sequences with one or two side walls receding "
                        "beside the camera, up to 25 degrees off its axis (default 0, the shipped "
                        "model's data)")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("synth", help="generate synthetic stereo event sequences (DSEC layout)",
                              description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    h, w = args.size
    return SynthConfig(height=h, width=w, duration_s=args.duration_s, window_ms=args.window_ms,
                       render_step_us=args.render_step_us, focal_px=args.focal_px,
                       baseline_m=args.baseline_m, max_disp=args.max_disp, contrast=args.contrast,
                       contrast_sigma=args.contrast_sigma, refractory_us=args.refractory_us,
                       noise_rate_hz=args.noise_hz, supersample=args.supersample,
                       hot_pixel_fraction=args.hot_pixels, hot_pixel_rate_hz=args.hot_pixel_hz,
                       t_offset_us=args.t_offset_us, near_back_plane_p=args.near_back_plane_p,
                       side_walls_p=args.side_walls_p)


def run(args: argparse.Namespace) -> int:
    try:
        generate(args.out, config_from_args(args), args.sequences, args.seed, args.overwrite,
                 log=lambda m: print(m, file=sys.stderr), jobs=args.jobs, family=args.family)
    except SynthError as e:
        print(f"tes_export synth: error: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    """``main(["--out", DIR, ...])``: the ``synth`` subcommand on its own."""
    p = argparse.ArgumentParser(prog="python -m tes_export synth", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

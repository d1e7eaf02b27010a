"""Synthetic stereo events: the ground truth agrees with the events, the renders and itself.

References used here are independent of the generator's ground-truth code path: the event
streams (threshold crossings of rendered intensity), the rendered intensity frames, closed-form
geometry for a hand-built scene, and the paper's Eq. 5-6 evaluated with the reference spatial
warp of ``tes_export.ops``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tes_export import families, synth
from tes_export.ops import spatial_warp

SMALL = synth.SynthConfig(height=48, width=64, duration_s=1.0)


@pytest.fixture(scope="module")
def seq() -> synth.SynthSequence:
    return synth.simulate(SMALL, seed=4, index=0)


@pytest.fixture(scope="module")
def scene_and_motion():
    cfg = SMALL
    rng = synth.sequence_rng(3, 0)
    cam = synth.make_camera(cfg)
    traj = synth.random_trajectory(cfg, rng)
    scene = synth.random_scene(cfg, cam, traj, rng)
    return cfg, cam, traj, scene


def warp(x: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Eq. 1 on one [H, W] map: x sampled at (w + dx, h + dy), zeros outside."""
    flow = torch.stack([torch.as_tensor(dx, dtype=torch.float32), torch.as_tensor(dy, dtype=torch.float32)])
    return spatial_warp(torch.as_tensor(x, dtype=torch.float32)[None, None], flow[None])[0, 0].numpy()


def tdc_warp(prev_disp, disp, dx_left, dx_right, dy_left):
    """Eq. 5-6: D~_t = W_s(D_{t-1}, {dxL, dy}) + W_s(dxR, {-D_t, 0}) - dxL."""
    residual = warp(dx_right, -disp, np.zeros_like(disp)) - dx_left  # Eq. 5
    return warp(prev_disp, dx_left, dy_left) + residual  # Eq. 6


def smooth_l1(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 7 (Smooth L1, beta 1)."""
    d = np.abs(a - b)
    return float(np.where(d < 1, 0.5 * d * d, d - 0.5).mean())


def count_image(ev: synth.Events, t0: int, t1: int, h: int, w: int) -> np.ndarray:
    m = (ev.t >= t0) & (ev.t < t1)
    img = np.zeros((h, w))
    np.add.at(img, (ev.y[m].astype(int), ev.x[m].astype(int)), np.where(ev.p[m] == 1, 1.0, -1.0))
    return img


def blur(img: np.ndarray) -> np.ndarray:
    """Separable Gaussian (sigma 1 px): event positions are integer, disparities are not."""
    g = np.exp(-0.5 * np.arange(-3, 4) ** 2)
    g /= g.sum()
    p = np.pad(img, 3, mode="edge")
    p = sum(g[i] * p[:, i : i + img.shape[1]] for i in range(7))
    return sum(g[i] * p[i : i + img.shape[0], :] for i in range(7))


def corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def event_correlations(seq: synth.SynthSequence, offsets_px=(0.0,)) -> tuple[np.ndarray, np.ndarray]:
    """Per window with >= 200 left events: the correlation of the blurred signed event-count
    images, left against right resampled at x - (d + offset) for each offset ([offsets, windows]),
    and left against right as is ([windows])."""
    cfg, gt = seq.config, seq.gt
    shifted, unshifted = [], []
    for j, t1 in enumerate(gt.timestamps_us):
        left = count_image(seq.left, t1 - cfg.window_us, t1, cfg.height, cfg.width)
        right = count_image(seq.right, t1 - cfg.window_us, t1, cfg.height, cfg.width)
        if np.abs(left).sum() < 200:
            continue
        left_b = blur(left)
        shifted.append([corr(left_b, blur(warp(right, -(gt.disparity[j] + o), np.zeros_like(gt.disparity[j]))))
                        for o in offsets_px])
        unshifted.append(corr(left_b, blur(right)))
    return np.array(shifted).reshape(-1, len(offsets_px)).T, np.array(unshifted)


def test_left_events_shifted_by_disparity_match_right_events(seq):
    """Signed event-count images: left vs right resampled at x - d correlate, unshifted do not."""
    (shifted,), unshifted = event_correlations(seq)
    assert len(shifted) >= 10
    assert shifted.mean() > 0.4, shifted
    assert shifted.mean() > unshifted.mean() + 0.3, (shifted, unshifted)
    assert (shifted > unshifted).mean() >= 0.9


def test_training_family_events_match_disparity_with_near_planes_and_side_walls():
    """The randomized training family, drawn without and with its near back plane and side-wall
    shares (noise, hot pixels and low contrasts make single windows weaker than the classic
    family's): over four sequences the events agree with the ground truth (right events resampled
    at x - d correlate with the left ones, far better than unshifted or at d +- 3 px), and as well
    with the shares as without them, so those scenes' ground truth is as consistent as the rest."""
    shares = dataclasses.replace(SMALL, near_back_plane_p=0.8, side_walls_p=1.0)
    pooled = {}
    for name, base in (("plain", SMALL), ("shares", shares)):
        runs = [event_correlations(families.simulate("randomized", base, 5, i), (0.0, 3.0, -3.0)) for i in range(4)]
        (shifted, *wrong) = np.concatenate([r[0] for r in runs], axis=1)
        unshifted = np.concatenate([r[1] for r in runs])
        assert len(shifted) >= 30, (name, len(shifted))
        assert shifted.mean() > unshifted.mean() + 0.2, (name, shifted, unshifted)
        assert (shifted > unshifted).mean() >= 0.85, (name, shifted, unshifted)
        # Textures correlate over a few pixels: a 3 px error is far less alike, not unalike.
        for w in wrong:
            assert shifted.mean() > w.mean() + 0.08, (name, shifted, w)
            assert (shifted > w).mean() >= 0.8, (name, shifted, w)
        pooled[name] = shifted.mean()
    assert pooled["shares"] > 0.8 * pooled["plain"], pooled


def test_rendered_pair_agrees_with_disparity_and_flow(scene_and_motion):
    """Left intensity at x equals right intensity at x - d; at t1 it equals t0's at x + flow."""
    cfg, cam, traj, scene = scene_and_motion
    steps = cfg.window_us // cfg.render_step_us
    gt = synth.compute_ground_truth(scene, cam, traj, steps, cfg.num_windows)
    h, w = cfg.height, cfg.width
    for j in (0, 7, 15):
        k1, k0 = (j + 1) * steps, j * steps
        left = synth.render_log_intensity(scene, cam, traj.rotation[k1:k1 + 1], traj.centre[k1:k1 + 1]).reshape(h, w)
        right = synth.render_log_intensity(scene, cam, traj.rotation[k1:k1 + 1],
                                           traj.right_centre(cam.baseline)[k1:k1 + 1]).reshape(h, w)
        before = synth.render_log_intensity(scene, cam, traj.rotation[k0:k0 + 1], traj.centre[k0:k0 + 1]).reshape(h, w)
        d = gt.disparity[j]
        vis = gt.stereo_visible[j].astype(bool)
        err = np.abs(warp(right, -d, np.zeros_like(d)) - left)[vis]
        assert np.median(err) < 0.005 and np.median(np.abs(right - left)[vis]) > 0.05
        fl = gt.flow_left[j]
        vis = gt.flow_visible_left[j].astype(bool)
        err = np.abs(warp(before, fl[0], fl[1]) - left)[vis]
        assert np.median(err) < 0.01
        assert np.median(err) < 0.5 * np.median(np.abs(before - left)[vis])


def test_temporal_disparity_consistency_full_resolution(seq):
    """Eq. 5-7 with the ground-truth flows reproduce the next disparity where nothing occludes.

    The statistics are robust (median, fraction within 0.1 px, Smooth L1 of the best 90 %):
    a few per cent of pixels sit next to an occlusion edge, where a bilinear tap of Eq. 6
    reads the other surface.
    """
    gt = seq.gt
    pred_err, still_err = [], []
    for j in range(1, len(gt.timestamps_us)):
        d1, d0 = gt.disparity[j], gt.disparity[j - 1]
        fl, fr = gt.flow_left[j], gt.flow_right[j]
        pred = tdc_warp(d0, d1, fl[0], fr[0], fl[1])
        zero = np.zeros_like(d1)
        still = tdc_warp(d0, d1, zero, zero, zero)
        m = (gt.stereo_visible[j] & gt.flow_visible_left[j]).astype(bool)
        assert m.mean() > 0.4
        err = np.abs(pred - d1)[m]
        assert np.median(err) < 1e-3
        assert (err < 0.1).mean() > 0.9
        keep = err <= np.quantile(err, 0.9)
        assert smooth_l1(pred[m][keep], d1[m][keep]) < 1e-4
        pred_err.append(err[keep].mean())
        still_err.append(np.abs(still - d1)[m].mean())
    # Zero flow is clearly worse, even against the untrimmed mean (slow phases included).
    assert np.mean(still_err) > 0.1
    assert np.mean(still_err) > 100 * np.mean(pred_err)


def test_temporal_disparity_consistency_quarter_resolution(seq):
    """The 1/4-res stereoscopic flow with 1/4-res disparity (pooled, /4) obeys Eq. 5-6 too."""
    gt = seq.gt
    h4, w4 = gt.stereo_flow.shape[2:]
    pool = lambda x: x.reshape(h4, 4, w4, 4).mean(axis=(1, 3))  # noqa: E731
    errs, still_errs = [], []
    for j in range(1, len(gt.timestamps_us)):
        d1, d0 = pool(gt.disparity[j]) / 4, pool(gt.disparity[j - 1]) / 4
        sf = gt.stereo_flow[j]
        np.testing.assert_allclose(sf[0], pool(gt.flow_left[j, 0]) / 4, atol=1e-5)
        np.testing.assert_allclose(sf[3], pool(gt.flow_right[j, 1]) / 4, atol=1e-5)
        m = pool((gt.stereo_visible[j] & gt.flow_visible_left[j]).astype(float)) == 1
        pred = tdc_warp(d0, d1, sf[0], sf[1], sf[2])
        errs.append(np.median(np.abs(pred - d1)[m]))
        still_errs.append(np.median(np.abs(d0 - d1)[m]))
    assert np.median(errs) < 0.02
    assert np.mean(errs) < 0.3 * np.mean(still_errs)


def test_ground_truth_matches_closed_form():
    """Fronto-parallel plane at Z, camera translating by (vx, 0, vz): d = fb / (Z - vz t),
    backward flow x0 - x with x0 = f (X - c0x) / (Z - c0z) + cx, y likewise."""
    cfg = synth.SynthConfig(height=32, width=48, duration_s=0.2)
    cam = synth.make_camera(cfg)
    z_plane, vx, vz = 4.0, 0.6, 0.9
    tex = synth._random_texture(np.random.default_rng(0), 64)
    plane = synth.Primitive("plane", np.array([0.0, 0.0, z_plane]), np.array([1.0, 0, 0]),
                            np.array([0, 1.0, 0]), 0, 0, texel_m=0.05)
    scene = synth.Scene((plane,), tex[None])
    steps = cfg.duration_us // cfg.render_step_us
    t = np.arange(steps + 1) * cfg.render_step_us * 1e-6
    traj = synth.Trajectory(times_us=np.arange(steps + 1) * cfg.render_step_us,
                            rotation=np.repeat(np.eye(3)[None], steps + 1, 0),
                            centre=np.stack([vx * t, 0 * t, vz * t], -1))
    win = cfg.window_us // cfg.render_step_us
    gt = synth.compute_ground_truth(scene, cam, traj, win, cfg.num_windows)
    ys, xs = np.mgrid[0:cfg.height, 0:cfg.width].astype(np.float64)
    f, b = cam.focal, cam.baseline
    for j in range(cfg.num_windows):
        t1 = (j + 1) * cfg.window_us * 1e-6
        t0 = t1 - cfg.window_us * 1e-6
        z1 = z_plane - vz * t1
        np.testing.assert_allclose(gt.disparity[j], f * b / z1, rtol=1e-5)
        np.testing.assert_allclose(gt.depth[j], z1, rtol=1e-5)
        for k, offset in ((0, 0.0), (1, b)):
            flow = (gt.flow_left, gt.flow_right)[k][j]
            wx = (xs - cam.cx) / f * z1 + vx * t1 + offset  # world X of the pixel's point
            wy = (ys - cam.cy) / f * z1
            x0 = f * (wx - vx * t0 - offset) / (z_plane - vz * t0) + cam.cx
            y0 = f * wy / (z_plane - vz * t0) + cam.cy
            np.testing.assert_allclose(flow[0], x0 - xs, atol=1e-4)
            np.testing.assert_allclose(flow[1], y0 - ys, atol=1e-4)
    # Nothing occludes a single plane: visible wherever the match lands inside the image.
    inside = xs - gt.disparity[-1] >= 0
    np.testing.assert_array_equal(gt.stereo_visible[-1].astype(bool), inside)


def test_default_sequences_keep_disparity_range_and_motion_phases():
    """At the default settings disparities lie in (0, 48) and the speed has slow and fast phases."""
    cfg = synth.SynthConfig()
    cam = synth.make_camera(cfg)
    steps = cfg.window_us // cfg.render_step_us
    for seed in range(2):
        rng = synth.sequence_rng(seed, 0)
        traj = synth.random_trajectory(cfg, rng)
        scene = synth.random_scene(cfg, cam, traj, rng)
        gt = synth.compute_ground_truth(scene, cam, traj, steps, cfg.num_windows)
        assert (gt.disparity > 0).all()  # dense: the back plane fills every ray
        assert gt.disparity.max() < cfg.max_disp
        assert len(scene.primitives) >= 4  # back plane + at least 3 patches
        speed = np.percentile(np.hypot(gt.flow_left[:, 0], gt.flow_left[:, 1]).reshape(cfg.num_windows, -1), 90, axis=1)
        assert speed.max() > 2.0 and speed.max() > 4 * speed.min(), speed
        # Depth changes over time (ego-motion has a forward component).
        assert np.abs(gt.depth[-1] - gt.depth[0]).mean() > 0.05


def test_event_simulator_crossing_times_and_refractory():
    """One pixel, log-intensity ramp 0 -> 1 over 1000 us, C = 0.25: crossings at 250, 500,
    750, 1000 us; a 200 us refractory period drops none, a 600 us one drops 500 and 750."""
    for refractory, expected, expected_off in ((200, [250, 500, 750, 1000], 2), (600, [250, 1000], 1)):
        sim = synth.EventSimulator(np.zeros(1), np.full(1, 0.25), np.full(1, 0.25), refractory)
        sim.step(np.zeros(1), np.ones(1), 0.0, 1000.0)
        pix, t, on = sim.result()
        np.testing.assert_allclose(t, expected, atol=1e-6)
        assert on.all() and (pix == 0).all()
        # The reference still moved to 1.0: a ramp down to 0.4 crosses 0.75 and 0.5, at
        # 2416.7 and 2833.3 us (416.7 us apart, inside a 600 us refractory period).
        sim.step(np.ones(1), np.full(1, 0.4), 2000.0, 3000.0)
        _, t2, on2 = sim.result()
        assert not on2[len(t):].any() and len(t2) - len(t) == expected_off
        np.testing.assert_allclose(t2[len(t)], 2000 + 1000 * 0.25 / 0.6, atol=1e-6)


def test_same_seed_same_sequence_other_seed_differs():
    cfg = synth.SynthConfig(height=32, width=48, duration_s=0.3)
    a, b, c = synth.simulate(cfg, 7), synth.simulate(cfg, 7), synth.simulate(cfg, 8)
    for side in ("left", "right"):
        for field in ("x", "y", "t", "p"):
            np.testing.assert_array_equal(getattr(getattr(a, side), field), getattr(getattr(b, side), field))
    np.testing.assert_array_equal(a.gt.disparity, b.gt.disparity)
    np.testing.assert_array_equal(a.gt.stereo_flow, b.gt.stereo_flow)
    assert len(a.left) > 100
    assert a.gt.disparity.shape == c.gt.disparity.shape and not np.array_equal(a.gt.disparity, c.gt.disparity)
    d = synth.simulate(cfg, 7, index=1)  # another sequence of the same seed is another scene
    assert not np.array_equal(a.gt.disparity, d.gt.disparity)


def test_grid_renderer_matches_general_ray_cast(scene_and_motion):
    """The fast grid renderer (outer sums, bounding boxes, supersampling) equals per-ray casts."""
    cfg, cam, traj, scene = scene_and_motion
    sel = np.array([0, 300, 700])
    ys, xs = np.mgrid[0:cfg.height, 0:cfg.width].astype(np.float64)
    for ss, offsets in ((1, [0.0]), (2, [-0.25, 0.25])):
        acc = 0
        for oy in offsets:
            for ox in offsets:
                li = synth.cast(scene, cam, traj.rotation[sel], traj.centre[sel], (xs + ox).reshape(1, -1),
                                (ys + oy).reshape(1, -1), shade=True).log_intensity
                acc = acc + np.exp(li.astype(np.float64))
        ref = np.log(acc / len(offsets) ** 2)
        got = synth.render_log_intensity(scene, cam, traj.rotation[sel], traj.centre[sel], supersample=ss)
        np.testing.assert_allclose(got, ref, atol=2e-4)


def test_render_schedule_bounds_motion_between_renders(scene_and_motion):
    cfg, cam, traj, _ = scene_and_motion
    sched = synth.render_schedule(traj, cam, cfg)
    assert sched[0] == 0 and sched[-1] == len(traj.times_us) - 1
    steps = np.diff(sched)
    assert steps.min() >= 1 and steps.max() <= cfg.max_render_steps
    assert (steps > 1).any() and (steps == 1).any()  # coarse in slow phases, fine in fast ones
    # Independent bound: project points at the nearest allowed depth at the image corners.
    z = cam.focal_baseline / cfg.max_disp
    corners = np.array([[0, 0], [cfg.width - 1, 0], [0, cfg.height - 1], [cfg.width - 1, cfg.height - 1]], float)
    for a, b in zip(sched[:-1], sched[1:]):
        if b - a == 1:
            continue
        d = np.stack([(corners[:, 0] - cam.cx) / cam.focal, (corners[:, 1] - cam.cy) / cam.focal, np.ones(4)], 1)
        world = traj.centre[a] + (traj.rotation[a] @ (d * z).T).T
        local = (traj.rotation[b].T @ (world - traj.centre[b]).T).T
        px = cam.focal * local[:, :2] / local[:, 2:3] + np.array([cam.cx, cam.cy])
        assert np.abs(px - corners).max() <= cfg.render_motion_px * 1.05

"""Scene families: the training family's draws follow their documented distributions, spheres and
hot pixels are simulated correctly, and the held-out families share no layout, motion or texture
code with the training data (checked by tracing every Python function call)."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

from tes_export import families, synth
from tes_export.families import heldout, randomized

SMALL = synth.SynthConfig(height=36, width=48, duration_s=0.5)


def test_training_config_draws_stay_in_their_ranges():
    base = synth.SynthConfig()
    draws = [randomized.draw_config(base, np.random.default_rng(i)) for i in range(300)]
    c = np.array([d.contrast for d in draws])
    assert c.min() >= 0.12 and c.max() <= 0.6
    # Log-uniform: about half below the geometric mean of the range.
    assert 0.4 < np.mean(c < np.sqrt(0.12 * 0.6)) < 0.6
    assert all(0 <= d.contrast_sigma <= 0.3 * d.contrast + 1e-12 for d in draws)
    r = np.array([d.refractory_us for d in draws])
    assert r.min() >= 30 and r.max() <= 3000 and r.min() < 100 and r.max() > 1000
    n = np.array([d.noise_rate_hz for d in draws])
    assert n.min() >= 0.01 and n.max() <= 3.0
    hot = np.array([d.hot_pixel_fraction for d in draws])
    assert 0.4 < np.mean(hot == 0) < 0.6 and hot.max() <= 0.003
    f = np.array([d.focal for d in draws]) / base.focal
    assert f.min() >= 0.6 and f.max() <= 1.5
    for d in draws:
        d.validate()


def test_training_layouts_cover_disparity_range_and_kinds():
    """Every layout and primitive kind occurs; nearest disparities reach both small and large
    values; the ground truth stays below max_disp (redrawn otherwise, as ``families.simulate``)."""
    kinds, near = set(), []
    steps = SMALL.window_us // SMALL.render_step_us
    for i in range(16):
        rng = families.family_rng("randomized", 0, i)
        cfg, scene, traj = randomized.build(SMALL, rng)
        kinds |= {p.shape for p in scene.primitives}
        gt = synth.compute_ground_truth(scene, synth.make_camera(cfg), traj, steps, cfg.num_windows)
        valid = gt.disparity[gt.disparity > 0]
        near.append(valid.max())
        assert valid.min() > 0
    assert {"plane", "rect", "sphere"} <= kinds
    near = np.array(near)
    assert near.min() < 20 and near.max() > 24, near
    assert (near < SMALL.max_disp).mean() > 0.8  # the rest are redrawn by families.simulate


@pytest.mark.parametrize("near_p", [0.0, 0.35])
def test_training_depths_follow_their_distribution(near_p):
    """d_near: U(6, 24) or U(24, 44) px at max_disp 48; the back plane far (logU(0.2, 1), p 0.2),
    near (U(0.4, 0.75) d_near, p near_back_plane_p) or a few px (U(1, 0.4 d_near)): the near case
    is what gives the training data large disparities over most of the view."""
    cfg = synth.SynthConfig(near_back_plane_p=near_p)
    assert cfg.max_disp == 48
    draws = np.array([randomized.draw_depths(cfg, np.random.default_rng(i)) for i in range(2000)])
    near, far = draws[:, 0], draws[:, 1]
    assert near.min() >= 6 and near.max() <= 44 and 0.45 < np.mean(near < 24) < 0.55
    ratio = far / near
    far_bg = far < 1.0
    near_plane = ratio >= 0.4
    # Three exclusive cases with their probabilities (2000 draws: +-0.035 is over 3 sigma).
    assert abs(far_bg.mean() - 0.2) < 0.03 and far.min() >= 0.2
    assert abs(near_plane.mean() - near_p) < 0.035 and ratio.max() <= 0.75
    middle = ~far_bg & ~near_plane
    assert np.all((far[middle] >= 1.0) & (far[middle] <= 0.4 * near[middle]))


def test_near_back_plane_share_is_checked(tmp_path):
    with pytest.raises(synth.SynthConfigError, match="near back plane"):
        synth.SynthConfig(near_back_plane_p=0.9).validate()
    synth.SynthConfig(near_back_plane_p=0.8).validate()
    # A flag the family would ignore is refused, and nothing is written.
    with pytest.raises(synth.SynthConfigError, match="randomized family"):
        synth.generate(tmp_path / "c", synth.SynthConfig(near_back_plane_p=0.3), 1, seed=0, family="classic")
    assert not (tmp_path / "c").exists()


def test_side_walls_share_is_checked(tmp_path):
    import h5py

    for bad in (-0.1, 1.1):
        with pytest.raises(synth.SynthConfigError, match="side walls"):
            synth.SynthConfig(side_walls_p=bad).validate()
    synth.SynthConfig(side_walls_p=1.0).validate()
    # A flag the family would ignore is refused, and nothing is written.
    for family in ("classic", "heldout-corridor"):
        with pytest.raises(synth.SynthConfigError, match="randomized family"):
            synth.generate(tmp_path / family, synth.SynthConfig(side_walls_p=0.3), 1, seed=0, family=family)
        assert not (tmp_path / family).exists()
    small = ["--size", "24x32", "--duration-s", "0.2", "--sequences", "1"]
    assert synth.main(["--out", str(tmp_path / "cli"), *small, "--side-walls-p", "0.3"]) == 2
    assert not (tmp_path / "cli").exists()
    # The flag reaches the family (and is recorded with the sequence's settings).
    assert synth.main(["--out", str(tmp_path / "r"), *small, "--family", "randomized", "--side-walls-p", "0.6"]) == 0
    with h5py.File(tmp_path / "r" / "seq_000" / "synthetic" / "ground_truth.h5") as f:
        assert json.loads(f.attrs["config"])["side_walls_p"] == 0.6


def _side_walls(scene, plain_scene):
    """The primitives a side walls draw added to the scene drawn without them, and their planes ``n.X = c``
    with ``n`` pointing from the camera to the wall (the scene without them comes first, unchanged)."""
    n_plain = len(plain_scene.primitives)
    for a, b in zip(plain_scene.primitives, scene.primitives[:n_plain]):
        assert a.shape == b.shape and np.array_equal(a.origin, b.origin) and np.array_equal(a.axis_u, b.axis_u)
    walls = []
    for k in range(n_plain, len(scene.primitives)):
        prim = scene.primitives[k]
        n = prim.normal / np.linalg.norm(prim.normal)
        n = n * np.sign(n @ prim.origin)
        walls.append((k, prim, n, float(n @ prim.origin)))
    return walls


def test_side_walls_recede_beside_the_camera():
    """With P=1 every sequence gets one or two vertical planes within 25 degrees of the optical axis
    beside the camera (neither camera reaches them). Where the border column on a wall's side sees
    the wall, its disparity is the plane's ``f b (n . R r) / (c - n . centre)``, larger than one
    column further in (rising towards the border) and below max_disp at every pose."""
    base = dataclasses.replace(SMALL, side_walls_p=1.0)
    steps = SMALL.window_us // SMALL.render_step_us
    counts, seen = [], 0
    for i in range(8):
        _, plain, _ = randomized.build(SMALL, families.family_rng("randomized", 0, i))
        cfg, scene, traj = randomized.build(base, families.family_rng("randomized", 0, i))
        cam = synth.make_camera(cfg)
        walls = _side_walls(scene, plain)
        counts.append(len(walls))
        for k, prim, n, c in walls:
            assert prim.shape == "plane" and abs(n[1]) < 1e-12 and abs(n[0]) >= np.cos(np.radians(25)) - 1e-12
            assert (c - traj.centre @ n).min() > 0 and (c - traj.right_centre(cam.baseline) @ n).min() > 0
            border = 0 if n[0] < 0 else cam.width - 1
            inner = border + (1 if n[0] < 0 else -1)
            ys = np.arange(cam.height, dtype=np.float64)[None]
            d = {}
            for col in (border, inner):
                hit = synth.cast(scene, cam, traj.rotation, traj.centre, np.full_like(ys, col), ys, shade=False)
                rays = np.stack(np.broadcast_arrays((col - cam.cx) / cam.focal, (ys - cam.cy) / cam.focal, 1.0), -1)
                reach = np.einsum("i,tij,tpj->tp", n, traj.rotation, rays)
                closed = cam.focal_baseline * reach / (c - traj.centre @ n)[:, None]
                on = hit.primitive == k
                np.testing.assert_allclose(cam.focal_baseline / hit.depth[on], closed[on], rtol=1e-9)
                assert closed.max() < cfg.max_disp
                d[col] = np.where(on, closed, np.nan)
            both = ~np.isnan(d[border]) & ~np.isnan(d[inner])
            assert np.all(d[border][both] > d[inner][both])
            seen += bool(both.any())
        gt = synth.compute_ground_truth(scene, cam, traj, steps, cfg.num_windows)
        assert gt.disparity.max() < cfg.max_disp
    assert set(counts) == {1, 2}, counts
    assert seen >= 0.75 * sum(counts), (seen, counts)  # most walls show at their border (objects may hide some)


def test_side_walls_leave_the_rest_of_the_stream_alone():
    """The walls come from a generator spawned off the sequence's: at P=0 nothing is spawned (the
    family draws what it drew before the flag), and at P>0 the sequence's own stream is where it was
    without them, so a sequence that draws no wall is the P=0 sequence, events included."""
    rng = families.family_rng("randomized", 0, 3)
    randomized.build(SMALL, rng)
    assert rng.bit_generator.seed_seq.n_children_spawned == 0
    some = dataclasses.replace(SMALL, side_walls_p=0.5)
    plain_next, walled, bare = [], [], []
    for i in range(6):
        rng0, rng1 = families.family_rng("randomized", 0, i), families.family_rng("randomized", 0, i)
        _, plain, traj0 = randomized.build(SMALL, rng0)
        _, scene, traj1 = randomized.build(some, rng1)
        assert rng0.random() == rng1.random()
        np.testing.assert_array_equal(traj0.centre, traj1.centre)
        (walled if len(_side_walls(scene, plain)) else bare).append(i)
    assert walled and bare, (walled, bare)
    a = families.simulate("randomized", SMALL, 0, bare[0])
    b = families.simulate("randomized", some, 0, bare[0])
    np.testing.assert_array_equal(a.gt.disparity, b.gt.disparity)
    for side in ("left", "right"):
        ea, eb = getattr(a, side), getattr(b, side)
        for field in ("x", "y", "t", "p"):
            np.testing.assert_array_equal(getattr(ea, field), getattr(eb, field))


def test_sphere_depth_matches_closed_form():
    """A sphere of radius r at depth Z straight ahead: the centre ray hits at Z - r, and every hit
    lies on the sphere; the grid renderer agrees with the per-ray caster."""
    cfg = synth.SynthConfig(height=32, width=40, duration_s=0.1)
    cam = synth.make_camera(cfg)
    z, r = 3.0, 1.0
    back = synth.Primitive("plane", np.array([0, 0, 10.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 0, 0, 0.05)
    ball = synth.Primitive("sphere", np.array([0, 0, z]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), r, r, 0.02)
    tex = np.stack([randomized.random_texture(np.random.default_rng(k), 64) for k in range(2)])
    scene = synth.Scene((back, ball), tex)
    rot, centre = np.eye(3)[None], np.zeros((1, 3))
    ys, xs = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    hit = synth.cast(scene, cam, rot, centre, xs.reshape(1, -1), ys.reshape(1, -1), shade=True)
    on_ball = hit.primitive[0] == 1
    assert 0.1 < on_ball.mean() < 0.9
    dx = (xs.ravel() - cam.cx) / cam.focal
    dy = (ys.ravel() - cam.cy) / cam.focal
    p = np.stack([dx, dy, np.ones_like(dx)], 1) * hit.depth[0][:, None]
    np.testing.assert_allclose(np.linalg.norm(p[on_ball] - [0, 0, z], axis=1), r, rtol=1e-9)
    # Pixels just outside the silhouette: the ray misses (distance from the centre line > r).
    ray_dist = np.linalg.norm(np.cross(np.stack([dx, dy, np.ones_like(dx)], 1), [0, 0, z]), axis=1) / np.sqrt(dx**2 + dy**2 + 1)
    np.testing.assert_array_equal(on_ball, ray_dist <= r)
    centre_px = np.argmin(dx**2 + dy**2)
    assert abs(hit.depth[0][centre_px] - (z - r)) < 0.01
    grid = synth.render_log_intensity(scene, cam, rot, centre)
    np.testing.assert_allclose(grid[0], hit.log_intensity[0], atol=2e-4)


def test_hot_pixels_fire_at_their_rate():
    cfg = synth.SynthConfig(height=32, width=40, duration_s=1.0, hot_pixel_fraction=0.01, hot_pixel_rate_hz=200.0,
                            noise_rate_hz=0.0, contrast=2.0, contrast_sigma=0.0)
    plain = synth.SynthConfig(height=32, width=40, duration_s=1.0, noise_rate_hz=0.0, contrast=2.0, contrast_sigma=0.0)
    hot = synth.simulate(cfg, seed=1)
    ref = synth.simulate(plain, seed=1)
    extra = len(hot.left) - len(ref.left)
    n_hot = round(0.01 * 32 * 40)
    assert abs(extra - n_hot * 200) < 5 * np.sqrt(n_hot * 200)
    pix = hot.left.y.astype(int) * 40 + hot.left.x
    counts = np.bincount(pix, minlength=32 * 40)
    assert (counts > 100).sum() == n_hot
    with pytest.raises(synth.SynthConfigError):
        synth.SynthConfig(hot_pixel_fraction=0.5).validate()


def _functions_called(fn, *args):
    """Code objects of every Python function executed while running fn(*args)."""
    seen = set()

    def prof(frame, event, arg):
        if event == "call":
            seen.add(frame.f_code)

    sys.setprofile(prof)
    try:
        fn(*args)
    finally:
        sys.setprofile(None)
    return seen


def _module_code(module):
    out = set()
    for obj in vars(module).values():
        code = getattr(obj, "__code__", None)
        if code is not None and getattr(obj, "__module__", None) == module.__name__:
            out.add(code)
    return out


SCENE_CODE = {synth.random_scene.__code__, synth.random_trajectory.__code__, synth._random_texture.__code__}


@pytest.mark.parametrize("family", families.HELDOUT)
def test_heldout_families_share_no_scene_code_with_training(family):
    base = synth.SynthConfig(height=36, width=48, duration_s=0.3)
    called = _functions_called(heldout.FAMILIES[family], base, families.family_rng(family, 0, 0))
    assert not called & _module_code(randomized)
    assert not called & SCENE_CODE
    assert called & _module_code(heldout)  # the trace works
    # And the other way round: the training family never runs held-out code.
    called_train = _functions_called(randomized.build, base, families.family_rng("randomized", 0, 0))
    assert not called_train & _module_code(heldout)
    assert called_train & _module_code(randomized)


@pytest.mark.parametrize("family", families.HELDOUT)
def test_heldout_families_have_valid_dense_ground_truth(family):
    base = synth.SynthConfig(height=36, width=48, duration_s=0.3)
    seq = families.simulate(family, base, seed=0, index=0)
    d = seq.gt.disparity
    assert (d > 0).mean() > 0.99 and d.max() < base.max_disp
    assert d.max() - d[d > 0].min() > 3  # several depths, not one plane
    assert len(seq.left) > 1000 and len(seq.right) > 1000
    other = families.simulate(family, base, seed=0, index=1)
    assert not np.array_equal(other.gt.disparity, d)


def test_unknown_family_is_a_config_error():
    with pytest.raises(synth.SynthConfigError):
        families.simulate("nope", SMALL, 0, 0)


def test_family_is_recorded_and_classic_is_unchanged(tmp_path):
    import h5py

    cfg = synth.SynthConfig(height=24, width=32, duration_s=0.2)
    synth.generate(tmp_path / "c", cfg, 1, seed=2)
    synth.generate(tmp_path / "r", cfg, 1, seed=2, family="randomized")
    with h5py.File(tmp_path / "c" / "seq_000" / "synthetic" / "ground_truth.h5") as f:
        assert f.attrs["family"] == "classic"
        np.testing.assert_array_equal(f["disparity"][()], synth.simulate(cfg, 2, 0).gt.disparity)
    with h5py.File(tmp_path / "r" / "seq_000" / "synthetic" / "ground_truth.h5") as f:
        assert f.attrs["family"] == "randomized"

"""Training losses (tes_export.losses) against hand-computed cases and the synthetic ground truth.

References: closed-form values worked out by hand below; the generator's exact full-resolution
flows and visibility masks (``tes_export.synth``, computed from the scene geometry, not from the
loss code).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tes_export import losses, synth


def sl1(e):
    e = abs(e)
    return 0.5 * e * e if e < 1 else e - 0.5


def test_stereo_loss_hand_computed():
    gt = torch.tensor([[[2.0, 4.0, 0.0, 50.0]]])  # 0: no GT, 50 >= max_disp 48: no GT
    d0 = torch.tensor([[[2.5, 6.0, 9.0, 9.0]]])  # errors 0.5, 2
    d1 = torch.tensor([[[2.0, 4.5, 9.0, 9.0]]])  # errors 0, 0.5
    df = torch.tensor([[[5.0, 4.0, 9.0, 9.0]]])  # errors 3, 0
    expect = (0.5 * (sl1(0.5) + sl1(2)) / 2 + 0.7 * (sl1(0) + sl1(0.5)) / 2 + 1.0 * (sl1(3) + sl1(0)) / 2)
    got = losses.stereo_loss(d0, d1, df, gt, max_disp=48)
    assert got.item() == pytest.approx(expect, rel=1e-6)


def test_stereo_loss_without_ground_truth_is_zero_with_gradient():
    d = torch.ones(1, 2, 2, requires_grad=True)
    loss = losses.stereo_loss(d, d, d, torch.zeros(1, 2, 2), 48)
    loss.backward()
    assert loss.item() == 0.0 and d.grad is not None


def test_upsample_flow_scales_values():
    sf = torch.full((1, 4, 2, 3), 0.5)
    up = losses.upsample_flow(sf, 8, 12)
    assert up.shape == (1, 4, 8, 12)
    assert torch.allclose(up, torch.full_like(up, 2.0))
    with pytest.raises(ValueError):
        losses.upsample_flow(sf, 8, 13)


def test_residual_disparity_reads_right_flow_at_matching_pixel():
    # dxR(x) = 0.1 x (varies along the row), dxL = 0.3, D = 4: dD(x) = 0.1 (x - 4) - 0.3  (Eq. 5)
    h, w = 3, 12
    xs = torch.arange(w, dtype=torch.float32).expand(h, w)
    sf = torch.zeros(1, 4, h, w)
    sf[0, 0] = 0.3
    sf[0, 1] = 0.1 * xs
    disp = torch.full((1, h, w), 4.0)
    dd = losses.residual_disparity(sf, disp)
    expect = 0.1 * (xs - 4) - 0.3
    assert torch.allclose(dd[0, :, 4:], expect[:, 4:], atol=1e-6)
    # Half-pixel disparity: linear interpolation of dxR.
    dd = losses.residual_disparity(sf, disp + 0.5)
    assert torch.allclose(dd[0, :, 5:], (0.1 * (xs - 4.5) - 0.3)[:, 5:], atol=1e-6)


def test_tdc_loss_hand_case_translating_plane():
    # A fronto-parallel plane at disparity 5 (t-1) and 6 (t): it came closer. Backward flows:
    # left pixel was 1 px to the right (dxL = +1), right pixel at x - D had dxR = +2:
    # D~ = D_{t-1} + dxR - dxL = 5 + 2 - 1 = 6 = D_t, so the loss is 0; with zero flow it is
    # SL1(6 - 5) = 0.5.
    h, w = 8, 24
    d_prev = torch.full((1, h, w), 5.0)
    d_t = torch.full((1, h, w), 6.0)
    sf = torch.zeros(1, 4, h, w)
    sf[0, 0], sf[0, 1] = 1.0, 2.0
    assert losses.tdc_loss(sf, d_t, d_prev, 48).item() == pytest.approx(0.0, abs=1e-7)
    assert losses.tdc_loss(torch.zeros_like(sf), d_t, d_prev, 48).item() == pytest.approx(0.5, rel=1e-6)
    # Wrong residual: dxR = dxL = 1 gives D~ = 5 everywhere the warp stays inside.
    sf[0, 1] = 1.0
    assert losses.tdc_loss(sf, d_t, d_prev, 48).item() == pytest.approx(0.5, rel=1e-6)


@pytest.fixture(scope="module")
def synthetic_seq():
    # 3 s: long enough to hold one of the generator's fast motion phases.
    return synth.simulate(synth.SynthConfig(height=48, width=64, duration_s=3.0), seed=11, index=0)


def test_tdc_loss_near_zero_with_ground_truth_flow(synthetic_seq):
    """Eq. 5-7 on the generator's exact geometry, where nothing occludes (visibility masks).

    With the true flow the per-pixel error is ~0 at the median and below 0.1 px for > 90 % of the
    pixels; the rest sit beside a depth edge, where a bilinear tap of Eq. 6 reads the other
    surface. Zero flow (copying the previous disparity) is several times worse.
    """
    gt = synthetic_seq.gt
    motion = np.abs(gt.flow_left[:, 0]).mean(axis=(1, 2))
    frames = np.argsort(motion[1:])[-6:] + 1  # the fastest frames
    assert motion[frames].mean() > 0.8  # px per window: zero flow must be wrong
    loss_gt, loss_quarter, loss_zero = [], [], []
    for j in frames:
        d_t = torch.from_numpy(gt.disparity[j])[None]
        d_prev = torch.from_numpy(gt.disparity[j - 1])[None]
        fl, fr = gt.flow_left[j], gt.flow_right[j]
        full = torch.from_numpy(np.stack([fl[0], fr[0], fl[1], fr[1]]))[None]
        visible = torch.from_numpy(gt.stereo_visible[j].astype(bool) & gt.flow_visible_left[j].astype(bool))[None]
        warped, target, keep = losses.tdc_terms(full, d_t, d_prev, 48)
        err = (warped - target).abs()[keep & visible]
        assert (keep & visible).float().mean() > 0.4
        assert err.median().item() < 1e-3
        assert (err < 0.1).float().mean().item() > 0.9
        loss_gt.append(losses.tdc_loss(full, d_t, d_prev, 48, mask=visible).item())
        quarter = torch.from_numpy(gt.stereo_flow[j])[None]  # what the network predicts: 1/4 res
        loss_quarter.append(losses.tdc_loss(quarter, d_t, d_prev, 48, mask=visible).item())
        loss_zero.append(losses.tdc_loss(torch.zeros_like(full), d_t, d_prev, 48, mask=visible).item())
    assert np.mean(loss_zero) > 4 * np.mean(loss_gt)
    # The 1/4-res flow, upsampled inside the loss, blurs across depth edges but is still far better.
    assert np.mean(loss_zero) > 2 * np.mean(loss_quarter)


def _moving_edge_events(v: float, n: int = 400, x0: float = 10.0, h: int = 12, w: int = 32, seed: int = 0):
    """Events of a vertical edge moving right at ``v`` px per window: x = x0 + v t, t in [0, 1)."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 1, n)).astype(np.float32)
    y = rng.integers(0, h, n).astype(np.float32)
    x = (x0 + v * t).astype(np.float32)
    p = np.ones(n, np.float32)
    xytp = torch.from_numpy(np.stack([x, y, t, p], 1))[None]
    return losses.EventBatch(xytp, torch.ones(1, n, dtype=torch.bool)), h, w


def test_contrast_loss_single_event_hand_computed():
    # One ON event at pixel (3, 2), zero flow: I_+ is 1 there, 0 elsewhere, N = 30 pixels:
    # sum_x (I - 1/N)^2 = 1 - 1/N; the OFF image is empty.
    n = 5 * 6
    ev = losses.EventBatch(torch.tensor([[[3.0, 2.0, 0.25, 1.0]]]), torch.ones(1, 1, dtype=torch.bool))
    loss = losses.contrast_loss(ev, torch.zeros(1, 2, 5, 6), 5, 6)
    assert loss.item() == pytest.approx(-(1 - 1 / n), rel=1e-6)
    # Half-way between two pixels: 0.5 each, sum of squares 0.5, so 0.5 - 1/N.
    ev = losses.EventBatch(torch.tensor([[[3.5, 2.0, 0.25, -1.0]]]), torch.ones(1, 1, dtype=torch.bool))
    loss = losses.contrast_loss(ev, torch.zeros(1, 2, 5, 6), 5, 6)
    assert loss.item() == pytest.approx(-(0.5 - 1 / n), rel=1e-6)
    # The flow moves the event: t = 0.25, flow dx = -2 -> x = 3 + 0.75 * 2 = 4.5 (still split in two).
    flow = torch.zeros(1, 2, 5, 6)
    flow[:, 0] = -2.0
    ev = losses.EventBatch(torch.tensor([[[3.0, 2.0, 0.25, 1.0]]]), torch.ones(1, 1, dtype=torch.bool))
    counts, _ = losses.image_of_warped_events(ev, flow, 5, 6)
    assert counts[0, 1, 2, 4].item() == pytest.approx(0.5) and counts[0, 1, 2, 5].item() == pytest.approx(0.5)
    # Padding (mask False) contributes nothing.
    ev = losses.EventBatch(torch.tensor([[[3.0, 2.0, 0.25, 1.0], [1.0, 1.0, 0.5, 1.0]]]), torch.tensor([[True, False]]))
    assert losses.contrast_loss(ev, torch.zeros(1, 2, 5, 6), 5, 6).item() == pytest.approx(-(1 - 1 / n), rel=1e-6)


def test_contrast_loss_is_lowest_at_the_true_flow_and_its_gradient_points_there():
    ev, h, w = _moving_edge_events(v=6.0)
    # The edge moves +6 px per window, so the backward flow at t1 is -6 px.

    def loss_and_grad(dx):
        flow = torch.full((1, 2, h, w), 0.0)
        flow[:, 0] = dx
        flow.requires_grad_(True)
        loss = losses.contrast_loss(ev, flow, h, w)
        loss.backward()
        return loss.item(), flow.grad[:, 0].sum().item()

    values = {dx: loss_and_grad(dx) for dx in (-9.3, -7.7, -6.0, -4.3, -2.2, 0.0, 1.7)}
    assert min(values, key=lambda k: values[k][0]) == -6.0
    assert values[0.0][0] > 0.5 * values[-6.0][0]  # losses are negative: zero flow is much less sharp
    # Gradient descent moves the flow towards -6 from either side.
    for dx, (_, g) in values.items():
        if dx > -6.0:
            assert g > 0, dx
        elif dx < -6.0:
            assert g < 0, dx


def test_stereo_contrast_loss_uses_each_cameras_flow():
    ev_l, h, w = _moving_edge_events(v=4.0, h=16, w=32, seed=1)
    ev_r, _, _ = _moving_edge_events(v=8.0, h=16, w=32, seed=2)
    sf = torch.zeros(1, 4, h // 4, w // 4)
    sf[:, 0], sf[:, 1] = -1.0, -2.0  # 1/4-res px: -4 and -8 full-res px
    right = losses.stereo_contrast_loss(sf, ev_l, ev_r, h, w).item()
    sf_swapped = sf[:, [1, 0, 2, 3]]
    wrong = losses.stereo_contrast_loss(sf_swapped, ev_l, ev_r, h, w).item()
    assert right < wrong


def test_flow_loss_weights():
    assert losses.flow_loss(torch.tensor(2.0), torch.tensor(-1000.0), 0.1, 1e-5).item() == pytest.approx(0.19)
    assert losses.FLOW_WEIGHTS == {"mvsec": (0.1, 1e-5), "dsec": (0.01, 1e-8)}

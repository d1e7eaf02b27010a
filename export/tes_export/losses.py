"""Training losses of TES (paper Sec. 3.4, Eq. 5-8 and the stereo loss).

    stereo_loss        L_stereo = 0.5 SL1(D^0) + 0.7 SL1(D^1) + 1.0 SL1(D)     over valid GT pixels
    residual_disparity Eq. (5)  dD = W_s(dxR, {-D_gt, 0}) - dxL
    warp_disparity     Eq. (6)  D~ = W_s(D_{t-1,gt}, {dxL, dyL}) + dD
    tdc_loss           Eq. (7)  L_tdc = SL1(D_gt, D~)
    contrast_loss      L_c      contrast maximisation: negative contrast of the image of warped events
    flow_loss          Eq. (8)  L_flow = lambda_t L_tdc + lambda_c L_c

Resolution: the stereoscopic flow SF is predicted at 1/4 resolution in 1/4-res pixels while the
ground-truth disparity is at full resolution. The TDC loss upsamples the flow to the GT's grid
(bilinear, ``align_corners=False``, values x4) and is computed at full resolution, so sparse GT
pixels are not averaged away and the residual-disparity lookup at ``w - D_gt`` uses the GT's
sub-pixel disparity. The contrast loss samples the same upsampled flow at each event.

Smooth L1 is ``torch.nn.functional.smooth_l1_loss`` with beta = 1, averaged over the pixels
that count (a mean, so the loss does not scale with image size or GT density).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from . import ops

# Stereo loss weights lambda_0, lambda_1, lambda_f (paper Sec. 3.4).
STEREO_WEIGHTS = (0.5, 0.7, 1.0)
# Flow-loss weights (lambda_t, lambda_c) of Eq. (8), supplement Table C: MVSEC and DSEC.
FLOW_WEIGHTS = {"mvsec": (0.1, 1e-5), "dsec": (0.01, 1e-8)}


def valid_mask(disparity_gt: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Pixels with ground truth: finite, > 0 (0 and NaN mean none) and below the max disparity."""
    return torch.isfinite(disparity_gt) & (disparity_gt > 0) & (disparity_gt < max_disp)


def masked_smooth_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean smooth L1 (beta 1) over ``mask``; 0 (with a graph to ``pred``) when nothing is valid."""
    if mask.any():
        return F.smooth_l1_loss(pred[mask], target[mask], reduction="mean", beta=1.0)
    return pred.sum() * 0.0


def stereo_loss(disp0, disp1, disp_final, disparity_gt, max_disp: int, weights=STEREO_WEIGHTS):
    """L_stereo: smooth L1 of the head-0, head-1 and final disparities ([N,H,W]) against GT."""
    mask = valid_mask(disparity_gt, max_disp)
    target = torch.where(mask, disparity_gt, torch.zeros_like(disparity_gt))
    terms = [masked_smooth_l1(d, target, mask) for d in (disp0, disp1, disp_final)]
    return sum(w * t for w, t in zip(weights, terms))


def upsample_flow(sf: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Stereoscopic flow [N,4,h,w] in grid-``h x w`` pixels -> [N,4,H,W] in full-res pixels.

    Bilinear (``align_corners=False``, i.e. 1/4-res cell centres sit at 4i + 1.5) and the values
    scaled by the resolution ratio, x4 for the network's 1/4-resolution flow.
    """
    n, c, h, w = sf.shape
    if (h, w) == (height, width):
        return sf
    if height % h or width % w or height // h != width // w:
        raise ValueError(f"flow grid {h}x{w} does not divide the disparity grid {height}x{width} evenly")
    scale = height // h
    return F.interpolate(sf, size=(height, width), mode="bilinear", align_corners=False) * scale


def residual_disparity(sf_full: torch.Tensor, disparity_t: torch.Tensor) -> torch.Tensor:
    """Eq. (5): dD = W_s(dxR, {-D_t, 0}) - dxL, everything at the GT's resolution.

    ``sf_full`` [N,4,H,W] = [dxL, dxR, dyL, dyR] in full-res px; ``disparity_t`` [N,H,W]. The right
    flow is read at the matching right pixel ``w - D_t`` (Eq. 1 with flow (-D_t, 0)).
    """
    dx_l, dx_r = sf_full[:, 0:1], sf_full[:, 1:2]
    shift = torch.stack([-disparity_t, torch.zeros_like(disparity_t)], dim=1)
    return (ops.spatial_warp_ref(dx_r, shift) - dx_l).squeeze(1)


def warp_disparity(sf_full: torch.Tensor, disparity_prev: torch.Tensor, disparity_t: torch.Tensor):
    """Eq. (6): D~_t = W_s(D_{t-1}, {dxL, dyL}) + dD_t. Returns ``(D~ [N,H,W], warped validity)``.

    The validity is the warp of the previous GT mask (>= 0.999 means all four bilinear
    neighbours had ground truth and lay inside the image).
    """
    flow_l = torch.cat([sf_full[:, 0:1], sf_full[:, 2:3]], dim=1)
    prev = disparity_prev.unsqueeze(1)
    warped = ops.spatial_warp_ref(prev, flow_l).squeeze(1)
    return warped + residual_disparity(sf_full, disparity_t), flow_l


def tdc_terms(sf: torch.Tensor, disparity_t: torch.Tensor, disparity_prev: torch.Tensor, max_disp: int):
    """Eq. (5)-(6) at the GT's resolution: ``(D~_t, D_t, keep)``, each [N,H,W].

    ``keep`` marks the pixels the TDC loss counts: D_t valid, every bilinear tap of the warped
    D_{t-1} valid, and the matching right pixel ``w - D_t`` inside the image (outside, Eq. 5
    would read the zero padding instead of dxR).
    """
    n, height, width = disparity_t.shape
    sf_full = upsample_flow(sf, height, width)
    valid_t = valid_mask(disparity_t, max_disp)
    valid_prev = valid_mask(disparity_prev, max_disp)
    d_t = torch.where(valid_t, disparity_t, torch.zeros_like(disparity_t))
    d_prev = torch.where(valid_prev, disparity_prev, torch.zeros_like(disparity_prev))
    warped, flow_l = warp_disparity(sf_full, d_prev, d_t)
    warped_valid = ops.spatial_warp_ref(valid_prev.unsqueeze(1).to(sf.dtype), flow_l).squeeze(1) > 0.999
    cols = torch.arange(width, dtype=d_t.dtype, device=d_t.device).view(1, 1, width)
    right_inside = (cols - d_t) >= 0
    return warped, d_t, valid_t & right_inside & warped_valid.detach()


def tdc_loss(sf: torch.Tensor, disparity_t: torch.Tensor, disparity_prev: torch.Tensor, max_disp: int,
             mask: torch.Tensor | None = None):
    """Eq. (7): L_tdc = SL1(D_t, D~_t) over the pixels of :func:`tdc_terms`.

    ``sf`` [N,4,h,w] (any grid dividing the GT's, e.g. the network's 1/4-res flow); ``disparity_t``,
    ``disparity_prev`` [N,H,W] ground truth (0/NaN invalid; densified by a teacher where sparse).
    Gradients reach the flow through both the spatial warp and the residual disparity.
    ``mask`` [N,H,W] (optional) further restricts the pixels (e.g. a visibility mask).
    """
    warped, d_t, keep = tdc_terms(sf, disparity_t, disparity_prev, max_disp)
    if mask is not None:
        keep = keep & mask.bool()
    return masked_smooth_l1(warped, d_t, keep)


@dataclass
class EventBatch:
    """Events of one window per sample, padded: ``xytp`` [N,M,4] (x, y px; t normalised to
    [0, 1] over the window; p in {-1, +1}), ``mask`` [N,M] (True for real events)."""

    xytp: torch.Tensor
    mask: torch.Tensor


def image_of_warped_events(events: EventBatch, flow: torch.Tensor, height: int, width: int):
    """Warp each event to the window end t1 along the backward flow and splat it bilinearly.

    ``flow`` [N,2,H,W] (dx, dy) full-res px, backward over the window: the pixel seen at ``x`` at
    t1 was at ``x + flow`` at t0, so an event at ``(x_e, t)`` is at ``x_e - (1 - t) flow(x_e)`` at
    t1 (t normalised, flow sampled at the event). Returns, per polarity (0: OFF, 1: ON), the
    event count image and the timestamp-weighted image, each [N,2,H,W]; the weight of event i is
    its distance to the reference time, ``tau_i = 1 - t_i``.
    """
    n, m, _ = events.xytp.shape
    x, y, t, p = events.xytp.unbind(-1)
    # Sample the flow at the events (bilinear, pixel centres at integers as in Eq. 1).
    gx = x * (2.0 / max(width - 1, 1)) - 1.0
    gy = y * (2.0 / max(height - 1, 1)) - 1.0
    grid = torch.stack([gx, gy], dim=-1).view(n, 1, m, 2)
    f = F.grid_sample(flow, grid, mode="bilinear", padding_mode="border", align_corners=True).view(n, 2, m)
    tau = 1.0 - t
    wx = x - tau * f[:, 0]
    wy = y - tau * f[:, 1]
    x0, y0 = torch.floor(wx), torch.floor(wy)
    pol = (p > 0).long()
    counts = torch.zeros(n, 2, height * width, dtype=flow.dtype, device=flow.device)
    stamps = torch.zeros_like(counts)
    batch = torch.arange(n, device=flow.device).view(n, 1).expand(n, m)
    for dx in (0, 1):
        for dy in (0, 1):
            xx, yy = x0 + dx, y0 + dy
            k = (1.0 - (wx - xx).abs()) * (1.0 - (wy - yy).abs())
            inside = events.mask & (xx >= 0) & (xx <= width - 1) & (yy >= 0) & (yy <= height - 1)
            k = torch.where(inside, k, torch.zeros_like(k))
            idx = (yy.clamp(0, height - 1) * width + xx.clamp(0, width - 1)).long()
            flat = (batch * 2 + pol) * (height * width) + idx
            counts.view(-1).index_add_(0, flat.view(-1), k.reshape(-1))
            stamps.view(-1).index_add_(0, flat.view(-1), (k * tau).reshape(-1))
    return counts.view(n, 2, height, width), stamps.view(n, 2, height, width)


def contrast_loss(events: EventBatch, flow: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """L_c of one camera: contrast maximisation (Gallego et al. 2018, the loss family of Zhu et al.
    2019 and Paredes-Valles et al. 2021), the negative contrast of the image of warped events.

    Events are warped to t1 by the flow and splatted bilinearly per polarity (I_+, I_-);
    ``L_c = -sum_p sum_x (I_p(x) - mean_x I_p)^2``, a sum over pixels (not a mean), averaged over
    the batch: a sharper IWE (events of an edge aligned on one pixel column) scores lower. The sum
    keeps the scale for which the paper's lambda_c is so small (1e-5 MVSEC, 1e-8 DSEC).

    Why not Zhu's average-timestamp loss: with bilinear splatting its value only rises in jumps
    (a pixel entering the support takes its full tau^2 at once) while its gradient between jumps
    points away from the true flow (tests/test_train_losses.py checks ours does not).
    ``flow`` may be at 1/4 resolution (upsampled like the TDC loss).
    """
    flow = upsample_flow(flow, height, width) if flow.shape[-2:] != (height, width) else flow
    counts, _ = image_of_warped_events(events, flow, height, width)
    dev = counts - counts.mean(dim=(2, 3), keepdim=True)
    return -(dev ** 2).sum(dim=(1, 2, 3)).mean()


def stereo_contrast_loss(sf: torch.Tensor, events_left: EventBatch, events_right: EventBatch,
                         height: int, width: int) -> torch.Tensor:
    """L_c(e_t) of Eq. (8) for the stereo pair: left events with (dxL, dyL), right with (dxR, dyR)."""
    sf_full = upsample_flow(sf, height, width)
    flow_l = torch.cat([sf_full[:, 0:1], sf_full[:, 2:3]], dim=1)
    flow_r = torch.cat([sf_full[:, 1:2], sf_full[:, 3:4]], dim=1)
    return contrast_loss(events_left, flow_l, height, width) + contrast_loss(events_right, flow_r, height, width)


def flow_loss(tdc: torch.Tensor, contrast: torch.Tensor, lambda_t: float, lambda_c: float) -> torch.Tensor:
    """Eq. (8): L_flow = lambda_t L_tdc + lambda_c L_c."""
    return lambda_t * tdc + lambda_c * contrast

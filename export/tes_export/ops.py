"""The five `tes` operators: torch reference implementations and their ONNX export.

Each operator is written once, here, with the exact semantics of docs/spec.md (section 2, "The
operators"). They are differentiable (training uses them directly). During `torch.onnx.export`
(``dynamo=False``) each call goes through an ``autograd.Function`` whose ``symbolic`` emits
either one ``tes``-domain node (``export_mode("tes")``) or the same computation lowered to
standard ONNX ops (``export_mode("standard")``).

Paper equations:
    spatial_warp      Eq. (1)   W_s(F, f)(c,h,w) = F(c, h + dy(h,w), w + dx(h,w))
    cost_volume_warp  Eq. (2)   dd(d,h,w) = dxL(h,w) - dxR(h, w - d)
                      Eq. (3)   W_c(C, f)(c,d,h,w) = C(c, d + dd, h + dyL, w + dxL)
    entropy           Eq. (4)   E(h,w) = -sum_d p log p,  p = softmax_d(P)
    entropy_fusion    Sec. 3.3  w0 * C_t + w1 * warped C_{t-1}
    disparity_regression  Sec. 3.1 "Disparity Regression", Table B1 Output2: trilinear
                      upsampling of the final logits by 4, softmax over disparity, soft argmin
                      (Kendall et al.): disp(h,w) = sum_d d softmax_d(up(P))(d,h,w)
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F

TES_DOMAIN = "tes"
TES_DOMAIN_VERSION = 1

_EXPORT_MODE = "tes"
# Names given to tensors in the exported graph, in the order the exporter meets them.
_TAGS: list[str] | None = None
# Eager mode: named intermediates of the current step, when recording (golden files).
_RECORD: dict[str, torch.Tensor] | None = None


@contextlib.contextmanager
def record():
    """Collect every named intermediate (``tag`` names) computed inside the block."""
    global _RECORD
    saved, _RECORD = _RECORD, {}
    try:
        yield _RECORD
    finally:
        _RECORD = saved


def _record(name: str, x: torch.Tensor) -> torch.Tensor:
    if _RECORD is not None:
        _RECORD[name] = x.detach().clone()
    return x


@contextlib.contextmanager
def export_mode(mode: str):
    """Select how the operators export: ``"tes"`` (custom nodes) or ``"standard"``."""
    global _EXPORT_MODE, _TAGS
    if mode not in ("tes", "standard"):
        raise ValueError(f"unknown export mode {mode!r}: expected 'tes' or 'standard'")
    saved = (_EXPORT_MODE, _TAGS)
    _EXPORT_MODE, _TAGS = mode, []
    try:
        yield _TAGS
    finally:
        _EXPORT_MODE, _TAGS = saved


def _exporting() -> bool:
    return torch.onnx.is_in_onnx_export()


# --------------------------------------------------------------------------------------------
# Reference implementations (what every runtime must reproduce)
# --------------------------------------------------------------------------------------------


def _normalise(coord: torch.Tensor, size: int) -> torch.Tensor:
    """Pixel coordinate (centres at integers) -> grid_sample's [-1, 1] with align_corners=True."""
    return coord * (2.0 / max(size - 1, 1)) - 1.0


def spatial_warp_ref(x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Eq. (1): backward bilinear warp of ``x[N,C,H,W]`` by ``flow[N,2,H,W]`` = (dx, dy) in pixels.

    ``y(c,h,w) = x(c, h + dy, w + dx)``; neighbours outside the image contribute 0.
    """
    _check_rank("SpatialWarp", "x", x, 4)
    _check_rank("SpatialWarp", "flow", flow, 4)
    n, _, h, w = x.shape
    if flow.shape != (n, 2, h, w):
        raise ValueError(f"SpatialWarp: flow must be [{n}, 2, {h}, {w}], got {list(flow.shape)}")
    ys = torch.arange(h, dtype=x.dtype, device=x.device).view(1, h, 1)
    xs = torch.arange(w, dtype=x.dtype, device=x.device).view(1, 1, w)
    gx = _normalise(xs + flow[:, 0], w)
    gy = _normalise(ys + flow[:, 1], h)
    grid = torch.stack((gx, gy), dim=-1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def disparity_flow(sf: torch.Tensor, d: int) -> torch.Tensor:
    """Eq. (2): ``dd(d,h,w) = dxL(h,w) - dxR(h, w - d)``, ``w - d`` clamped to ``[0, W-1]``.

    ``sf[N,4,H,W]`` = [dxL, dxR, dyL, dyR]; returns ``[N, d, H, W]``.
    """
    w = sf.shape[-1]
    cols = torch.arange(w, device=sf.device).view(1, w) - torch.arange(d, device=sf.device).view(d, 1)
    cols = cols.clamp(0, w - 1)  # [d, W]
    dx_r = sf[:, 1]  # [N, H, W]
    dx_r_shifted = dx_r[:, :, cols]  # [N, H, d, W]
    return sf[:, 0:1] - dx_r_shifted.permute(0, 2, 1, 3)


def cost_volume_warp_ref(cost: torch.Tensor, sf: torch.Tensor) -> torch.Tensor:
    """Eq. (2)-(3): trilinear backward warp of ``cost[N,C,D,H,W]`` by the stereoscopic flow.

    Samples ``cost`` at ``(d + dd(d,h,w), h + dyL(h,w), w + dxL(h,w))``. Spatial neighbours outside
    the volume contribute 0; the disparity coordinate is clamped to ``[0, D-1]`` (border).
    """
    _check_rank("CostVolumeWarp", "cost", cost, 5)
    _check_rank("CostVolumeWarp", "sf", sf, 4)
    n, _, d, h, w = cost.shape
    if sf.shape != (n, 4, h, w):
        raise ValueError(f"CostVolumeWarp: sf must be [{n}, 4, {h}, {w}], got {list(sf.shape)}")
    dd = disparity_flow(sf, d)  # [N, D, H, W]
    ds = torch.arange(d, dtype=cost.dtype, device=cost.device).view(1, d, 1, 1)
    ys = torch.arange(h, dtype=cost.dtype, device=cost.device).view(1, 1, h, 1)
    xs = torch.arange(w, dtype=cost.dtype, device=cost.device).view(1, 1, 1, w)
    # Clamping the coordinate is exactly border padding on the disparity axis, so zeros padding
    # in grid_sample then only acts on H and W.
    zd = (ds + dd).clamp(0, d - 1)
    zy = (ys + sf[:, 2:3]).expand(n, d, h, w)
    zx = (xs + sf[:, 0:1]).expand(n, d, h, w)
    grid = torch.stack((_normalise(zx, w), _normalise(zy, h), _normalise(zd, d)), dim=-1)
    return F.grid_sample(cost, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def entropy_ref(logits: torch.Tensor) -> torch.Tensor:
    """Eq. (4): ``-sum_d p log p`` over the disparity axis of ``logits[N,1,D,H,W]`` -> ``[N,1,H,W]``.

    Uses log-softmax, so it is finite for any finite logits.
    """
    _check_rank("Entropy", "logits", logits, 5)
    if logits.shape[1] != 1:
        raise ValueError(f"Entropy: logits must have 1 channel, got {logits.shape[1]}")
    logp = torch.log_softmax(logits, dim=2)
    return -(logp.exp() * logp).sum(dim=2)


def entropy_fusion_ref(cost: torch.Tensor, warped_cost: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Entropy-based reliability fusion (Sec. 3.3): ``w0 * C_t + w1 * warped C_{t-1}``.

    ``w[N,2,H,W]`` broadcasts over channels and disparities.
    """
    _check_rank("EntropyFusion", "cost", cost, 5)
    if warped_cost.shape != cost.shape:
        raise ValueError(
            f"EntropyFusion: warped_cost {list(warped_cost.shape)} must match cost {list(cost.shape)}"
        )
    n, _, _, h, wd = cost.shape
    if w.shape != (n, 2, h, wd):
        raise ValueError(f"EntropyFusion: w must be [{n}, 2, {h}, {wd}], got {list(w.shape)}")
    return w[:, 0:1].unsqueeze(2) * cost + w[:, 1:2].unsqueeze(2) * warped_cost


def disparity_regression_ref(logits: torch.Tensor) -> torch.Tensor:
    """Sec. 3.1 (disparity regression), Table B1 Output2: ``logits[N,1,d,h,w]`` -> ``[N,4h,4w]``.

    The logits are upsampled trilinearly (``align_corners=False``) to ``[N,1,4d,4h,4w]`` (D = 4d
    is the maximum disparity), turned into a probability over the disparity axis with softmax,
    and regressed with the soft argmin ``sum_d d p_d`` (pixels of the full-resolution image).
    """
    _check_rank("DisparityRegression", "logits", logits, 5)
    if logits.shape[1] != 1:
        raise ValueError(f"DisparityRegression: logits must have 1 channel, got {logits.shape[1]}")
    _, _, d, h, w = logits.shape
    up = F.interpolate(logits, size=(4 * d, 4 * h, 4 * w), mode="trilinear", align_corners=False)[:, 0]
    disp = torch.arange(4 * d, dtype=up.dtype, device=up.device).view(1, 4 * d, 1, 1)
    return (torch.softmax(up, dim=1) * disp).sum(dim=1)


def _disparity_regression_standard(logits: torch.Tensor) -> torch.Tensor:
    """:func:`disparity_regression_ref` as the ``--ops standard`` graph computes it.

    The soft argmin is written as ``sum_d d e_d / sum_d e_d`` with ``e = exp(l - max_d l)``: the
    same function, but ONNX Runtime runs a Softmax over a non-last axis as transpose, softmax,
    transpose (46 % of an MVSEC frame); this form exports to ReduceMax, Exp and ReduceSum.
    """
    _, _, d, h, w = logits.shape
    up = F.interpolate(logits, size=(4 * d, 4 * h, 4 * w), mode="trilinear", align_corners=False)
    # up[:, 0], not squeeze(1): torch exports squeeze as an If on the shape, which tract refuses.
    up = up[:, 0]
    disp = torch.arange(4 * d, dtype=up.dtype, device=up.device).view(1, 4 * d, 1, 1)
    e = torch.exp(up - up.amax(dim=1, keepdim=True))
    return (e * disp).sum(dim=1) / e.sum(dim=1)


def _check_rank(op: str, name: str, t: torch.Tensor, rank: int) -> None:
    if t.dim() != rank:
        raise ValueError(f"{op}: {name} must have rank {rank}, got shape {list(t.shape)}")


# --------------------------------------------------------------------------------------------
# ONNX export: one tes node, or the standard-op lowering
# --------------------------------------------------------------------------------------------


def _const(g, value, dtype=torch.float32):
    return g.op("Constant", value_t=torch.tensor(value, dtype=dtype))


def _slice(g, x, start: int, end: int, axis: int):
    return g.op(
        "Slice",
        x,
        _const(g, [start], torch.int64),
        _const(g, [end], torch.int64),
        _const(g, [axis], torch.int64),
    )


def _pixel_to_grid(g, coord, size: int):
    scale = 2.0 / max(size - 1, 1)
    return g.op("Sub", g.op("Mul", coord, _const(g, scale)), _const(g, 1.0))


def _lower_spatial_warp(g, shape, x, flow):
    _, _, h, w = shape
    xs = _const(g, torch.arange(w, dtype=torch.float32).view(1, 1, w).tolist())
    ys = _const(g, torch.arange(h, dtype=torch.float32).view(1, h, 1).tolist())
    sq = _const(g, [1], torch.int64)
    fx = g.op("Squeeze", _slice(g, flow, 0, 1, 1), sq)
    fy = g.op("Squeeze", _slice(g, flow, 1, 2, 1), sq)
    gx = g.op("Unsqueeze", _pixel_to_grid(g, g.op("Add", fx, xs), w), _const(g, [3], torch.int64))
    gy = g.op("Unsqueeze", _pixel_to_grid(g, g.op("Add", fy, ys), h), _const(g, [3], torch.int64))
    grid = g.op("Concat", gx, gy, axis_i=3)
    return g.op("GridSample", x, grid, align_corners_i=1, mode_s="linear", padding_mode_s="zeros")


def _lower_cost_volume_warp(g, shape, cost, sf):
    _, _, d, h, w = shape
    cols = (torch.arange(w).view(1, w) - torch.arange(d).view(d, 1)).clamp(0, w - 1)
    dx_l = _slice(g, sf, 0, 1, 1)  # [N,1,H,W]
    dx_r = _slice(g, sf, 1, 2, 1)  # [N,1,H,W]
    dy_l = _slice(g, sf, 2, 3, 1)
    # dxR(h, w - d) for every d: gather columns, then [N,1,H,d*W] -> [N,1,d,H,W]
    shifted = g.op("Gather", dx_r, _const(g, cols.reshape(-1).tolist(), torch.int64), axis_i=3)
    shifted = g.op("Reshape", shifted, _const(g, [-1, 1, h, d, w], torch.int64))
    shifted = g.op("Transpose", shifted, perm_i=[0, 1, 3, 2, 4])
    dd = g.op("Sub", g.op("Unsqueeze", dx_l, _const(g, [2], torch.int64)), shifted)  # [N,1,d,H,W]
    ds = _const(g, torch.arange(d, dtype=torch.float32).view(1, 1, d, 1, 1).tolist())
    zd = g.op("Clip", g.op("Add", dd, ds), _const(g, 0.0), _const(g, float(d - 1)))
    zeros = g.op("Mul", zd, _const(g, 0.0))  # broadcast helper, [N,1,d,H,W]
    xs = _const(g, torch.arange(w, dtype=torch.float32).view(1, 1, 1, 1, w).tolist())
    ys = _const(g, torch.arange(h, dtype=torch.float32).view(1, 1, 1, h, 1).tolist())
    zx = g.op("Add", g.op("Add", g.op("Unsqueeze", dx_l, _const(g, [2], torch.int64)), xs), zeros)
    zy = g.op("Add", g.op("Add", g.op("Unsqueeze", dy_l, _const(g, [2], torch.int64)), ys), zeros)
    # [N,1,d,H,W] each -> grid [N,d,H,W,3] in (x, y, z) order
    grid = g.op(
        "Concat",
        _pixel_to_grid(g, zx, w),
        _pixel_to_grid(g, zy, h),
        _pixel_to_grid(g, zd, d),
        axis_i=1,
    )
    grid = g.op("Transpose", grid, perm_i=[0, 2, 3, 4, 1])
    return g.op("GridSample", cost, grid, align_corners_i=1, mode_s="linear", padding_mode_s="zeros")


def _lower_entropy(g, shape, logits):
    logp = g.op("LogSoftmax", logits, axis_i=2)
    plogp = g.op("Mul", g.op("Exp", logp), logp)
    return g.op("Neg", g.op("ReduceSum", plogp, _const(g, [2], torch.int64), keepdims_i=0))


def _lower_entropy_fusion(g, shape, cost, warped_cost, w):
    ax = _const(g, [2], torch.int64)
    w0 = g.op("Unsqueeze", _slice(g, w, 0, 1, 1), ax)
    w1 = g.op("Unsqueeze", _slice(g, w, 1, 2, 1), ax)
    return g.op("Add", g.op("Mul", w0, cost), g.op("Mul", w1, warped_cost))


def _emit(g, op_type: str, lower, tag: str, shape, *inputs):
    """``shape``: the first input's static shape, taken while tracing (the JIT graph may not
    carry it this late)."""
    shape = list(shape)
    if _EXPORT_MODE == "tes":
        y = g.op(f"{TES_DOMAIN}::{op_type}", *inputs)
        if op_type == "Entropy":
            sizes = shape[:2] + shape[3:]
        elif op_type == "DisparityRegression":
            sizes = [shape[0], 4 * shape[3], 4 * shape[4]]
        else:
            sizes = shape
        # The exporter cannot infer a custom node's type; downstream symbolics need it.
        y.setType(torch._C.TensorType.create_from_tensor(torch.zeros(sizes)))
    else:
        y = lower(g, shape, *inputs)
    return _tag_value(g, y, tag)


def _tag_value(g, y, tag: str):
    out = g.op("Identity", y)
    out.setType(y.type())
    if _TAGS is not None:
        _TAGS.append(tag)
    return out


class _SpatialWarp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, flow, tag, shape):
        return spatial_warp_ref(x, flow)

    @staticmethod
    def symbolic(g, x, flow, tag, shape):
        return _emit(g, "SpatialWarp", _lower_spatial_warp, tag, shape, x, flow)


class _CostVolumeWarp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, cost, sf, tag, shape):
        return cost_volume_warp_ref(cost, sf)

    @staticmethod
    def symbolic(g, cost, sf, tag, shape):
        return _emit(g, "CostVolumeWarp", _lower_cost_volume_warp, tag, shape, cost, sf)


class _Entropy(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, tag, shape):
        return entropy_ref(logits)

    @staticmethod
    def symbolic(g, logits, tag, shape):
        return _emit(g, "Entropy", _lower_entropy, tag, shape, logits)


class _EntropyFusion(torch.autograd.Function):
    @staticmethod
    def forward(ctx, cost, warped_cost, w, tag, shape):
        return entropy_fusion_ref(cost, warped_cost, w)

    @staticmethod
    def symbolic(g, cost, warped_cost, w, tag, shape):
        return _emit(g, "EntropyFusion", _lower_entropy_fusion, tag, shape, cost, warped_cost, w)


class _DisparityRegression(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, tag, shape):
        return disparity_regression_ref(logits)

    @staticmethod
    def symbolic(g, logits, tag, shape):
        # Only ``--ops tes`` reaches this: the standard form is traced from torch code instead.
        return _emit(g, "DisparityRegression", None, tag, shape, logits)


class _Tag(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, tag):
        return x.clone()

    @staticmethod
    def symbolic(g, x, tag):
        return _tag_value(g, x, tag)


# --------------------------------------------------------------------------------------------
# Public API: call these from the network
# --------------------------------------------------------------------------------------------


def spatial_warp(x: torch.Tensor, flow: torch.Tensor, tag: str = "spatial_warp") -> torch.Tensor:
    """Eq. (1). See :func:`spatial_warp_ref`."""
    if _exporting():
        return _SpatialWarp.apply(x, flow, tag, tuple(x.shape))
    return _record(tag, spatial_warp_ref(x, flow))


def cost_volume_warp(cost: torch.Tensor, sf: torch.Tensor, tag: str = "cost_volume_warp") -> torch.Tensor:
    """Eq. (2)-(3). See :func:`cost_volume_warp_ref`."""
    if _exporting():
        return _CostVolumeWarp.apply(cost, sf, tag, tuple(cost.shape))
    return _record(tag, cost_volume_warp_ref(cost, sf))


def entropy(logits: torch.Tensor, tag: str = "entropy") -> torch.Tensor:
    """Eq. (4). See :func:`entropy_ref`."""
    if _exporting():
        return _Entropy.apply(logits, tag, tuple(logits.shape))
    return _record(tag, entropy_ref(logits))


def entropy_fusion(
    cost: torch.Tensor, warped_cost: torch.Tensor, w: torch.Tensor, tag: str = "entropy_fusion"
) -> torch.Tensor:
    """Sec. 3.3 fusion. See :func:`entropy_fusion_ref`."""
    if _exporting():
        return _EntropyFusion.apply(cost, warped_cost, w, tag, tuple(cost.shape))
    return _record(tag, entropy_fusion_ref(cost, warped_cost, w))


def disparity_regression(logits: torch.Tensor, tag: str = "disparity") -> torch.Tensor:
    """Sec. 3.1 disparity regression. See :func:`disparity_regression_ref`.

    ``--ops tes`` exports one ``DisparityRegression`` node (the kernel computes each pixel's
    upsampled logits on the fly, never the ``[N,4d,4h,4w]`` volume); ``--ops standard`` exports
    Resize, ReduceMax, Exp and ReduceSum (:func:`_disparity_regression_standard`).
    """
    if _exporting():
        if _EXPORT_MODE == "tes":
            return _DisparityRegression.apply(logits, tag, tuple(logits.shape))
        return _Tag.apply(_disparity_regression_standard(logits), tag)
    return _record(tag, disparity_regression_ref(logits))


def tag(x: torch.Tensor, name: str) -> torch.Tensor:
    """Name an intermediate tensor in the exported graph (identity in torch)."""
    if _exporting():
        return _Tag.apply(x, name)
    return _record(name, x)

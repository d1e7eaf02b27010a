"""The TES network (paper Sec. 3, supplement Table B1), one time step at a time.

Layout follows Table B1 top to bottom: :class:`FeatureExtractor` (Conv0-4, Avg1-2, Fusion),
:class:`StereoscopicFlowNet` (Flow0-1), feature warping and fusion, the concatenation cost
volume, :class:`CostAggregation` (3D-Conv0-2), :class:`Hourglass` 0 and 1 with their output
heads, the entropy filter and :class:`FusionWeights`, cost-volume warping and entropy fusion,
hourglass 2 and the soft-argmin regression.

``TESNet.step(voxel_left, voxel_right, state)`` is the streaming API; ``state=None`` starts a
stream. Every tensor that crosses the ONNX boundary is named with :func:`ops.tag` so the exported
graph and the golden file use the names of docs/contract.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import ops
from .config import SIZE_MULTIPLE, TESConfig

# ---------------------------------------------------------------------------------------------
# Building blocks (PSMNet / GwcNet style: conv + BN, ReLU unless a residual add follows)
# ---------------------------------------------------------------------------------------------


def conv_bn(cin, cout, k=3, stride=1, dilation=1, relu=True) -> nn.Sequential:
    pad = dilation * (k - 1) // 2
    layers = [nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False), nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def conv_bn_3d(cin, cout, k=3, stride=1, relu=True) -> nn.Sequential:
    layers = [nn.Conv3d(cin, cout, k, stride, (k - 1) // 2, bias=False), nn.BatchNorm3d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def deconv_bn_3d(cin, cout, k=7, stride=3) -> nn.Sequential:
    # output = (n-1)*stride - 2*pad + k + output_padding = 3n for k=7, stride=3, pad=3, op=2
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, k, stride, (k - 1) // 2, output_padding=stride - 1, bias=False),
        nn.BatchNorm3d(cout),
    )


class BasicBlock(nn.Module):
    """[3x3, c; 3x3, c] with identity (or 1x1 projection) shortcut."""

    def __init__(self, cin, cout, stride=1, dilation=1):
        super().__init__()
        self.conv1 = conv_bn(cin, cout, 3, stride, dilation)
        self.conv2 = conv_bn(cout, cout, 3, 1, dilation, relu=False)
        self.shortcut = None
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return F.relu(y + (x if self.shortcut is None else self.shortcut(x)))


def _stage(cin, cout, blocks, stride=1, dilation=1) -> nn.Sequential:
    return nn.Sequential(
        BasicBlock(cin, cout, stride, dilation), *[BasicBlock(cout, cout, 1, dilation) for _ in range(blocks - 1)]
    )


# ---------------------------------------------------------------------------------------------
# Table B1 modules
# ---------------------------------------------------------------------------------------------


class FeatureExtractor(nn.Module):
    """Conv0-Conv4, Avg1, Avg2 and Fusion of Table B1: voxel grid -> F_t at 1/4 resolution."""

    def __init__(self, cfg: TESConfig):
        super().__init__()
        c1, c2, c3 = cfg.stage_channels
        self.conv0 = nn.Sequential(conv_bn(cfg.bins, c1, stride=2), conv_bn(c1, c1), conv_bn(c1, c1))
        self.conv1 = _stage(c1, c1, 2)
        self.conv2 = _stage(c1, c2, 3, stride=2)
        self.conv3 = _stage(c2, c3, 2)
        self.conv4 = _stage(c3, c3, 2, dilation=2)
        self.pool_sizes = cfg.pool_sizes
        self.avg = nn.ModuleList([conv_bn(c3, c1) for _ in cfg.pool_sizes])
        self.fusion = nn.Sequential(
            conv_bn(c2 + c3 + c1 * len(cfg.pool_sizes), c3),
            nn.Conv2d(c3, cfg.feature_channels, 3, 1, 1),
        )

    def forward(self, voxel):
        x2 = self.conv2(self.conv1(self.conv0(voxel)))
        x4 = self.conv4(self.conv3(x2))
        size = x4.shape[-2:]
        pooled = [
            F.interpolate(conv(F.avg_pool2d(x4, k, k)), size=size, mode="bilinear", align_corners=False)
            for k, conv in zip(self.pool_sizes, self.avg)
        ]
        return self.fusion(torch.cat([x2, x4, *pooled], dim=1))


class StereoscopicFlowNet(nn.Module):
    """Flow0-Flow1: cat(F_t^L, F_t^R) -> SF_t = [dxL, dxR, dyL, dyR] (backward, 1/4-res px).

    Nine 3x3 convolutions (Sec. 3.2). The last is zero-initialised, so an untrained network
    starts from zero flow, i.e. plain copying of the previous state.
    """

    def __init__(self, cfg: TESConfig):
        super().__init__()
        cin = 2 * cfg.feature_channels
        layers = [conv_bn(cin, cfg.flow_channels)]
        layers += [conv_bn(cfg.flow_channels, cfg.flow_channels) for _ in range(cfg.flow_layers - 1)]
        self.flow0 = nn.Sequential(*layers)
        self.skip = None if cin == cfg.flow_channels else nn.Conv2d(cin, cfg.flow_channels, 1)
        self.flow1 = nn.Conv2d(cfg.flow_channels, 4, 3, 1, 1)
        nn.init.zeros_(self.flow1.weight)
        nn.init.zeros_(self.flow1.bias)

    def forward(self, feat_left, feat_right):
        x = torch.cat([feat_left, feat_right], dim=1)
        y = self.flow0(x) + (x if self.skip is None else self.skip(x))
        return self.flow1(y)


def concat_cost_volume(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """Kendall et al. concatenation volume: C[:Cf,d,h,w] = L[:,h,w], C[Cf:,d,h,w] = R[:,h,w-d] (0 if w<d)."""
    w = left.shape[-1]
    slices = [torch.cat([left, F.pad(right[..., : w - d], (d, 0)) if d else right], dim=1) for d in range(levels)]
    return torch.stack(slices, dim=2)


class CostAggregation(nn.Module):
    """3D-Conv0, 3D-Conv1 and their sum 3D-Conv2."""

    def __init__(self, cfg: TESConfig):
        super().__init__()
        c = cfg.cost_channels
        self.conv0 = nn.Sequential(conv_bn_3d(2 * cfg.feature_channels, c), conv_bn_3d(c, c))
        self.conv1 = nn.Sequential(conv_bn_3d(c, c), conv_bn_3d(c, c, relu=False))

    def forward(self, volume):
        x = self.conv0(volume)
        return x + self.conv1(x)


class OutputHead(nn.Module):
    """3D-Output: [3x3x3, c], [3x3x3, 1] -> disparity logits at 1/4 resolution."""

    def __init__(self, c):
        super().__init__()
        self.net = nn.Sequential(conv_bn_3d(c, c), nn.Conv3d(c, 1, 3, 1, 1))

    def forward(self, x):
        return self.net(x)


class Hourglass(nn.Module):
    """3D-Stack: 7x7x7 stride-3 conv down to 1/12, 3x3x3 convs, 7x7x7 stride-3 deconv back.

    ``kind`` selects the wiring of Table B1: ``"first"`` (Stack0), ``"second"`` (Stack1, adds the
    first hourglass's inner features), ``"final"`` (Stack2, the refinement hourglass).
    """

    def __init__(self, cfg: TESConfig, kind: str):
        super().__init__()
        if kind not in ("first", "second", "final"):
            raise ValueError(f"hourglass kind {kind!r}: expected first, second or final")
        c, ch = cfg.cost_channels, cfg.hourglass_channels
        self.kind = kind
        self.down = conv_bn_3d(c, ch, 7, stride=3)
        if kind == "final":
            self.inner1 = nn.Sequential(conv_bn_3d(ch, ch), conv_bn_3d(ch, ch))
            self.inner2 = nn.Sequential(conv_bn_3d(ch, ch), conv_bn_3d(ch, ch), conv_bn_3d(ch, ch, relu=False))
        else:
            self.inner1 = conv_bn_3d(ch, ch, relu=kind == "first")
            self.inner2 = nn.Sequential(conv_bn_3d(ch, ch), conv_bn_3d(ch, ch), conv_bn_3d(ch, ch, relu=False))
        self.up = deconv_bn_3d(ch, c)

    def forward(self, x, base, prev=None):
        """``base``: 3D-Conv2 (added after the deconv); ``prev``: (s1, s3) of the first hourglass."""
        s0 = self.down(x)
        if self.kind == "second":  # Stack1-1 adds Stack0-3, Stack1-3 adds Stack0-1
            s1 = F.relu(self.inner1(s0) + prev[1])
            s3 = F.relu(self.inner2(s1) + prev[0])
        else:  # first and final: the residual inside the hourglass only
            s1 = self.inner1(s0)
            s3 = F.relu(self.inner2(s1) + s1)
        out = F.relu(self.up(s3) + base)
        return out, (s1, s3)


class FusionWeights(nn.Module):
    """Weight0 & Weight1: cat(E_t, warped E_{t-1}) -> [3x3, c] x 3 -> 3x3, 2 -> sigmoid."""

    def __init__(self, cfg: TESConfig):
        super().__init__()
        c = cfg.weight_channels
        self.net = nn.Sequential(conv_bn(2, c), conv_bn(c, c), conv_bn(c, c), nn.Conv2d(c, 2, 3, 1, 1))

    def forward(self, entropy, warped_entropy):
        return torch.sigmoid(self.net(torch.cat([entropy, warped_entropy], dim=1)))


def regress_disparity(logits: torch.Tensor, max_disp: int) -> torch.Tensor:
    """Trilinear upsampling of [N,1,D/4,H/4,W/4] logits to [N,1,D,H,W], softmax, soft-argmin
    (:func:`ops.disparity_regression_ref`; the exported graph uses :func:`ops.disparity_regression`)."""
    if logits.shape[2] * 4 != max_disp:
        raise ValueError(f"regress_disparity: {logits.shape[2]} disparity levels do not upsample to max_disp {max_disp}")
    return ops.disparity_regression_ref(logits)


# ---------------------------------------------------------------------------------------------
# The whole network
# ---------------------------------------------------------------------------------------------


@dataclass
class State:
    """What a stream carries from t-1 to t (docs/contract.md: prev_* / next_*)."""

    feat_left: torch.Tensor  # F'^L, [N, Cf, H/4, W/4]
    feat_right: torch.Tensor  # F'^R
    cost: torch.Tensor  # final cost, [N, Cc, D/4, H/4, W/4]
    entropy: torch.Tensor  # final entropy, [N, 1, H/4, W/4]
    valid: torch.Tensor  # [N]: 1 when this state is real, 0 on a stream's first frame

    def detach(self) -> "State":
        return State(*(t.detach() for t in self.as_tuple()))

    def as_tuple(self):
        return (self.feat_left, self.feat_right, self.cost, self.entropy, self.valid)


STATE_NAMES = ("feat_left", "feat_right", "cost", "entropy", "valid")


class TESNet(nn.Module):
    STATE_NAMES = STATE_NAMES

    def __init__(self, cfg: TESConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.encoder = FeatureExtractor(cfg)
        self.flow = StereoscopicFlowNet(cfg)
        if cfg.feature_warp:
            # Feature Warping: cat(F_t, W_s(F'_{t-1})) -> 3x3 conv -> F'_t
            self.fuse_feat = nn.Conv2d(2 * cfg.feature_channels, cfg.feature_channels, 3, 1, 1)
        self.aggregation = CostAggregation(cfg)
        self.hourglass0 = Hourglass(cfg, "first")
        self.hourglass1 = Hourglass(cfg, "second")
        self.head0 = OutputHead(cfg.cost_channels)  # training only
        self.head1 = OutputHead(cfg.cost_channels)  # P_t, for the entropy filter
        if cfg.entropy_fusion:
            self.weights = FusionWeights(cfg)
        self.hourglass2 = Hourglass(cfg, "final")
        self.head2 = OutputHead(cfg.cost_channels)

    # -- shapes ----------------------------------------------------------------------------

    def check_voxel(self, voxel: torch.Tensor, side: str) -> None:
        cfg = self.cfg
        ph, pw = cfg.padded_size
        expected = f"[N, {cfg.bins}, H, W] with H, W multiples of {SIZE_MULTIPLE} (config {cfg.name}: [N, {cfg.bins}, {ph}, {pw}])"
        if voxel.dim() != 4:
            raise ValueError(f"voxel_{side}: expected {expected}, got shape {list(voxel.shape)}")
        _, b, h, w = voxel.shape
        min_side = 4 * max(cfg.pool_sizes)
        if b != cfg.bins or h % SIZE_MULTIPLE or w % SIZE_MULTIPLE or h < min_side or w < min_side:
            raise ValueError(
                f"voxel_{side}: expected {expected} and at least {min_side}x{min_side}, got shape {list(voxel.shape)}"
            )

    def state_shapes(self, n: int, h: int, w: int) -> dict[str, tuple[int, ...]]:
        cfg = self.cfg
        h4, w4 = h // 4, w // 4
        return {
            "feat_left": (n, cfg.feature_channels, h4, w4),
            "feat_right": (n, cfg.feature_channels, h4, w4),
            "cost": (n, cfg.cost_channels, cfg.disp_levels, h4, w4),
            "entropy": (n, 1, h4, w4),
            "valid": (n,),
        }

    def initial_state(self, n: int, h: int, w: int, device=None, dtype=torch.float32) -> State:
        """Zeros everywhere, ``valid = 0``: the first frame of a stream."""
        return State(*(torch.zeros(s, device=device, dtype=dtype) for s in self.state_shapes(n, h, w).values()))

    def check_state(self, state: State, n: int, h: int, w: int) -> None:
        for name, shape in self.state_shapes(n, h, w).items():
            got = tuple(getattr(state, name).shape)
            if got != shape:
                raise ValueError(f"state.{name}: expected shape {list(shape)}, got {list(got)}")

    # -- one time step -----------------------------------------------------------------------

    def step(self, voxel_left: torch.Tensor, voxel_right: torch.Tensor, state: State | None = None):
        """One time step. Returns ``(disparity [N,H,W], new_state, aux)``.

        ``aux`` holds the stereoscopic flow ``"flow"`` [N,4,H/4,W/4] and, in training mode, the
        head-0 and head-1 disparities ``"disp0"``, ``"disp1"``.
        """
        cfg, tag = self.cfg, ops.tag
        self.check_voxel(voxel_left, "left")
        self.check_voxel(voxel_right, "right")
        if voxel_left.shape != voxel_right.shape:
            raise ValueError(
                f"voxel_left {list(voxel_left.shape)} and voxel_right {list(voxel_right.shape)} differ"
            )
        n, _, h, w = voxel_left.shape
        if state is None:
            state = self.initial_state(n, h, w, voxel_left.device, voxel_left.dtype)
        self.check_state(state, n, h, w)

        # Feature extraction (shared weights) and stereoscopic flow
        feat_l = tag(self.encoder(voxel_left), "feat_left")
        feat_r = tag(self.encoder(voxel_right), "feat_right")
        sf = tag(self.flow(feat_l, feat_r), "flow")
        flow_l = torch.cat([sf[:, 0:1], sf[:, 2:3]], dim=1)  # (dxL, dyL)
        flow_r = torch.cat([sf[:, 1:2], sf[:, 3:4]], dim=1)  # (dxR, dyR)

        # Feature warping (Eq. 1) and fusion -> F'_t
        if cfg.feature_warp:
            warped_l = ops.spatial_warp(state.feat_left, flow_l, "warped_feat_left")
            warped_r = ops.spatial_warp(state.feat_right, flow_r, "warped_feat_right")
            fused_l = self.fuse_feat(torch.cat([feat_l, warped_l], dim=1))
            fused_r = self.fuse_feat(torch.cat([feat_r, warped_r], dim=1))
        else:
            fused_l, fused_r = feat_l, feat_r
        fused_l = tag(fused_l, "next_feat_left")
        fused_r = tag(fused_r, "next_feat_right")

        # Initial cost volume and aggregation
        volume = concat_cost_volume(fused_l, fused_r, cfg.disp_levels)
        base = self.aggregation(volume)
        cost0, inner0 = self.hourglass0(base, base)
        cost1, _ = self.hourglass1(cost0, base, inner0)
        cost1 = tag(cost1, "cost_init")  # C_t
        logits1 = tag(self.head1(cost1), "logits1")  # P_t

        # Cost refinement via temporal aggregation (Sec. 3.3)
        valid = state.valid.view(n, 1, 1, 1)
        if cfg.cost_warp:
            warped_cost = ops.cost_volume_warp(state.cost, sf, "warped_cost")
            if cfg.entropy_fusion:
                ent = ops.entropy(logits1, "entropy")  # Eq. 4
                warped_ent = ops.spatial_warp(state.entropy, flow_l, "warped_entropy")
                weights = self.weights(ent, warped_ent)
            else:
                weights = torch.full((n, 2, h // 4, w // 4), 0.5, dtype=cost1.dtype, device=cost1.device)
            # First frame: [w0, w1] = [1, 0], so the fused cost is C_t itself.
            first = torch.tensor([1.0, 0.0], dtype=weights.dtype, device=weights.device).view(1, 2, 1, 1)
            weights = tag(weights * valid + first * (1 - valid), "fusion_weights")
            fused_cost = ops.entropy_fusion(cost1, warped_cost, weights, "fused_cost")
        else:
            fused_cost = cost1

        final_cost, _ = self.hourglass2(fused_cost, base)
        final_cost = tag(final_cost, "next_cost")
        logits_final = tag(self.head2(final_cost), "logits_final")
        final_entropy = ops.entropy(logits_final, "next_entropy")
        disparity = ops.disparity_regression(logits_final, "disparity")

        new_state = State(fused_l, fused_r, final_cost, final_entropy, torch.ones_like(state.valid))
        aux = {"flow": sf}
        if self.training:
            aux["disp0"] = regress_disparity(self.head0(cost0), cfg.max_disp)
            aux["disp1"] = regress_disparity(logits1, cfg.max_disp)
        return disparity, new_state, aux

    def forward(self, voxel_left, voxel_right, state: State | None = None):
        return self.step(voxel_left, voxel_right, state)


def build_network(cfg: TESConfig) -> TESNet:
    return TESNet(cfg)


def graph_weights(path) -> dict[str, torch.Tensor]:
    """The weights inside an exported ``model.onnx``, by state-dict name.

    Initializers are named by their state-dict keys; the exporter stores a tensor that equals
    another once and names the copy through an ``Identity`` node (a residual block's two BatchNorm
    biases get identical Adam updates and stay equal), so those aliases are read back too.
    """
    import onnx
    from onnx import numpy_helper

    try:
        graph = onnx.load(str(path)).graph
    except OSError:
        raise
    except Exception as e:  # protobuf's DecodeError: not an ONNX file
        raise ValueError(f"{path}: not an ONNX model ({e})") from e
    tensors = {}
    for t in graph.initializer:
        name = t.name[len("net."):] if t.name.startswith("net.") else t.name
        tensors[name] = torch.from_numpy(numpy_helper.to_array(t).copy())
    by_graph_name = {t.name: tensors[t.name[len("net."):] if t.name.startswith("net.") else t.name]
                     for t in graph.initializer}
    for n in graph.node:
        if n.op_type == "Identity" and n.input[0] in by_graph_name and n.output[0].startswith("net."):
            tensors.setdefault(n.output[0][len("net."):], by_graph_name[n.input[0]])
    return tensors


def load_weights(net: TESNet, path) -> None:
    """Load a safetensors state dict, or the weights of an exported ``model.onnx`` (which has no
    training-only head: ``head0`` keeps its initial values); names what does not match the network."""
    from safetensors.torch import load_file

    from_graph = str(path).endswith(".onnx")
    tensors = graph_weights(path) if from_graph else load_file(str(path))
    own = net.state_dict()
    missing = sorted(k for k in set(own) - set(tensors)
                     if not k.endswith(_BN_COUNTER) and not (from_graph and k.startswith(_TRAINING_ONLY)))
    unknown = sorted(set(tensors) - set(own))
    wrong = sorted(
        f"{k}: file {list(tensors[k].shape)} vs network {list(own[k].shape)}"
        for k in set(own) & set(tensors)
        if tuple(tensors[k].shape) != tuple(own[k].shape)
    )
    if missing or unknown or wrong:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)}: {missing[:8]}")
        if unknown:
            parts.append(f"unknown {len(unknown)}: {unknown[:8]}")
        if wrong:
            parts.append(f"wrong shape {len(wrong)}: {wrong[:8]}")
        raise ValueError(f"weights {path} do not fit network {net.cfg.name}: " + "; ".join(parts))
    net.load_state_dict(tensors, strict=False)


# BatchNorm's step counter: a training statistic no graph uses, so weight files leave it out.
_BN_COUNTER = "num_batches_tracked"
# The auxiliary head of the first cost volume's disparity (loss on D^0), absent from exported graphs.
_TRAINING_ONLY = ("head0.",)


def save_weights(net: TESNet, path) -> None:
    """The state dict without BatchNorm step counters: exactly the tensors the ONNX graph uses."""
    from safetensors.torch import save_file

    tensors = {k: v.detach().contiguous() for k, v in net.state_dict().items() if not k.endswith(_BN_COUNTER)}
    save_file(tensors, str(path))

"""The authors' released DSEC network (``--config dsec-official``), one time step at a time.

This is the network of the checkpoint ``checkpoints/dsec_best.tar`` of the authors' public
repository, rebuilt from the facts of their code: a PSMNet feature extractor on 15-bin voxel
grids, a 4-channel stereoscopic-flow head on the concatenated features, feature warping of the
previous fused features followed by a shared concat + conv fusion, the PSMNet concatenation cost
volume (192 disparities, 48 levels at 1/4), their 3D stack (``dres0``, ``dres1``, three
hourglasses, three classifiers), the cost-volume warp of the previous final cost followed by a
concat + squeeze block and the refinement hourglass, and trilinear upsampling + soft-argmin.

Module and attribute names follow theirs, so this network's ``state_dict`` keys are their
checkpoint's keys without DataParallel's ``module.`` prefix (:func:`load_checkpoint`).

What differs from their code, and why (docs/official-model.md):

- a stream step computes both their first-frame output (pred2, state out2) and the refined one
  (pred3, state out3) and selects with ``prev_valid`` by arithmetic (``v*a + (1-v)*b``, exact
  for v in {0, 1}), so one static ONNX graph serves every frame;
- their two-step cost warp (bilinear in x, y, then linear along disparity with border padding)
  is the ``tes`` operator CostVolumeWarp, which samples the same trilinear weights in one pass;
  their implementation normalises the flattened ``H*W`` row index to [-1, 1] in float32 and
  back, which leaks weights of order 1e-3 into neighbouring pixels at 120 x 160; we do not.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import ops
from .network import regress_disparity

FAMILY = "dsec-official"
# Two stride-2 stages in the encoder, two more in each hourglass: sizes are multiples of 16.
SIZE_MULTIPLE = 16
# The encoder's widest average pooling is 64 x 64 at 1/4 resolution.
LARGEST_POOL = 64


@dataclass(frozen=True)
class OfficialConfig:
    """The released network's fixed hyper-parameters (their ``config/dsec_infer.yaml``)."""

    name: str = FAMILY
    family: str = FAMILY
    representation: str = FAMILY  # the voxel grid it was trained on (tes-events chooses it)
    bins: int = 15
    max_disp: int = 192
    input_height: int = 480
    input_width: int = 640

    @property
    def disp_levels(self) -> int:
        return self.max_disp // 4

    @property
    def padded_size(self) -> tuple[int, int]:
        return self.input_height, self.input_width

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def validate(self) -> None:
        if self.max_disp % 16:
            raise ValueError(f"config {self.name}: max_disp {self.max_disp} must be a multiple of 16")


def load_official_config(raw: dict) -> OfficialConfig:
    fields = {f.name for f in dataclasses.fields(OfficialConfig)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ValueError(f"config {raw.get('name')}: unknown keys {unknown}")
    cfg = OfficialConfig(**raw)
    cfg.validate()
    return cfg


def check_size(h: int, w: int) -> None:
    """The padded sizes the network takes: multiples of 16, at least 256 (64 at 1/4)."""
    least = 4 * LARGEST_POOL
    bad = [f"{n} {v}" for n, v in (("height", h), ("width", w)) if v % SIZE_MULTIPLE or v < least]
    if bad:
        raise ValueError(
            f"size {h}x{w} does not fit {FAMILY}: height and width must be multiples of {SIZE_MULTIPLE} "
            f"and at least {least} (the encoder's {LARGEST_POOL}x{LARGEST_POOL} pooling at 1/4 resolution, "
            f"two stride-2 stages in each hourglass); got {', '.join(bad)}. Their DSEC size is 480x640"
        )


# ---------------------------------------------------------------------------------------------
# Building blocks, named as in their code so that the state-dict keys are theirs
# ---------------------------------------------------------------------------------------------


def convbn(cin, cout, k, stride, pad, dilation=1) -> nn.Sequential:
    """Conv2d (no bias) + BatchNorm2d; a dilated conv pads by its dilation."""
    pad = dilation if dilation > 1 else pad
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False), nn.BatchNorm2d(cout))


def convbn_3d(cin, cout, k=3, stride=1, pad=1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, k, stride, pad, bias=False), nn.BatchNorm3d(cout))


def conv_prelu(cin, cout) -> nn.Sequential:
    """The flow head's unit: 3x3 Conv2d with bias, BatchNorm2d, PReLU per channel."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=True), nn.BatchNorm2d(cout), nn.PReLU(cout))


class BasicBlock(nn.Module):
    """PSMNet residual block: no ReLU after the sum (as in their code)."""

    def __init__(self, cin, cout, stride, downsample, dilation):
        super().__init__()
        self.conv1 = nn.Sequential(convbn(cin, cout, 3, stride, 1, dilation), nn.ReLU(inplace=True))
        self.conv2 = convbn(cout, cout, 3, 1, 1, dilation)
        self.downsample = downsample

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return y + (x if self.downsample is None else self.downsample(x))


def _layer(cin, cout, blocks, stride, dilation) -> nn.Sequential:
    down = None
    if stride != 1 or cin != cout:
        down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
    return nn.Sequential(
        BasicBlock(cin, cout, stride, down, dilation), *[BasicBlock(cout, cout, 1, None, dilation) for _ in range(blocks - 1)]
    )


class FeatureExtraction(nn.Module):
    """PSMNet encoder: voxel grid [N,15,H,W] -> 32 channels at 1/4 resolution.

    Four average-pooling branches (64, 32, 16, 8 at 1/4 resolution) are upsampled bilinearly
    (align_corners False) and concatenated with layer2 and layer4: 64 + 128 + 4*32 = 320.
    """

    POOLS = (64, 32, 16, 8)  # branch1..branch4

    def __init__(self, bins: int):
        super().__init__()
        self.firstconv = nn.Sequential(
            convbn(bins, 32, 3, 2, 1), nn.ReLU(inplace=True),
            convbn(32, 32, 3, 1, 1), nn.ReLU(inplace=True),
            convbn(32, 32, 3, 1, 1), nn.ReLU(inplace=True),
        )
        self.layer1 = _layer(32, 32, 3, 1, 1)
        self.layer2 = _layer(32, 64, 16, 2, 1)
        self.layer3 = _layer(64, 128, 3, 1, 1)
        self.layer4 = _layer(128, 128, 3, 1, 2)
        for i, k in enumerate(self.POOLS, start=1):
            setattr(self, f"branch{i}", nn.Sequential(nn.AvgPool2d(k, k), convbn(128, 32, 1, 1, 0), nn.ReLU(inplace=True)))
        self.lastconv = nn.Sequential(convbn(320, 128, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(128, 32, 1, bias=False))

    def forward(self, x):
        raw = self.layer2(self.layer1(self.firstconv(x)))
        skip = self.layer4(self.layer3(raw))
        size = skip.shape[-2:]
        up = lambda b: F.interpolate(b(skip), size=size, mode="bilinear", align_corners=False)  # noqa: E731
        # Their concatenation order: raw, skip, branch4, branch3, branch2, branch1.
        pooled = [up(self.branch4), up(self.branch3), up(self.branch2), up(self.branch1)]
        return self.lastconv(torch.cat([raw, skip, *pooled], dim=1))


class FlowBlock(nn.Module):
    """Stereoscopic flow head on cat(F^L, F^R) (their ``IFBlock(64)``): eight conv-BN-PReLU units
    with a residual sum, then one conv-BN-PReLU to 4 channels [dxL, dxR, dyL, dyR] (1/4-res px)."""

    def __init__(self, c: int = 64):
        super().__init__()
        self.convblock = nn.Sequential(*[conv_prelu(c, c) for _ in range(8)])
        self.lastconv_new = conv_prelu(c, 4)

    def forward(self, x):
        return self.lastconv_new(self.convblock(x) + x)


class Hourglass(nn.Module):
    """PSMNet stacked-hourglass unit: 1/4 -> 1/8 -> 1/16 -> 1/8 -> 1/4, with the ``presqu`` /
    ``postsqu`` links of the previous hourglass. Returns (out, pre, post)."""

    def __init__(self, c: int):
        super().__init__()
        c2 = 2 * c
        self.conv1 = nn.Sequential(convbn_3d(c, c2, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = convbn_3d(c2, c2, 3, 1, 1)
        self.conv3 = nn.Sequential(convbn_3d(c2, c2, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(convbn_3d(c2, c2, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv5 = nn.Sequential(nn.ConvTranspose3d(c2, c2, 3, 2, 1, output_padding=1, bias=False), nn.BatchNorm3d(c2))
        self.conv6 = nn.Sequential(nn.ConvTranspose3d(c2, c, 3, 2, 1, output_padding=1, bias=False), nn.BatchNorm3d(c))

    def forward(self, x, presqu=None, postsqu=None):
        pre = self.conv2(self.conv1(x))
        pre = F.relu(pre if postsqu is None else pre + postsqu)
        out = self.conv4(self.conv3(pre))
        post = F.relu(self.conv5(out) + (pre if presqu is None else presqu))
        return self.conv6(post), pre, post


def classifier(c: int) -> nn.Sequential:
    return nn.Sequential(convbn_3d(c, c), nn.ReLU(inplace=True), nn.Conv3d(c, 1, 3, 1, 1, bias=False))


def psm_cost_volume(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """PSMNet concatenation volume: ``C[:Cf,d,h,w] = L[:,h,w]``, ``C[Cf:,d,h,w] = R[:,h,w-d]``,
    both zero where ``w < d`` (unlike the MVSEC family's volume, the left half is zeroed too).

    Written as a broadcast multiply by the 0/1 mask ``w >= d`` and one gather of the shifted
    columns: three nodes in ONNX instead of a pad and a concat per level, and exact.
    """
    w = left.shape[-1]
    d = torch.arange(levels, device=left.device).view(levels, 1)
    cols = torch.arange(w, device=left.device).view(1, w) - d  # [D, W]
    mask = (cols >= 0).to(left.dtype).view(1, 1, levels, 1, w)
    shifted = right[..., cols.clamp(min=0)]  # [N, C, H, D, W]
    return torch.cat([left.unsqueeze(2) * mask, shifted.permute(0, 1, 3, 2, 4) * mask], dim=1)


# ---------------------------------------------------------------------------------------------
# The network
# ---------------------------------------------------------------------------------------------

STATE_NAMES = ("feat_left", "feat_right", "cost", "valid")


@dataclass
class OfficialState:
    """What their inference loop carries: fused features (left, right) and the final cost."""

    feat_left: torch.Tensor  # [N, 32, H/4, W/4]
    feat_right: torch.Tensor
    cost: torch.Tensor  # [N, 32, D/4, H/4, W/4]: out2 after a first frame, out3 after a later one
    valid: torch.Tensor  # [N]: 1 when this state is real, 0 on a stream's first frame

    def as_tuple(self):
        return (self.feat_left, self.feat_right, self.cost, self.valid)

    def detach(self) -> "OfficialState":
        return OfficialState(*(t.detach() for t in self.as_tuple()))


class OfficialNet(nn.Module):
    """Their ``TESNet`` (``models/model_large.py``) with state as explicit tensors."""

    STATE_NAMES = STATE_NAMES
    FEATURES = 32
    COST = 32

    def __init__(self, cfg: OfficialConfig | None = None):
        super().__init__()
        cfg = cfg or OfficialConfig()
        cfg.validate()
        self.cfg = cfg
        c = self.COST
        self.feature_extraction = FeatureExtraction(cfg.bins)
        self.dres0 = nn.Sequential(convbn_3d(2 * self.FEATURES, c), nn.ReLU(inplace=True), convbn_3d(c, c), nn.ReLU(inplace=True))
        self.dres1 = nn.Sequential(convbn_3d(c, c), nn.ReLU(inplace=True), convbn_3d(c, c))
        self.dres2 = Hourglass(c)
        self.dres3 = Hourglass(c)
        self.dres4 = Hourglass(c)
        self.classif1 = classifier(c)
        self.classif2 = classifier(c)
        self.classif3 = classifier(c)
        self.of_block = FlowBlock(2 * self.FEATURES)
        self.fusion = nn.Sequential(convbn(2 * self.FEATURES, self.FEATURES, 3, 1, 1), nn.ReLU(inplace=True))
        self.cost_squeeze_block = nn.Sequential(convbn_3d(2 * c, c), nn.ReLU(inplace=True))

    # -- shapes ----------------------------------------------------------------------------

    def check_voxel(self, voxel: torch.Tensor, side: str) -> None:
        b = self.cfg.bins
        if voxel.dim() != 4 or voxel.shape[1] != b:
            raise ValueError(f"voxel_{side}: expected [N, {b}, H, W], got shape {list(voxel.shape)}")
        check_size(voxel.shape[2], voxel.shape[3])

    def state_shapes(self, n: int, h: int, w: int) -> dict[str, tuple[int, ...]]:
        h4, w4 = h // 4, w // 4
        return {
            "feat_left": (n, self.FEATURES, h4, w4),
            "feat_right": (n, self.FEATURES, h4, w4),
            "cost": (n, self.COST, self.cfg.disp_levels, h4, w4),
            "valid": (n,),
        }

    def initial_state(self, n: int, h: int, w: int, device=None, dtype=torch.float32) -> OfficialState:
        return OfficialState(*(torch.zeros(s, device=device, dtype=dtype) for s in self.state_shapes(n, h, w).values()))

    def state_from_tuple(self, tensors) -> OfficialState:
        return OfficialState(*tensors)

    # -- one time step -----------------------------------------------------------------------

    def step(self, voxel_left, voxel_right, state: OfficialState | None = None):
        """Returns ``(disparity [N,H,W], new_state, aux)``; ``aux["flow"]`` is [N,4,H/4,W/4]."""
        tag = ops.tag
        self.check_voxel(voxel_left, "left")
        self.check_voxel(voxel_right, "right")
        if voxel_left.shape != voxel_right.shape:
            raise ValueError(f"voxel_left {list(voxel_left.shape)} and voxel_right {list(voxel_right.shape)} differ")
        n, _, h, w = voxel_left.shape
        if state is None:
            state = self.initial_state(n, h, w, voxel_left.device, voxel_left.dtype)
        for name, shape in self.state_shapes(n, h, w).items():
            got = tuple(getattr(state, name).shape)
            if got != shape:
                raise ValueError(f"state.{name}: expected shape {list(shape)}, got {list(got)}")

        feat_l = tag(self.feature_extraction(voxel_left), "feat_left")
        feat_r = tag(self.feature_extraction(voxel_right), "feat_right")
        sf = tag(self.of_block(torch.cat([feat_l, feat_r], dim=1)), "flow")  # [dxL, dxR, dyL, dyR]
        flow_l = torch.cat([sf[:, 0:1], sf[:, 2:3]], dim=1)
        flow_r = torch.cat([sf[:, 1:2], sf[:, 3:4]], dim=1)

        # Their flow_warp is grid_sample, bilinear, zeros outside, align_corners: SpatialWarp (Eq. 1).
        warped_l = ops.spatial_warp(state.feat_left, flow_l, "warped_feat_left")
        warped_r = ops.spatial_warp(state.feat_right, flow_r, "warped_feat_right")
        fused_l = tag(self.fusion(torch.cat([feat_l, warped_l], dim=1)), "next_feat_left")
        fused_r = tag(self.fusion(torch.cat([feat_r, warped_r], dim=1)), "next_feat_right")

        volume = psm_cost_volume(fused_l, fused_r, self.cfg.disp_levels)
        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        out1, pre1, post1 = self.dres2(cost0)
        out1 = out1 + cost0
        out2, _, _ = self.dres3(out1, pre1, post1)
        out2 = tag(out2 + cost0, "cost_init")  # their cost2_, the first-frame state
        logits_init = tag(self.classif2(out2) + self.classif1(out1), "logits_init")  # pred2's

        # Their two-step cost warp of the previous final cost: CostVolumeWarp (Eq. 2-3).
        warped_cost = ops.cost_volume_warp(state.cost, sf, "warped_cost")
        squeezed = self.cost_squeeze_block(torch.cat([warped_cost, out2], dim=1))
        out3, _, _ = self.dres4(squeezed)
        out3 = tag(out3, "refined_cost")
        logits_final = tag(self.classif3(out3), "logits_final")  # pred3's

        # First frame (prev_valid = 0): pred2 and out2, as their loop does without a previous
        # cost; later frames pred3 and out3. Selecting the logits before the regression is exact
        # (v in {0, 1}) and regresses once: the full-resolution soft-argmin is ~8 % of a frame.
        v5 = state.valid.view(n, 1, 1, 1, 1)
        logits = logits_final * v5 + logits_init * (1 - v5)
        disparity = tag(regress_disparity(logits, self.cfg.max_disp), "disparity")
        next_cost = tag(out3 * v5 + out2 * (1 - v5), "next_cost")
        new_state = OfficialState(fused_l, fused_r, next_cost, torch.ones_like(state.valid))
        return disparity, new_state, {"flow": sf}

    def forward(self, voxel_left, voxel_right, state: OfficialState | None = None):
        return self.step(voxel_left, voxel_right, state)


# ---------------------------------------------------------------------------------------------
# Their checkpoint
# ---------------------------------------------------------------------------------------------

_BN_COUNTER = "num_batches_tracked"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read as this network's weights (the message says why)."""


def read_checkpoint(path) -> dict[str, torch.Tensor]:
    """The state dict of ``path``: a ``torch.save`` dict with ``state_dict`` (their layout), or a
    bare state dict; DataParallel's ``module.`` prefix is dropped. Loaded with
    ``weights_only=True``: a checkpoint can hold no code that runs."""
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise
    except Exception as e:  # noqa: BLE001 - the unpickler fails in many ways on a foreign file
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path}: not a readable torch file ({first})") from None
    state = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(
            f"checkpoint {path}: expected a dict of tensors, or a dict whose 'state_dict' is one"
        )
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}


def load_checkpoint(net: OfficialNet, path) -> dict[str, int]:
    """Load their checkpoint into ``net``; every tensor is mapped or the load is refused.

    Refuses, in one message, every missing, unexpected and mis-shaped tensor. BatchNorm step
    counters are accepted when present and not required (no graph uses them). Returns counts.
    """
    tensors = read_checkpoint(path)
    own = net.state_dict()
    missing = sorted(k for k in set(own) - set(tensors) if not k.endswith(_BN_COUNTER))
    unexpected = sorted(set(tensors) - set(own))
    wrong = sorted(
        f"{k} (checkpoint {list(tensors[k].shape)}, network {list(own[k].shape)})"
        for k in set(own) & set(tensors)
        if tuple(tensors[k].shape) != tuple(own[k].shape)
    )
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing: " + ", ".join(missing))
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected: " + ", ".join(unexpected))
        if wrong:
            parts.append(f"{len(wrong)} of the wrong shape: " + ", ".join(wrong))
        hint = ""
        if len(missing) > len(own) // 2:
            hint = " (is it a checkpoint of another network?)"
        raise CheckpointError(f"checkpoint {path} does not fit {FAMILY}{hint}: " + "; ".join(parts))
    net.load_state_dict(tensors, strict=False)
    return {"tensors": len(tensors), "network": len(own)}


def random_checkpoint_statistics(net: OfficialNet, seed: int) -> None:
    """Random BatchNorm statistics and affine terms, and a flow of about a pixel, so that an
    untrained network's tensors vary and every warp path (fractional, partly out of range) is
    exercised. The classifiers keep their initial scale: 192 disparities make the soft-argmin's
    rounding error grow with the logits' spread (docs/official-model.md)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) * 0.5 + 0.75)
                m.weight.copy_(1 + 0.1 * torch.randn(m.weight.shape, generator=g))
                m.bias.copy_(0.05 * torch.randn(m.bias.shape, generator=g))
        # A flow of around a pixel, partly out of range, fractional: every warp path is exercised.
        last = net.of_block.lastconv_new
        last[0].weight.mul_(0.2)
        last[1].bias.copy_(torch.tensor([1.3, 0.7, -0.4, 0.2]))
        last[2].weight.fill_(0.25)

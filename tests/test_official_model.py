"""The authors' released DSEC network (`--config dsec-official`): its warps against the `tes`
operators, its cost volume, the import of their checkpoint, and the refusals (bad checkpoints,
sizes the network cannot take). Torch only; the runtimes are in test_official_conformance.py."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from conftest import OFFICIAL_SEED, write_official_checkpoint
from tes_export import ops
from tes_export.official import CheckpointError, OfficialNet, check_size, load_checkpoint, psm_cost_volume

# -- their warps, written from their description, against the tes operators -------------------


def _sample(img, x, y):
    """grid_sample at pixel coordinates (align_corners), as their samplers call it."""
    h, w = img.shape[-2:]
    grid = torch.stack((2 * x / (w - 1) - 1, 2 * y / (h - 1) - 1), dim=-1)
    return grid


def their_flow_warp(feat, flow):
    """Backward bilinear warp by (dx, dy), zeros outside: their feature warp."""
    n, _, h, w = feat.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=feat.dtype), torch.arange(w, dtype=feat.dtype), indexing="ij")
    grid = _sample(feat, xs + flow[:, 0], ys + flow[:, 1])
    return F.grid_sample(feat, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def their_disp_warp(img, disp):
    """Sample each row at x - disp, border padding: their disparity warp."""
    n, _, h, w = img.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=img.dtype), torch.arange(w, dtype=img.dtype), indexing="ij")
    grid = _sample(img, xs - disp[:, 0], ys.expand(n, h, w))
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)


def their_cost_warp(cost, sf):
    """Their two steps: the previous cost warped spatially by the left flow (bilinear, zeros),
    then along disparity by the residual dxR(w - d) - dxL(w) (linear, border padding), each
    disparity's residual taken from dxR sampled at integer w - d with border padding."""
    n, c, d, h, w = cost.shape
    levels = torch.arange(d, dtype=cost.dtype).view(1, d, 1, 1).expand(n, d, h, w).reshape(n * d, 1, h, w)
    dx_r = sf[:, 1:2].expand(n, d, h, w).reshape(n * d, 1, h, w)
    right_at = their_disp_warp(dx_r, levels).view(n, d, h, w)
    residual = (right_at - sf[:, 0:1]).view(n, 1, d, h * w).transpose(2, 3)  # [N,1,HW,D]
    flow_l = torch.cat([sf[:, 0:1], sf[:, 2:3]], dim=1)
    spatial = their_flow_warp(cost.reshape(n, c * d, h, w), flow_l).view(n, c, d, h * w).transpose(2, 3)
    out = their_disp_warp(spatial, residual)  # [N,C,HW,D]
    return out.transpose(2, 3).reshape(n, c, d, h, w)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_their_cost_warp_is_cost_volume_warp(seed):
    # Flows of up to 4 px push samples out of the image (zeros) and d + dd out of [0, D-1]
    # (border); w - d < 0 takes dxR at column 0 (clamped). HW is small, so their float32
    # normalisation of the flattened row index is exact to ~1e-6.
    g = torch.Generator().manual_seed(seed)
    cost = torch.randn(1, 3, 6, 5, 7, generator=g)
    sf = (torch.rand(1, 4, 5, 7, generator=g) - 0.5) * 8
    sf[:, 1, :, :2] += 5.0  # residuals far below and above the disparity range
    want = their_cost_warp(cost, sf)
    got = ops.cost_volume_warp_ref(cost, sf)
    assert torch.allclose(got, want, atol=1e-5), float((got - want).abs().max())
    # Both border cases happened.
    dd = ops.disparity_flow(sf, 6) + torch.arange(6).view(1, 6, 1, 1)
    assert (dd < 0).any() and (dd > 5).any()


def test_their_feature_warp_is_spatial_warp():
    g = torch.Generator().manual_seed(3)
    feat = torch.randn(1, 4, 6, 9, generator=g)
    flow = (torch.rand(1, 2, 6, 9, generator=g) - 0.5) * 6
    assert torch.allclose(ops.spatial_warp_ref(feat, flow), their_flow_warp(feat, flow), atol=1e-6)


def test_cost_volume_zeroes_both_halves_left_of_d():
    g = torch.Generator().manual_seed(4)
    left, right = torch.randn(1, 3, 4, 10, generator=g), torch.randn(1, 3, 4, 10, generator=g)
    vol = psm_cost_volume(left, right, 6)
    for d in range(6):
        assert torch.equal(vol[:, :3, d, :, d:], left[..., d:])
        assert torch.equal(vol[:, 3:, d, :, d:], right[..., : 10 - d])
        assert not vol[:, :, d, :, :d].any()


# -- their checkpoint ----------------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["theirs", "bare"])
def test_checkpoint_in_their_layout_maps_every_tensor(tmp_path, layout):
    path = tmp_path / "dsec_best.tar"
    written = write_official_checkpoint(path, layout=layout)
    net = OfficialNet()
    counts = load_checkpoint(net, path)
    own = net.state_dict()
    assert counts["tensors"] == len(written) == len(own) == counts["network"]
    for k, v in written.items():
        assert torch.equal(own[k], v), k


def test_export_graph_holds_the_checkpoint(official_checkpoint, official_tes_export):
    # Every weight of the graph is the checkpoint's tensor of the same name (nothing was left at
    # its initial value), and every checkpoint tensor the graph needs is there.
    written = write_official_checkpoint(official_checkpoint.parent / "again.tar")
    graph = load_file(str(official_tes_export / "weights.safetensors"))
    assert graph, "no initializers"
    for k, v in graph.items():
        assert k in written, f"graph initializer {k} is not a checkpoint tensor"
        assert torch.equal(v, written[k]), k
    # BatchNorm step counters are the only tensors no graph reads; torch's exporter may share
    # equal tensors under one name, so a few others may be missing by name but not by value.
    left = [k for k in written if k not in graph and not k.endswith("num_batches_tracked")]
    values = list(graph.values())
    for k in left:
        assert any(v.shape == written[k].shape and torch.equal(v, written[k]) for v in values), k


def test_checkpoint_with_renamed_missing_and_misshaped_tensors_lists_all_three(tmp_path):
    path = tmp_path / "ckpt.tar"
    write_official_checkpoint(path)
    obj = torch.load(path, weights_only=True)
    sd = obj["state_dict"]
    sd["module.dres0.0.0.weightt"] = sd.pop("module.dres0.0.0.weight")  # renamed
    del sd["module.classif3.2.weight"]  # missing
    sd["module.fusion.0.0.weight"] = torch.zeros(32, 63, 3, 3)  # wrong shape
    torch.save(obj, path)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(OfficialNet(), path)
    msg = str(e.value)
    for part in ("2 missing", "dres0.0.0.weight", "classif3.2.weight", "1 unexpected", "dres0.0.0.weightt",
                 "1 of the wrong shape", "fusion.0.0.weight (checkpoint [32, 63, 3, 3], network [32, 64, 3, 3])"):
        assert part in msg, (part, msg)


# -- bad input: one clear error each, nothing written ------------------------------------------------


class _Result:
    def __init__(self, returncode, stderr):
        self.returncode, self.stderr = returncode, stderr


@pytest.fixture
def export_cli(tmp_path, capsys):
    """`python -m tes_export export --config dsec-official ...` in-process (the CLI's main)."""
    from tes_export.export import main

    def run(*args):
        out = tmp_path / "out"
        capsys.readouterr()
        rc = main(["--config", "dsec-official", "--out", str(out), "--frames", "1", *map(str, args)])
        return _Result(rc, capsys.readouterr().err), out

    return run


def _assert_refused(r, out, *words):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    line = r.stderr.strip().splitlines()
    assert len(line) == 1 and line[0].startswith("error: "), r.stderr
    for w in words:
        assert w in line[0], (w, line[0])
    assert not out.exists()
    assert not any(p.name.startswith(".out.") for p in out.parent.iterdir())


def test_not_a_torch_file_is_refused(tmp_path, export_cli):
    bad = tmp_path / "notes.tar"
    bad.write_text("these are not weights\n")
    _assert_refused(*export_cli("--checkpoint", bad, "--size", "256x256"), "not a readable torch file")


def test_truncated_checkpoint_is_refused(tmp_path, export_cli):
    path = tmp_path / "dsec_best.tar"
    write_official_checkpoint(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _assert_refused(*export_cli("--checkpoint", path, "--size", "256x256"), "not a readable torch file")


def test_checkpoint_of_the_mvsec_family_is_refused(tmp_path, export_cli):
    from tes_export.config import load_config
    from tes_export.network import TESNet

    path = tmp_path / "mvsec.tar"
    net = TESNet(load_config("mvsec"))
    torch.save({"state_dict": {f"module.{k}": v for k, v in net.state_dict().items()}}, path)
    _assert_refused(*export_cli("--checkpoint", path, "--size", "256x256"),
                    "does not fit dsec-official (is it a checkpoint of another network?)", "missing", "unexpected")


def test_checkpoint_that_is_not_a_state_dict_is_refused(tmp_path, export_cli):
    path = tmp_path / "list.tar"
    torch.save([1, 2, 3], path)
    _assert_refused(*export_cli("--checkpoint", path, "--size", "256x256"), "expected a dict of tensors")


@pytest.mark.parametrize("size", ["240x320", "256x250", "480x648"])
def test_size_the_network_cannot_take_is_refused_before_export(tmp_path, size, export_cli):
    _assert_refused(*export_cli("--size", size), f"size {size} does not fit dsec-official",
                    "multiples of 16", "at least 256")


def test_valid_sizes():
    for h, w in [(256, 256), (480, 640), (272, 1024)]:
        check_size(h, w)
    with pytest.raises(ValueError):
        check_size(256, 264)
    # The network itself agrees: 16-multiples >= 256 run, with state shapes at 1/4.
    assert OfficialNet().state_shapes(1, 480, 640)["cost"] == (1, 32, 48, 120, 160)


def test_first_frame_is_pred2_later_frames_pred3(official_tes_export):
    from tes_export.network import regress_disparity

    golden = load_file(str(official_tes_export / "golden.safetensors"))
    from conftest import OFFICIAL_TEST_MAX_DISP

    pred = lambda f, name: regress_disparity(golden[f"{f}/{name}"], OFFICIAL_TEST_MAX_DISP)  # noqa: E731
    assert torch.equal(golden["f000/disparity"], pred("f000", "logits_init"))  # pred2
    assert torch.equal(golden["f000/next_cost"], golden["f000/cost_init"])  # out2
    for i in range(1, 6):
        f = f"f{i:03d}"
        assert torch.equal(golden[f"{f}/disparity"], pred(f, "logits_final")), f  # pred3
        assert torch.equal(golden[f"{f}/next_cost"], golden[f"{f}/refined_cost"]), f  # out3
        # ... and the two differ, so the rule is visible.
        assert (pred(f, "logits_init") - golden[f"{f}/disparity"]).abs().max() > 1e-2, f
    # The warped previous cost is real from frame 1 on.
    assert not golden["f000/warped_cost"].any() and golden["f001/warped_cost"].abs().max() > 1e-2
    assert OFFICIAL_SEED != 0

"""The TES network, its reference operators and the ONNX export (issue: network + export)."""

from __future__ import annotations

import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from safetensors.numpy import load_file

from tes_export import ops
from tes_export.config import load_config
from tes_export.export import export_package_dir
from tes_export.network import STATE_NAMES, TESNet, load_weights, save_weights

torch.manual_seed(0)


# ---------------------------------------------------------------------------------------------
# Reference operators against hand-computed cases
# ---------------------------------------------------------------------------------------------


def test_spatial_warp_zero_flow_is_identity():
    # float64: grid_sample's normalise/unnormalise round trip is exact to ~1e-15 there
    x = torch.randn(2, 3, 5, 7, dtype=torch.float64)
    y = ops.spatial_warp(x, torch.zeros(2, 2, 5, 7, dtype=torch.float64))
    torch.testing.assert_close(y, x, atol=1e-12, rtol=0)


def test_spatial_warp_integer_flow_is_exact_shift_with_zeros_outside():
    x = torch.randn(1, 2, 6, 8, dtype=torch.float64)
    flow = torch.zeros(1, 2, 6, 8, dtype=torch.float64)
    flow[:, 0] = 2.0  # sample x + 2
    flow[:, 1] = -1.0  # sample y - 1
    y = ops.spatial_warp(x, flow)
    expected = torch.zeros_like(x)
    expected[:, :, 1:, : 8 - 2] = x[:, :, :-1, 2:]
    torch.testing.assert_close(y, expected, atol=1e-12, rtol=0)


def test_spatial_warp_fractional_is_bilinear():
    x = torch.arange(12.0).view(1, 1, 3, 4)
    flow = torch.zeros(1, 2, 3, 4)
    flow[0, 0, 1, 1] = 0.25  # between (1,1)=5 and (1,2)=6
    flow[0, 1, 1, 1] = 0.5  # halfway to row 2: (2,1)=9, (2,2)=10
    y = ops.spatial_warp(x, flow)
    top = 0.75 * 5 + 0.25 * 6
    bottom = 0.75 * 9 + 0.25 * 10
    assert y[0, 0, 1, 1].item() == pytest.approx(0.5 * top + 0.5 * bottom, abs=1e-6)
    # Half a pixel outside the left border: the outside neighbour contributes 0.
    flow2 = torch.zeros(1, 2, 3, 4)
    flow2[0, 0, 0, 0] = -0.5
    assert ops.spatial_warp(x, flow2)[0, 0, 0, 0].item() == pytest.approx(0.5 * 0.0, abs=1e-6)
    flow2[0, 0, 0, 1] = -0.5
    assert ops.spatial_warp(x, flow2)[0, 0, 0, 1].item() == pytest.approx(0.5 * 0 + 0.5 * 1, abs=1e-6)


def test_spatial_warp_far_outside_is_zero():
    x = torch.randn(1, 3, 4, 4)
    flow = torch.full((1, 2, 4, 4), 100.0)
    assert ops.spatial_warp(x, flow).abs().max().item() == 0.0


def naive_cost_volume_warp(cost: np.ndarray, sf: np.ndarray) -> np.ndarray:
    """docs/spec.md's CostVolumeWarp written as loops (independent of the torch implementation)."""
    n, c, d_, h_, w_ = cost.shape
    out = np.zeros_like(cost)
    for b in range(n):
        for d in range(d_):
            for h in range(h_):
                for w in range(w_):
                    dxl, dyl = sf[b, 0, h, w], sf[b, 2, h, w]
                    dxr = sf[b, 1, h, min(max(w - d, 0), w_ - 1)]
                    zd = min(max(d + dxl - dxr, 0.0), d_ - 1.0)
                    zy, zx = h + dyl, w + dxl
                    d0, y0, x0 = math.floor(zd), math.floor(zy), math.floor(zx)
                    acc = np.zeros(c)
                    for dd in (0, 1):
                        for yy in (0, 1):
                            for xx in (0, 1):
                                di, yi, xi = d0 + dd, y0 + yy, x0 + xx
                                wt = (
                                    (1 - abs(zd - di)) * (1 - abs(zy - yi)) * (1 - abs(zx - xi))
                                )
                                if wt <= 0 or not (0 <= yi < h_ and 0 <= xi < w_):
                                    continue
                                if not 0 <= di < d_:
                                    continue
                                acc += wt * cost[b, :, di, yi, xi]
                    out[b, :, d, h, w] = acc
    return out


def test_cost_volume_warp_matches_naive_loops():
    g = torch.Generator().manual_seed(3)
    cost = torch.randn(1, 2, 5, 4, 6, generator=g, dtype=torch.float64)
    sf = torch.randn(1, 4, 4, 6, generator=g, dtype=torch.float64) * 1.7  # fractional, some out of range
    sf[0, 1, 0, 0] = 9.0  # large dxR: dd far below 0, exercises the disparity clamp
    sf[0, 0, 1, 2] = 6.5  # dd far above D-1
    y = ops.cost_volume_warp(cost, sf).numpy()
    ref = naive_cost_volume_warp(cost.numpy(), sf.numpy())
    np.testing.assert_allclose(y, ref, atol=1e-10)


def test_cost_volume_warp_zero_flow_is_identity():
    cost = torch.randn(1, 3, 4, 5, 6, dtype=torch.float64)
    sf = torch.zeros(1, 4, 5, 6, dtype=torch.float64)
    torch.testing.assert_close(ops.cost_volume_warp(cost, sf), cost, atol=1e-12, rtol=0)


def test_entropy_uniform_onehot_and_extreme():
    d = 12
    assert torch.allclose(ops.entropy(torch.zeros(1, 1, d, 2, 3)), torch.full((1, 1, 2, 3), math.log(d)))
    onehot = torch.full((1, 1, d, 2, 3), -1e4)
    onehot[:, :, 4] = 1e4
    e = ops.entropy(onehot)
    assert torch.isfinite(e).all() and e.abs().max().item() < 1e-6
    mixed = torch.randn(1, 1, d, 2, 3) * 1e4
    assert torch.isfinite(ops.entropy(mixed)).all()


def test_entropy_fusion_is_weighted_sum():
    c, wc = torch.randn(1, 2, 3, 4, 5), torch.randn(1, 2, 3, 4, 5)
    w = torch.rand(1, 2, 4, 5)
    y = ops.entropy_fusion(c, wc, w)
    h, x = 2, 3
    assert y[0, 1, 2, h, x].item() == pytest.approx(
        w[0, 0, h, x].item() * c[0, 1, 2, h, x].item() + w[0, 1, h, x].item() * wc[0, 1, 2, h, x].item(), abs=1e-6
    )


def test_disparity_regression_hand_cases_and_standard_form():
    # Flat logits: uniform over D = 4d disparities, mean (D - 1) / 2.
    assert torch.allclose(ops.disparity_regression(torch.zeros(1, 1, 3, 2, 2)), torch.full((1, 8, 8), 5.5))
    # One level j far above the others: the upsampled column peaks equally at 4j + 1 and 4j + 2
    # (7/8 of level j each), so the soft argmin is 4j + 1.5.
    logits = torch.zeros(1, 1, 4, 2, 3)
    logits[:, :, 2] = 1e3
    assert torch.allclose(ops.disparity_regression(logits), torch.full((1, 8, 12), 9.5))
    # The --ops standard graph's form (exp of the max-shifted logits) is the same function.
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 1, 12, 3, 5, generator=g, dtype=torch.float64) * 20
    torch.testing.assert_close(ops._disparity_regression_standard(logits), ops.disparity_regression_ref(logits),
                               atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="1 channel"):
        ops.disparity_regression(torch.zeros(1, 2, 3, 2, 2))


def test_gradcheck_each_op():
    g = torch.Generator().manual_seed(0)
    dt = torch.float64
    x = torch.randn(1, 2, 4, 5, generator=g, dtype=dt, requires_grad=True)
    # keep samples away from integer coordinates, where bilinear is not differentiable
    flow = (torch.rand(1, 2, 4, 5, generator=g, dtype=dt) * 0.8 + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(ops.spatial_warp, (x, flow))
    cost = torch.randn(1, 2, 3, 4, 5, generator=g, dtype=dt, requires_grad=True)
    sf = torch.rand(1, 4, 4, 5, generator=g, dtype=dt) * 0.3
    sf[:, 0] += 0.45  # dd = dxL - dxR stays fractional and inside [0, D-1] away from integers
    sf.requires_grad_()
    assert torch.autograd.gradcheck(ops.cost_volume_warp, (cost, sf))
    logits = torch.randn(1, 1, 6, 2, 3, generator=g, dtype=dt, requires_grad=True)
    assert torch.autograd.gradcheck(ops.entropy, (logits,))
    wc = torch.randn(1, 2, 3, 4, 5, generator=g, dtype=dt, requires_grad=True)
    w = torch.rand(1, 2, 4, 5, generator=g, dtype=dt, requires_grad=True)
    assert torch.autograd.gradcheck(ops.entropy_fusion, (cost, wc, w))


# ---------------------------------------------------------------------------------------------
# The network
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["mvsec", "dsec"])
def test_configurations_build_with_documented_shapes(name):
    cfg = load_config(name)
    net = TESNet(cfg).eval()
    h, w = cfg.padded_size
    assert (h, w) == {"mvsec": (264, 348), "dsec": (480, 648)}[name]
    # The meta device computes shapes only, so the DSEC check does not cost a 9 s frame.
    net = net.to("meta")
    x = torch.zeros(1, cfg.bins, h, w, device="meta")
    with torch.no_grad():
        disp, state, aux = net.step(x, x)
    assert tuple(disp.shape) == (1, h, w)
    assert tuple(aux["flow"].shape) == (1, 4, h // 4, w // 4)
    d4 = cfg.max_disp // 4
    assert tuple(state.cost.shape) == (1, cfg.cost_channels, d4, h // 4, w // 4)
    assert tuple(state.feat_left.shape) == (1, cfg.feature_channels, h // 4, w // 4)
    assert tuple(state.entropy.shape) == (1, 1, h // 4, w // 4)


def test_mvsec_parameters_match_table_b1():
    net = TESNet(load_config("mvsec"))
    params = sum(p.numel() for n, p in net.named_parameters() if not n.startswith("head0"))
    assert abs(params - 1.04e6) / 1.04e6 < 0.02


def _small_net(seed=0):
    from tes_export.export import golden_weights

    torch.manual_seed(seed)
    net = TESNet(load_config("mvsec")).eval()
    golden_weights(net, seed)
    return net


def test_stream_state_changes_output_and_reset_reproduces_frame0():
    net = _small_net()
    g = torch.Generator().manual_seed(1)
    frames = [(torch.randn(1, 5, 72, 96, generator=g), torch.randn(1, 5, 72, 96, generator=g)) for _ in range(4)]
    with torch.no_grad():
        state, outs = None, []
        for vl, vr in frames:
            d, state, _ = net.step(vl, vr, state)
            outs.append(d)
        # Frame 3 with its carried state differs from frame 3 alone
        alone, _, _ = net.step(*frames[3], None)
        assert (alone - outs[3]).abs().max().item() > 1e-3
        # A reset (state=None) reproduces frame 0 exactly
        again, _, _ = net.step(*frames[0], None)
    torch.testing.assert_close(again, outs[0], atol=0, rtol=0)


def test_bad_inputs_name_the_expected_shape():
    net = _small_net()
    with pytest.raises(ValueError, match=r"\[N, 5, H, W\]"):
        net.step(torch.zeros(5, 72, 96), torch.zeros(5, 72, 96))
    with pytest.raises(ValueError, match=r"\[N, 5, H, W\]"):
        net.step(torch.zeros(1, 4, 72, 96), torch.zeros(1, 4, 72, 96))
    with pytest.raises(ValueError, match=r"multiples of 12"):
        net.step(torch.zeros(1, 5, 70, 96), torch.zeros(1, 5, 70, 96))
    with pytest.raises(ValueError, match="differ"):
        net.step(torch.zeros(1, 5, 72, 96), torch.zeros(1, 5, 84, 96))
    with pytest.raises(ValueError, match="unknown config 'kitti'"):
        load_config("kitti")


def test_weights_that_do_not_fit_name_the_mismatch(tmp_path):
    net = _small_net()
    path = tmp_path / "w.safetensors"
    save_weights(net, path)
    dsec = TESNet(load_config("dsec"))
    with pytest.raises(ValueError, match="wrong shape") as e:
        load_weights(dsec, path)
    assert "aggregation.conv0.0.0.weight: file [12, 24, 3, 3, 3] vs network [32, 64, 3, 3, 3]" in str(e.value)
    from safetensors.torch import load_file as load_t, save_file

    t = load_t(str(path))
    t.pop("flow.flow1.bias")
    t["extra.weight"] = torch.zeros(1)
    save_file(t, str(tmp_path / "w2.safetensors"))
    with pytest.raises(ValueError, match=r"missing 1: \['flow.flow1.bias'\].*unknown 1: \['extra.weight'\]"):
        load_weights(net, tmp_path / "w2.safetensors")


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------


@pytest.fixture()
def standard_export(mvsec_standard_export):
    return mvsec_standard_export


@pytest.fixture()
def tes_export_dir(mvsec_tes_export):
    return mvsec_tes_export


def test_standard_export_matches_torch_in_onnxruntime(standard_export):
    golden = load_file(str(standard_export / "golden.safetensors"))
    sess = ort.InferenceSession(str(standard_export / "model.onnx"), providers=["CPUExecutionProvider"])
    out_names = [o.name for o in sess.get_outputs()]
    state = {f"prev_{n}": golden[f"f000/prev_{n}"] for n in STATE_NAMES}
    for i in range(8):
        f = f"f{i:03d}/"
        feeds = dict(state, voxel_left=golden[f + "voxel_left"], voxel_right=golden[f + "voxel_right"])
        out = dict(zip(out_names, sess.run(None, feeds)))
        np.testing.assert_allclose(out["disparity"], golden[f + "disparity"], atol=1e-4, rtol=0)
        np.testing.assert_allclose(out["flow"], golden[f + "flow"], atol=1e-4, rtol=0)
        state = {f"prev_{n}": out[f"next_{n}"] for n in STATE_NAMES}
    # The clip is temporal: state carried changed the answer after frame 0
    assert np.abs(golden["f007/disparity"] - golden["f000/disparity"]).max() > 1e-3
    assert np.abs(golden["f003/warped_cost"]).max() > 0


def test_standard_export_names_every_intermediate(standard_export):
    model = onnx.load(str(standard_export / "model.onnx"))
    produced = {o for n in model.graph.node for o in n.output}
    for name in ["feat_left", "flow", "warped_feat_left", "cost_init", "logits1", "entropy",
                 "warped_entropy", "warped_cost", "fusion_weights", "fused_cost", "next_cost",
                 "logits_final", "next_entropy", "disparity"]:
        assert name in produced, name
    assert not any(n.domain == "tes" for n in model.graph.node)
    golden = load_file(str(standard_export / "golden.safetensors"))
    assert "f005/warped_entropy" in golden and "f000/prev_cost" in golden


def test_tes_export_passes_checker_and_holds_tes_nodes(tes_export_dir):
    model = onnx.load(str(tes_export_dir / "model.onnx"))
    onnx.checker.check_model(model)
    tes_nodes = [n.op_type for n in model.graph.node if n.domain == "tes"]
    assert tes_nodes == ["SpatialWarp", "SpatialWarp", "CostVolumeWarp", "Entropy", "SpatialWarp",
                         "EntropyFusion", "Entropy", "DisparityRegression"]
    assert {(o.domain, o.version) for o in model.opset_import} >= {("tes", 1), ("", 20)}
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["tes.ops"] == "tes" and '"max_disp": 48' in meta["tes.config"]
    # Weights are named as the torch state dict
    inits = {i.name for i in model.graph.initializer}
    assert "encoder.conv0.0.0.weight" in inits


def test_export_rejects_bad_size(tmp_path):
    with pytest.raises(ValueError, match="multiples of 12"):
        export_package_dir("mvsec", tmp_path / "x", size=(70, 96))
    assert not (tmp_path / "x").exists()
    assert not list(tmp_path.iterdir())

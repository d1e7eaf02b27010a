"""``export --graph-only``: the graph without initializer values, filled back by the weights file
(what ``tes convert --weights`` does) gives the full export, initializer for initializer; and the
weights inside an exported graph read back into the network (``load_weights(net, model.onnx)``)."""

from __future__ import annotations

import onnx
import pytest
import torch
from onnx import numpy_helper
from safetensors.numpy import load_file

from tes_export import export
from tes_export.config import load_config
from tes_export.network import TESNet, load_weights


def test_graph_only_export_refills_to_the_full_export(tmp_path):
    export.export_package_dir("mvsec", tmp_path / "full", size=(72, 72), golden="none")
    export.export_package_dir("mvsec", tmp_path / "bare", size=(72, 72), golden="none", graph_only=True)
    assert not (tmp_path / "bare" / "golden.safetensors").exists()
    full = onnx.load(str(tmp_path / "full" / "model.onnx"))
    bare = onnx.load(str(tmp_path / "bare" / "model.onnx"))
    assert (tmp_path / "bare" / "model.onnx").stat().st_size * 10 < (tmp_path / "full" / "model.onnx").stat().st_size
    assert [n.SerializeToString() for n in bare.graph.node] == [n.SerializeToString() for n in full.graph.node]
    weights = load_file(str(tmp_path / "bare" / "weights.safetensors"))
    assert [t.name for t in bare.graph.initializer] == [t.name for t in full.graph.initializer]
    for b, f in zip(bare.graph.initializer, full.graph.initializer):
        assert not b.raw_data and list(b.dims) == list(f.dims) and b.data_type == f.data_type
        assert (weights[b.name] == numpy_helper.to_array(f)).all()


def test_weights_read_back_from_an_exported_graph(tmp_path):
    """Weights written into model.onnx and read back by name: every tensor but the training-only
    head0, the residual blocks' two equal BatchNorm biases (one initializer and an Identity alias
    in the graph, as after training: their Adam updates are identical) included."""
    from tes_export.network import save_weights

    cfg = load_config("mvsec")
    torch.manual_seed(0)
    ref = TESNet(cfg).eval()
    export.golden_weights(ref, 0)
    with torch.no_grad():
        for block in ("encoder.conv2.0", "encoder.conv3.0"):
            b = torch.randn(ref.get_parameter(f"{block}.conv2.1.bias").shape)
            ref.get_parameter(f"{block}.conv2.1.bias").copy_(b)
            ref.get_parameter(f"{block}.shortcut.1.bias").copy_(b)
    save_weights(ref, tmp_path / "w.safetensors")
    export.export_package_dir("mvsec", tmp_path / "full", weights=tmp_path / "w.safetensors", size=(72, 72),
                              golden="none")
    graph = onnx.load(str(tmp_path / "full" / "model.onnx")).graph
    assert any(n.op_type == "Identity" and n.output[0].endswith("shortcut.1.bias") for n in graph.node)
    torch.manual_seed(1)  # other initial values: whatever is not read back shows
    net = TESNet(cfg).eval()
    load_weights(net, tmp_path / "full" / "model.onnx")
    got, want = net.state_dict(), ref.state_dict()
    differs = sorted(k for k in want if not torch.equal(got[k], want[k]) and not k.endswith("num_batches_tracked"))
    assert differs and all(k.startswith("head0.") for k in differs)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not an ONNX model"):
        load_weights(net, bad)

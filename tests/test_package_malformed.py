"""Malformed input to `tes convert` / package loading: each case gives a clear error, a
non-zero exit of the `tes` binary, and no output directory."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest
from onnx import helper

from test_package_common import branches_graph, init, model, run_tes, vi


def convert_fails(tmp_path, data: bytes, *needles):
    src = tmp_path / "m.onnx"
    src.write_bytes(data)
    out = tmp_path / "pkg"
    r = run_tes("convert", src, "--out", out)
    assert r.returncode != 0, r.stdout
    for n in needles:
        assert n in r.stderr, r.stderr
    assert not out.exists()
    assert not any(p.name.startswith(".tes-convert-") for p in tmp_path.iterdir()), "temporary dir left behind"
    return r.stderr


def test_truncated_file(tmp_path):
    data = branches_graph().SerializeToString()
    convert_fails(tmp_path, data[: len(data) // 2], "cannot decode the ONNX protobuf")


def test_random_bytes(tmp_path):
    data = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    convert_fails(tmp_path, data, "error:")


def test_unsupported_opset(tmp_path):
    m = branches_graph()
    m.opset_import[0].version = 9
    convert_fails(tmp_path, m.SerializeToString(), "standard ONNX opset 9")


def test_unsupported_tes_version(tmp_path):
    m = branches_graph()
    m.opset_import[1].version = 2
    convert_fails(tmp_path, m.SerializeToString(), "domain `tes` version 2")


def test_cycle(tmp_path):
    nodes = [
        helper.make_node("Add", ["x", "b"], ["a"], name="n1"),
        helper.make_node("Relu", ["a"], ["b"], name="n2"),
    ]
    m = model(nodes, [vi("x", [1, 2])], [vi("b", [1, 2])], tes=False)
    convert_fails(tmp_path, m.SerializeToString(), "cycle", "`n1`", "`n2`")


def test_dangling_name(tmp_path):
    nodes = [helper.make_node("Add", ["x", "ghost"], ["y"], name="add")]
    m = model(nodes, [vi("x", [1, 2])], [vi("y", [1, 2])], tes=False)
    convert_fails(tmp_path, m.SerializeToString(), "dangling", "`ghost`")


def test_duplicate_tensor_names(tmp_path):
    nodes = [
        helper.make_node("Relu", ["x"], ["y"], name="r1"),
        helper.make_node("Sigmoid", ["x"], ["y"], name="r2"),
    ]
    m = model(nodes, [vi("x", [1, 2])], [vi("y", [1, 2])], tes=False)
    convert_fails(tmp_path, m.SerializeToString(), "duplicate names", "`y` is produced by both `r1` and `r2`")


def test_duplicate_node_and_initializer_names(tmp_path):
    nodes = [
        helper.make_node("Add", ["x", "c"], ["y"], name="same"),
        helper.make_node("Relu", ["y"], ["z"], name="same"),
    ]
    inits = [init("c", np.ones((1, 2), np.float32)), init("c", np.zeros((1, 2), np.float32))]
    m = model(nodes, [vi("x", [1, 2])], [vi("z", [1, 2])], inits, tes=False)
    convert_fails(tmp_path, m.SerializeToString(), "node name `same` is used twice", "initializer `c` appears twice")


@pytest.mark.parametrize("op,n_in", [("SpatialWarp", 1), ("SpatialWarp", 3), ("Entropy", 2), ("EntropyFusion", 2),
                                     ("CostVolumeWarp", 1), ("DisparityRegression", 2)])
def test_tes_op_with_wrong_arity(tmp_path, op, n_in):
    ins = [f"i{k}" for k in range(n_in)]
    nodes = [helper.make_node(op, ins, ["y"], name="bad", domain="tes")]
    m = model(nodes, [vi(i, [1, 1, 2, 2]) for i in ins], [vi("y", [1, 1, 2, 2])])
    convert_fails(tmp_path, m.SerializeToString(), f"node `bad` ({op})", f"found {n_in} input(s)")


def test_unknown_tes_op_and_domain(tmp_path):
    m = model([helper.make_node("Warp", ["x"], ["y"], name="w", domain="tes")], [vi("x", [1])], [vi("y", [1])])
    convert_fails(tmp_path, m.SerializeToString(), "unknown tes operator `Warp`")
    shutil.rmtree(tmp_path / "pkg", ignore_errors=True)
    m = model([helper.make_node("Gelu", ["x"], ["y"], name="g", domain="com.microsoft")], [vi("x", [1])], [vi("y", [1])])
    convert_fails(tmp_path, m.SerializeToString(), "domain `com.microsoft`")


def test_state_contract(tmp_path):
    m = branches_graph()
    del m.metadata_props[:]
    m.metadata_props.add(key="tes.states", value=json.dumps([{"input": "prev_logits", "output": "z"}]))
    convert_fails(tmp_path, m.SerializeToString(), "state contract", "does not pair `prev_X` with `next_X`")


def test_existing_output_is_not_overwritten(tmp_path):
    (tmp_path / "pkg").mkdir()
    onnx.save(branches_graph(), tmp_path / "m.onnx")
    r = run_tes("convert", tmp_path / "m.onnx", "--out", tmp_path / "pkg")
    assert r.returncode != 0 and "already exists" in r.stderr
    assert list((tmp_path / "pkg").iterdir()) == []


@pytest.fixture()
def pkg(tmp_path):
    onnx.save(branches_graph(), tmp_path / "m.onnx")
    run_tes("convert", tmp_path / "m.onnx", "--out", tmp_path / "pkg", check=True)
    return tmp_path / "pkg"


def test_tampered_subgraph_is_refused(pkg):
    assert run_tes("inspect", pkg).returncode == 0
    p = pkg / "subgraph_01.onnx"
    data = bytearray(p.read_bytes())
    data[-1] ^= 1
    p.write_bytes(bytes(data))
    r = run_tes("inspect", pkg)
    assert r.returncode != 0
    assert "checksum mismatch for subgraph_01.onnx" in r.stderr


def test_bad_checksum_in_manifest_is_refused(pkg):
    m = json.loads((pkg / "manifest.json").read_text())
    m["files"]["fused.onnx"] = "0" * 64
    (pkg / "manifest.json").write_text(json.dumps(m))
    r = run_tes("inspect", pkg)
    assert r.returncode != 0 and "checksum mismatch for fused.onnx" in r.stderr


def test_unknown_format_version_is_refused(pkg):
    m = json.loads((pkg / "manifest.json").read_text())
    m["format_version"] = 99
    (pkg / "manifest.json").write_text(json.dumps(m))
    r = run_tes("inspect", pkg)
    assert r.returncode != 0 and "unsupported package format version 99" in r.stderr


def test_path_escape_in_manifest_is_refused(pkg):
    m = json.loads((pkg / "manifest.json").read_text())
    m["plan"][0]["file"] = "../m.onnx"
    (pkg / "manifest.json").write_text(json.dumps(m))
    r = run_tes("inspect", pkg)
    assert r.returncode != 0 and "invalid file name `../m.onnx`" in r.stderr

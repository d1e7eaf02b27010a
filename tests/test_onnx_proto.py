"""tes-onnx's fixture `every_field.onnx` is what the `onnx` package writes for a model with every
field of onnx.proto set: regenerated here from the installed `onnx`, it must equal the committed
file (so `cargo test -p tes-onnx`'s byte-for-byte round trip checks the schema of this `onnx`)."""

import importlib.util
import subprocess
import sys

from conftest import ROOT

FIXTURE_DIR = ROOT / "crates" / "tes-onnx" / "tests"


def _generator():
    spec = importlib.util.spec_from_file_location("make_every_field", FIXTURE_DIR / "make_every_field.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_field_is_set():
    _, missing = _generator().every_field_model()
    assert missing == []


def test_committed_fixture_is_current(tmp_path):
    out = tmp_path / "every_field.onnx"
    subprocess.run([sys.executable, str(FIXTURE_DIR / "make_every_field.py"), str(out)], check=True)
    assert out.read_bytes() == (FIXTURE_DIR / "every_field.onnx").read_bytes(), (
        "the installed onnx writes a different every_field.onnx: rerun make_every_field.py and "
        "cargo test -p tes-onnx (a schema change may need new fields in crates/tes-onnx)"
    )


def test_fixture_parses_with_onnx():
    import onnx

    m = onnx.load_model_from_string((FIXTURE_DIR / "every_field.onnx").read_bytes())
    assert m.functions and m.graph.node and m.graph.node[0].device_configurations

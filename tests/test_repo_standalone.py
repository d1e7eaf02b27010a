"""The repository stands alone: no tracked file points at a file outside the checkout."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# A reference to a file beside the checkout: the old design document, or a path that climbs
# out of the repository from its root.
OUTSIDE = re.compile(r"DESIGN\.md|(?<![\w./])\.\./shared\b")


def tracked_text_files():
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    for name in out.splitlines():
        path = ROOT / name
        if path.suffix in {".onnx", ".safetensors", ".png", ".npy", ".npz", ".h5", ".lock"} or not path.is_file():
            continue
        try:
            yield name, path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue


def test_no_file_points_outside_the_repository():
    hits = [
        f"{name}:{i + 1}: {line.strip()}"
        for name, text in tracked_text_files()
        for i, line in enumerate(text.splitlines())
        if OUTSIDE.search(line) and name != "tests/test_repo_standalone.py"
    ]
    assert not hits, "references outside the repository:\n" + "\n".join(hits)


def test_the_pattern_finds_what_it_must():
    assert OUTSIDE.search("see ../shared/DESIGN.md")
    assert OUTSIDE.search('the contract of `DESIGN.md`')
    assert not OUTSIDE.search("docs/spec.md section 2")

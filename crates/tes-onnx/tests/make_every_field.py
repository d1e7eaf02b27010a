"""Writes `every_field.onnx`: a ModelProto in which every field of every message of onnx.proto
is set, with non-default values (proto2 keeps a field set to its default; our plain-value types
would not), every choice of every oneof taken somewhere. It is written by the `onnx` package's
protobuf, the reference encoder; `roundtrip.rs` checks that tes-onnx decodes and re-encodes it
to the same bytes (no field dropped, same numbers, types and packing).

    python crates/tes-onnx/tests/make_every_field.py [OUT]

tests/test_onnx_proto.py regenerates it and compares with the committed file.
"""

import sys
from pathlib import Path

from google.protobuf.descriptor import FieldDescriptor as F
from onnx import ModelProto

# A message type appears at most this many times on one path from the root: recursive types
# (a graph in a node's attribute, a sequence of a type) are entered again, not forever.
MAX_REPEATS = 2


def _scalar(f, k):
    """A non-default value of field `f`'s type, varied by `k`."""
    n = f.number + k
    if f.type in (F.TYPE_INT64, F.TYPE_INT32, F.TYPE_UINT64, F.TYPE_UINT32):
        return n + 1
    if f.type in (F.TYPE_FLOAT, F.TYPE_DOUBLE):
        return n + 0.5
    if f.type == F.TYPE_STRING:
        return f"{f.name}-{k}"
    if f.type == F.TYPE_BYTES:
        return f"{f.name}-{k}".encode()
    if f.type == F.TYPE_ENUM:
        values = [v.number for v in f.enum_type.values if v.number != 0]
        return values[k % len(values)]
    raise TypeError(f"{f.full_name}: type {f.type}")


def fill(msg, path, choice, seen):
    """Sets every field of `msg` (one member per oneof: the `choice`-th); `path` holds the
    message types above it. `seen` collects the full names of the fields set."""
    d = msg.DESCRIPTOR
    path = path + [d.full_name]
    for f in d.fields:
        if f.containing_oneof is not None:
            members = f.containing_oneof.fields
            if members[choice % len(members)] is not f:
                continue
        if f.message_type is not None:
            if path.count(f.message_type.full_name) >= MAX_REPEATS:
                continue
            if f.is_repeated:
                # One element per oneof choice of the element type, so each is taken.
                n = max([1] + [len(o.fields) for o in f.message_type.oneofs])
                for k in range(n):
                    fill(getattr(msg, f.name).add(), path, k, seen)
            else:
                fill(getattr(msg, f.name), path, choice, seen)
        elif f.is_repeated:
            getattr(msg, f.name).extend([_scalar(f, 0), _scalar(f, 1)])
        else:
            setattr(msg, f.name, _scalar(f, choice))
        seen.add(f.full_name)


def all_fields(desc, out=None):
    """Full names of every field reachable from `desc`."""
    out = set() if out is None else out
    for f in desc.fields:
        if f.full_name in out:
            continue
        out.add(f.full_name)
        if f.message_type is not None:
            all_fields(f.message_type, out)
    return out


def every_field_model():
    """The model and whether every field was set (the names not set)."""
    m = ModelProto()
    seen = set()
    fill(m, [], 0, seen)
    return m, sorted(all_fields(ModelProto.DESCRIPTOR) - seen)


def main():
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("every_field.onnx")
    m, missing = every_field_model()
    if missing:
        sys.exit(f"fields not set: {missing}")
    out.write_bytes(m.SerializeToString(deterministic=True))
    print(f"wrote {out} ({out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
